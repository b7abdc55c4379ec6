"""One point of a sweep, as a Dask worker runs it: what ``corral sim`` does, in a
temporary directory.

The point's scenario arrives as a plain dict (a remote worker needs no scenario file).
It is validated and synthesised, run by the in-process engine into ``session.mcap``
(``runtime="engine"``, the same calls as ``corral sim``) or by a lockstep swarm of agent
processes (``runtime="lockstep"``, the same as ``corral swarm``; its agents read the
scenario from a TOML file written for them), and the summary is computed from that file
by :func:`corral.summary.summarize`: so a point's ``summary.json`` is the one ``corral
sim`` writes for the same scenario, byte for byte. The directory is removed afterwards;
the session's bytes come back only when asked for (``--keep-sessions``).

Writing the file and summarising it is not slower than summarising records kept in
memory: on the paper scenario, 2 s simulated, recording and summarising through the file
took 142 ms against 138 ms in memory, and at 15 s 0.73 s against 0.97 s (decoding the
records is most of either); so the file it is, which keeps one code path.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from agent.errors import CorralError

__all__ = ["RUNTIMES", "PointOutcome", "run_point"]

RUNTIMES = ("engine", "lockstep")


@dataclass(frozen=True)
class PointOutcome:
    """What a worker sends back: ``summary_json`` (the text of ``summary.json``) when
    ``status`` is ``"ok"``, else the one-line ``message``; ``wall_s`` the point's own
    wall time in the worker; ``session`` the MCAP bytes if kept."""

    status: str
    wall_s: float
    summary_json: str | None = None
    message: str | None = None
    session: bytes | None = None


def one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if isinstance(exc, CorralError) else f"{type(exc).__name__}: {text}"


def run_point(raw: dict[str, Any], src: str, runtime: str = "engine",
              keep_session: bool = False) -> PointOutcome:
    """Run one point to its summary; a scenario or synthesis that fails is an ``error``
    outcome with the one-line message, never an exception. Blocks for the run."""
    t0 = time.perf_counter()
    try:
        with tempfile.TemporaryDirectory(prefix="corral-point-") as tmp:
            session = _run(raw, src, runtime, Path(tmp))
            from corral.summary import summarize, summary_json

            text = summary_json(summarize(session))
            blob = session.read_bytes() if keep_session else None
    except CorralError as exc:
        return PointOutcome("error", time.perf_counter() - t0, message=one_line(exc))
    return PointOutcome("ok", time.perf_counter() - t0, summary_json=text, session=blob)


def _run(raw: dict[str, Any], src: str, runtime: str, out: Path) -> Path:
    from agent.graph import check_scenario_graphs
    from agent.observer import discretise_observer
    from agent.scenario import scenario_from_dict
    from agent.synthesis import synthesise
    from corral.session import SessionMeta

    sc = scenario_from_dict(raw, src)
    gains = synthesise(sc)
    obs = discretise_observer(sc.S, sc.dt_s)
    check_scenario_graphs(sc, obs.Phi, obs.Gamma0)
    if runtime == "lockstep":
        import tomli_w

        from corral.swarm import run_swarm

        path = out / "scenario.toml"
        path.write_text(tomli_w.dumps(raw), encoding="utf-8")
        return run_swarm(sc, str(path), [], out, "lockstep").session
    if runtime != "engine":
        raise CorralError(f"--runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    from agent.engine import Engine
    from corral.session import SessionWriter

    session = out / "session.mcap"
    meta = SessionMeta(swarm=sc.swarm, clock="sim", scenario=dict(sc.resolved),
                       followers=sc.follower_ids, leaders=sc.leader_ids,
                       position=sc.position, dt_s=sc.dt_s)
    with SessionWriter(session, metadata=meta) as writer:
        Engine(sc, gains).run(sink=writer.write)
    return session

"""Run the benchmarks, print a table per section, write bench/results.json.

``python -m bench [--quick] [SECTION ...]`` (``make bench``: all of them, about 7 minutes
on two cores; ``--quick``: about a minute). Sections:

* costs -- what one wake-up and one Zenoh message cost on this machine (the floor);
* latency -- beacon one-way latency, raw zenoh-python against Corral's bus, peer to peer
  and through ``corral router``;
* realtime_capacity -- agent processes at 100 Hz: deadline misses, CPU and memory per
  agent, beside a bare 100 Hz sleep loop (the machine's own misses);
* engine -- ``corral sim``'s engine, agent-steps per second, 10 to 10,000 followers;
* paper -- the paper scenario across triggers, hold models, coupling laws and switching:
  broadcasts, containment error, settle times, IAE;
* lockstep -- the paper scenario as a 7-process lockstep swarm against ``corral sim``,
  and generated swarms of 8 to 64 agent processes;
* realtime -- the paper scenario as a realtime swarm;
* mavlink -- vehicles through the bridge at 50 Hz (``bench/bench_mavlink.py``);
* sessions -- recorder throughput, replay and ``--verify`` speed
  (``bench/bench_sessions.py``);
* safety -- the safety filter's CPU per follower-period at 4, 16 and 64 neighbours, beside
  the unfiltered follower period; the QP solvers it was chosen from; the batch form
  (``bench/bench_safety.py``);
* sweep -- ``corral sweep`` on 1 and 2 workers, its overhead per point and its driver's
  memory over 10,000 points (``bench/bench_sweep.py``).

Each timing is a median over repeats, with min and max where repeated; each section's
wall time is printed and kept in results.json.
"""

from __future__ import annotations

import argparse
import functools
import json
import platform
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


def _timed(fn: Callable[[], Any], repeats: int) -> tuple[float, float, float, Any]:
    times, last = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        last = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), max(times), last


def bench_engine(quick: bool) -> list[dict[str, Any]]:
    from agent.engine import Engine
    from agent.generate import generated_scenario
    from agent.synthesis import synthesise

    rows = []
    for p in (10, 100, 1000) if quick else (10, 100, 1000, 10000):
        duration = 2.0 if p >= 1000 else 5.0
        sc = generated_scenario(p, overrides={"duration_s": duration})
        gains = synthesise(sc)
        med, lo, hi, _ = _timed(lambda sc=sc, gains=gains: Engine(sc, gains).run(), 1 if quick else 3)
        rows.append({"followers": p, "sim_s": duration, "wall_s": med, "wall_min_s": lo,
                     "wall_max_s": hi, "agent_steps_per_s": p * sc.ticks / med,
                     "x_realtime": duration / med})
    return rows


def _sim_summary(overrides: list[str]) -> dict[str, Any]:
    from corral.cli import main

    with tempfile.TemporaryDirectory() as d:
        argv = ["sim", str(PAPER), "--out", d, "--quiet"]
        for o in overrides:
            argv += ["--set", o]
        if main(argv) != 0:
            raise SystemExit(f"corral sim failed for {overrides}")
        return json.loads((Path(d) / "summary.json").read_text())  # type: ignore[no-any-return]


def bench_paper_matrix(quick: bool) -> list[dict[str, Any]]:
    rows = []
    triggers = {"periodic": ["trigger.rule=periodic"],
                "relative-zoh": ["trigger.rule=relative", "trigger.hold=zoh"],
                "relative-model": ["trigger.rule=relative", "trigger.hold=model"],
                "mixed-zoh": ["trigger.rule=mixed", "trigger.hold=zoh"],
                "mixed-model": ["trigger.rule=mixed", "trigger.hold=model"]}
    for switching in ("fixed",) if quick else ("schedule", "fixed"):
        for law in ("fixed",) if quick else ("fixed", "variable"):
            for tname, tset in triggers.items():
                s = _sim_summary([f"topology.switching={switching}", f"coupling.law={law}", *tset])
                rows.append({
                    "switching": switching, "coupling": law, "trigger": tname,
                    "containment_error_final": s["containment_error_final"],
                    "hull_x_max_final": max(v["final"] for v in s["hull_distance_x"].values()),
                    "hull_eta_max_final": max(v["final"] for v in s["hull_distance_eta"].values()),
                    "settle_x_s": s["settle_time_s"]["x"], "settle_eta_s": s["settle_time_s"]["eta"],
                    "iae": s["iae"], "bcast_per_follower_s": s["broadcasts_per_follower_per_s"],
                    "min_inter_event_s": min(v for v in s["min_inter_event_s"].values() if v),
                    "min_pairwise_distance": s["min_pairwise_distance"],
                })
    return rows


def _clock_run(out: Path) -> tuple[int, float]:
    """Periods and seconds of the run proper, as the clock logged them (start-up and the
    wait for hellos excluded)."""
    line = next(ln for ln in (out / "logs" / "clock.log").read_text().splitlines()
                if ln.startswith("clock:"))
    words = line.split()
    return int(words[1]), float(words[4])


@functools.cache
def _short_run() -> dict[str, Any]:
    """A 20-period paper swarm, run once per bench: the CPU of start-up, hello and stop."""
    return _swarm_run(PAPER, ["duration_s=0.2"])


def _agent_startup_cpu() -> float:
    """CPU seconds an agent process spends on start-up, synthesis and joining (the median
    agent of :func:`_short_run`); taken off each agent's CPU to get its CPU while running."""
    return float(_short_run()["agent_cpu_s_median"])


def _swarm_run(path: Path, overrides: list[str], clock: str = "lockstep",
               startup_cpu_s: float = 0.0) -> dict[str, Any]:
    """One ``corral swarm`` run with its processes' CPU and memory (and, realtime, the
    session's deadline misses)."""
    from agent.scenario import load_scenario
    from bench._procs import ProcSampler
    from corral.summary import summarize
    from corral.swarm import run_swarm

    sc = load_scenario(path, overrides)
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out"
        bare = _BareLoop() if clock == "realtime" else None
        try:
            with ProcSampler(str(out)) as procs:
                t0 = time.perf_counter()
                res = run_swarm(sc, str(path), overrides, out, clock=clock)
                wall = time.perf_counter() - t0
        finally:
            beside = bare.stop() if bare is not None else None
        ticks, run_s = _clock_run(out)
        row: dict[str, Any] = {"ticks": ticks, "run_s": run_s, "wall_incl_startup_s": wall}
        if clock == "lockstep":
            row["ticks_per_s"] = ticks / run_s
            row["x_realtime"] = row["ticks_per_s"] * sc.dt_s
        else:
            s = summarize(res.session)
            periods = s["ticks"] * len(sc.followers)
            misses = sum(s["deadline_misses"].values())
            assert beside is not None
            row |= {"follower_periods": periods, "deadline_misses": misses,
                    "miss_rate": misses / max(1, periods),
                    "bare_loop_miss_rate": beside["miss_rate"],
                    "containment_error_final": s["containment_error_final"]}
        row |= procs.summary(run_s, startup_cpu_s)
    return row


def _spread(rows: list[dict[str, Any]], key: str) -> dict[str, float]:
    values = [r[key] for r in rows]
    return {key: statistics.median(values), f"{key}_min": min(values), f"{key}_max": max(values)}


def _recorded_sim() -> None:
    """What ``corral sim`` times: the engine writing the whole session to MCAP."""
    from agent.engine import Engine
    from agent.scenario import load_scenario
    from agent.synthesis import synthesise
    from corral.session import SessionMeta, SessionWriter

    sc = load_scenario(PAPER)
    meta = SessionMeta(swarm=sc.swarm, clock="sim", scenario=dict(sc.resolved),
                       followers=sc.follower_ids, leaders=sc.leader_ids,
                       position=sc.position, dt_s=sc.dt_s)
    with tempfile.TemporaryDirectory() as d, SessionWriter(Path(d) / "s.mcap", metadata=meta) as w:
        Engine(sc, synthesise(sc)).run(sink=w.write)


def bench_lockstep(quick: bool) -> list[dict[str, Any]]:
    """The paper scenario as a 7-process lockstep swarm beside ``corral sim`` of it; then
    generated scenarios of 8, 16, 32 and 64 agent processes (3 leaders + followers)."""
    from agent.generate import generated_scenario, to_toml

    rows = []
    sim_x = 15.0 / _timed(_recorded_sim, 1 if quick else 3)[0]
    short, startup = _short_run(), _agent_startup_cpu()  # taken off the runs below
    runs = [_swarm_run(PAPER, [], startup_cpu_s=startup) for _ in range(1 if quick else 3)]
    cpu_tick_ms = statistics.median(
        1e3 * (r["cpu_s_total"] - short["cpu_s_total"]) / (r["ticks"] - short["ticks"]) for r in runs)
    rows.append({"scenario": "paper", "agents": 7, "repeats": len(runs),
                 "cpu_ms_per_period": cpu_tick_ms,
                 **_spread(runs, "x_realtime"), "ticks_per_s": statistics.median(
                     r["ticks_per_s"] for r in runs),
                 "corral_sim_x_realtime": sim_x,
                 "ratio_to_sim": statistics.median(r["x_realtime"] for r in runs) / sim_x,
                 **{k: runs[0][k] for k in ("agent_cpu_pct_median", "agent_rss_mib_median")}})
    family = (8,) if quick else (8, 16, 32, 64)
    duration = 1.0 if quick else 3.0
    for agents in family:
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / f"gen{agents}.toml"
            sc = generated_scenario(agents - 3, overrides={"duration_s": duration})
            path.write_text(to_toml(dict(sc.resolved)))
            repeats = 1 if quick or agents >= 64 else (3 if agents <= 16 else 2)
            runs = [_swarm_run(path, [], startup_cpu_s=startup) for _ in range(repeats)]
        rows.append({"scenario": f"generated-{agents - 3}", "agents": agents, "repeats": repeats,
                     **_spread(runs, "x_realtime"), "ticks_per_s": statistics.median(
                         r["ticks_per_s"] for r in runs),
                     "cpu_ms_per_period": None, "corral_sim_x_realtime": None,
                     "ratio_to_sim": None,
                     **{k: runs[0][k] for k in ("agent_cpu_pct_median", "agent_rss_mib_median")}})
    return rows


def bench_realtime(quick: bool) -> list[dict[str, Any]]:
    """The paper scenario (fixed graph) as a realtime swarm at 100 Hz."""
    duration = 3.0 if quick else 15.0
    row = _swarm_run(PAPER, ["topology.switching=fixed", f"duration_s={duration}"],
                     clock="realtime", startup_cpu_s=_agent_startup_cpu())
    return [{"agents": 7, "rate_hz": 100, **row}]


def bench_latency(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_latency import run

    return run(1000, 1) if quick else run(3000, 3)


_BARE_LOOP = """
import sys, time
from agent.realtime import sleep_until
period, n = 10_000_000, int(sys.argv[1])
epoch = time.time_ns() + 100_000_000
for k in range(n):
    sleep_until(epoch + k * period)
    print(time.time_ns() - (epoch + k * period), flush=True)
"""


def _lateness(late_ns: list[int]) -> dict[str, Any]:
    from bench._procs import pct

    late = sorted(late_ns)
    misses = sum(1 for x in late if x > 10_000_000)
    return {"periods": len(late), "misses": misses, "miss_rate": misses / max(1, len(late)),
            "late_p99_ms": pct(late, 0.99) / 1e6 if late else None}


class _BareLoop:
    """The machine's own floor, beside a run: a process that only sleeps to each 100 Hz
    period (as an agent does) and notes how late it woke. A wake-up more than a period
    late is a deadline miss no agent could have avoided."""

    def __init__(self, max_s: float = 300.0) -> None:
        import subprocess

        self.proc = subprocess.Popen([sys.executable, "-c", _BARE_LOOP, str(round(max_s * 100))],
                                     stdout=subprocess.PIPE, text=True, cwd=ROOT)

    def stop(self) -> dict[str, Any]:
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=30)
        return _lateness([int(x) for x in out.split("\n")[:-1]])  # whole lines only


def _bare_loop(seconds: float) -> dict[str, Any]:
    loop = _BareLoop(seconds)
    loop.proc.wait(timeout=seconds + 30)
    f = loop.stop()
    return {"agents": 0, "rate_hz": 100, "follower_periods": f["periods"],
            "deadline_misses": f["misses"], "miss_rate": f["miss_rate"],
            "late_p99_ms": f["late_p99_ms"]}


def bench_realtime_capacity(quick: bool) -> list[dict[str, Any]]:
    """Agent processes (followers of a generated scenario, plus 3 leaders) at 100 Hz, with
    each agent's CPU while running (its start-up taken off) and peak memory."""
    from agent.generate import generated_scenario, to_toml

    rows = [_bare_loop(3.0 if quick else 10.0)]
    startup = _agent_startup_cpu()
    for agents in (8,) if quick else (8, 12, 16, 24, 32, 64):
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "gen.toml"
            sc = generated_scenario(agents - 3, overrides={"duration_s": 3.0 if quick else 5.0})
            path.write_text(to_toml(dict(sc.resolved)))
            row = _swarm_run(path, [], clock="realtime", startup_cpu_s=startup)
        rows.append({"agents": agents, "rate_hz": 100, **row})
    return rows


def bench_mavlink(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_mavlink import run

    return run(quick)


def bench_costs(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_costs import run

    return run(quick)


def bench_sessions(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_sessions import run

    return run(quick)


def bench_safety(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_safety import run

    return run(quick)


def bench_sweep(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_sweep import run

    return run(quick)


SECTIONS: dict[str, Callable[[bool], list[dict[str, Any]]]] = {
    "costs": bench_costs,
    "latency": bench_latency,
    "realtime_capacity": bench_realtime_capacity,
    "engine": bench_engine,
    "paper": bench_paper_matrix,
    "lockstep": bench_lockstep,
    "realtime": bench_realtime,
    "mavlink": bench_mavlink,
    "sessions": bench_sessions,
    "safety": bench_safety,
    "sweep": bench_sweep,
}

#: the columns printed where a section's rows carry more (all of them go to results.json)
_RT = ("agents", "rate_hz", "follower_periods", "deadline_misses", "miss_rate",
       "bare_loop_miss_rate", "late_p99_ms",
       "agent_cpu_pct_median", "agent_cpu_pct_max", "agent_rss_mib_median", "wall_incl_startup_s")
COLUMNS: dict[str, tuple[str, ...]] = {
    "realtime": (*_RT, "containment_error_final"),
    "realtime_capacity": _RT,
    "mavlink": ("vehicles", "host", "loop", "telemetry_hz_min", "setpoint_hz_min", "miss_rate",
                "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "fresh_p99_ms",
                "stale_pct", "bridge_cpu_pct",
                "sim_cpu_pct", "load1", "sustained"),
    "safety": ("what", "neighbours", "kind", "followers", "us_call", "us_min", "us_max",
               "active", "qps", "infeasible", "err_max", "viol_max", "wrong",
               "neighbours_mean", "ms_period", "us_follower"),
}


def _print(name: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n## {name}")
    if not rows:
        return
    every = list(dict.fromkeys(c for r in rows for c in r))
    cols = [c for c in COLUMNS.get(name, tuple(every)) if c in every]
    fmt = [max(len(c), *(len(_cell(r.get(c, ""))) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, fmt, strict=True)))
    for r in rows:
        print("  ".join(_cell(r.get(c, "")).ljust(w) for c, w in zip(cols, fmt, strict=True)))


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench")
    ap.add_argument("sections", nargs="*", metavar="SECTION",
                    help=f"any of: {' '.join(SECTIONS)} (default: all)")
    ap.add_argument("--quick", action="store_true", help="smaller and fewer runs (about a minute)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results.json"))
    args = ap.parse_args(argv)
    unknown = [name for name in args.sections if name not in SECTIONS]
    if unknown:
        ap.error(f"unknown section {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    results: dict[str, Any] = {"machine": {"python": sys.version.split()[0],
                                           "platform": platform.platform(),
                                           "cpus": __import__("os").cpu_count()},
                               "quick": args.quick}
    took: dict[str, float] = {}
    for name in args.sections or list(SECTIONS):
        t0 = time.perf_counter()
        rows = SECTIONS[name](args.quick)
        took[name] = time.perf_counter() - t0
        results[name] = rows
        _print(name, rows)
        print(f"({name}: {took[name]:.0f} s)")
    results["seconds"] = took
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

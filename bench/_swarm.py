"""One ``corral swarm`` run as a user runs it, measured from outside: the bench's swarm rows.

:func:`swarm_run` starts ``python -m corral swarm`` as a process (the code of this checkout,
or of another one -- ``git worktree add /tmp/base <commit>`` -- for a baseline of earlier
code, run with this venv's interpreter and that checkout first on the path), samples the
CPU and memory of its processes from /proc while it runs (:class:`bench._procs.ProcSampler`),
and reads what the run says of itself: the periods and seconds of the run proper from the
clock's log (start-up and the hello wait excluded), the start-up from the launcher's last
line, the hosts from ``logs/hosts.txt``; realtime rows add the session's deadline misses
and, beside them, a bare sleep loop's (the machine's own misses in the same seconds);
``load_1min``, the higher of the one-minute load averages before and after the run.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

from bench._procs import ProcSampler, pct

ROOT = Path(__file__).resolve().parent.parent

_BARE_LOOP = """
import sys, time
from agent.realtime import sleep_until
period, n = int(sys.argv[1]), int(sys.argv[2])
epoch = time.time_ns() + 100_000_000
for k in range(n):
    sleep_until(epoch + k * period)
    print(time.time_ns() - (epoch + k * period), flush=True)
"""


class BareLoop:
    """The machine's own floor, beside a run: a process that only sleeps to each period
    (as an agent does) and notes how late it woke. A wake-up more than a period late is a
    deadline miss no agent could have avoided."""

    def __init__(self, rate_hz: float = 100.0, max_s: float = 300.0) -> None:
        self.period_ns = round(1e9 / rate_hz)
        self.proc = subprocess.Popen(
            [sys.executable, "-c", _BARE_LOOP, str(self.period_ns), str(round(max_s * rate_hz))],
            stdout=subprocess.PIPE, text=True, cwd=ROOT)

    def stop(self) -> dict[str, Any]:
        self.proc.terminate()
        out, _ = self.proc.communicate(timeout=30)
        late = sorted(int(x) for x in out.split("\n")[:-1])  # whole lines only
        misses = sum(1 for x in late if x > self.period_ns)
        return {"periods": len(late), "misses": misses, "miss_rate": misses / max(1, len(late)),
                "late_p99_ms": pct(late, 0.99) / 1e6 if late else None}


def bare_loop(seconds: float, rate_hz: float = 100.0) -> dict[str, Any]:
    """A bare loop alone for ``seconds``."""
    loop = BareLoop(rate_hz, seconds)
    loop.proc.wait(timeout=seconds + 30)
    return loop.stop()


def _clock_line(out: Path) -> tuple[int, float, float]:
    """Periods, seconds of the run proper and of the hello wait, as the clock logged them."""
    line = next(ln for ln in (out / "logs" / "clock.log").read_text().splitlines()
                if ln.startswith("clock:"))
    m = re.match(r"clock: (\d+) periods in ([\d.]+) s .* after ([\d.]+) s waiting", line)
    assert m, line
    return int(m[1]), float(m[2]), float(m[3])


def swarm_run(scenario: Path, overrides: list[str] | None = None, *, clock: str = "lockstep",
              hosts: str = "auto", code: Path = ROOT, bare_loop_hz: float | None = None,
              timeout_s: float = 1800.0) -> dict[str, Any]:
    """One run; a row of what it measured (see the module docstring). ``hosts``: the
    layout (``corral swarm --hosts``); code from before hosts has only ``per-agent``."""
    from agent.scenario import load_scenario
    from corral.summary import summarize

    sc = load_scenario(scenario, list(overrides or []))
    with tempfile.TemporaryDirectory() as d:
        out = Path(d) / "out"
        argv = [sys.executable, "-m", "corral", "swarm", str(scenario), "--out", str(out),
                *[a for o in overrides or [] for a in ("--set", o)]]
        if clock != "lockstep":
            argv += ["--clock", clock]
        if (code / "agent" / "host.py").exists():
            argv += ["--hosts", hosts]
        elif hosts != "per-agent":
            raise ValueError(f"{code} has no agent hosts: only --hosts per-agent")
        env = dict(os.environ, PYTHONPATH=str(code))
        load_before = os.getloadavg()[0]  # a shared machine: the load beside every figure
        bare = BareLoop(bare_loop_hz) if bare_loop_hz else None
        try:
            with ProcSampler(str(out)) as procs:
                done = subprocess.run(argv, env=env, cwd=code, capture_output=True, text=True,
                                      timeout=timeout_s)
        finally:
            beside = bare.stop() if bare is not None else None
        if done.returncode != 0:
            raise RuntimeError(f"corral swarm failed ({done.returncode}): {done.stderr[-2000:]}")
        ticks, run_s, hello_s = _clock_line(out)
        m = re.search(r"start-up ([\d.]+) s, ([\d.]+) s in all", done.stdout)
        hosts_txt = out / "logs" / "hosts.txt"
        layout = ([ln.split(": ", 1) for ln in hosts_txt.read_text().splitlines()]
                  if hosts_txt.exists() else [[a, a] for a in (*sc.leader_ids, *sc.follower_ids)])
        row: dict[str, Any] = {
            "agents": len(sc.followers) + len(sc.leaders), "hosts": hosts,
            "processes": len(layout), "code": "this" if code == ROOT else str(code),
            "ticks": ticks, "run_s": run_s, "ticks_per_s": ticks / run_s,
            "x_realtime": ticks / run_s * sc.dt_s,
            "startup_s": float(m[1]) if m else None, "wall_s": float(m[2]) if m else None,
            "hello_wait_s": hello_s,
            "load_1min": round(max(load_before, os.getloadavg()[0]), 1)}
        if clock == "realtime":
            s = summarize(out / "session.mcap")
            periods = s["ticks"] * len(sc.followers)
            misses = sum(s["deadline_misses"].values())
            assert beside is not None
            row |= {"rate_hz": round(1 / sc.dt_s), "follower_periods": periods,
                    "deadline_misses": misses, "miss_rate": misses / max(1, periods),
                    "bare_loop_miss_rate": beside["miss_rate"],
                    "bare_late_p99_ms": beside["late_p99_ms"],
                    "containment_error_final": s["containment_error_final"]}
        row |= procs.summary(run_s)
    return row

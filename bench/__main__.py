"""Run the benchmarks, print a table per section, write bench/results.json.

Sections: engine (corral sim agent-steps/s and speed over real time, 10..10,000
followers), lockstep (ticks/s of the paper scenario as a 7-process swarm), realtime
(deadline misses of a realtime swarm), communication and convergence (the paper
scenario's summary numbers across coupling laws, triggers, hold models, switching).
Each timing is a median over repeats, with min and max.
"""

from __future__ import annotations

import argparse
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
    from agent.cli import main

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
                "mixed-zoh": ["trigger.rule=mixed", "trigger.hold=zoh"],
                "mixed-model": ["trigger.rule=mixed", "trigger.hold=model"]}
    for switching in ("schedule", "fixed"):
        for law in ("fixed", "variable"):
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


def bench_lockstep(quick: bool) -> list[dict[str, Any]]:
    from agent.scenario import load_scenario
    from agent.swarm import run_swarm

    rows = []
    sc = load_scenario(PAPER)
    for _ in range(1 if quick else 3):
        with tempfile.TemporaryDirectory() as d:
            res = run_swarm(sc, str(PAPER), [], Path(d))
            clock_log = (Path(d) / "logs" / "clock.log").read_text()
        line = next(ln for ln in clock_log.splitlines() if ln.startswith("clock:"))
        ticks_s = float(line.split("(")[1].split()[0])
        rows.append({"agents": 7, "ticks": res.ticks, "ticks_per_s": ticks_s,
                     "x_realtime": ticks_s * sc.dt_s, "wall_incl_startup_s": res.wall_s})
    return rows


def bench_realtime(quick: bool) -> list[dict[str, Any]]:
    from agent.scenario import load_scenario
    from agent.swarm import run_swarm
    from bridge.summary import summarize

    rows = []
    duration = 5.0 if quick else 15.0
    overrides = ["topology.switching=fixed", f"duration_s={duration}"]
    sc = load_scenario(PAPER, overrides)
    with tempfile.TemporaryDirectory() as d:
        run_swarm(sc, str(PAPER), overrides, Path(d), clock="realtime")
        s = summarize(Path(d) / "session.mcap")
    misses = sum(s["deadline_misses"].values())
    rows.append({"agents": 7, "rate_hz": 1 / sc.dt_s, "periods": s["ticks"] * 4,
                 "deadline_misses": misses, "miss_rate": misses / max(1, s["ticks"] * 4),
                 "containment_error_final": s["containment_error_final"]})
    return rows


def bench_latency(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_latency import run

    return run(1000 if quick else 5000)


def bench_realtime_capacity(quick: bool) -> list[dict[str, Any]]:
    """Agent processes (followers of a generated scenario, plus 3 leaders) at 100 Hz."""
    from agent.generate import generated_scenario, to_toml
    from agent.scenario import load_scenario
    from agent.swarm import run_swarm
    from bridge.summary import summarize

    rows = []
    for p in (5, 13) if quick else (5, 13, 29, 61):
        with tempfile.TemporaryDirectory() as d:
            path = Path(d) / "gen.toml"
            path.write_text(to_toml(dict(generated_scenario(p, overrides={"duration_s": 5.0}).resolved)))
            sc = load_scenario(path)
            res = run_swarm(sc, str(path), [], Path(d) / "out", clock="realtime")
            s = summarize(res.session)
        misses = sum(s["deadline_misses"].values())
        periods = s["ticks"] * p
        rows.append({"agents": p + 3, "rate_hz": 100, "follower_periods": periods,
                     "deadline_misses": misses, "miss_rate": misses / max(1, periods),
                     "ticks_incomplete": s["ticks_incomplete"]})
    return rows


SECTIONS: dict[str, Callable[[bool], list[dict[str, Any]]]] = {
    "latency": bench_latency,
    "realtime_capacity": bench_realtime_capacity,
    "engine": bench_engine,
    "paper": bench_paper_matrix,
    "lockstep": bench_lockstep,
    "realtime": bench_realtime,
}


def _print(name: str, rows: list[dict[str, Any]]) -> None:
    print(f"\n## {name}")
    if not rows:
        return
    cols = list(rows[0])
    fmt = [max(len(c), *(len(_cell(r[c])) for r in rows)) for c in cols]
    print("  ".join(c.ljust(w) for c, w in zip(cols, fmt, strict=True)))
    for r in rows:
        print("  ".join(_cell(r[c]).ljust(w) for c, w in zip(cols, fmt, strict=True)))


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench")
    ap.add_argument("sections", nargs="*", choices=[*SECTIONS, []][:-1] or None)
    ap.add_argument("--quick", action="store_true", help="smaller and fewer runs (about a minute)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results.json"))
    args = ap.parse_args(argv)
    results: dict[str, Any] = {"machine": {"python": sys.version.split()[0],
                                           "platform": platform.platform(),
                                           "cpus": __import__("os").cpu_count()},
                               "quick": args.quick}
    for name in args.sections or list(SECTIONS):
        rows = SECTIONS[name](args.quick)
        results[name] = rows
        _print(name, rows)
    Path(args.out).write_text(json.dumps(results, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

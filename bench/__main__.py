"""Run the benchmarks, print a table per section, write bench/results.json.

``python -m bench [--quick] [SECTION ...]`` (``make bench``: all of them, about 7 minutes
on two cores; ``--quick``: about a minute). Sections:

* costs -- what one wake-up and one Zenoh message cost on this machine (the floor);
* latency -- beacon one-way latency, raw zenoh-python against Corral's bus, peer to peer
  and through ``corral router``;
* realtime_capacity -- generated swarms on the wall clock (64 agents at 100 Hz, 256 at
  20 Hz): deadline misses beside a bare sleep loop's (the machine's own misses), CPU and
  memory per host and per hosted agent;
* engine -- ``corral sim``'s engine, agent-steps per second, 10 to 10,000 followers;
* paper -- the paper scenario across triggers, hold models, coupling laws and switching:
  broadcasts, containment error, settle times, IAE;
* lockstep -- lockstep swarms as ``corral swarm`` runs them: the paper's 7 agents, 64 and
  1,000 generated ones, in the default layout, one process per agent (the baseline) and
  two hosts, start-up apart, each with the safety filter (the scenarios' default) and
  without it (``safety.enabled=false``: the scenarios as issue 13 measured them);
  ``--baseline DIR`` runs earlier code's beside them;
* realtime -- the paper scenario as a realtime swarm, default layout and per agent;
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


def _generated(d: str, followers: int, overrides: dict[str, Any],
               without: tuple[str, ...] = ()) -> Path:
    """A generated scenario (3 leaders and ``followers``) written where ``corral swarm``
    reads it, as ``python -m agent.generate`` writes one; ``without``: tables left out
    (for a baseline's code, which does not know them)."""
    from agent.generate import generated_scenario, to_toml

    table = dict(generated_scenario(followers, overrides=overrides).resolved)
    path = Path(d) / f"gen{followers + 3}{'-without-' + '-'.join(without) if without else ''}.toml"
    path.write_text(to_toml({k: v for k, v in table.items() if k not in without}))
    return path


def _row(figure: str, target: str, runs: list[dict[str, Any]], key: str = "x_realtime",
         **extra: Any) -> dict[str, Any]:
    """A table row: the median (min, max) of ``key`` over ``runs``, the first run's other
    figures, and the highest load average of any run (``load_1min``)."""
    loads = [r["load_1min"] for r in runs if "load_1min" in r]
    return {"figure": figure, "target": target, "repeats": len(runs), **_spread(runs, key),
            **{k: v for k, v in runs[0].items() if k != key},
            **({"load_1min": max(loads)} if loads else {}), **extra}


def bench_lockstep(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    """Lockstep swarms, as ``corral swarm`` runs them: the paper's 7 agents in the default
    layout, one process per agent (today's deployment layout, the baseline) and two hosts
    (one per core); generated swarms of 64 and 1,000 agents likewise; with ``baseline``
    (a checkout of earlier code), its one-process-per-agent runs in the same bench run.
    ``corral sim`` of the paper beside them."""
    from bench._swarm import swarm_run

    rows = []
    sim_x = 15.0 / _timed(_recorded_sim, 1 if quick else 3)[0]
    rep = 1 if quick else 3
    # issue 13's targets were set before the safety filter (issue 15) existed: each swarm
    # also as it was then, without the filter and its poses (OFF), the targets' rows
    off = ["safety.enabled=false"]
    rows.append(_row("paper, 7 agents, default layout (safety filter on)", "(with issue 15)",
                     [swarm_run(PAPER) for _ in range(rep)], corral_sim_x_realtime=sim_x))
    rows.append(_row("paper, 7 agents, default layout, safety.enabled=false", ">= 50x",
                     [swarm_run(PAPER, off) for _ in range(rep)]))
    rows.append(_row("paper, 7 agents, --hosts per-agent (safety filter on)", "(with issue 15)",
                     [swarm_run(PAPER, hosts="per-agent")]))
    rows.append(_row("paper, 7 agents, --hosts per-agent, safety.enabled=false", ">= 8x",
                     [swarm_run(PAPER, off, hosts="per-agent") for _ in range(rep)]))
    rows.append(_row("paper, 7 agents, --hosts 2, safety.enabled=false", "(layouts)",
                     [swarm_run(PAPER, off, hosts="2")]))
    if baseline is not None:
        rows.append(_row("paper, 7 agents, baseline code (per agent)", "(baseline)",
                         [swarm_run(PAPER, hosts="per-agent", code=baseline)
                          for _ in range(rep)]))
    with tempfile.TemporaryDirectory() as d:
        g64 = _generated(d, 61, {"duration_s": 1.0 if quick else 3.0})
        rows.append(_row("generated 64 agents, default layout (safety filter on)",
                         "(with issue 15)", [swarm_run(g64)]))
        rows.append(_row("generated 64 agents, default layout, safety.enabled=false",
                         ">= 10x; start-up <= 5 s",
                         [swarm_run(g64, off) for _ in range(1 if quick else 2)]))
        if not quick:
            rows.append(_row("generated 64 agents, --hosts 2, safety.enabled=false",
                             "(layouts)", [swarm_run(g64, off, hosts="2")]))
            rows.append(_row("generated 64 agents, --hosts per-agent, safety.enabled=false",
                             "(baseline layout)", [swarm_run(g64, off, hosts="per-agent")]))
            if baseline is not None:
                g64_then = _generated(d, 61, {"duration_s": 3.0}, without=("safety",))
                rows.append(_row("generated 64 agents, baseline code (per agent)", "(baseline)",
                                 [swarm_run(g64_then, hosts="per-agent", code=baseline)]))
        g1000 = _generated(d, 997, {"duration_s": 0.5 if quick else 2.0})
        rows.append(_row("generated 1,000 agents, default layout (safety filter on)",
                         "(with issue 15)", [swarm_run(g1000)]))
        rows.append(_row("generated 1,000 agents, default layout, safety.enabled=false",
                         ">= 0.5x", [swarm_run(g1000, off)]))
        if not quick:
            rows.append(_row("generated 1,000 agents, --hosts 2, safety.enabled=false",
                             "(layouts)", [swarm_run(g1000, off, hosts="2")]))
    return rows


def bench_realtime(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    """The paper scenario (fixed graph) as a realtime swarm at 100 Hz, default layout and
    one process per agent, a bare sleep loop beside each."""
    from bench._swarm import swarm_run

    sets = ["topology.switching=fixed", f"duration_s={3.0 if quick else 15.0}"]
    return [_row(f"paper, 7 agents, 100 Hz, {hosts}", "misses <= bare loop + 0.5 points",
                 [swarm_run(PAPER, sets, clock="realtime", hosts=hosts, bare_loop_hz=100)],
                 key="miss_rate") for hosts in ("auto", "per-agent")]


def bench_latency(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    from bench.bench_latency import run_with_baseline

    return run_with_baseline(1000, 1, baseline) if quick else run_with_baseline(3000, 3, baseline)


def bench_realtime_capacity(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    """Generated swarms on the wall clock: 64 agents at 100 Hz (default layout, and one
    process per agent, the baseline) and 256 at 20 Hz, each with a bare sleep loop at
    the same rate beside it (the machine's own misses in the same seconds); each host's
    CPU and memory, and memory per hosted agent."""
    from bench._swarm import bare_loop, swarm_run

    rows = [{"figure": "bare sleep loop alone, 100 Hz", "target": "(the floor)",
             **bare_loop(3.0 if quick else 10.0)}]
    off = ["safety.enabled=false"]  # as issue 13 measured them, before the filter

    def realtime(figure: str, target: str, scenario: Path, hz: int, overrides: list[str],
                 hosts: str = "auto") -> None:
        rows.append(_row(figure, target, [swarm_run(scenario, overrides, clock="realtime",
                                                    hosts=hosts, bare_loop_hz=hz)],
                         key="miss_rate"))

    with tempfile.TemporaryDirectory() as d:
        g64 = _generated(d, 61, {"duration_s": 3.0 if quick else 5.0})
        realtime("64 agents, 100 Hz, auto (safety filter on)", "(with issue 15)", g64, 100, [])
        realtime("64 agents, 100 Hz, auto, safety.enabled=false",
                 "misses <= bare loop + 0.5 points", g64, 100, off)
        if not quick:
            realtime("64 agents, 100 Hz, per-agent, safety.enabled=false", "(baseline)", g64,
                     100, off, hosts="per-agent")
        g256 = _generated(d, 253, {"duration_s": 5.0 if quick else 10.0, "dt_s": 0.05})
        realtime("256 agents, 20 Hz, auto (safety filter on)", "(with issue 15)", g256, 20, [])
        realtime("256 agents, 20 Hz, auto, safety.enabled=false",
                 "misses <= bare loop + 0.5 points; <= 15 MiB RSS per hosted agent", g256, 20,
                 off)
    return rows


def bench_mavlink(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_mavlink import run

    return run(quick)


def bench_costs(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_costs import run

    return run(quick)


def bench_sessions(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    from bench.bench_sessions import run

    return run(quick, baseline)


def bench_safety(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_safety import run

    return run(quick)


def bench_sweep(quick: bool) -> list[dict[str, Any]]:
    from bench.bench_sweep import run

    return run(quick)


#: the sections that can run a baseline of earlier code (``--baseline DIR``) beside theirs
_WITH_BASELINE = ("latency", "lockstep", "realtime", "realtime_capacity", "sessions")
SECTIONS: dict[str, Callable[..., list[dict[str, Any]]]] = {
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
_RT = ("figure", "target", "processes", "follower_periods", "deadline_misses", "miss_rate",
       "bare_loop_miss_rate", "bare_late_p99_ms", "late_p99_ms", "misses", "periods",
       "host_cpu_pct_median", "host_cpu_pct_max", "host_rss_mib_max", "rss_mib_per_agent",
       "recorder_cpu_s", "startup_s")
COLUMNS: dict[str, tuple[str, ...]] = {
    "lockstep": ("figure", "target", "repeats", "processes", "x_realtime", "x_realtime_min",
                 "x_realtime_max", "ticks_per_s", "run_s", "startup_s", "hello_wait_s",
                 "host_cpu_pct_median", "host_cpu_pct_max", "rss_mib_per_agent",
                 "host_rss_mib_max", "recorder_cpu_s", "launcher_cpu_s",
                 "corral_sim_x_realtime"),
    "realtime": (*_RT, "containment_error_final"),
    "realtime_capacity": _RT,
    "mavlink": ("vehicles", "host", "loop", "telemetry_hz_min", "setpoint_hz_min", "miss_rate",
                "latency_p50_ms", "latency_p99_ms", "latency_max_ms", "fresh_p99_ms",
                "stale_pct", "bridge_cpu_pct",
                "sim_cpu_pct", "load1", "sustained"),
    "safety": ("what", "neighbours", "kind", "followers", "us_call", "us_min", "us_max",
               "active", "qps", "infeasible", "err_max", "viol_max", "wrong",
               "neighbours_mean", "ms_period", "us_follower", "beacons_per_follower_s",
               "poses_per_follower_s", "safetys_per_follower_s", "pose_bytes_mean"),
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
    ap.add_argument("--baseline", type=Path, metavar="DIR",
                    help="a checkout of earlier code (git worktree add DIR COMMIT) whose "
                         "swarms run beside this code's in the lockstep and realtime "
                         "sections, with this venv")
    args = ap.parse_args(argv)
    unknown = [name for name in args.sections if name not in SECTIONS]
    if unknown:
        ap.error(f"unknown section {', '.join(unknown)}; choose from {', '.join(SECTIONS)}")
    results: dict[str, Any] = {"machine": {"python": sys.version.split()[0],
                                           "platform": platform.platform(),
                                           "cpus": __import__("os").cpu_count()},
                               "quick": args.quick,
                               "baseline": str(args.baseline) if args.baseline else None}
    took: dict[str, float] = {}
    for name in args.sections or list(SECTIONS):
        t0 = time.perf_counter()
        rows = (SECTIONS[name](args.quick, args.baseline) if name in _WITH_BASELINE
                else SECTIONS[name](args.quick))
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

"""``corral sweep``: scaling with workers, overhead per point, and the driver's memory
(targets: 2 workers >= 1.8x 1 worker on a 64-point sweep of the paper scenario; overhead
<= 50 ms a point; a 10,000-point sweep of a 2 s scenario with the driver under 500 MiB).

*speedup*: the same 64 points (``trigger.sigma`` x ``trigger.eps0``, 8 x 8, the paper
scenario, 15 s simulated) on a LocalCluster of 1 and of 2 worker processes, each into a
fresh directory; ``wall_s`` is the whole :func:`corral.sweep.run_sweep` call (planning,
cluster start, points, files, results.csv; no report), ``compute_s`` without the
cluster's start and stop. The ratio is of ``wall_s``.

*overhead*: 100 points of the paper scenario cut to 2 s, run once by a sweep on one worker
and once serially in this process by :func:`corral._sweep_point.run_point` (what a
worker runs for a point: validation, synthesis, the engine writing ``session.mcap``, the
summary from the file) -- the baseline, in the same run, interleaved with the sweeps
(three rounds). Overhead per point = (sweep wall - cluster start and stop - baseline) /
points: planning and hashing, Dask, transport, the files the driver writes. The same in
CPU seconds (this process and its reaped children, the cluster's workers; less what a
cluster's start and stop alone cost), which a busy machine disturbs less.

*memory*: a driver process of its own runs a sweep of N random initial conditions of the
2 s scenario on a LocalCluster of 2 workers (whose scheduler lives in the driver) and
reports its peak resident set (``VmHWM``); the baseline, in the same run, is the same
driver for 100 points. Its workers' memory is theirs, not the driver's.

    python -m bench.bench_sweep [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "scenarios" / "paper.toml"


def _quiet(_text: str) -> None:
    pass


def _speedup(quick: bool) -> list[dict[str, Any]]:
    from corral.sweep import run_sweep

    side = 4 if quick else 8
    sigmas = ",".join(f"{0.01 * (i + 1):.2f}" for i in range(side))
    eps = ",".join(f"{0.002 * (i + 1):.3f}" for i in range(side))
    duration = 5.0 if quick else 15.0
    rows = []
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as d:
            res = run_sweep(PAPER, d, grid=[f"trigger.sigma={sigmas}", f"trigger.eps0={eps}"],
                            duration=duration, workers=workers, report=False, say=_quiet)
        assert res.failed == 0 and res.computed == side * side
        rows.append({"what": "speedup", "points": res.total, "sim_s": duration,
                     "workers": workers, "wall_s": res.wall_s,
                     "compute_s": res.wall_s - res.startup_s - res.shutdown_s,
                     "startup_s": res.startup_s})
    rows[1]["speedup"] = rows[0]["wall_s"] / rows[1]["wall_s"]
    rows[1]["speedup_compute"] = rows[0]["compute_s"] / rows[1]["compute_s"]
    return rows


def _cpu() -> float:
    """CPU seconds of this process and of its reaped children (a LocalCluster's workers)."""
    me, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def _overhead(quick: bool) -> list[dict[str, Any]]:
    from agent.overrides import apply_overrides
    from agent.scenario import scenario_from_dict
    from corral._sweep_axes import parse_grid, plan
    from corral._sweep_point import run_point
    from corral.sweep import _base, _dask, run_sweep

    n = 40 if quick else 100
    sigmas = ",".join(f"{0.001 * (i + 1):.3f}" for i in range(n))
    grid = [f"trigger.sigma={sigmas}"]
    raw, src = _base(PAPER, [], 2.0)
    base = scenario_from_dict(raw, src)
    points = list(plan(raw, base.resolved, [parse_grid(g) for g in grid], [], None, 0))
    rows = []
    for _ in range(1 if quick else 3):  # interleaved, so a busy spell hits both alike
        t0, c0 = time.perf_counter(), _cpu()
        for p in points:
            assert run_point(apply_overrides(raw, list(p.overrides)), src).status == "ok"
        baseline, baseline_cpu = time.perf_counter() - t0, _cpu() - c0
        c0 = _cpu()
        with _dask(1, None, _quiet):
            pass
        cluster_cpu = _cpu() - c0
        c0 = _cpu()
        with tempfile.TemporaryDirectory() as d:
            res = run_sweep(PAPER, d, grid=grid, duration=2.0, workers=1, report=False,
                            say=_quiet)
        sweep_cpu = _cpu() - c0
        assert res.failed == 0 and res.computed == n
        compute = res.wall_s - res.startup_s - res.shutdown_s
        rows.append({"what": "overhead", "points": n, "sim_s": 2.0, "workers": 1,
                     "baseline_per_point_ms": 1e3 * baseline / n,
                     "sweep_per_point_ms": 1e3 * compute / n,
                     "overhead_per_point_ms": 1e3 * (compute - baseline) / n,
                     "baseline_cpu_per_point_ms": 1e3 * baseline_cpu / n,
                     "overhead_cpu_per_point_ms": 1e3 * (sweep_cpu - cluster_cpu - baseline_cpu) / n,
                     "startup_s": res.startup_s, "shutdown_s": res.shutdown_s})
    return rows


def _memory_child(samples: int, out: str) -> None:
    from corral.sweep import run_sweep

    def hwm() -> float:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
        return float("nan")

    start = hwm()
    res = run_sweep(PAPER, out, random=["followers.*.x0=uniform(-10,10)"], samples=samples,
                    duration=2.0, workers=2, report=False, say=_quiet)
    print(json.dumps({"points": res.total, "failed": res.failed, "wall_s": res.wall_s,
                      "driver_rss_start_mib": start, "driver_peak_mib": hwm()}))


def _memory(quick: bool) -> list[dict[str, Any]]:
    rows = []
    for n in (100, 1000 if quick else 10000):
        with tempfile.TemporaryDirectory() as d:
            proc = subprocess.run([sys.executable, "-m", "bench.bench_sweep", "--memory-child",
                                   str(n), d], cwd=ROOT, capture_output=True, text=True,
                                  check=True, timeout=3600)
        rows.append({"what": "memory", **json.loads(proc.stdout.strip().splitlines()[-1])})
    return rows


def run(quick: bool) -> list[dict[str, Any]]:
    return _speedup(quick) + _overhead(quick) + _memory(quick)


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_sweep")
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--memory-child", nargs=2, metavar=("N", "DIR"), help=argparse.SUPPRESS)
    ap.add_argument("--only", choices=("speedup", "overhead", "memory"))
    args = ap.parse_args()
    if args.memory_child:
        _memory_child(int(args.memory_child[0]), args.memory_child[1])
        return 0
    parts = {"speedup": _speedup, "overhead": _overhead, "memory": _memory}
    for name, fn in parts.items():
        if args.only in (None, name):
            for row in fn(args.quick):
                print(json.dumps(row))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``corral sweep``: the subcommand's arguments and its entry (:mod:`corral.sweep` does
the work). Exit status 0 when every point succeeded, 1 when any failed (each is a row
with status ``error``), 2 on bad input (nothing runs), 130 on Ctrl-C."""

from __future__ import annotations

import argparse
import sys
from typing import Any

__all__ = ["add_parsers", "cmd_sweep"]


def cmd_sweep(args: argparse.Namespace) -> int:
    from corral.sweep import run_sweep

    def say(text: str) -> None:
        if not args.quiet:
            print(text, flush=True)

    res = run_sweep(args.scenario, args.out, grid=args.grid or [], random=args.random or [],
                    samples=args.samples, seed=args.seed, sets=args.set or [],
                    duration=args.duration, workers=args.workers, scheduler=args.scheduler,
                    runtime=args.runtime, keep_sessions=args.keep_sessions,
                    progress=sys.stderr.isatty() and not args.quiet, dry_run=args.dry_run,
                    say=say)
    if not args.dry_run:
        say(f"{res.total} points: {res.skipped} already done, {res.computed} computed, "
            f"{res.failed} failed, in {res.wall_s:.1f} s; wrote {res.out / 'results.csv'}, "
            f"{res.out / 'report.html'}")
    if res.failed:
        first = next(r for r in res.rows if r["status"] != "ok")
        print(f"{res.failed} point{'s' if res.failed > 1 else ''} failed, first {first['id']}: "
              f"{first['message']}", file=sys.stderr)
    return 1 if res.failed else 0


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("sweep", help="many runs of a scenario (grid, random), locally or on "
                       "a Dask cluster; results.csv and report.html")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--out", required=True, metavar="DIR",
                   help="results.csv, report.html, points/<id>/ (rerun: only missing points)")
    p.add_argument("--grid", action="append", metavar="KEY=V1,V2,...",
                   help="sweep KEY over these values, split at commas outside brackets "
                        "(repeatable: the cartesian product; '*' in KEY: every entry)")
    p.add_argument("--random", action="append",
                   metavar="KEY=uniform(a,b)|normal(mu,sd)|choice(v1,...)",
                   help="draw KEY for each of --samples points (repeatable; "
                        "followers.*.x0: each follower its own)")
    p.add_argument("--samples", type=int, metavar="N", help="points drawn for --random")
    p.add_argument("--seed", type=int, default=0, metavar="S",
                   help="seed of the draws (default 0): same command, same points")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override a scenario field for every point (repeatable)")
    p.add_argument("--duration", type=float, metavar="S", help="simulated seconds")
    p.add_argument("--workers", type=int, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="use this Dask cluster (dask scheduler / dask worker, dask-jobqueue)")
    p.add_argument("--runtime", choices=("engine", "lockstep"), default="engine",
                   help="engine: each point as corral sim (default); lockstep: as a lockstep "
                        "swarm of agent processes (slower, the same numbers)")
    p.add_argument("--keep-sessions", action="store_true",
                   help="keep each point's session.mcap in points/<id>/")
    p.add_argument("--dry-run", action="store_true",
                   help="check every point's scenario, say how many are left; run nothing")
    p.add_argument("--quiet", action="store_true", help="print nothing but failures")
    p.set_defaults(func=cmd_sweep)

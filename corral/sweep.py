"""``corral sweep``: many runs of one scenario, on this machine or on a Dask cluster.

:func:`run_sweep` plans the points (:mod:`corral._sweep_axes`: ``--grid``, ``--random``
with ``--samples`` and ``--seed``, ``--set``), gives each the id of its resolved
scenario (a hash), and runs the ones not already done in ``DIR`` on Dask: a
``LocalCluster`` with one single-threaded worker process per core by default, or the
cluster at ``--scheduler tcp://HOST:PORT``. A worker runs a point as ``corral sim`` does
(:mod:`corral._sweep_point`) and sends back its summary; this process, the driver,
writes ``DIR/points/<id>/summary.json`` and ``point.json`` as each arrives (so Ctrl-C
leaves every finished point on disk, and workers need no shared file system), then
``DIR/results.csv`` (one row per point, in plan order) and ``DIR/report.html``.

Points are submitted a few per worker thread at a time, never all at once: the
scheduler's and the driver's memory stay flat however many points there are. A point
whose scenario is refused, whose synthesis fails or whose worker died is a row with
status ``error`` and the one-line message; failed points are run again next time.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import json
import logging
import math
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from agent.errors import CorralError
from agent.overrides import apply_overrides, parse_override, read_scenario_file
from agent.scenario import scenario_from_dict
from corral._sweep_axes import (
    Axis,
    Point,
    cell,
    expand_key,
    parse_grid,
    parse_random,
    plan,
    point_raw,
)
from corral._sweep_point import RUNTIMES, PointOutcome, one_line, run_point

__all__ = ["METRICS", "SweepResult", "point_id", "run_sweep"]

#: the summary's scalars in results.csv, after the swept keys
METRICS = (
    "containment_error_final", "containment_error_eta_final",
    "hull_distance_x_final_max", "hull_distance_x_last_third_max",
    "hull_distance_eta_final_max", "hull_distance_eta_last_third_max",
    "settle_time_x_s", "settle_time_eta_s", "iae", "broadcasts_per_follower_per_s",
    "broadcast_fraction", "min_inter_event_s", "min_pairwise_distance",
)


@dataclass
class SweepResult:
    """``rows`` (plan order) as written to results.csv; ``columns`` the swept ones;
    ``startup_s`` and ``shutdown_s`` the time it took to have a Dask client with a
    worker and to let it go, ``wall_s`` the whole call's."""

    out: Path
    total: int
    skipped: int = 0
    computed: int = 0
    failed: int = 0
    wall_s: float = 0.0
    startup_s: float = 0.0
    shutdown_s: float = 0.0
    columns: list[str] = field(default_factory=list)
    rows: list[dict[str, Any]] = field(default_factory=list)
    where: str = ""


def point_id(resolved: Any) -> str:
    """16 hex digits of the SHA-256 of the resolved scenario as canonical JSON."""
    text = json.dumps(resolved, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _metrics(s: dict[str, Any]) -> dict[str, Any]:
    def worst(block: str, part: str) -> float | None:
        vals = [v.get(part) for v in (s.get(block) or {}).values()]
        return None if not vals or any(v is None for v in vals) else max(vals)

    gaps = [v for v in (s.get("min_inter_event_s") or {}).values() if v is not None]
    settle = s.get("settle_time_s") or {}
    return {
        "containment_error_final": s.get("containment_error_final"),
        "containment_error_eta_final": s.get("containment_error_eta_final"),
        "hull_distance_x_final_max": worst("hull_distance_x", "final"),
        "hull_distance_x_last_third_max": worst("hull_distance_x", "max_last_third"),
        "hull_distance_eta_final_max": worst("hull_distance_eta", "final"),
        "hull_distance_eta_last_third_max": worst("hull_distance_eta", "max_last_third"),
        "settle_time_x_s": settle.get("x"), "settle_time_eta_s": settle.get("eta"),
        "iae": s.get("iae"),
        "broadcasts_per_follower_per_s": s.get("broadcasts_per_follower_per_s"),
        "broadcast_fraction": s.get("broadcast_fraction"),
        "min_inter_event_s": min(gaps) if gaps else None,
        "min_pairwise_distance": s.get("min_pairwise_distance"),
    }


def _write_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class _Store:
    """``DIR/points/<id>/``: ``summary.json`` (and ``session.mcap``) of a point, then
    ``point.json`` last, which marks it finished."""

    def __init__(self, out: Path) -> None:
        self.root = out / "points"

    def done(self, pid: str) -> tuple[dict[str, Any], float | None] | None:
        d = self.root / pid
        try:
            rec = json.loads((d / "point.json").read_text())
            if rec.get("status") != "ok":
                return None
            return json.loads((d / "summary.json").read_text()), rec.get("wall_s")
        except (OSError, ValueError):
            return None

    def save(self, pid: str, point: Point, outcome: PointOutcome, runtime: str) -> None:
        d = self.root / pid
        d.mkdir(parents=True, exist_ok=True)
        if outcome.summary_json is not None:
            _write_atomic(d / "summary.json", outcome.summary_json.encode())
        if outcome.session is not None:
            _write_atomic(d / "session.mcap", outcome.session)
        rec = {"id": pid, "status": outcome.status, "message": outcome.message,
               "wall_s": outcome.wall_s, "runtime": runtime, "values": dict(point.values),
               "overrides": [list(o) for o in point.overrides]}
        _write_atomic(d / "point.json", (json.dumps(rec, indent=2) + "\n").encode())


@contextlib.contextmanager
def _dask(workers: int | None, scheduler: str | None, say: Callable[[str], None]
          ) -> Iterator[tuple[Any, str]]:
    """A Dask client: of a LocalCluster of ``workers`` single-threaded processes on
    127.0.0.1 (default: one per core), or of the cluster at ``scheduler``."""
    from distributed import Client, LocalCluster

    if scheduler is not None:
        try:
            client = Client(scheduler, timeout="10s")  # type: ignore[no-untyped-call]
        except (OSError, TimeoutError, ValueError) as exc:
            raise CorralError(f"--scheduler {scheduler}: cannot connect: {one_line(exc)}") from None
        with client:
            if not client.scheduler_info().get("workers"):
                say(f"waiting for a worker to join {scheduler}")
                client.wait_for_workers(1)
            yield client, f"the cluster at {scheduler}"
        return
    n = workers if workers is not None else (os.cpu_count() or 1)
    with _workers_ignore_sigint():
        cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,  # type: ignore[no-untyped-call]
                               host="127.0.0.1", silence_logs=logging.ERROR,
                               # its HTTP server (health, metrics; the dashboard if bokeh
                               # is installed): any free port of loopback, not 8787
                               dashboard_address="127.0.0.1:0")
    with cluster, Client(cluster) as client:  # type: ignore[no-untyped-call]
        yield client, f"a local cluster of {n} worker process{'es' if n > 1 else ''}"


@contextlib.contextmanager
def _workers_ignore_sigint() -> Iterator[None]:
    """Start worker processes with SIGINT ignored (inherited through exec), so Ctrl-C
    in a terminal, which signals the whole process group, interrupts this process
    alone; leaving the cluster's context then stops the workers in order."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


class _Bar:
    """A rich progress bar of points done and failed, their rate and the time left."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.prog: Any = None
        if not enabled or total == 0:
            return
        from rich.progress import (
            BarColumn,
            MofNCompleteColumn,
            Progress,
            TextColumn,
            TimeRemainingColumn,
        )

        self.prog = Progress(TextColumn("sweep"), BarColumn(), MofNCompleteColumn(),
                             TextColumn("{task.fields[failed]} failed"),
                             TextColumn("{task.fields[rate]:.2f} points/s"),
                             TimeRemainingColumn(), transient=True)
        self.task = self.prog.add_task("sweep", total=total, failed=0, rate=0.0)
        self.t0 = time.perf_counter()
        self.prog.start()

    def update(self, done: int, failed: int) -> None:
        if self.prog is not None:
            rate = done / max(1e-9, time.perf_counter() - self.t0)
            self.prog.update(self.task, completed=done, failed=failed, rate=rate, refresh=True)

    def close(self) -> None:
        if self.prog is not None:
            self.prog.stop()


def _base(scenario: str | Path, sets: Sequence[str], duration: float | None
          ) -> tuple[dict[str, Any], str]:
    src, raw = str(scenario), read_scenario_file(scenario)
    fixed: list[tuple[str, Any]] = []
    for text in sets:
        key, value = parse_override(text)
        fixed += [(k, value) for k in expand_key(key, raw, "--set")]
    if duration is not None:
        fixed.append(("duration_s", duration))
    return apply_overrides(raw, fixed), src


def run_sweep(scenario: str | Path, out: str | Path, *, grid: Sequence[str] = (),
              random: Sequence[str] = (), samples: int | None = None, seed: int = 0,
              sets: Sequence[str] = (), duration: float | None = None,
              workers: int | None = None, scheduler: str | None = None,
              runtime: str = "engine", keep_sessions: bool = False, report: bool = True,
              progress: bool = False, dry_run: bool = False,
              say: Callable[[str], None] = print) -> SweepResult:
    """Run a sweep into ``out`` (see the module docstring); blocks until every point is
    done. Bad input raises CorralError before anything runs; KeyboardInterrupt leaves
    the finished points and a ``results.csv`` of them. ``dry_run``: plan and validate
    every point, say how many there are to compute, write nothing."""
    t0 = time.perf_counter()
    if runtime not in RUNTIMES:
        raise CorralError(f"--runtime {runtime!r}: expected one of {', '.join(RUNTIMES)}")
    if scheduler is not None and workers is not None:
        raise CorralError("--workers: the cluster at --scheduler has its own workers")
    if workers is not None and workers < 1:
        raise CorralError(f"--workers: expected at least 1, found {workers}")
    raw, src = _base(scenario, sets, duration)
    base = scenario_from_dict(raw, src)  # the base scenario must itself be valid
    axes_g: list[Axis] = [parse_grid(g) for g in grid]
    axes_r: list[Axis] = [parse_random(r) for r in random]
    points = list(plan(raw, base.resolved, axes_g, axes_r, samples, seed))
    outdir = Path(out)
    try:
        if not dry_run:
            outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CorralError(f"--out {outdir}: cannot create directory: {exc.strerror}") from None
    store = _Store(outdir)
    res = SweepResult(outdir, len(points))
    res.columns = list(dict.fromkeys(k for p in points for k in p.values))
    rows: dict[int, dict[str, Any]] = {}
    todo: dict[str, list[Point]] = {}  # id -> the points that share that scenario
    for p in points:
        try:
            pid = point_id(scenario_from_dict(point_raw(raw, p), src).resolved)
        except CorralError as exc:  # refused by the scenario: an error row, now
            pid = point_id(point_raw(raw, p))
            outcome = PointOutcome("error", 0.0, message=one_line(exc))
            if not dry_run:
                store.save(pid, p, outcome, runtime)
            rows[p.index] = _row(pid, p, outcome, None)
            res.failed += 1
            continue
        prior = store.done(pid)
        if prior is not None:
            rows[p.index] = _row(pid, p, PointOutcome("ok", prior[1] or math.nan), prior[0])
            res.skipped += 1
        else:
            todo.setdefault(pid, []).append(p)
    n_todo = sum(len(v) for v in todo.values())
    if dry_run:
        res.rows = [rows[i] for i in sorted(rows)]
        say(f"sweep: {len(points)} points, {res.skipped} already done, {res.failed} refused, "
            f"{n_todo} to compute (dry run: nothing computed)")
        return res
    try:
        if todo:
            t_start = time.perf_counter()
            with _dask(workers, scheduler, say) as (client, where):
                res.where, res.startup_s = where, time.perf_counter() - t_start
                say(f"sweep: {len(points)} points, {res.skipped} already done, {n_todo} to "
                    f"compute on {where}")
                _compute(client, raw, src, todo, runtime, keep_sessions, store, rows, res,
                         progress)
                t_stop = time.perf_counter()
            res.shutdown_s = time.perf_counter() - t_stop
        else:
            say(f"sweep: {len(points)} points, {res.skipped} already done, 0 to compute")
    finally:
        res.rows = [rows[i] for i in sorted(rows)]
        _write_csv(outdir / "results.csv", res)
        res.wall_s = time.perf_counter() - t0
    if report:
        from corral._sweep_report import write_sweep_report

        write_sweep_report(outdir, res.rows, res.columns)
        res.wall_s = time.perf_counter() - t0
    return res


def _compute(client: Any, raw: dict[str, Any], src: str, todo: dict[str, list[Point]],
             runtime: str, keep: bool, store: _Store, rows: dict[int, dict[str, Any]],
             res: SweepResult, progress: bool) -> None:
    from distributed import as_completed

    queue = iter(todo.items())
    pending: dict[str, tuple[str, list[Point]]] = {}
    ac = as_completed()  # type: ignore[no-untyped-call]

    def submit() -> None:
        nxt = next(queue, None)
        if nxt is not None:
            pid, pts = nxt
            fut = client.submit(run_point, point_raw(raw, pts[0]), src, runtime, keep,
                                key=f"corral-point-{pid}")
            pending[fut.key] = (pid, pts)
            ac.add(fut)  # type: ignore[no-untyped-call]

    threads = sum(client.nthreads().values()) or 1
    for _ in range(2 * threads + 2):
        submit()
    bar = _Bar(sum(len(v) for v in todo.values()), progress)
    try:
        for fut in ac:
            pid, pts = pending.pop(fut.key)
            try:
                outcome: PointOutcome = fut.result()
            except Exception as exc:  # the worker died (KilledWorker) or the task broke
                outcome = PointOutcome("error", math.nan, message=one_line(exc))
            fut.release()
            store.save(pid, pts[0], outcome, runtime)
            summary = json.loads(outcome.summary_json) if outcome.summary_json else None
            for p in pts:
                rows[p.index] = _row(pid, p, outcome, summary)
            res.computed += len(pts)
            res.failed += len(pts) if outcome.status != "ok" else 0
            bar.update(res.computed, res.failed)
            submit()
    finally:
        bar.close()


def _row(pid: str, p: Point, outcome: PointOutcome, summary: dict[str, Any] | None
         ) -> dict[str, Any]:
    row: dict[str, Any] = {"id": pid, "status": outcome.status, **p.values}
    row.update(_metrics(summary) if summary is not None else dict.fromkeys(METRICS))
    row["wall_s"] = outcome.wall_s if math.isfinite(outcome.wall_s) else None
    row["message"] = outcome.message
    return row


def _write_csv(path: Path, res: SweepResult) -> None:
    header = ["id", "status", *res.columns, *METRICS, "wall_s", "message"]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="", encoding="utf-8") as f:
        w = csv.writer(f)
        w.writerow(header)
        for row in res.rows:
            w.writerow([cell(row.get(h)) for h in header])
    os.replace(tmp, path)


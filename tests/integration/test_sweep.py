"""``corral sweep`` on real Dask clusters: a LocalCluster of 2 worker processes, and a
``dask scheduler`` with a ``dask worker`` started as separate processes on 127.0.0.1 and
used through ``--scheduler``. Short scenarios (0.5-1 s simulated) keep it quick."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from corral.cli import main
from corral.swarm import free_port
from corral.sweep import run_sweep
from tests.conftest import PAPER, ROOT

DASK = str(Path(sys.executable).with_name("dask"))
SIX = ["--grid", "trigger.sigma=0.02,0.05,0.1", "--grid", "coupling.law=fixed,variable"]


def _table(out: Path) -> list[dict[str, str]]:
    """results.csv without the wall time (the one column that differs between runs)."""
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("wall_s")
    return rows


def _session_members(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            found.append(int(entry.name))
    return found


def _wait_gone(sid: int, timeout_s: float = 30.0) -> list[int]:
    deadline = time.monotonic() + timeout_s
    while (left := _session_members(sid)) and time.monotonic() < deadline:
        time.sleep(0.1)
    return left


def _stop(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    assert _wait_gone(proc.pid) == [], f"{proc.args} left processes behind"


@pytest.fixture(scope="module")
def scheduler(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A cluster started by hand, as the docs say: ``dask scheduler`` and a ``dask worker``
    with two single-threaded worker processes, each its own process session."""
    from distributed import Client

    logs = tmp_path_factory.mktemp("dask")
    port = free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs: list[subprocess.Popen[bytes]] = []
    try:
        for name, argv in (
            ("scheduler", [DASK, "scheduler", "--host", "127.0.0.1", "--port", str(port),
                           "--no-dashboard"]),
            ("worker", [DASK, "worker", address, "--host", "127.0.0.1", "--nworkers", "2",
                        "--nthreads", "1", "--no-dashboard"]),
        ):
            with open(logs / f"{name}.log", "wb") as log:
                procs.append(subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                              stdin=subprocess.DEVNULL, start_new_session=True))
        with Client(address, timeout="30s") as client:  # type: ignore[no-untyped-call]
            client.wait_for_workers(2, timeout=60)
        yield address
    finally:
        for proc in reversed(procs):
            _stop(proc)


@pytest.fixture(scope="module")
def local_six(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, int]:
    """The six points of the issue, 1 s each, on a LocalCluster of 2 worker processes."""
    out = tmp_path_factory.mktemp("local") / "sweep"
    code = main(["sweep", str(PAPER), *SIX, "--duration", "1", "--workers", "2",
                 "--out", str(out)])
    return out, code


def test_local_cluster_writes_a_row_per_point(local_six: tuple[Path, int]) -> None:
    out, code = local_six
    assert code == 0
    rows = _table(out)
    assert [(r["trigger.sigma"], r["coupling.law"]) for r in rows] == [
        (s, law) for s in ("0.02", "0.05", "0.1") for law in ("fixed", "variable")]
    assert all(r["status"] == "ok" and r["message"] == "" for r in rows)
    for r in rows:
        summary = json.loads((out / "points" / r["id"] / "summary.json").read_text())
        assert float(r["containment_error_final"]) == summary["containment_error_final"]
        assert summary["parameters"]["trigger"]["sigma"] == float(r["trigger.sigma"])
        assert not (out / "points" / r["id"] / "session.mcap").exists()
    assert (out / "report.html").exists() and (out / "pareto.png").exists()


def test_rerun_computes_nothing(local_six: tuple[Path, int],
                                capsys: pytest.CaptureFixture[str]) -> None:
    out, _ = local_six
    before = _table(out)
    capsys.readouterr()
    assert main(["sweep", str(PAPER), *SIX, "--duration", "1", "--out", str(out)]) == 0
    said = capsys.readouterr().out
    assert "6 points, 6 already done, 0 to compute" in said
    assert _table(out) == before


def test_point_summary_is_corral_sims(local_six: tuple[Path, int], tmp_path: Path) -> None:
    out, _ = local_six
    row = _table(out)[3]  # sigma 0.05, variable: the paper's own
    assert main(["sim", str(PAPER), "--duration", "1", "--set", "trigger.sigma=0.05",
                 "--set", "coupling.law=variable", "--out", str(tmp_path), "--quiet"]) == 0
    ours = (out / "points" / row["id"] / "summary.json").read_bytes()
    assert ours == (tmp_path / "summary.json").read_bytes()


def test_remote_cluster_gives_the_same_table(local_six: tuple[Path, int], scheduler: str,
                                             tmp_path: Path) -> None:
    out, _ = local_six
    code = main(["sweep", str(PAPER), *SIX, "--duration", "1", "--scheduler", scheduler,
                 "--out", str(tmp_path)])
    assert code == 0
    assert _table(tmp_path) == _table(out)


def test_same_seed_same_table(scheduler: str, tmp_path: Path) -> None:
    argv = ["sweep", str(PAPER), "--random", "followers.*.x0=uniform(-10,10)",
            "--random", "trigger.hold=choice(zoh,model)", "--samples", "3", "--duration",
            "0.5", "--scheduler", scheduler]
    for name, seed in (("a", "7"), ("b", "7"), ("c", "8")):
        assert main([*argv, "--seed", seed, "--out", str(tmp_path / name)]) == 0
    a, b, c = (_table(tmp_path / n) for n in "abc")
    assert a == b
    assert len(a) == 3 and len({r["id"] for r in a}) == 3
    assert [r["followers.F1.x0"] for r in a] != [r["followers.F1.x0"] for r in c]
    x0 = [json.loads(r[f"followers.F{i}.x0"]) for r in a for i in range(1, 5)]
    assert all(len(v) == 2 and all(-10 <= c <= 10 for c in v) for v in x0)
    for r in a:  # each follower drew its own, and the point's scenario has them
        p = json.loads((tmp_path / "a" / "points" / r["id"] / "summary.json").read_text())
        assert p["parameters"]["followers"]["F3"]["x0"] == json.loads(r["followers.F3.x0"])
        assert p["parameters"]["trigger"]["hold"] == r["trigger.hold"]


def test_failing_points_are_rows_and_the_rest_finish(scheduler: str, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    """One point the scenario refuses (found before anything runs), one whose synthesis
    has no solution (found in the worker); the other two finish; exit status 1."""
    code = main(["sweep", str(PAPER), "--grid", "trigger.sigma=0.05,-1",
                 "--grid", "followers.F1.B=[[-2],[-1]],[[0],[0]]", "--duration", "0.5",
                 "--scheduler", scheduler, "--out", str(tmp_path)])
    assert code == 1
    rows = _table(tmp_path)
    status = [(r["trigger.sigma"], r["followers.F1.B"], r["status"]) for r in rows]
    assert status == [("0.05", "[[-2],[-1]]", "ok"), ("0.05", "[[0],[0]]", "error"),
                      ("-1", "[[-2],[-1]]", "error"), ("-1", "[[0],[0]]", "error")]
    assert "regulator equation" in rows[1]["message"]
    assert "trigger.sigma: expected >= 0, found -1" in rows[2]["message"]
    assert all("\n" not in r["message"] for r in rows)
    assert rows[0]["containment_error_final"] != "" and rows[1]["containment_error_final"] == ""
    err = capsys.readouterr().err
    assert "3 points failed" in err and "Traceback" not in err


def test_keep_sessions(scheduler: str, tmp_path: Path) -> None:
    from corral.summary import summarize

    res = run_sweep(PAPER, tmp_path, grid=["trigger.hold=zoh,model"], duration=0.3,
                    scheduler=scheduler, keep_sessions=True, report=False, say=lambda _t: None)
    assert res.failed == 0 and res.computed == 2
    for r in res.rows:
        d = tmp_path / "points" / r["id"]
        assert summarize(d / "session.mcap")["containment_error_final"] == r[
            "containment_error_final"]


def test_lockstep_runtime_gives_the_same_numbers(scheduler: str, tmp_path: Path) -> None:
    """A point as a lockstep swarm of agent processes (in a Dask worker) against the
    engine: equal to 1e-9, as corral swarm is to corral sim."""
    from corral.sweep import METRICS

    common = {"grid": ["trigger.hold=model"], "duration": 0.3, "scheduler": scheduler,
              "report": False, "say": lambda _t: None}
    engine = run_sweep(PAPER, tmp_path / "engine", **common)  # type: ignore[arg-type]
    swarm = run_sweep(PAPER, tmp_path / "swarm", runtime="lockstep", **common)  # type: ignore[arg-type]
    assert swarm.failed == 0 and engine.failed == 0
    (e,), (s,) = engine.rows, swarm.rows
    assert e["id"] == s["id"]
    for m in METRICS:
        if e[m] is None:
            assert s[m] is None, m
        else:
            assert s[m] == pytest.approx(e[m], abs=1e-9), m
    summary = json.loads((tmp_path / "swarm" / "points" / s["id"] / "summary.json").read_text())
    assert summary["clock"] == "lockstep"


def test_ctrl_c_then_resume_computes_only_the_missing_points(scheduler: str,
                                                             tmp_path: Path) -> None:
    """Ctrl-C (SIGINT to the whole process group, as a terminal sends it) while a sweep on
    a LocalCluster runs: exit 130, every finished point on disk, no process left; the
    rerun computes only the others and leaves the finished ones untouched."""
    sigmas = ",".join(f"{0.01 * i:.2f}" for i in range(1, 13))
    argv = ["sweep", str(PAPER), "--grid", f"trigger.sigma={sigmas}", "--duration", "0.5",
            "--out", str(tmp_path)]
    proc = subprocess.Popen([sys.executable, "-m", "corral", *argv, "--workers", "1"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            start_new_session=True)
    deadline = time.monotonic() + 120
    while (len(list(tmp_path.glob("points/*/point.json"))) < 3 and proc.poll() is None
           and time.monotonic() < deadline):
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err.decode()
    assert _wait_gone(proc.pid) == []
    assert b"Traceback" not in err
    finished = {p.parent.name: p.stat().st_mtime_ns for p in tmp_path.glob("points/*/point.json")}
    assert 3 <= len(finished) < 12
    assert {r["id"] for r in _table(tmp_path)} == set(finished)

    res = run_sweep(PAPER, tmp_path, grid=[f"trigger.sigma={sigmas}"], duration=0.5,
                    scheduler=scheduler, report=False, say=lambda _t: None)
    assert (res.skipped, res.computed, res.failed) == (len(finished), 12 - len(finished), 0)
    for pid, mtime in finished.items():
        assert (tmp_path / "points" / pid / "point.json").stat().st_mtime_ns == mtime
    assert len(_table(tmp_path)) == 12


def test_unreachable_scheduler_is_a_one_line_error(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", str(PAPER), "--grid", "trigger.sigma=1", "--out", str(tmp_path),
                 "--scheduler", f"tcp://127.0.0.1:{free_port()}"])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: --scheduler tcp://127.0.0.1:")
    assert "cannot connect" in err and len(err.strip().splitlines()) == 1

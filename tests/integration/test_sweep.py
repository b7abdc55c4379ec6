"""``corral sweep`` on real Dask clusters: a LocalCluster of 2 worker processes, and a
``dask scheduler`` with a ``dask worker`` started as separate processes on 127.0.0.1 and
used through ``--scheduler``. Short scenarios (0.5-1 s simulated) keep it quick."""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
import shlex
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
#: the commands docs/sweeps.md and the README show, run here exactly as written (in a
#: directory of their own holding scenarios/)
DOC_LOCAL = ("corral sweep scenarios/paper.toml --grid trigger.sigma=0.02,0.05,0.1 "
             "--grid coupling.law=fixed,variable --out out/sweep")
DOC_SCHEDULER = "dask scheduler --host 127.0.0.1 --port 8786 --dashboard-address 127.0.0.1:0"
DOC_WORKER = ("dask worker tcp://127.0.0.1:8786 --host 127.0.0.1 --nworkers 2 --nthreads 1 "
              "--dashboard-address 127.0.0.1:0")
DOC_REMOTE = ("corral sweep scenarios/paper.toml --grid trigger.sigma=0.02,0.05,0.1 "
              "--grid coupling.law=fixed,variable --scheduler tcp://127.0.0.1:8786 "
              "--out out/sweep-remote")
TESTED = {DOC_LOCAL, DOC_SCHEDULER, DOC_WORKER, DOC_REMOTE}


@pytest.fixture(scope="module")
def docs_dir(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    """A working directory for the documented commands, holding scenarios/; entered
    for the module."""
    d = tmp_path_factory.mktemp("docs")
    (d / "scenarios").symlink_to(ROOT / "scenarios")
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(d)
        yield d


def _run_doc(line: str) -> int:
    argv = shlex.split(line)
    assert argv[0] == "corral"
    return main(argv[1:])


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
def scheduler(docs_dir: Path) -> Iterator[str]:
    """The cluster docs/sweeps.md starts by hand: ``dask scheduler`` and a ``dask worker``
    with two single-threaded worker processes, each in its own process session."""
    from distributed import Client

    procs: list[subprocess.Popen[bytes]] = []
    try:
        for name, line in (("scheduler", DOC_SCHEDULER), ("worker", DOC_WORKER)):
            argv = shlex.split(line)
            with open(docs_dir / f"{name}.log", "wb") as log:
                procs.append(subprocess.Popen([DASK, *argv[1:]], stdout=log,
                                              stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                              start_new_session=True))
        with Client("tcp://127.0.0.1:8786", timeout="30s") as client:  # type: ignore[no-untyped-call]
            client.wait_for_workers(2, timeout=60)
        yield "tcp://127.0.0.1:8786"
    finally:
        for proc in reversed(procs):
            _stop(proc)


@pytest.fixture(scope="module")
def local_six(docs_dir: Path) -> tuple[Path, int, str]:
    """The six points of the docs' first command (15 s each) on the default cluster: a
    LocalCluster with one worker process per core (two on this machine)."""
    said = io.StringIO()
    with contextlib.redirect_stdout(said):
        code = _run_doc(DOC_LOCAL)
    return docs_dir / "out" / "sweep", code, said.getvalue()


def test_local_cluster_writes_a_row_per_point(local_six: tuple[Path, int, str]) -> None:
    out, code, said = local_six
    assert code == 0
    assert f"on a local cluster of {os.cpu_count()} worker processes" in said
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


def test_rerun_computes_nothing(local_six: tuple[Path, int, str],
                                capsys: pytest.CaptureFixture[str]) -> None:
    out, _, _ = local_six
    before = _table(out)
    capsys.readouterr()
    assert _run_doc(DOC_LOCAL) == 0
    said = capsys.readouterr().out
    assert "6 points, 6 already done, 0 to compute" in said
    assert _table(out) == before


def test_point_summary_is_corral_sims(local_six: tuple[Path, int, str], tmp_path: Path) -> None:
    out, _, _ = local_six
    row = _table(out)[3]  # sigma 0.05, variable: the paper's own
    assert main(["sim", "scenarios/paper.toml", "--set", "trigger.sigma=0.05",
                 "--set", "coupling.law=variable", "--out", str(tmp_path), "--quiet"]) == 0
    ours = (out / "points" / row["id"] / "summary.json").read_bytes()
    assert ours == (tmp_path / "summary.json").read_bytes()


def test_remote_cluster_gives_the_same_table(local_six: tuple[Path, int, str], scheduler: str,
                                             docs_dir: Path) -> None:
    out, _, _ = local_six
    assert scheduler in DOC_REMOTE
    assert _run_doc(DOC_REMOTE) == 0
    assert _table(docs_dir / "out" / "sweep-remote") == _table(out)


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


def _doc_commands() -> list[tuple[str, list[str]]]:
    """Every ``corral sweep`` and ``dask`` command line in a code block of README.md and
    docs/*.md, as (file, argv) with trailing comments dropped."""
    found = []
    for path in (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))):
        in_code = False
        for line in path.read_text(encoding="utf-8").splitlines():
            if line.startswith("```"):
                in_code = not in_code
                continue
            ours = in_code and line.lstrip().startswith(("corral sweep", "dask "))
            argv = shlex.split(line, comments=True) if ours else []
            if argv[:2] == ["corral", "sweep"] or argv[:1] == ["dask"]:
                found.append((path.name, argv))
    return found


def test_documented_commands_are_the_tested_ones_or_studies(docs_dir: Path) -> None:
    """The docs show the commands the tests above run, exactly; and the studies of
    docs/paper.md (minutes to an hour each, run for the docs, not here), each of which
    is checked in full by --dry-run: every point's scenario valid, none refused."""
    tested = [shlex.split(c) for c in TESTED]
    studies = 0
    for name, argv in _doc_commands():
        if argv in tested:
            continue
        assert name == "paper.md", f"{name}: {shlex.join(argv)} is not run by a test"
        assert main([*argv[1:], "--dry-run"]) == 0, shlex.join(argv)
        studies += 1
    assert studies >= 4
    readme = [argv for name, argv in _doc_commands() if name == "README.md"]
    assert shlex.split(DOC_LOCAL) in readme
    text = (ROOT / "docs" / "paper.md").read_text(encoding="utf-8")
    figures = re.findall(r"\]\((img/sweep-[\w-]+\.png)\)", text)
    assert len(figures) >= 4
    assert all((ROOT / "docs" / f).is_file() for f in figures), figures


def test_documented_python_runs(local_six: tuple[Path, int, str],
                                capsys: pytest.CaptureFixture[str]) -> None:
    """docs/sweeps.md's "From Python": its three points are among the six already done."""
    text = (ROOT / "docs" / "sweeps.md").read_text(encoding="utf-8")
    block = text.split("## From Python", 1)[1].split("```python\n", 1)[1].split("```", 1)[0]
    capsys.readouterr()
    scope: dict[str, object] = {}
    exec(block, scope)
    assert "3 points, 3 already done, 0 to compute" in capsys.readouterr().out
    rows = scope["res"].rows  # type: ignore[attr-defined]
    assert [r["trigger.sigma"] for r in rows] == [0.02, 0.05, 0.1]


def test_progress_bar_on_a_terminal_as_points_arrive(scheduler: str, tmp_path: Path) -> None:
    """On a terminal (a pseudo-terminal here) the bar is drawn as each point arrives:
    1/4, 2/4, 3/4 are all seen, with the failed count and the rate."""
    import pty

    master, slave = pty.openpty()
    proc = subprocess.Popen(
        [sys.executable, "-m", "corral", "sweep", str(PAPER), "--grid",
         "trigger.sigma=0.01,0.02,0.03,0.04", "--duration", "0.5", "--scheduler", scheduler,
         "--out", str(tmp_path)], stdin=slave, stdout=slave, stderr=slave, cwd=ROOT,
        env={**os.environ, "COLUMNS": "120", "TERM": "xterm"})
    os.close(slave)
    seen = b""
    while True:
        try:
            chunk = os.read(master, 65536)
        except OSError:  # EIO: the other side is closed
            break
        if not chunk:
            break
        seen += chunk
    os.close(master)
    assert proc.wait(timeout=60) == 0
    text = seen.decode(errors="replace")
    for k in (1, 2, 3):
        assert f"{k}/4" in text
    assert "0 failed" in text and "points/s" in text
    assert "4 points: 0 already done, 4 computed, 0 failed" in text

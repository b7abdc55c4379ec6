"""``corral sim`` end to end: containment on the paper scenario, read from the MCAP file."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from corral.cli import main
from corral.session import read_session
from tests.conftest import PAPER, PLANAR, ROOT

FIELDS = {"containment_error_final", "hull_distance_x", "hull_distance_eta", "settle_time_s",
          "iae", "broadcasts", "broadcasts_per_follower_per_s", "periodic_broadcasts_equivalent",
          "min_inter_event_s", "min_pairwise_distance", "scenario", "parameters"}


def _sim(tmp: Path, name: str, *overrides: str) -> dict[str, Any]:
    out = tmp / name
    argv = ["sim", str(PAPER), "--out", str(out), "--quiet"]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 0
    return json.loads((out / "summary.json").read_text())  # type: ignore[no-any-return]


def test_paper_reaches_containment_without_switching(tmp_path: Path) -> None:
    # the paper as printed: with the safety filter F1 and F4 are held d_safe apart where
    # their targets W v are closer, so the error to W v is the filter's (test_safety_runs)
    s = _sim(tmp_path, "a", "topology.switching=fixed", "trigger.rule=periodic",
             "safety.enabled=false")
    assert s.keys() >= FIELDS
    for fid in ("F1", "F2", "F3", "F4"):
        assert s["hull_distance_eta"][fid]["final"] < 1e-3
        assert s["hull_distance_x"][fid]["final"] < 3e-2
    assert s["containment_error_final"] < 3e-2
    assert s["broadcasts"] == {f: 1500 for f in ("F1", "F2", "F3", "F4")}
    assert s["periodic_broadcasts_equivalent"] == 1500
    assert s["settle_time_s"]["eta"] is not None


def test_containment_error_is_of_order_dt(tmp_path: Path) -> None:
    """u is held over each period, so the plant's error is O(dt): dividing dt by ten
    divides it by about ten (fixed weights; docs/paper.md §5 and §7)."""
    common = ("topology.switching=fixed", "trigger.rule=periodic", "coupling.law=fixed",
              "safety.enabled=false")  # the paper's controller alone
    coarse = _sim(tmp_path, "c", *common)["containment_error_final"]
    fine = _sim(tmp_path, "f", *common, "dt_s=0.001")["containment_error_final"]
    assert coarse < 3e-2
    assert 7 < coarse / fine < 13


def test_session_holds_every_period_and_event(tmp_path: Path) -> None:
    s = _sim(tmp_path, "s", "duration_s=2")
    session = read_session(tmp_path / "s" / "session.mcap")
    assert not session.truncated
    assert session.meta.followers == ("F1", "F2", "F3", "F4")
    assert session.meta.scenario["trigger"]["rule"] == "mixed"
    counts: dict[str, int] = {}
    for topic, _kind, _t, _rec in session.messages:
        counts[topic] = counts.get(topic, 0) + 1
    assert counts["corral/paper/telemetry/F1"] == 200
    assert counts["corral/paper/leader/L7"] == 200
    assert sum(counts[f"corral/paper/beacon/F{i}"] for i in range(1, 5)) == sum(
        s["broadcasts"].values())
    assert counts["corral/paper/topology"] == 2  # G1 at t=0, G2 at t=1 s


def test_range_scenario_runs(tmp_path: Path) -> None:
    out = tmp_path / "planar"
    assert main(["sim", str(PLANAR), "--out", str(out), "--quiet", "--duration", "20"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert max(v["final"] for v in s["hull_distance_eta"].values()) < 0.5


def test_sim_as_subprocess_with_report(tmp_path: Path) -> None:
    out = tmp_path / "r"
    proc = subprocess.run([sys.executable, "-m", "corral", "sim", str(PAPER), "--out", str(out),
                           "--duration", "3", "--report"], capture_output=True, text=True,
                          cwd=ROOT, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert (out / "report.html").exists() and (out / "states.png").stat().st_size > 1000
    html = (out / "report.html").read_text()
    assert "containment_error_final" in html


@pytest.mark.parametrize("bad", ["--out", "/proc/corral-cannot-write"])
def test_sim_bad_output_dir(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["sim", str(PAPER), "--out", "/proc/corral-cannot-write/x"] if bad != "--out" else [
        "sim", str(PAPER)]
    code = main(argv)
    assert code == 2
    assert "Traceback" not in capsys.readouterr().err

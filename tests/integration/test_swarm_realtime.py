"""A realtime swarm (wall clock, whatever has arrived) of the paper scenario without
switching reaches containment."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from corral.cli import main
from tests.conftest import PAPER

pytestmark = pytest.mark.slow


def test_realtime_swarm_reaches_containment(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    # the paper as printed: on the wall clock a neighbour's pose may be a period old, and
    # the paper's plants have no speed limit to bound where it is by now (docs/safety.md)
    assert main(["swarm", str(PAPER), "--clock", "realtime", "--speed", "1", "--set",
                 "topology.switching=fixed", "--set", "safety.enabled=false", "--out", str(out),
                 "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["clock"] == "realtime"
    assert s["ticks"] >= 1400  # a few periods may be incomplete at the edges
    for fid in ("F1", "F2", "F3", "F4"):
        assert s["hull_distance_eta"][fid]["final"] < 1e-3
        assert s["hull_distance_x"][fid]["final"] < 0.1
    # a period of delay on what is heard costs O(dt) of error against W v (sim: 2e-2)
    assert s["containment_error_final"] < 0.2
    assert set(s["deadline_misses"]) == {"F1", "F2", "F3", "F4"}

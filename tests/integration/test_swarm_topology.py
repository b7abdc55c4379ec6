"""Swarm sessions carry the graph schedule as ``TopologyEvent`` records (from the clock),
in every clock, as ``corral sim`` sessions do: the summary's ``topology_switches`` and the
report's graph schedule are read from them. (Lockstep's records equal sim's:
test_swarm_lockstep.)"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from agent.wire import Telemetry, TopologyEvent
from corral.cli import main
from corral.session import read_session
from tests.conftest import PAPER, PLANAR

pytestmark = pytest.mark.slow


def test_realtime_swarm_records_each_switch_at_its_period(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    assert main(["swarm", str(PAPER), "--clock", "realtime", "--speed", "4",
                 "--duration", "3.5", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["topology_switches"] == 4  # G1 at 0 s, G2 at 1 s, G3 at 2 s, G1 at 3 s
    assert s["graphs_used"] == ["G1", "G2", "G3"]
    session = read_session(out / "session.mcap")
    events = [r for _t, _k, _s, r in session.messages if isinstance(r, TopologyEvent)]
    assert [(e.tick, e.graph) for e in events] == [(0, "G1"), (100, "G2"), (200, "G3"), (300, "G1")]
    # each at the stamp of its period, and the graph the followers used in that period
    used = {(r.tick, r.graph): r.stamp_ns for _t, _k, _s, r in session.messages
            if isinstance(r, Telemetry) and r.agent_id == "F1"}
    for e in events:
        assert used[(e.tick, e.graph)] == e.stamp_ns


def test_range_topology_is_one_graph_by_name(tmp_path: Path) -> None:
    out = tmp_path / "range"
    assert main(["swarm", str(PLANAR), "--duration", "2", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["topology_switches"] == 1
    assert len(s["graphs_used"]) == 1 and s["graphs_used"][0].endswith("@range")

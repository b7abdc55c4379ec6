"""The safety filter in runs (docs/safety.md): the paper's scenario kept apart and
contained through ``corral sim``, two followers swapping places head on (in process, and
on the realtime clock each on a host of its own), and the quad swarm with every vehicle at
one altitude flown through the MAVLink bridge."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from corral.cli import main
from tests.conftest import PAPER, ROOT

D_SAFE = 0.3  # = the paper's beta_hat


def _sim(tmp_path: Path, name: str, scenario: Path | str, *overrides: str) -> dict[str, Any]:
    out = tmp_path / name
    argv = ["sim", str(scenario), "--out", str(out), "--quiet"]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 0
    s: dict[str, Any] = json.loads((out / "summary.json").read_text())
    return s


def test_paper_without_switching_is_separated_and_contained(tmp_path: Path) -> None:
    s = _sim(tmp_path, "fixed", PAPER, "topology.switching=fixed")
    assert s["d_safe_m"] == D_SAFE
    assert s["min_pairwise_distance"] >= D_SAFE - 1e-3
    assert {f: v["final"] for f, v in s["hull_distance_x"].items()} == dict.fromkeys(
        ("F1", "F2", "F3", "F4"), 0.0)
    assert s["verdict"]["contained"]
    assert s["safety_infeasible"] == 0
    assert all(0 < v < 1 for v in s["safety_active_fraction"].values())


def test_paper_with_switching_is_separated(tmp_path: Path) -> None:
    s = _sim(tmp_path, "switching", PAPER)
    assert s["min_pairwise_distance"] >= D_SAFE - 1e-3


def test_paper_as_printed_collides(tmp_path: Path) -> None:
    """The filter off: the paper's own coupling lets two followers pass within 0.02."""
    s = _sim(tmp_path, "printed", PAPER, "safety.enabled=false")
    assert s["min_pairwise_distance"] < 0.02
    assert s["d_safe_m"] is None and s["safety_active_fraction"] is None


SWAP = '''
name = "swap"
dt_s = 0.01
duration_s = 12.0
position = [0, 1]
[exosystem]
S = [[0, 0], [0, 0]]
[leaders.LA]
v0 = [3.0, 0.0]
[leaders.LB]
v0 = [-3.0, 0.0]
[followers.F1]
A = [[0, 0], [0, 0]]
B = [[1, 0], [0, 1]]
K1 = [[-1, 0], [0, -1]]
x0 = [-3.0, 0.0]
[followers.F2]
A = [[0, 0], [0, 0]]
B = [[1, 0], [0, 1]]
K1 = [[-1, 0], [0, -1]]
x0 = [3.0, 0.01]
[topology.graphs]
G = ["LA->F1", "LB->F2"]
[safety]
d_safe_m = 0.5
'''


def test_head_on_swap_passes_at_d_safe(tmp_path: Path) -> None:
    """Two single integrators whose targets are each other's starts (1 cm off the axis:
    exactly symmetric, they would stop facing each other) pass at >= d_safe and arrive."""
    path = tmp_path / "swap.toml"
    path.write_text(SWAP)
    s = _sim(tmp_path, "swap", path)
    assert s["min_pairwise_distance"] >= 0.5 - 1e-3
    assert max(v["final"] for v in s["hull_distance_x"].values()) < 0.05
    off = _sim(tmp_path, "swap-off", path, "safety.enabled=false")
    assert off["min_pairwise_distance"] < 0.05


# the head-on swap with a [vehicle] table: velocity commands of at most 3 m/s an axis, so
# a neighbour is never faster than speed_max_m_s (its hypot, 4.24 m/s), and d_safe 2 m
SWAP_LIMITED = '''
name = "swap-limited"
dt_s = 0.05
duration_s = 20.0
position = [0, 1]
[exosystem]
S = [[0, 0], [0, 0]]
[leaders.LA]
v0 = [8.0, 0.0]
[leaders.LB]
v0 = [-8.0, 0.0]
[followers.F1]
A = [[0, 0], [0, 0]]
B = [[1, 0], [0, 1]]
K1 = [[-1, 0], [0, -1]]
x0 = [-8.0, 0.0]
[followers.F2]
A = [[0, 0], [0, 0]]
B = [[1, 0], [0, 1]]
K1 = [[-1, 0], [0, -1]]
x0 = [8.0, 0.1]
[topology.graphs]
G = ["LA->F1", "LB->F2"]
[vehicle]
state = ["north", "east"]
input = ["v_north", "v_east"]
frame = "local"
'''


def _realtime_per_agent(tmp_path: Path, name: str, *overrides: str) -> dict[str, Any]:
    """The limited swap on the realtime clock at 4x, a process per agent: each follower's
    only neighbour is on another host."""
    path = tmp_path / "swap-limited.toml"
    path.write_text(SWAP_LIMITED)
    out = tmp_path / name
    argv = ["swarm", str(path), "--clock", "realtime", "--hosts", "per-agent", "--speed", "4",
            "--out", str(out), "--quiet"]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 0
    s: dict[str, Any] = json.loads((out / "summary.json").read_text())
    assert s["clock"] == "realtime"
    return s


@pytest.mark.slow
def test_realtime_hosts_filter_against_followers_on_other_hosts(tmp_path: Path) -> None:
    """Two followers on different hosts swap places head on, on the wall clock: each host
    hears the other's poses and filters against them aged by the wall clock, so they pass
    at >= d_safe and arrive. No tolerance beyond rounding: at the period boundaries the
    summary measures, a pose's wall age is at least the periods since it (a host runs
    period k no earlier than it is due), so its disc holds the neighbour wherever speed_max
    lets it be; a brake (zero velocity) keeps a follower's half of the pair's condition."""
    s = _realtime_per_agent(tmp_path, "rt")
    print(f"realtime, per agent: min pairwise {s['min_pairwise_distance']:.4f} m, braked "
          f"{s['safety_infeasible']}, deadline misses {s['deadline_misses']}")
    assert s["d_safe_m"] == 2.0
    assert s["min_pairwise_distance"] >= 2.0 - 1e-3
    assert max(v["final"] for v in s["hull_distance_x"].values()) < 0.05


@pytest.mark.slow
def test_realtime_hosts_without_the_filter_collide(tmp_path: Path) -> None:
    """The same run with the filter off: they pass well within d_safe (so the test above
    measures the filter against the other host's follower, not a lucky path)."""
    s = _realtime_per_agent(tmp_path, "rt-off", "safety.enabled=false")
    assert s["min_pairwise_distance"] < 1.0


QUAD = ROOT / "scenarios" / "quad-swarm.toml"
HULL_TOLERANCE_M = 0.5  # test_bridge_swarm's: a vehicle ends inside the hull within this


@pytest.mark.slow
def test_quad_swarm_at_one_altitude_through_the_bridge_keeps_two_metres(tmp_path: Path) -> None:
    """Issue 15: every vehicle at 5 m (nothing apart but the filter), four processes
    flying simulated ArduCopters through the bridge at 3x: the closest two stay >= 2 m
    apart horizontally and every one ends inside the leaders' hull. (The vehicles lag
    their setpoints; the filter looks ahead by safety.response_s: docs/safety.md.)"""
    out = tmp_path / "quads"
    argv = ["swarm", str(QUAD), "--plant", "mavlink-sim", "--speed", "3", "--out", str(out),
            "--quiet"]
    for f in ("F1", "F2", "F3", "F4"):
        argv += ["--set", f"followers.{f}.altitude_m=5"]
    assert main(argv) == 0
    s: dict[str, Any] = json.loads((out / "summary.json").read_text())
    final = {f: v["final"] for f, v in s["hull_distance_x"].items()}
    print(f"quad swarm at 5 m: min horizontal distance {s['min_pairwise_distance']:.3f} m, "
          f"hull distance final {final}, braked {s['safety_infeasible']}")
    assert s["d_safe_m"] == 2.0
    assert s["min_pairwise_distance"] >= 2.0
    assert all(d < HULL_TOLERANCE_M for d in final.values()), final

"""The scenario loader (agent/scenario.py): msgspec declarations, the hand checks, and the
resolved dict that recorded sessions carry."""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from agent.errors import ScenarioError
from agent.scenario import load_scenario, scenario_from_dict
from tests.conftest import PAPER, ROOT

QUAD = ROOT / "scenarios" / "quad-swarm.toml"
#: each session's ``corral`` metadata ``scenario``, recorded before the msgspec loader (commit
#: df04115) with ``corral sim SCENARIO --duration 0.2 --out DIR``
RECORDED: dict[str, Any] = json.loads((ROOT / "tests" / "data" / "resolved-before-msgspec.json")
                                      .read_text())


@pytest.mark.parametrize("path", sorted(RECORDED))
def test_a_session_recorded_before_loads_to_the_same_scenario(path: str) -> None:
    old = RECORDED[path]
    # a [safety] table the file has gained since (quad-swarm's alpha) is the file's
    since = tomllib.loads((ROOT / path).read_text()).get("safety", {})
    again = scenario_from_dict({**old, "safety": since}, "session (recorded scenario)")
    now = load_scenario(ROOT / path, ["duration_s=0.2"])
    assert again.resolved == now.resolved
    # the same content; each follower now also writes out its default origin_ned_m, and
    # the scenario its [safety] table, fitted to its scale
    expected = json.loads(json.dumps(old))
    for f in expected["followers"].values():
        f.setdefault("origin_ned_m", [0.0, 0.0])
    expected.setdefault("safety", json.loads(json.dumps(now.resolved["safety"])))
    assert json.loads(json.dumps(dict(now.resolved), sort_keys=True)) == expected


@pytest.mark.parametrize("overrides", [[], ['topology.switching="range"', "topology.radius=5.0"]])
def test_resolved_is_strict_json_and_reads_back(overrides: list[str]) -> None:
    sc = load_scenario(PAPER, overrides)
    text = json.dumps(dict(sc.resolved), allow_nan=False)
    assert scenario_from_dict(json.loads(text)).resolved == sc.resolved


def test_matrices_are_read_only_float64() -> None:
    sc = load_scenario(PAPER, ["followers.F1.x0=[6, -4]"])
    f = sc.followers[0]
    for a in (sc.S, sc.leaders[0].v0, f.A, f.B, f.K1, f.x0, f.eta0):
        assert isinstance(a, np.ndarray) and a.dtype == np.float64 and not a.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        f.x0[0] = 1.0
    with pytest.raises(AttributeError):
        f.x0 = np.zeros(2)  # type: ignore[misc]


def test_defaults_that_depend_on_other_keys(tmp_path: Path) -> None:
    sc = load_scenario(ROOT / "tests" / "minimal.toml")
    assert sc.swarm == sc.name == "tiny" and sc.position == (0, 1)
    assert np.array_equal(sc.followers[0].eta0, sc.followers[0].x0)
    assert sc.topology.graph == "G1" and sc.topology.sequence == ("G1",)
    assert math.isinf(sc.topology.radius) and sc.resolved["topology"]["radius"] is None


@pytest.mark.parametrize("silence", ["0", '"none"', "false"])
def test_no_heartbeat_is_none_and_written_0(silence: str) -> None:
    sc = load_scenario(PAPER, [f"trigger.max_silence_s={silence}"])
    assert sc.trigger.max_silence_s is None and sc.resolved["trigger"]["max_silence_s"] == 0
    assert scenario_from_dict(dict(sc.resolved)).trigger.max_silence_s is None


def _cylinder(tmp_path: Path, radius: str) -> Path:
    text = QUAD.read_text().replace("north_m = [-30.0, 30.0]\neast_m = [-30.0, 30.0]\n", "")
    p = tmp_path / "cylinder.toml"
    p.write_text(text.replace('shape = "box"', f'shape = "cylinder"\n{radius}'))
    return p


def test_a_cylinder_fence_takes_its_own_keys(tmp_path: Path) -> None:
    sc = load_scenario(_cylinder(tmp_path, "radius_m = 25.0"))
    fence = sc.followers[0].vehicle.geofence  # type: ignore[union-attr]
    assert (fence.shape, fence.radius_m, fence.center_m) == ("cylinder", 25.0, (0.0, 0.0))
    assert set(sc.resolved["vehicle"]["geofence"]) == {"shape", "center_m", "radius_m",
                                                       "altitude_m", "margin_m"}


def test_a_cylinder_fence_needs_its_radius(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match=r"vehicle\.geofence\.radius_m: required with shape "
                                            r"'cylinder'$"):
        load_scenario(_cylinder(tmp_path, ""))


P = "scenarios/paper.toml: "
MESSAGES = {  # --set on the paper scenario -> the whole message after the file name
    "trigger.sigmaa=1": "unknown key 'trigger.sigmaa'",
    "followers.F1.id=1": "unknown key 'followers.F1.id'",
    "followers.F1.vehicle=1": "unknown key 'followers.F1.vehicle'",
    "followers.F5.A=[[1, 0], [0, 1]]": "missing key 'followers.F5.B'",
    "trigger.rule=often": "trigger.rule: expected one of periodic, relative, mixed, found 'often'",
    "coupling.weight=0": "coupling.weight: expected > 0, found 0",
    "coupling.weight=true": "coupling.weight: expected a number, found True",
    "trigger.sigma=inf": "trigger.sigma: expected a finite number, found inf",
    "record_every=1.5": "record_every: expected an integer, found 1.5",
    "position=[-1]": "position[0]: expected >= 0, found -1",
    "position=[0, 0]": "position: expected distinct indices in 0..1, found [0, 0]",
    "topology.sequence=[]": "topology.sequence: expected a list of length >= 1, found []",
    'swarm="a b"': "swarm: expected an id (a letter, then letters, digits, _ or -), found 'a b'",
    "followers.9F.A=[[1, 0], [0, 1]]": "followers key '9F': expected an id (a letter, then "
                                       "letters, digits, _ or -), found '9F'",
    'topology.graphs.1G=["L5->F1"]': "topology.graphs key '1G': expected an id (a letter, then "
                                     "letters, digits, _ or -), found '1G'",
    "observer=3": "observer: expected a table, found 3",
    "followers.F2=3": "followers.F2: expected a table named by an id (a letter, then letters, "
                      "digits, _ or -)",
    "followers.F1.x0=[1, 2, 3]": "followers.F1.x0: expected a 2 vector (n = 2 states in "
                                 "exosystem.S), found 3",
    "followers.F1.K1=[[1, 1, 1]]": "followers.F1.K1: expected a 1×2 matrix (m×n, m = 1 inputs in "
                                   "B, n = 2 states in exosystem.S), found 1×3",
    "exosystem.S=[[1, 2]]": "exosystem.S: expected a 1×1 matrix (n×n, n = 1 states in "
                            "exosystem.S), found 1×2",
    "followers.F1.A=[[1, 2], [3]]": "followers.F1.A: expected a list of numbers or of rows of one "
                                    "length, found [[1, 2], [3]]",
    "coupling.gamma1=0.5": "coupling.gamma1: expected gamma1 < beta_hat (0.3), found 0.5",
    "duration_s=0.001": "duration_s: expected at least one control period (0.01 s)",
    "trigger.max_silence_s=0.001": "trigger.max_silence_s: expected at least dt_s (0.01), "
                                   "found 0.001",
    "topology.graph=G9": "topology.graph: unknown graph 'G9' (declared: G1, G2, G3)",
    'topology.graphs.G1=["L5->F1", "L5->F1"]': "topology.graphs.G1: edge 'L5->F1': appears twice",
    'topology.graphs.G1=["F1->F1"]': "topology.graphs.G1: edge 'F1->F1': a self-loop",
    'topology.graphs.G1=["L5->F9"]': "topology.graphs.G1: edge 'L5->F9': unknown agent 'F9'",
    'topology.switching="range"': "topology.radius: expected a radius (m) with switching = "
                                  "\"range\"",
}


@pytest.mark.parametrize("override", sorted(MESSAGES))
def test_each_bad_value_is_named_with_its_dotted_key(override: str) -> None:
    with pytest.raises(ScenarioError) as err:
        load_scenario("scenarios/paper.toml", [override])
    assert str(err.value) == P + MESSAGES[override]


def test_a_recorded_scenario_names_its_source() -> None:
    bad = json.loads(json.dumps(RECORDED["scenarios/paper.toml"]))
    bad["trigger"]["sigma"] = -1.0
    with pytest.raises(ScenarioError, match=r"^session x \(recorded scenario\): trigger\.sigma: "
                                            r"expected >= 0, found -1\.0$"):
        scenario_from_dict(bad, "session x (recorded scenario)")

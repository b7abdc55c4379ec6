"""The scenario's [vehicle] table: loaded, resolved, and every bad value named."""

from __future__ import annotations

from pathlib import Path

import pytest

from agent.errors import ScenarioError
from agent.scenario import load_scenario
from agent.vehicle import Lifecycle
from agent.wire import LIFECYCLE_STATES
from tests.conftest import ROOT

QUAD = ROOT / "scenarios" / "quad-swarm.toml"


def test_quad_swarm_loads_with_its_vehicle_table() -> None:
    sc = load_scenario(QUAD)
    v = sc.followers[0].vehicle
    assert v is not None and v.input_kind == "velocity"
    assert v.state == ("north", "east", "v_north", "v_east")
    assert [f.altitude_m for f in sc.followers] == [3.0, 5.0, 7.0, 9.0]
    assert v.geofence.shape == "box" and v.geofence.north_m == (-30.0, 30.0)
    assert sc.resolved["vehicle"]["geofence"]["altitude_m"] == [1.0, 15.0]
    assert sc.resolved["followers"]["F3"]["altitude_m"] == 7.0


def test_scenarios_without_a_vehicle_table_have_none() -> None:
    sc = load_scenario(ROOT / "scenarios" / "planar-quads.toml")
    assert all(f.vehicle is None and f.altitude_m is None for f in sc.followers)


@pytest.mark.parametrize(("override", "message"), [
    ('vehicle.state=["north", "east", "v_north"]', "expected 4 components"),
    ('vehicle.state=["north", "east", "v_north", "speed"]', r"vehicle\.state\[3\]: expected one of north, .*, found 'speed'"),
    ('vehicle.state=["north", "north", "v_north", "v_east"]', "expected distinct components"),
    ('vehicle.input=["v_north", "a_east"]', "all velocity .* or all acceleration"),
    ('vehicle.frame="utm"', "expected one of gps, local"),
    ("vehicle.origin=[-135.0, 0.0]", r"vehicle\.origin\[0\]: expected >= -90, found -135"),
    ("vehicle.max_velocity_m_s=[3.0, 0.0, 1.0]", r"vehicle\.max_velocity_m_s\[1\]: expected > 0, found 0"),
    ("vehicle.bus_timeout_s=0.5", "expected more than trigger.max_silence_s"),
    ("vehicle.telemetry_hz=100", "expected <= 50"),
    ('vehicle.exit_action="hover"', "expected one of land, hold"),
    ('vehicle.geofence.shape="sphere"', "expected one of none, box, cylinder"),
    ("vehicle.geofence.north_m=[30.0, -30.0]", "low < high"),
    ("vehicle.geofence.radius_m=5.0", "unknown key 'vehicle.geofence.radius_m'"),
    ("vehicle.wobble=1", "unknown key 'vehicle.wobble'"),
    ("followers.F4.altitude_m=40.0", "F4.altitude_m: expected within vehicle.geofence"),
    ("followers.F4.altitude_m=-1.0", "altitude_m: expected > 0"),
])
def test_bad_vehicle_values_are_named(override: str, message: str) -> None:
    with pytest.raises(ScenarioError, match=message):
        load_scenario(QUAD, [override])


def test_frame_local_takes_no_origin(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="only with frame"):
        load_scenario(QUAD, ['vehicle.frame="local"'])
    text = QUAD.read_text().replace('origin = [-35.363261, 149.165230]', "")
    p = tmp_path / "local.toml"
    p.write_text(text.replace('frame = "gps"', 'frame = "local"'))
    sc = load_scenario(p, ["followers.F2.origin_ned_m=[3.0, 4.0]"])
    assert sc.followers[1].origin_ned_m == (3.0, 4.0)


def test_lifecycle_states_match_the_wire() -> None:
    assert tuple(s.value for s in Lifecycle) == LIFECYCLE_STATES

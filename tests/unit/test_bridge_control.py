"""State map, setpoints, saturation and the companion-side geofence (pure functions)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.scenario import load_scenario
from agent.vehicle import GeofenceSpec
from bridge._mavlink_autopilot import ARDUPILOT, PX4
from bridge._mavlink_control import (
    ACCELERATION_MASK,
    VELOCITY_MASK,
    Setpoint,
    StateMap,
    fence_distances,
    flat_ne,
    limit_to_fence,
)
from tests.conftest import ROOT

QUAD = ROOT / "scenarios" / "quad-swarm.toml"
BOX = GeofenceSpec("box", north_m=(-10.0, 10.0), east_m=(-5.0, 5.0), altitude_m=(1.0, 20.0),
                   margin_m=1.0)
BRAKE = (2.0, 2.0, 1.0)


def _map(*overrides: str) -> StateMap:
    sc = load_scenario(QUAD, list(overrides))
    assert sc.followers[0].vehicle is not None
    return StateMap(sc.followers[0].vehicle)


def test_state_map_picks_and_orders_ned_components() -> None:
    m = _map()
    assert m.x((1.0, 2.0, -3.0), (0.1, 0.2, 0.3)).tolist() == [1.0, 2.0, 0.1, 0.2]


def test_velocity_input_holds_altitude_and_saturates() -> None:
    m = _map()
    sp = m.setpoint(np.array([5.0, -1.0]), (0.0, 0.0, -2.0), (0, 0, 0), (0.0, 0.0, -3.0))
    assert sp.type_mask == VELOCITY_MASK == 0x0DC7
    assert sp.vector == pytest.approx((3.0, -1.0, -1.0))  # N saturated; up 1 m at gain 1/s


def test_acceleration_input_uses_its_mask() -> None:
    m = _map('vehicle.input=["a_north", "a_east"]')
    sp = m.setpoint(np.array([9.0, 0.5]), (0.0, 0.0, -3.0), (0, 0, 0.5), (0.0, 0.0, -3.0))
    assert sp.type_mask == ACCELERATION_MASK == 0x0C3F
    assert sp.vector == pytest.approx((2.5, 0.5, -1.0))  # saturated; damped vertical hold


@pytest.mark.parametrize(("u", "fault"), [
    ([math.nan, 0.0], "not finite"),
    ([0.0, math.inf], "not finite"),
    ([61.0, 0.0], "beyond"),  # reject_factor 20 x 3 m/s
    ([1.0], "expected 2 inputs"),
])
def test_input_faults(u: list[float], fault: str) -> None:
    got = _map().input_fault(np.array(u))
    assert got is not None and fault in got


def test_input_within_bounds_is_no_fault() -> None:
    assert _map().input_fault(np.array([59.0, -3.0])) is None


def test_box_distances() -> None:
    d = {name: dist for name, _n, dist in fence_distances(BOX, (8.0, -1.0, -4.0))}
    assert d == {"north max": 2.0, "north min": 18.0, "east max": 6.0, "east min": 4.0,
                 "altitude max": 16.0, "altitude min": 3.0}


def test_cylinder_radius() -> None:
    fence = GeofenceSpec("cylinder", center_m=(1.0, 1.0), radius_m=10.0, altitude_m=(0.0, 50.0))
    (name, normal, dist), *_ = fence_distances(fence, (4.0, 5.0, -2.0))
    assert name == "radius" and dist == pytest.approx(5.0)
    assert normal == pytest.approx((0.6, 0.8, 0.0))


def test_velocity_towards_the_fence_is_limited_to_stop_at_it() -> None:
    sp, check = limit_to_fence(Setpoint(VELOCITY_MASK, (3.0, 0.0, 0.0)), BOX, (8.0, 0.0, -5.0),
                               (3.0, 0.0, 0.0), BRAKE, 1.0)
    assert check.limited == "north max" and not check.outside
    assert sp.vector[0] == pytest.approx(math.sqrt(2 * 2.0 * 1.0))  # 2 m left, 1 m margin


def test_velocity_away_from_the_fence_is_untouched() -> None:
    sp, check = limit_to_fence(Setpoint(VELOCITY_MASK, (-3.0, 1.0, 0.0)), BOX, (9.5, 0.0, -5.0),
                               (0.0, 0.0, 0.0), BRAKE, 1.0)
    assert check.limited == "" and sp.vector == (-3.0, 1.0, 0.0)


def test_outside_the_fence_is_commanded_back_in() -> None:
    sp, check = limit_to_fence(Setpoint(VELOCITY_MASK, (0.0, 0.0, 0.0)), BOX, (12.0, 0.0, -5.0),
                               (0.0, 0.0, 0.0), BRAKE, 1.0)
    assert check.outside and sp.vector[0] == pytest.approx(-3.0)  # gain x (2 m + 1 m margin)


def test_acceleration_towards_the_fence_brakes_once_stopping_distance_is_reached() -> None:
    sp, check = limit_to_fence(Setpoint(ACCELERATION_MASK, (1.0, 0.0, 0.0)), BOX, (8.0, 0.0, -5.0),
                               (3.0, 0.0, 0.0), BRAKE, 1.0)
    assert check.limited == "north max" and sp.vector[0] == pytest.approx(-2.0)


@given(st.floats(-9.0, 9.0), st.floats(-4.0, 4.0), st.floats(-5.0, 5.0), st.floats(-5.0, 5.0))
def test_fenced_velocity_never_outruns_its_braking_distance(n: float, e: float, vn: float,
                                                             ve: float) -> None:
    """Inside the box, the outward speed left after limiting can always be braked to zero
    (at the axis's braking acceleration) before the fence less its margin."""
    pos = (n, e, -5.0)
    sp, _check = limit_to_fence(Setpoint(VELOCITY_MASK, (vn, ve, 0.0)), BOX, pos, (0, 0, 0),
                                BRAKE, 1.0)
    for _name, normal, dist in fence_distances(BOX, pos):
        out = sum(sp.vector[i] * normal[i] for i in range(3))
        room = dist - BOX.margin_m
        assert out <= (math.sqrt(2 * 2.0 * room) if room > 0 else 1.0 * room) + 1e-9


def test_flat_earth_offsets() -> None:
    n, e = flat_ne(-35.363261 + 1e-4, 149.165230 + 1e-4, (-35.363261, 149.165230))
    assert n == pytest.approx(11.132, abs=1e-3) and e == pytest.approx(9.078, abs=1e-3)


def test_px4_custom_modes_and_set_mode_params() -> None:
    assert (PX4.offboard, PX4.hold, PX4.land) == (0x00060000, 0x03040000, 0x06040000)
    assert PX4.set_mode_params(PX4.hold, armed=True) == (129.0, 4.0, 3.0)
    assert PX4.mode_name(0x03040000) == "AUTO.LOITER" and PX4.mode_name(0x00030000) == "POSCTL"
    assert PX4.same_mode(0x06040000 | 0x1234, 0x06040000)


def test_ardupilot_modes_and_set_mode_params() -> None:
    assert (ARDUPILOT.offboard, ARDUPILOT.hold, ARDUPILOT.land) == (4, 17, 9)
    assert ARDUPILOT.set_mode_params(4, armed=False) == (1.0, 4.0, 0.0)
    assert ARDUPILOT.mode_name(0) == "STABILIZE" and ARDUPILOT.takeoff_command

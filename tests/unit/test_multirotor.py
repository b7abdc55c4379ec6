"""The multirotor model on its own: velocity lag, limits, ground, yaw, wind, determinism."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from sim_plant._errors import SimConfigError
from sim_plant.multirotor import (
    GRAVITY_M_S2,
    Multirotor,
    MultirotorParams,
    MultirotorState,
    wrap_pi,
)

DT_S = 0.0025
AIRBORNE = (0.0, 0.0, -10.0)


def run(model: Multirotor, seconds: float, dt_s: float = DT_S) -> MultirotorState:
    state = model.state
    for _ in range(round(seconds / dt_s)):
        state = model.step(dt_s)
    return state


def test_velocity_follows_a_first_order_lag() -> None:
    params = MultirotorParams(tau_xy_s=0.5, max_accel_xy_m_s2=100.0)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 0.0))
    state = run(model, 0.5)
    assert state.velocity_ned_m_s[0] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-3)


def test_lag_is_exact_for_any_step_size() -> None:
    coarse = Multirotor(MultirotorParams(max_accel_xy_m_s2=100.0), position_ned_m=AIRBORNE)
    fine = Multirotor(MultirotorParams(max_accel_xy_m_s2=100.0), position_ned_m=AIRBORNE)
    for model in (coarse, fine):
        model.command_velocity((2.0, 0.0, 0.0))
    v_coarse = run(coarse, 1.0, dt_s=0.25).velocity_ned_m_s[0]
    v_fine = run(fine, 1.0, dt_s=0.001).velocity_ned_m_s[0]
    assert v_coarse == pytest.approx(v_fine, rel=1e-9)


def test_vertical_axis_has_its_own_time_constant() -> None:
    params = MultirotorParams(tau_xy_s=0.1, tau_z_s=1.0, max_accel_z_m_s2=100.0)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 1.0))
    v = run(model, 1.0).velocity_ned_m_s
    assert v[0] == pytest.approx(1.0, abs=1e-3)
    assert v[2] == pytest.approx(1.0 - math.exp(-1.0), rel=1e-3)


def test_acceleration_limit_caps_the_lag() -> None:
    model = Multirotor(MultirotorParams(max_accel_xy_m_s2=2.0), position_ned_m=AIRBORNE)
    model.command_velocity((10.0, 0.0, 0.0))
    state = run(model, 1.0)
    assert state.velocity_ned_m_s[0] == pytest.approx(2.0, rel=1e-6)
    assert state.acceleration_ned_m_s2[0] == pytest.approx(2.0, rel=1e-6)


def test_velocity_limits_apply_to_commands() -> None:
    params = MultirotorParams(max_speed_xy_m_s=5.0, max_speed_up_m_s=2.0)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((30.0, 40.0, -9.0))
    v = run(model, 10.0).velocity_ned_m_s
    assert math.hypot(v[0], v[1]) == pytest.approx(5.0)
    assert v[0] / v[1] == pytest.approx(30.0 / 40.0)
    assert v[2] == pytest.approx(-2.0)


def test_acceleration_setpoint_integrates_to_velocity() -> None:
    model = Multirotor(position_ned_m=AIRBORNE)
    model.command_acceleration((1.0, -0.5, 0.0))
    state = run(model, 2.0)
    assert state.velocity_ned_m_s[:2] == pytest.approx((2.0, -1.0))
    assert state.position_ned_m[:2] == pytest.approx((2.0, -1.0))  # a t^2 / 2


def test_position_integrates_velocity() -> None:
    model = Multirotor(
        MultirotorParams(max_accel_xy_m_s2=1e3, tau_xy_s=0.01), position_ned_m=AIRBORNE
    )
    model.command_velocity((0.0, 3.0, 0.0))
    before = run(model, 1.0).position_ned_m[1]
    after = run(model, 2.0).position_ned_m[1]
    assert after - before == pytest.approx(6.0, rel=1e-4)


def test_ground_stops_descent_and_sliding() -> None:
    model = Multirotor(position_ned_m=(0.0, 0.0, -1.0))
    model.command_velocity((2.0, 0.0, 1.0))
    first = run(model, 5.0)
    assert first.on_ground and first.position_ned_m[2] == 0.0
    assert first.velocity_ned_m_s == (0.0, 0.0, 0.0)
    later = run(model, 2.0)
    assert later.position_ned_m == first.position_ned_m


def test_climbing_leaves_the_ground() -> None:
    model = Multirotor()
    assert model.state.on_ground
    model.command_velocity((0.0, 0.0, -1.0))
    state = run(model, 2.0)
    assert not state.on_ground and state.position_ned_m[2] < -1.0


def test_cut_motors_fall_at_g() -> None:
    model = Multirotor(position_ned_m=(0.0, 0.0, -100.0), motors_enabled=False)
    state = run(model, 1.0)
    assert state.velocity_ned_m_s[2] == pytest.approx(GRAVITY_M_S2, rel=1e-6)
    assert state.position_ned_m[2] == pytest.approx(-100.0 + GRAVITY_M_S2 / 2, rel=1e-4)


def test_no_ground_plane_when_disabled() -> None:
    model = Multirotor(ground_down_m=None)
    model.command_velocity((0.0, 0.0, 1.0))
    assert run(model, 2.0).position_ned_m[2] > 1.0


def test_yaw_turns_the_short_way_at_most_the_rate_limit() -> None:
    params = MultirotorParams(max_yaw_rate_rad_s=math.radians(45.0))
    model = Multirotor(params, yaw_rad=math.radians(170.0))
    model.command_yaw(math.radians(-170.0))  # 20 degrees clockwise, across +-pi
    halfway = run(model, 0.1)
    assert halfway.yaw_rate_rad_s > 0.0
    assert abs(halfway.yaw_rate_rad_s) <= params.max_yaw_rate_rad_s + 1e-12
    assert run(model, 3.0).yaw_rad == pytest.approx(math.radians(-170.0), abs=1e-6)


def test_yaw_rate_command() -> None:
    model = Multirotor()
    model.command_yaw_rate(0.5)
    assert run(model, 3.0).yaw_rate_rad_s == pytest.approx(0.5, rel=1e-3)


def test_tilt_follows_acceleration_with_nose_down_for_forward() -> None:
    model = Multirotor(position_ned_m=AIRBORNE, yaw_rad=math.pi / 2)  # facing east
    model.command_acceleration((0.0, 2.0, 0.0))  # accelerate east = forward
    state = run(model, 0.1)
    assert state.pitch_rad == pytest.approx(-math.atan2(2.0, GRAVITY_M_S2))
    assert state.roll_rad == pytest.approx(0.0, abs=1e-12)


def test_steady_wind_drifts_a_hovering_vehicle() -> None:
    params = MultirotorParams(wind_ned_m_s=(0.0, 5.0, 0.0), drag_per_s=0.5, tau_xy_s=0.5)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    v = run(model, 20.0).velocity_ned_m_s
    # dv/dt = -v/tau + drag (w - v) settles at drag w / (1/tau + drag)
    assert v[1] == pytest.approx(0.5 * 5.0 / (2.0 + 0.5), rel=1e-2)


def _noisy(seed: int) -> list[MultirotorState]:
    params = MultirotorParams(
        gust_std_m_s=1.0, position_noise_std_m=0.3, velocity_noise_std_m_s=0.1, seed=seed
    )
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 0.0))
    out = []
    for _ in range(200):
        model.step(0.01)
        out.append(model.measure())
    return out


def test_same_seed_same_run() -> None:
    assert _noisy(7) == _noisy(7)


def test_different_seed_different_run() -> None:
    assert _noisy(7) != _noisy(8)


def test_measure_adds_noise_but_state_is_true() -> None:
    params = MultirotorParams(position_noise_std_m=1.0, seed=1)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    assert model.state.position_ned_m == AIRBORNE
    assert model.measure().position_ned_m != AIRBORNE


@pytest.mark.parametrize(
    "bad",
    [
        {"tau_xy_s": 0.0},
        {"max_speed_xy_m_s": -1.0},
        {"max_accel_z_m_s2": math.nan},
        {"gust_std_m_s": -0.1},
        {"wind_ned_m_s": (0.0, math.inf, 0.0)},
    ],
)
def test_params_are_validated(bad: dict[str, object]) -> None:
    with pytest.raises(SimConfigError):
        MultirotorParams(**bad)  # type: ignore[arg-type]


def test_non_finite_commands_are_refused() -> None:
    model = Multirotor()
    with pytest.raises(ValueError, match="velocity_ned_m_s"):
        model.command_velocity((math.nan, 0.0, 0.0))
    with pytest.raises(ValueError, match="dt_s"):
        model.step(0.0)


def test_wrap_pi() -> None:
    assert wrap_pi(3 * math.pi) == pytest.approx(math.pi)
    assert wrap_pi(-math.pi) == pytest.approx(math.pi)
    assert wrap_pi(-0.5) == -0.5


finite = st.floats(-50.0, 50.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(
    v=st.tuples(finite, finite, finite),
    a=st.tuples(finite, finite, finite),
    use_accel=st.booleans(),
    dt_s=st.floats(1e-4, 0.2),
)
def test_limits_hold_for_any_setpoint(
    v: tuple[float, float, float], a: tuple[float, float, float], use_accel: bool, dt_s: float
) -> None:
    params = MultirotorParams()
    model = Multirotor(params, position_ned_m=(0.0, 0.0, -1000.0))
    if use_accel:
        model.command_acceleration(a)
    else:
        model.command_velocity(v)
    for _ in range(20):
        s = model.step(dt_s)
        vx, vy, vz = s.velocity_ned_m_s
        assert math.hypot(vx, vy) <= params.max_speed_xy_m_s + 1e-9
        assert -params.max_speed_up_m_s - 1e-9 <= vz <= params.max_speed_down_m_s + 1e-9
        ax, ay, az = s.acceleration_ned_m_s2
        assert math.hypot(ax, ay) <= params.max_accel_xy_m_s2 + 1e-6
        assert abs(az) <= params.max_accel_z_m_s2 + 1e-6


# -- the response shaping (sim_plant._tracking fits it to real autopilots) ----------------


def test_dead_time_delays_every_command() -> None:
    model = Multirotor(MultirotorParams(delay_s=0.2, max_accel_xy_m_s2=100.0),
                       position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 0.0))
    assert run(model, 0.19).velocity_ned_m_s[0] == 0.0
    assert run(model, 0.1).velocity_ned_m_s[0] > 0.1


def test_a_second_lag_gives_the_two_lag_step_response() -> None:
    """Two equal lags tau: 50 % of a step at 1.678 tau (1 - (1 + t/tau) e^(-t/tau))."""
    tau = 0.3
    model = Multirotor(MultirotorParams(tau_xy_s=tau, tau_pre_xy_s=tau, max_accel_xy_m_s2=100.0),
                       position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 0.0))
    v = run(model, 1.678 * tau, dt_s=0.0005).velocity_ned_m_s[0]
    assert v == pytest.approx(0.5, abs=0.01)


def test_gain_and_creep_set_the_steady_speed() -> None:
    params = MultirotorParams(gain_xy=0.9, creep_xy=0.3, creep_tau_s=1.0,
                              max_accel_xy_m_s2=100.0)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((1.0, 0.0, 0.0))
    early = run(model, 1.5).velocity_ned_m_s[0]  # the fast 0.6 and most of the creep
    late = run(model, 10.0).velocity_ned_m_s[0]
    assert 0.6 < early < 0.85 and late == pytest.approx(0.9, abs=1e-3)


def test_a_biased_velocity_estimate_drifts_the_vehicle_it_reports_still() -> None:
    """Commanded to hold still in velocity, the vehicle sinks (and wanders) while its
    estimate says it holds: the loop tracks the estimate."""
    params = MultirotorParams(sink_m_s=0.15, drift_std_m_s=0.1, drift_tau_s=5.0, seed=3)
    model = Multirotor(params, position_ned_m=AIRBORNE)
    model.command_velocity((0.0, 0.0, 0.0))
    state = run(model, 4.0)
    est = model.estimate
    sunk = state.position_ned_m[2] - AIRBORNE[2]
    assert sunk == pytest.approx(0.15 * (4.0 - params.tau_z_s), abs=0.01)  # 0.15 m/s down, lagged
    assert est.velocity_ned_m_s[2] == pytest.approx(0.0, abs=1e-4)  # reported: holding
    assert est.position_ned_m == state.position_ned_m  # the position is not biased
    assert math.hypot(*state.position_ned_m[:2]) > 0.01  # it wandered


def test_the_bias_is_a_function_of_the_seed() -> None:
    def drift(seed: int) -> tuple[float, float, float]:
        model = Multirotor(MultirotorParams(drift_std_m_s=0.1, seed=seed),
                           position_ned_m=AIRBORNE)
        return run(model, 2.0).position_ned_m

    assert drift(5) == drift(5) and drift(5) != drift(6)

"""The safety filter as a follower runs it (agent/guard.py): the [safety] table, poses,
stale and silent neighbours, the timeout policy, braking in a run."""

from __future__ import annotations

import numpy as np
import pytest

from agent.engine import Engine
from agent.guard import Guard, HostGuard, guard_setup
from agent.scenario import load_scenario, scenario_from_dict
from agent.synthesis import synthesise
from agent.wire import Pose, SafetyAction, Telemetry, decode, encode
from sim_plant._tracking import tracking_params
from sim_plant.multirotor import Multirotor, MultirotorParams
from tests.conftest import PAPER, ROOT

QUAD = ROOT / "scenarios" / "quad-swarm.toml"


def test_defaults_fit_the_scale() -> None:
    paper, quad = load_scenario(PAPER).safety, load_scenario(QUAD).safety
    assert (paper.enabled, paper.d_safe_m, paper.alpha, paper.rate_hz) == (True, 0.3, 20.0, 100.0)
    assert (quad.d_safe_m, quad.radius_m, quad.alpha, quad.rate_hz) == (2.0, 10.0, 1.5, 10.0)
    assert quad.speed_max_m_s == pytest.approx(3 * 2 ** 0.5)
    assert quad.response_s == pytest.approx(0.7 + 0.1) and paper.response_s == 0.0
    assert guard_setup(load_scenario(PAPER, ["safety.enabled=false"])) is None


@pytest.mark.parametrize(("key", "value", "says"), [
    ("alpha", 500, "safety.alpha: expected at most 1 / dt_s (100), found 500"),
    ("radius_m", 0.2, "safety.radius_m: expected more than d_safe_m (0.3), found 0.2"),
    ("rate_hz", 1000, "safety.rate_hz: expected at most one pose a period (100), found 1000"),
])
def test_bad_safety_tables_are_refused(key: str, value: float, says: str) -> None:
    with pytest.raises(ValueError, match=says.replace("(", r"\(").replace(")", r"\)")):
        load_scenario(PAPER, [f"safety.{key}={value}"])


def test_unknown_safety_key_is_an_error() -> None:
    with pytest.raises(ValueError, match=r"safety\.d_safe"):
        load_scenario(PAPER, ["safety.d_safe=1"])


def test_poses_come_at_the_rate_and_round_trip() -> None:
    sc = load_scenario(PAPER, ["safety.rate_hz=25"])
    g = Guard(sc, guard_setup(sc), "F1")  # type: ignore[arg-type]
    x = np.array([1.0, 2.0])
    ticks = [k for k in range(12) if g.pose(k, x) is not None]
    assert ticks == [0, 4, 8]
    p = g.pose(12, x)
    assert p is not None and p.tick == 12 and p.position == (1.0, 2.0)
    assert decode("pose", encode(p)) == p
    assert len(p.reach) == 4 and len(p.drift) == 2


def _quad_guard(overrides: list[str] = ()) -> Guard:  # type: ignore[assignment]
    sc = load_scenario(QUAD, list(overrides))
    setup = guard_setup(sc)
    assert setup is not None
    g = Guard(sc, setup, "F1")
    g.use_setpoints()  # as a vehicle follower's (agent.realtime)
    return g


def _pose(g: Guard, who: str, tick: int, pos: tuple[float, float]) -> Pose:
    return Pose(who, tick, 0, pos, (0.0, 0.0), g.reach)  # a vehicle like g's


def test_a_silent_neighbour_is_an_inflated_disc_then_the_worst_case_then_a_brake() -> None:
    """F2's poses stop at period 0, 4 m east of F1, whose controller asks 1 m/s east.
    While the pose is young F1 may go on; as F2's disc grows (½ a τ² while the pose is
    younger than pose_timeout_s) F1 is held back, then backs off; past the timeout F2 is
    the worst case (its speed limit × age: 4.7 m at 1.1 s, over F1) and F1 brakes (a
    velocity setpoint: zero), says so, and sends no NaN. (No look-ahead: the disc alone.)"""
    g = _quad_guard(["safety.alpha=2", "safety.response_s=0"])
    g.hear(_pose(g, "F2", 0, (0.0, 4.0)))
    x = np.array([0.0, 0.0, 0.0, 1.0])  # north, east, v_north, v_east
    u = np.array([0.0, 1.0])
    words, east = [], []
    for k in (1, 3, 5, 7, 9, 11, 20):
        out, act = g.filter(k, x, u)
        assert np.isfinite(out).all()
        words.append("clear" if act is None else "braked" if act.braked else "active")
        east.append(float(out[1]))
        assert act is None or (act.tick, act.u_nominal) == (k, (0.0, 1.0))
    assert words == ["clear", "clear", "active", "active", "active", "braked", "braked"]
    assert 1.0 > east[2] > east[3] > 0 > east[4]  # held back harder, then backing off
    assert east[5:] == [0.0, 0.0]
    # the command kept while held back leaves F1 d_safe clear of every point of the disc
    # one period on
    out, _ = g.filter(7, x, u)
    r = 0.5 * g.setup.accel_max_m_s2 * (0.7 + 0.1) ** 2
    p1 = x[:2] + 0.1 * out
    assert np.linalg.norm(p1 - np.array([0.0, 4.0])) - r >= g.setup.params.d_safe_m


def _swap_on_arducopters(overrides: list[str], offset_m: float) -> tuple[float, float]:
    """F1 and F2 of the quad swarm, 20 m apart, told to swap places at 3 m/s in lanes
    ``offset_m`` apart, each on the project's multirotor with ArduCopter's
    fitted velocity response (0.15 s dead time, two 0.27 s lags: sim_plant._tracking),
    filtered as a vehicle follower's setpoints are; poses a period. Returns the least
    horizontal distance (sampled every 10 ms) and the larger distance from its goal at
    the end."""
    sc = load_scenario(QUAD, overrides)
    setup = guard_setup(sc)
    assert setup is not None
    guards = [Guard(sc, setup, f) for f in ("F1", "F2")]
    for g in guards:
        g.use_setpoints()
    model = tracking_params("arducopter", MultirotorParams())
    start = [(-10.0, 0.0), (10.0, offset_m)]
    vehicles = [Multirotor(model, position_ned_m=(n, e, -5.0), ground_down_m=None)
                for n, e in start]
    goals = [np.array([10.0, 0.0]), np.array([-10.0, offset_m])]  # parallel lanes
    least = np.inf
    for k in range(250):
        xs = [np.array([*v.state.position_ned_m[:2], *v.state.velocity_ned_m_s[:2]])
              for v in vehicles]
        for i, g in enumerate(guards):
            pose = g.pose(k, xs[i])
            assert pose is not None
            guards[1 - i].hear(pose)
        for i, g in enumerate(guards):
            to = goals[i] - xs[i][:2]
            nominal = to / max(np.linalg.norm(to), 1e-9) * min(3.0, float(np.linalg.norm(to)))
            u, _ = g.filter(k, xs[i], nominal)
            vehicles[i].command_velocity((float(u[0]), float(u[1]), 0.0))
        for _ in range(10):
            for v in vehicles:
                v.step(sc.dt_s / 10)
            a, b = (np.array(v.state.position_ned_m[:2]) for v in vehicles)
            least = min(least, float(np.linalg.norm(a - b)))
    end = max(float(np.linalg.norm(np.array(v.state.position_ned_m[:2]) - g))
              for v, g in zip(vehicles, goals, strict=True))
    return least, end


@pytest.mark.parametrize("offset_m", [0.01, 0.3, 1.0, 2.0])
def test_look_ahead_keeps_lagging_vehicles_apart(offset_m: float) -> None:
    """Velocity setpoints reach the vehicle late (its autopilot's loop): filtered at the
    points ``p + response_s · v`` as well as at the positions, two vehicles that swap
    places head on pass at >= d_safe (2 m) and arrive; filtered as if they tracked the
    setpoints perfectly (``response_s = 0``), the lag takes them well inside it."""
    least, end = _swap_on_arducopters([], offset_m)
    assert least >= 2.0 and end < 0.1
    blind, _ = _swap_on_arducopters(["safety.response_s=0"], offset_m)
    assert blind < least


def test_look_ahead_without_lag_is_blind_head_on() -> None:
    least, _ = _swap_on_arducopters(["safety.response_s=0"], 0.01)
    assert least < 1.0


def test_a_neighbour_that_left_is_no_obstacle() -> None:
    g = _quad_guard()
    g.hear(_pose(g, "F2", 0, (0.0, 2.5)))
    x, u = np.array([0.0, 0.0, 0.0, 1.0]), np.array([0.0, 1.0])
    assert g.filter(1, x, u)[1] is not None
    g.forget("F2")
    assert g.filter(2, x, u)[1] is None


def test_boxed_in_by_drift_brakes_and_the_run_records_it() -> None:
    """Two followers whose plants drift into each other along an axis neither input
    moves: no command is safe; the run brakes (the least-violating command), the
    telemetry says infeasible, the summary counts it, and no NaN reaches a plant."""
    raw = {
        "name": "boxed", "dt_s": 0.01, "duration_s": 2.0, "position": [0, 1],
        "exosystem": {"S": [[-1, 0], [0, 0]]},  # the leaders drift the same way
        "leaders": {"L1": {"v0": [-1.0, 0.0]}, "L2": {"v0": [1.0, 0.0]}},
        "followers": {
            "F1": {"A": [[-1, 0], [0, 0]], "B": [[0], [1]], "K1": [[0, -1]], "x0": [-0.4, 0]},
            "F2": {"A": [[-1, 0], [0, 0]], "B": [[0], [1]], "K1": [[0, -1]], "x0": [0.4, 0]},
        },
        "topology": {"graphs": {"G": ["L1->F1", "L2->F2"]}},
    }
    sc = scenario_from_dict(raw)
    braked: list[bool] = []
    us: list[float] = []

    def sink(topic: str, kind: str, ts: int, payload: bytes) -> None:
        rec = decode(kind, payload)
        if isinstance(rec, Telemetry):
            us.extend(rec.u)
        elif isinstance(rec, SafetyAction):
            braked.append(rec.braked)

    eng = Engine(sc, synthesise(sc))
    eng.run(sink=sink)
    assert any(braked)
    assert int(eng.safety_infeasible.sum()) == sum(braked)
    assert np.isfinite(us).all()


def test_a_hosts_followers_are_filtered_as_each_guard_alone() -> None:
    """HostGuard (an agent host's followers) on poses heard from elsewhere -- one without
    reach or drift (a foreign producer's), one older than that held (ignored) -- gives
    each follower what its Guard alone gives, bit for bit."""
    sc = load_scenario(PAPER, ["safety.speed_max_m_s=5"])
    setup = guard_setup(sc)
    assert setup is not None
    hg = HostGuard(sc, setup, ["F1", "F3"])
    alone = {f: Guard(sc, setup, f) for f in ("F1", "F3")}
    x = np.array([[0.0, 0.0], [0.2, 0.1]])  # F1, F3 at t_4 (a pose period)
    mine = hg.poses(4, x, np.ones(2, dtype=bool), np.ones(2, dtype=bool))
    heard = [Pose("F2", 4, 0, (0.15, -0.1), (1.0, 0.0), alone["F1"].reach, (0.01, 0.0)),
             Pose("F4", 3, 0, (-0.2, 0.05), (0.0, 1.0)),  # says no reach, no drift
             Pose("F2", 2, 0, (9.0, 9.0), (0.0, 0.0))]  # older than F2's pose of 4
    for p in heard:
        hg.hear(p)
    for g in alone.values():
        for p in [*mine, *heard]:
            g.hear(p)
    u = np.array([[3.0], [-2.0]])
    safe, records = hg.filter(4, x, u, np.ones(2, dtype=bool))
    for i, f in enumerate(("F1", "F3")):
        want, action = alone[f].filter(4, x[i], u[i])
        assert np.array_equal(safe[i], want)
        assert [r for r in records if r.agent_id == f] == ([] if action is None else [action])
    assert any(isinstance(r, SafetyAction) for r in records)

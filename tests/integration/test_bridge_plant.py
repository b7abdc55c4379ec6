"""The MAVLink plant against corral vehicle-sim over real TCP on 127.0.0.1.

Each test flies one simulated vehicle (ArduCopter or PX4 personality) at 10x speed
through a :class:`~tests.integration.bridgetools.Tap` that records what the bridge sent.
Waits are on the tap, the plant's emitted records or the simulator's snapshot, each
bounded in wall time.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, replace

import numpy as np
import pytest

from agent.errors import PlantError
from agent.scenario import Scenario
from agent.vehicle import Lifecycle
from bridge._mavlink_sims import sim_config
from bridge.mavlink import MavlinkPlant
from sim_plant.vehicle_sim import VehicleSim, VehicleSnapshot
from tests.integration.bridgetools import (
    BRAKE,
    GUIDED,
    LAND,
    PX4_HOLD,
    PX4_OFFBOARD,
    SPEED,
    STABILIZE,
    WAIT_S,
    Records,
    Tap,
    fly,
    follower,
    plant,
    quad,
    vehicle,
)

CMD_DO_SET_MODE, CMD_ARM, CMD_TAKEOFF = 176, 400, 22


@dataclass
class Rig:
    sc: Scenario
    sim: VehicleSim
    tap: Tap
    plant: MavlinkPlant
    records: Records


@contextmanager
def rig(personality: str = "arducopter", overrides: list[str] | None = None,
        fid: str = "F1", params: tuple[tuple[str, float], ...] = ()) -> Iterator[Rig]:
    """A vehicle, a tap, and a connected (READY) plant for follower ``fid``."""
    sc = quad(overrides)
    spec = follower(sc, fid)
    records = Records()
    with vehicle(spec, personality, params=params) as sim, Tap(sim.tcp_port) as tap, \
            plant(sc, spec, tap.port, records) as p:
        yield Rig(sc, sim, tap, p, records)


@contextmanager
def engaged(personality: str = "arducopter", overrides: list[str] | None = None,
            params: tuple[tuple[str, float], ...] = ()) -> Iterator[Rig]:
    with rig(personality, overrides, params=params) as r:
        r.plant.prepare()
        r.plant.engage()
        yield r


def test_arducopter_lifecycle_guided_arm_takeoff_fly_land() -> None:
    with rig() as r:
        assert r.plant.lifecycle is Lifecycle.READY
        r.plant.prepare()
        snap = r.sim.snapshot()
        assert snap.mode_name == "GUIDED" and snap.armed and -snap.position_ned_m[2] > 2.6
        modes = [s.fields["param2"] for s in r.tap.commands(CMD_DO_SET_MODE)]
        assert modes and all(m == GUIDED for m in modes)
        arm = r.tap.commands(CMD_ARM)[-1]
        takeoff = r.tap.commands(CMD_TAKEOFF)[-1]
        assert takeoff.fields["param7"] == 3.0 and arm.wall < takeoff.wall
        r.plant.engage()
        x0 = r.plant.state()
        x = fly(r.plant, (1.0, -0.5), 50, r.sc.dt_s)  # 5 s at 1 m/s north, 0.5 m/s west
        assert x[2] == pytest.approx(1.0, abs=0.05) and x[3] == pytest.approx(-0.5, abs=0.05)
        # 5 s at 1 m/s, behind ArduCopter's measured response (0.7 s: a 0.15 s dead time
        # and two 0.27 s lags), read one period before the end
        assert x[0] - x0[0] == pytest.approx(4.1, abs=0.5)
        sp = r.tap.setpoints()[-1].fields
        assert sp["type_mask"] == 0x0DC7 and sp["coordinate_frame"] == 1
        assert sp["vx"] == pytest.approx(1.0) and abs(sp["vz"]) < 0.5  # altitude held
        r.plant.finish()
        assert r.plant.lifecycle is Lifecycle.DONE
        snap = r.sim.snapshot()
        assert not snap.armed and snap.landed
    assert r.records.states() == ["ready", "armed", "airborne", "engaged", "landing", "done"]
    assert r.records.of("vehicle"), "vehicle telemetry published"


def test_px4_streams_setpoints_then_offboard_then_arms() -> None:
    with rig("px4") as r:
        r.plant.prepare()
        offboard = [s for s in r.tap.commands(CMD_DO_SET_MODE)
                    if (int(s.fields["param2"]) << 16) == PX4_OFFBOARD]
        assert offboard, "OFFBOARD asked for with param2 = main mode 6"
        first_mode = offboard[0].wall
        before = [s for s in r.tap.setpoints() if s.wall < first_mode]
        assert len(before) >= 5  # >= 2 Hz for a second of vehicle time, before the switch
        assert all(s.fields["type_mask"] == 0x0DC7 for s in before)
        assert r.tap.commands(CMD_ARM)[0].wall > first_mode
        assert not r.tap.commands(CMD_TAKEOFF)  # PX4 climbs on setpoints in OFFBOARD
        snap = r.sim.snapshot()
        assert snap.custom_mode == PX4_OFFBOARD and snap.armed and -snap.position_ned_m[2] > 2.6
        r.plant.engage()
        fly(r.plant, (0.0, 1.0), 20, r.sc.dt_s)
        assert r.sim.snapshot().custom_mode == PX4_OFFBOARD  # the stream kept it there
        r.plant.finish()
        assert not r.sim.snapshot().armed
    warnings = [e.detail for e in r.records.of("event") if e.event == "warning"]
    assert any("COM_OBL_RC_ACT is 0 (Position)" in w for w in warnings)


def test_guided_is_confirmed_from_heartbeat_not_ack() -> None:
    """ArduCopter SITL was seen to ACK GUIDED and stay in STABILIZE: here the first
    DO_SET_MODE is swallowed and ACCEPTED is forged; the bridge sees STABILIZE in the
    HEARTBEAT and asks again."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    with rig() as r:
        r.tap.swallow = lambda m: m.get_type() == "COMMAND_LONG" and m.command == CMD_DO_SET_MODE
        r.tap.on_swallow = lambda m: [mavlink2.MAVLink_command_ack_message(CMD_DO_SET_MODE, 0)]
        r.plant.prepare()
        sets = r.tap.commands(CMD_DO_SET_MODE)
        assert sets[0].fields["swallowed"] and not sets[1].fields["swallowed"]
        assert r.sim.snapshot().mode_name == "GUIDED"
        assert r.tap.commands(CMD_ARM)[0].wall > sets[1].wall


def test_nan_output_holds_and_is_never_sent() -> None:
    with engaged() as r:
        fly(r.plant, (0.5, 0.0), 5, r.sc.dt_s)
        t = time.monotonic()
        r.plant.apply(np.array([math.nan, 0.0]))
        assert r.plant.lifecycle is Lifecycle.HOLDING
        snap = r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)
        r.plant.apply(np.array([1.0, 1.0]))  # held: not sent either
        assert all(all(math.isfinite(s.fields[k]) for k in ("vx", "vy", "vz"))
                   and abs(s.fields["vx"]) < 0.6 for s in r.tap.setpoints(t))
        assert snap.counts.invalid_setpoint == 0
    failsafes = [e.detail for e in r.records.of("event") if e.event == "failsafe"]
    assert any("not finite" in f for f in failsafes)


def test_out_of_range_output_holds() -> None:
    with engaged() as r:
        r.plant.apply(np.array([1e4, 0.0]))  # reject_factor 20 x 3 m/s = 60 m/s
        assert r.plant.lifecycle is Lifecycle.HOLDING
        r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)
        assert all(abs(s.fields["vx"]) < 1.0 for s in r.tap.setpoints())


def test_saturation_per_axis() -> None:
    with engaged() as r:
        fly(r.plant, (10.0, -0.2), 3, r.sc.dt_s)
        sp = r.tap.setpoints()[-1].fields
        assert sp["vx"] == pytest.approx(3.0) and sp["vy"] == pytest.approx(-0.2)


def test_geofence_stops_the_vehicle_at_the_fence() -> None:
    """F1 starts at 8 m south, 8 m west; a fence 4 m north of it (margin 1 m): flying
    north at 3 m/s, it stops short of the fence, and the event is published."""
    fence = ["vehicle.geofence.north_m=[-30.0, -4.0]"]
    with engaged(overrides=fence) as r:
        x = fly(r.plant, (3.0, 0.0), 60, r.sc.dt_s)
        for _ in range(24):  # still commanding north; a loaded machine may lag the sim
            if abs(x[2]) < 0.1:
                break
            x = fly(r.plant, (3.0, 0.0), 10, r.sc.dt_s)
        assert -4.0 - 1.0 - 0.3 < x[0] < -4.0  # stopped at fence minus margin, not beyond
        assert abs(x[2]) < 0.1
    details = [e.detail for e in r.records.of("event") if e.event == "fence"]
    assert details and "north max" in details[0]


def test_await_fresh_is_the_next_position_and_only_that() -> None:
    """A vehicle follower's period runs on the next LOCAL_POSITION_NED (agent.realtime,
    VehiclePeriods): await_fresh gives its arrival once one newer than state()'s has
    come, and nothing while the vehicle says nothing."""
    with engaged() as r:
        r.plant.state()
        read = r.plant.link.view.locals
        before = time.time_ns()
        arrived = r.plant.await_fresh(before, WAIT_S)
        assert arrived is not None and before - 1_000_000 <= arrived <= time.time_ns()
        assert r.plant.link.view.locals > read
        again = r.plant.await_fresh(before, 0.0)  # still newer than what state() gave: at once
        assert again is not None and again >= arrived - 1_000_000  # (clock conversion)
        assert r.plant.await_fresh(time.time_ns() + 10**9, 0.1) is None  # none arrives then
        r.tap.mute.set()
        r.plant.state()
        r.plant.await_fresh(0, 0.3)  # one already past the tap when muted may still land
        r.plant.state()
        assert r.plant.await_fresh(0, 0.3) is None  # (state() raises after 1 s of silence)


def test_telemetry_silence_stops_commanding_and_raises() -> None:
    with engaged() as r:
        fly(r.plant, (0.5, 0.0), 5, r.sc.dt_s)
        muted = time.monotonic()
        r.tap.mute.set()
        with pytest.raises(PlantError, match="telemetry silent"):
            fly(r.plant, (0.5, 0.0), 200, r.sc.dt_s)
        raised = time.monotonic()
        limit = max(r.sc.followers[0].vehicle.telemetry_timeout_s / SPEED, 1.0)  # type: ignore[union-attr]
        assert raised - muted < limit + 0.3
        assert [e for e in r.records.of("event") if e.event == "failsafe"]
        assert not r.tap.setpoints(muted + limit + 0.05)  # nothing commanded after
    # leaving the context sent the exit action (LAND) blind, once
    assert r.tap.commands(CMD_DO_SET_MODE)[-1].fields["param2"] == LAND


def test_leaving_by_exception_leaves_it_landing() -> None:
    seen: list[Rig] = []
    with pytest.raises(RuntimeError, match="controller bug"), engaged() as r:
        seen.append(r)
        fly(r.plant, (2.0, 0.0), 10, r.sc.dt_s)
        raise RuntimeError("controller bug")
    (r,) = seen
    assert r.records.states()[-2:] == ["landing", "done"]
    snap = r.sim.wait_for(lambda s: s.custom_mode == LAND, WAIT_S)
    assert snap.mode_name == "LAND"  # not GUIDED flying its last 2 m/s


def test_exit_action_hold_leaves_it_braking() -> None:
    with engaged(overrides=["vehicle.exit_action=\"hold\""]) as r:
        fly(r.plant, (1.0, 0.0), 5, r.sc.dt_s)
    assert r.records.states()[-2:] == ["holding", "done"]
    r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)


def test_px4_hold_is_auto_loiter() -> None:
    with engaged("px4") as r:
        r.plant.hold("test")
        r.sim.wait_for(lambda s: s.custom_mode == PX4_HOLD, WAIT_S)
        assert r.records.wait(lambda rec: not r.plant._stream, 5.0)  # streaming stopped


def test_stalled_controller_is_held_by_the_watchdog() -> None:
    with engaged() as r:
        fly(r.plant, (1.0, 0.0), 3, r.sc.dt_s)
        assert r.records.wait(lambda rec: "holding" in rec.states(), WAIT_S)
        r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)
    assert any("no controller output" in e.detail for e in r.records.of("event"))


def test_sysid_shared_with_another_follower_is_refused() -> None:
    """F2 is pointed at F1's vehicle (same sysid): F2 refuses before commanding it."""
    sc = quad()
    f1, f2 = follower(sc, "F1"), follower(sc, "F2")
    rec1, rec2 = Records(), Records()
    with vehicle(f1) as sim, Tap(sim.tcp_port) as tap2:
        with plant(sc, f1, sim.tcp_port, rec1) as p1:
            assert rec1.wait(lambda r: bool(r.of("vehicle")))

            def peers() -> dict[str, object]:
                return {"F1": rec1.of("vehicle")[-1]}

            with plant(sc, f2, tap2.port, rec2, peers=peers) as p2:  # type: ignore[arg-type]
                with pytest.raises(PlantError, match="sysid 1 is also F1's vehicle"):
                    p2.prepare()
                assert p2.lifecycle is Lifecycle.DONE
            assert not tap2.commands(CMD_ARM) and not tap2.commands(CMD_DO_SET_MODE)
            assert not tap2.setpoints()
            assert p1.lifecycle is Lifecycle.READY
        assert not sim.snapshot().armed


def test_wrong_sysid_is_not_flown() -> None:
    sc = quad(["vehicle.connect_timeout_s=2.0"])
    spec = follower(sc)
    with vehicle(spec) as sim:
        p = plant(sc, spec, sim.tcp_port, Records(), sysid=7)
        t = time.monotonic()
        with pytest.raises(PlantError, match=r"no vehicle HEARTBEAT .* sysid 7 \(heard sysid \[1\]\)"), p:
            pass
        assert time.monotonic() - t < 4.0  # 2 s (the floor of a wall-time limit)
        assert sim.snapshot().custom_mode == STABILIZE


def test_engage_before_takeoff_is_a_lifecycle_error() -> None:
    from bridge.mavlink import LifecycleError

    with rig() as r, pytest.raises(LifecycleError, match="expected lifecycle airborne, found ready"):
        r.plant.engage()


def test_a_vehicle_on_another_clock_than_speed_is_refused() -> None:
    """A simulator at 10x flown as if real (speed 1): refused before arming."""
    sc = quad()
    spec = follower(sc)
    records = Records()
    with vehicle(spec) as sim, plant(sc, spec, sim.tcp_port, records, speed=1.0) as p:
        with pytest.raises(PlantError, match="clock runs at 10x wall time but the run's speed is 1"):
            p.prepare()
        assert not sim.snapshot().armed


def test_a_pilot_taking_over_is_left_in_command() -> None:
    """Someone else switches the vehicle to LOITER: the bridge stops commanding it, and
    does not land it at the end of the run either."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    with engaged() as r:
        fly(r.plant, (1.0, 0.0), 5, r.sc.dt_s)
        gcs = socket.create_connection(("127.0.0.1", r.sim.tcp_port))
        try:
            mav = mavlink2.MAVLink(None, 250, 190)
            gcs.sendall(mav.set_mode_encode(1, 1, 5).pack(mav))  # LOITER
            assert r.records.wait(lambda rec: "holding" in rec.states(), WAIT_S)
            taken = time.monotonic()
            fly(r.plant, (1.0, 0.0), 5, r.sc.dt_s)  # the loop goes on; nothing is sent
            r.plant.finish()
        finally:
            gcs.close()
        assert not r.tap.setpoints(taken + 0.05)
        assert all(c.fields["param2"] != LAND for c in r.tap.commands(CMD_DO_SET_MODE))
        assert r.sim.snapshot().mode_name == "LOITER"
    assert any("mode taken: LOITER" in (rec.reason or "") for rec in r.records.of("lifecycle"))


# -- the real autopilots' own behaviour: failsafes, pilots, ArduCopter's boot -------------


def _fly_until(r: Rig, done: Callable[[VehicleSnapshot], bool], u: tuple[float, ...],
               limit_s: float = WAIT_S) -> VehicleSnapshot:
    """The follower's loop goes on (apply every period) until ``done(snapshot)``."""
    deadline = time.monotonic() + limit_s
    while not done(snap := r.sim.snapshot()):
        assert time.monotonic() < deadline, f"not reached in {limit_s} s: {snap}"
        fly(r.plant, u, 2, r.sc.dt_s)
    return snap


def test_px4_offboard_loss_is_left_to_the_vehicle() -> None:
    """Setpoints stop reaching PX4 (the link cut): its failsafe takes it out of OFFBOARD
    (Position, no RC: it descends), lands and disarms it, then reports OFFBOARD while
    disarmed. The bridge lets go at the first HEARTBEAT in Position and says so; with the
    link back and its loop still calling apply, it sends nothing more -- no setpoint, no
    mode, and never an arming -- and leaves the vehicle to itself at the end."""
    with engaged("px4") as r:
        fly(r.plant, (0.5, 0.0), 10, r.sc.dt_s)
        r.tap.cut.set()
        assert r.records.wait(lambda rec: "holding" in rec.states(), WAIT_S)
        r.tap.cut.clear()
        let_go = time.monotonic()
        assert r.sim.snapshot().mode_name == "POSCTL"
        down = _fly_until(r, lambda s: not s.armed, (0.5, 0.0))
        assert down.landed and down.custom_mode == PX4_OFFBOARD  # OFFBOARD, disarmed
        fly(r.plant, (0.5, 0.0), 20, r.sc.dt_s)  # the loop goes on; the vehicle says OFFBOARD
        r.plant.finish()
        assert not r.tap.setpoints(let_go)
        assert not r.tap.commands(CMD_DO_SET_MODE, let_go) and not r.tap.commands(CMD_ARM, let_go)
        assert not r.sim.snapshot().armed and r.plant.lifecycle is Lifecycle.DONE
    failsafes = [e.detail for e in r.records.of("event") if e.event == "failsafe"]
    assert any("vehicle left OFFBOARD for POSCTL" in f for f in failsafes), failsafes
    assert r.records.states()[-2:] == ["holding", "done"]
    assert "left to the pilot (mode taken: POSCTL)" in r.records.of("lifecycle")[-1].reason


def test_px4_offboard_loss_to_land_by_com_obl_rc_act() -> None:
    """COM_OBL_RC_ACT 4 (Land): the failsafe lands it in AUTO.LAND; the bridge lets go the
    same way."""
    with engaged("px4", params=(("COM_OBL_RC_ACT", 4.0),)) as r:
        fly(r.plant, (0.5, 0.0), 5, r.sc.dt_s)
        r.tap.cut.set()
        assert r.records.wait(lambda rec: "holding" in rec.states(), WAIT_S)
        assert r.sim.snapshot().mode_name == "AUTO.LAND"
    assert any("mode taken: AUTO.LAND" in (rec.reason or "") for rec in r.records.of("lifecycle"))


def test_a_vehicle_disarmed_by_a_pilot_is_let_go() -> None:
    """Someone else disarms the vehicle in the air (a ground station's force disarm): the
    bridge stops commanding at once, is done with it, and never arms it again."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    with engaged() as r:
        fly(r.plant, (1.0, 0.0), 5, r.sc.dt_s)
        gcs = socket.create_connection(("127.0.0.1", r.sim.tcp_port))
        try:
            mav = mavlink2.MAVLink(None, 250, 190)
            gcs.sendall(mav.command_long_encode(1, 1, CMD_ARM, 0, 0, 21196, 0, 0, 0, 0, 0)
                        .pack(mav))
            assert r.records.wait(lambda rec: "done" in rec.states(), WAIT_S)
        finally:
            gcs.close()
        let_go = time.monotonic()
        fly(r.plant, (1.0, 0.0), 10, r.sc.dt_s)
        r.plant.finish()
        assert not r.tap.setpoints(let_go + 0.05) and not r.tap.commands(CMD_ARM, let_go)
    assert "disarmed by the vehicle" in r.records.of("lifecycle")[-1].reason


def test_arducopter_guided_reverted_at_ready_is_asked_again() -> None:
    """ArduCopter ACCEPTs GUIDED while it boots, shows it, and silently reverts to
    STABILIZE at "ArduPilot Ready". The bridge's arming, begun while it boots (here: a 4 s
    boot at 2x), asks for GUIDED, is refused while booting, finds STABILIZE after the
    revert, asks again, and ends armed in GUIDED, each mode confirmed by HEARTBEAT."""
    from bridge._mavlink_autopilot import ARDUPILOT, Autopilot
    from bridge._mavlink_link import MavLink
    from bridge._mavlink_uri import parse_uri

    sc = quad()
    speed = 2.0
    config = replace(sim_config(follower(sc), 1, 0, speed, 1.0, "arducopter"), boot_delay_s=4.0)
    with VehicleSim(config) as sim, Tap(sim.tcp_port) as tap:
        spec = parse_uri(f"mavlink+tcp://127.0.0.1:{tap.port}?sysid=1")
        with MavLink(spec, "F1", time.monotonic() + WAIT_S) as link:
            assert link.wait(lambda vw: vw.heartbeat is not None, WAIT_S)
            ap = Autopilot(link, ARDUPILOT, "F1", speed, lambda _text: None)
            assert ap.set_mode(GUIDED, WAIT_S)  # ACCEPTED and shown, while booting
            assert not sim.snapshot().booted and link.view.heartbeat.system_status == 1
            ap.arm(60.0)
            snap = sim.snapshot()
    assert snap.booted and snap.armed and snap.mode_name == "GUIDED"
    guided = [s for s in tap.commands(CMD_DO_SET_MODE) if s.fields["param2"] == GUIDED]
    arms = tap.commands(CMD_ARM)
    assert len(guided) >= 2 and guided[-1].wall > arms[0].wall  # asked again after a refusal


def test_resume_takes_a_held_vehicle_back_to_engaged() -> None:
    """An operator's hold, then resume: GUIDED again (confirmed by HEARTBEAT), engaged, and
    the controller's output flies it."""
    with engaged() as r:
        fly(r.plant, (1.0, 0.0), 5, r.sc.dt_s)
        r.plant.hold("operator hold")
        r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)
        assert r.records.wait(lambda rec: r.plant._pending is None, WAIT_S)  # hold confirmed
        assert r.plant.resume("operator resume") is None
        assert r.records.wait(lambda rec: rec.states()[-1] == "engaged", WAIT_S)
        assert r.sim.snapshot().mode_name == "GUIDED"
        x = fly(r.plant, (0.0, 1.0), 30, r.sc.dt_s)
        assert x[3] == pytest.approx(1.0, abs=0.05)
    assert r.records.states()[3:7] == ["engaged", "holding", "engaged", "landing"]
    resumed = r.records.of("lifecycle")[5]
    assert (resumed.state, resumed.previous, resumed.reason) == \
        ("engaged", "holding", "operator resume")


def test_resume_is_refused_once_the_vehicle_is_not_in_the_hold_mode() -> None:
    """A pilot switches the held vehicle to LOITER: resume is refused (and nothing sent);
    as it is while the hold is not yet confirmed, and when not held at all."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    with engaged() as r:
        assert r.plant.resume("operator resume") == "not holding (lifecycle engaged)"
        r.plant.hold("operator hold")
        r.sim.wait_for(lambda s: s.custom_mode == BRAKE, WAIT_S)
        assert r.records.wait(lambda rec: r.plant._pending is None, WAIT_S)
        gcs = socket.create_connection(("127.0.0.1", r.sim.tcp_port))
        try:
            mav = mavlink2.MAVLink(None, 250, 190)
            gcs.sendall(mav.set_mode_encode(1, 1, 5).pack(mav))  # LOITER
            assert r.records.wait(lambda rec: bool(r.plant._hands_off), WAIT_S)
        finally:
            gcs.close()
        asked = time.monotonic()
        refused = r.plant.resume("operator resume")
        assert refused is not None and "left to the pilot (mode taken: LOITER)" in refused
        assert not r.tap.commands(CMD_DO_SET_MODE, asked) and not r.tap.setpoints(asked + 0.05)
        assert r.sim.snapshot().mode_name == "LOITER"
    warnings = [e.detail for e in r.records.of("event") if e.event == "warning"]
    assert any(w.startswith("resume refused:") for w in warnings)


def test_px4_auto_land_ends_in_hold_and_is_done_not_let_go() -> None:
    """PX4 reports Hold (AUTO.LOITER) once AUTO.LAND has disarmed it: that is the landing's
    end, not a pilot taking over."""
    with engaged("px4") as r:
        fly(r.plant, (0.5, 0.0), 5, r.sc.dt_s)
        r.plant.finish()
        assert r.sim.snapshot().custom_mode == PX4_HOLD
    assert r.records.of("lifecycle")[-1].reason == "landed, disarmed"
    assert not [e for e in r.records.of("event") if e.event == "failsafe"]

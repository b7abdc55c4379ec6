"""The simulated flight controller: modes, arming, guidance, failsafes, land detection.

It sits between MAVLink and :class:`~sim_plant.multirotor.Multirotor`: each
:meth:`Autopilot.tick` turns the current mode and targets into a velocity or
acceleration command for the model, then steps it. Everything is in simulated time.
Positions are local NED metres from home (the EKF origin); altitude is ``-z``.

Behaviour follows ArduCopter (or PX4, by :class:`Personality`) where the tests or a
bridge can see it; docs/vehicle-sim.md lists the simplifications.

Threading: owned by the simulator's loop thread; nothing here locks.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from enum import Enum
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._params import ParamTable
from sim_plant._personality import (
    PX4_AUTO_LOITER,
    PX4_AUTO_TAKEOFF,
    PX4_POSCTL,
    Behaviour,
    Limits,
    ModeSpec,
    Personality,
)
from sim_plant.mavlink_vocabulary import copter_mode
from sim_plant.multirotor import Multirotor, MultirotorState, Vec3

__all__ = ["Autopilot", "PositionTarget", "SetpointOutcome"]

ACCEPTED: Final[int] = mavlink.MAV_RESULT_ACCEPTED
DENIED: Final[int] = mavlink.MAV_RESULT_DENIED
UNSUPPORTED: Final[int] = mavlink.MAV_RESULT_UNSUPPORTED
FAILED: Final[int] = mavlink.MAV_RESULT_FAILED
SEV_CRITICAL: Final[int] = mavlink.MAV_SEVERITY_CRITICAL
SEV_WARNING: Final[int] = mavlink.MAV_SEVERITY_WARNING
SEV_INFO: Final[int] = mavlink.MAV_SEVERITY_INFO
_ON_GROUND: Final[int] = mavlink.MAV_LANDED_STATE_ON_GROUND
_IN_AIR: Final[int] = mavlink.MAV_LANDED_STATE_IN_AIR
_TAKING_OFF: Final[int] = mavlink.MAV_LANDED_STATE_TAKEOFF
_LANDING: Final[int] = mavlink.MAV_LANDED_STATE_LANDING
LAND_DETECT_S = 1.0  # ArduCopter's land detector needs about a second on the ground
HOLD_CAPTURE_M_S = 0.1  # braking ends, and position hold starts, below this speed
ACCEL_Z_M_S2 = 2.5
KP_POS = 1.0
_ZERO: Vec3 = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class PositionTarget:
    """A decoded setpoint in the local NED frame; None = ignored by the type mask."""

    position_ned_m: Vec3 | None
    velocity_ned_m_s: Vec3 | None
    acceleration_ned_m_s2: Vec3 | None
    yaw_rad: float | None
    yaw_rate_rad_s: float | None


class SetpointOutcome(Enum):
    APPLIED = "applied"
    STORED = "stored"  # PX4: refreshes the offboard stream but OFFBOARD is not active
    IGNORED = "ignored"  # outside GUIDED: silently ignored, as ArduCopter does
    BRAKED = "braked"  # a mask or frame ArduCopter does not support: the vehicle stops
    REJECTED = "rejected"  # unusable (force bit): dropped without effect


class _Sub(Enum):
    HOLD = "hold"
    POS = "pos"
    POSVEL = "posvel"
    VEL = "vel"
    ACCEL = "accel"
    TAKEOFF = "takeoff"


def _sqrt_ctrl(error: float, accel: float) -> float:
    """ArduPilot's square-root controller: linear near zero, constant decel far away."""
    linear = accel / (KP_POS * KP_POS)
    if abs(error) <= linear:
        return KP_POS * error
    return math.copysign(math.sqrt(2.0 * accel * (abs(error) - 0.5 * linear)), error)


def _clip_xy(vx: float, vy: float, limit: float) -> tuple[float, float]:
    h = math.hypot(vx, vy)
    if h > limit > 0.0:
        return vx * limit / h, vy * limit / h
    return vx, vy


class Autopilot:
    """Flight-mode logic over a :class:`Multirotor`; call :meth:`tick` at a fixed rate.

    ``send_text(severity, text)`` is called (on the owner's thread) for STATUSTEXT.
    Command methods return a MAV_RESULT value.
    """

    def __init__(
        self,
        personality: Personality,
        params: ParamTable,
        model: Multirotor,
        ekf_delay_s: float,
        home_alt_amsl_m: float,
        send_text: Callable[[int, str], None],
    ) -> None:
        self._pers = personality
        self._params = params
        self._model = model
        self._ekf_delay_s = ekf_delay_s
        self._home_alt_amsl_m = home_alt_amsl_m
        self._text = send_text
        self.time_s = 0.0
        boot = personality.mode(personality.boot_mode)
        assert boot is not None
        self.mode: ModeSpec = boot
        self.armed = False
        self.landed = True
        self._limits = personality.limits(params)
        self._ground_s = 0.0
        self._landed_s = 0.0
        self._sub = _Sub.HOLD
        self._hold: Vec3 | None = None
        self._target_pos: Vec3 = _ZERO
        self._target_vel: Vec3 = _ZERO
        self._target_acc: Vec3 = _ZERO
        self._target_s = 0.0
        self._takeoff_alt_m = 0.0
        self._land_xy: tuple[float, float] = (0.0, 0.0)
        self._rtl_phase = 0
        self._fence_breached = False
        self._offboard: PositionTarget | None = None
        self._offboard_last_s = -math.inf
        self._offboard_prev_s = -math.inf
        model.set_motors(False)

    # -- queries ---------------------------------------------------------------------

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def ekf_ready(self) -> bool:
        return self.time_s >= self._ekf_delay_s

    @property
    def state(self) -> MultirotorState:
        return self._model.state

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: on ground, in air, taking off, landing."""
        beh = self.mode.behaviour
        if self.landed or not self.armed:
            return _ON_GROUND
        if beh is Behaviour.LAND or (beh is Behaviour.RTL and self._rtl_phase >= 2):
            return _LANDING
        taking_off = self._sub is _Sub.TAKEOFF or self.mode.behaviour is Behaviour.TAKEOFF
        return _TAKING_OFF if taking_off else _IN_AIR

    def params_changed(self) -> None:
        self._limits = self._pers.limits(self._params)

    # -- commands --------------------------------------------------------------------

    def set_mode(self, custom_mode: int) -> int:
        spec = self._pers.mode(custom_mode)
        if spec is None:
            self._text(SEV_WARNING, f"Unknown mode {custom_mode}")
            return FAILED
        if spec is self.mode:
            return ACCEPTED
        if self.armed and not spec.selectable_armed:
            self._text(SEV_WARNING, f"Mode change to {spec.name} failed: no mission")
            return FAILED
        self._enter(spec)
        return ACCEPTED

    def arm(self, force: bool) -> int:
        if self.armed:
            return ACCEPTED
        if not force:
            reason = self._arm_refusal()
            if reason is not None:
                self._text(SEV_CRITICAL, reason)
                return self._pers.arm_denied_result
        self.armed = True
        self.landed = self._model.state.on_ground
        self._landed_s = 0.0
        self._model.set_motors(True)
        self._model.command_velocity(_ZERO)
        self._enter(self.mode, force=True)
        return ACCEPTED

    def disarm(self, force: bool) -> int:
        if not self.armed:
            return ACCEPTED
        if not (self.landed or force):
            self._text(SEV_CRITICAL, "Disarm refused: not landed")
            return self._pers.arm_denied_result
        self._disarm()
        return ACCEPTED

    def takeoff(self, param7: float) -> int:
        if not math.isfinite(param7):
            if not self._pers.is_px4:
                return DENIED
            param7 = math.nan
        if self._pers.is_px4:
            # PX4: param7 is AMSL; NaN or below home means MIS_TAKEOFF_ALT above home.
            rel = param7 - self._home_alt_amsl_m if math.isfinite(param7) else math.nan
            self._takeoff_alt_m = rel if rel > 0.5 else self._limits.takeoff_alt_default_m
            if not self.landed:
                return DENIED
            spec = self._pers.mode(PX4_AUTO_TAKEOFF)
            assert spec is not None
            self._enter(spec, force=True)
            return ACCEPTED
        if self.mode.behaviour is not Behaviour.GUIDED or not self.armed or not self.landed:
            return FAILED
        if param7 <= 0.0:
            return FAILED
        p = self._model.state.position_ned_m
        self._sub = _Sub.TAKEOFF
        self._takeoff_alt_m = param7
        self._target_pos = (p[0], p[1], -param7)
        return ACCEPTED

    def land(self) -> int:
        return self.set_mode(self._pers.mode_by_behaviour(Behaviour.LAND).custom_mode)

    def return_to_launch(self) -> int:
        return self.set_mode(self._pers.mode_by_behaviour(Behaviour.RTL).custom_mode)

    def position_target(self, target: PositionTarget, supported: bool) -> SetpointOutcome:
        """Apply a decoded SET_POSITION_TARGET_LOCAL_NED; ``supported`` = mask and frame ok."""
        if self._pers.is_px4:
            if not supported:
                return SetpointOutcome.REJECTED
            self._offboard_prev_s, self._offboard_last_s = self._offboard_last_s, self.time_s
            self._offboard = target
            if self.mode.behaviour is not Behaviour.OFFBOARD:
                return SetpointOutcome.STORED
            self._apply_target(target)
            return SetpointOutcome.APPLIED
        if self.mode.behaviour is not Behaviour.GUIDED:
            return SetpointOutcome.IGNORED
        if not supported:
            self._brake()
            return SetpointOutcome.BRAKED
        self._apply_target(target)
        return SetpointOutcome.APPLIED

    # -- the loop --------------------------------------------------------------------

    def tick(self, dt_s: float) -> None:
        """Run guidance and failsafes for one step of ``dt_s`` simulated seconds."""
        self.time_s += dt_s
        if self.armed:
            self._failsafes()
        climbing = False
        if self.armed:
            climbing = self._guide(dt_s)
            if self.landed and not climbing:
                self._model.command_velocity(_ZERO)
            elif self.landed:
                self.landed = False
                self._landed_s = 0.0
        self._model.step(dt_s)
        if self.armed:
            self._detect_landing(dt_s, climbing)

    # -- internals -------------------------------------------------------------------

    def _arm_refusal(self) -> str | None:
        px4 = self._pers.is_px4
        if not self.ekf_ready:
            return (
                "Arming denied: no position estimate" if px4 else "PreArm: Need Position Estimate"
            )
        if not self.mode.can_arm:
            return "Arming denied: mode not armable" if px4 else "Arm: Mode not armable"
        if self.mode.behaviour is Behaviour.OFFBOARD and not self._offboard_ok():
            return "Arming denied: no offboard setpoint stream"
        return None

    def _offboard_ok(self) -> bool:
        loss = self._limits.offboard_loss_s or 1.0
        fresh = self.time_s - self._offboard_last_s <= loss
        return fresh and self._offboard_last_s - self._offboard_prev_s <= 0.5

    def _disarm(self) -> None:
        self.armed = False
        self._model.set_motors(False)
        self._sub = _Sub.HOLD
        self._hold = None
        self._text(SEV_INFO, "Disarming motors")

    def _enter(self, spec: ModeSpec, force: bool = False) -> None:
        if spec is self.mode and not force:
            return
        self.mode = spec
        p = self._model.state.position_ned_m
        self._fence_breached = False
        if spec.behaviour in (Behaviour.GUIDED, Behaviour.HOLD, Behaviour.MANUAL):
            self._brake()
        elif spec.behaviour is Behaviour.LAND:
            self._land_xy = (p[0], p[1])
        elif spec.behaviour is Behaviour.RTL:
            self._rtl_phase = 0
        elif spec.behaviour is Behaviour.TAKEOFF:
            self._target_pos = (p[0], p[1], -self._takeoff_alt_m)
        elif spec.behaviour is Behaviour.OFFBOARD:
            self._brake()
            if self._offboard is not None and self._offboard_ok():
                self._apply_target(self._offboard)

    def _brake(self) -> None:
        self._sub = _Sub.HOLD
        self._hold = None

    def _apply_target(self, t: PositionTarget) -> None:
        now = self.time_s
        self._target_s = now
        if t.yaw_rad is not None:
            self._model.command_yaw(t.yaw_rad)
        elif t.yaw_rate_rad_s is not None:
            self._model.command_yaw_rate(t.yaw_rate_rad_s)
        pos, vel, acc = t.position_ned_m, t.velocity_ned_m_s, t.acceleration_ned_m_s2
        self._target_vel = vel if vel is not None else _ZERO
        self._target_acc = acc if acc is not None else _ZERO
        if pos is not None and vel is not None:
            self._sub, self._target_pos = _Sub.POSVEL, pos
        elif pos is not None:
            self._sub, self._target_pos = _Sub.POS, pos
        elif vel is not None:
            self._sub = _Sub.VEL
        elif acc is not None:
            self._sub = _Sub.ACCEL
        else:
            self._brake()

    def _failsafes(self) -> None:
        lim = self._limits
        beh = self.mode.behaviour
        if (
            beh is Behaviour.OFFBOARD
            and lim.offboard_loss_s is not None
            and self.time_s - self._offboard_last_s > lim.offboard_loss_s
        ):
            self._text(SEV_WARNING, "Failsafe: offboard lost, switching to Position")
            spec = self._pers.mode(PX4_POSCTL)
            assert spec is not None
            self._enter(spec)
        if not lim.fence_enabled or self.landed or beh in (Behaviour.LAND, Behaviour.RTL):
            return
        p = self._model.state.position_ned_m
        outside = (lim.fence_radius_m > 0.0 and math.hypot(p[0], p[1]) > lim.fence_radius_m) or (
            lim.fence_alt_max_m > 0.0 and -p[2] > lim.fence_alt_max_m
        )
        if outside and not self._fence_breached:
            self._fence_breached = True
            self._fence_action()

    def _fence_action(self) -> None:
        pers = self._pers
        rtl = pers.mode_by_behaviour(Behaviour.RTL).custom_mode
        land = pers.mode_by_behaviour(Behaviour.LAND).custom_mode
        code: int | None
        if pers.is_px4:
            self._text(SEV_CRITICAL, "Geofence breached")
            action = int(self._params.get("GF_ACTION"))
            code = {2: PX4_AUTO_LOITER, 3: rtl, 5: land}.get(action)
        else:
            self._text(SEV_CRITICAL, "Fence Breached")
            action = int(self._params.get("FENCE_ACTION"))
            brake = copter_mode("BRAKE")
            code = rtl if action not in (0, 2, 4) else {0: None, 2: land, 4: brake}[action]
        spec = pers.mode(code) if code is not None else None
        if spec is not None:
            self._enter(spec)

    def _guide(self, dt_s: float) -> bool:
        """Command the model for this step; True if the command would lift off the ground."""
        beh = self.mode.behaviour
        s = self._model.state
        lim = self._limits
        if beh is Behaviour.MANUAL:
            self._model.command_velocity(_ZERO)
            return False
        if beh is Behaviour.LAND:
            return self._land_cmd(s, self._land_xy)
        if beh is Behaviour.RTL:
            return self._rtl_cmd(s)
        if beh is Behaviour.TAKEOFF:
            if -s.position_ned_m[2] >= self._takeoff_alt_m - 0.1:
                spec = self._pers.mode(PX4_AUTO_LOITER)
                assert spec is not None
                self._enter(spec)
                return False
            return self._goto(s, self._target_pos)
        if beh is Behaviour.HOLD or self._sub is _Sub.HOLD:
            return self._hold_cmd(s)
        timed_out = self.time_s - self._target_s > lim.setpoint_timeout_s
        if self._sub is _Sub.TAKEOFF:
            if -s.position_ned_m[2] >= self._takeoff_alt_m - 0.1:
                self._sub = _Sub.POS
            return self._goto(s, self._target_pos)
        if self._sub is _Sub.POS:
            return self._goto(s, self._target_pos)
        if timed_out and not self._pers.is_px4:
            return self._on_timeout(s)
        age = self.time_s - self._target_s
        if self._sub is _Sub.POSVEL:
            v = self._target_vel
            tp = self._target_pos
            moving = (tp[0] + v[0] * age, tp[1] + v[1] * age, tp[2] + v[2] * age)
            return self._goto(s, moving, feedforward=v)
        if self._sub is _Sub.VEL:
            v, a = self._target_vel, self._target_acc
            return self._velocity((v[0] + a[0] * age, v[1] + a[1] * age, v[2] + a[2] * age))
        return self._acceleration(s, self._target_acc)

    def _on_timeout(self, s: MultirotorState) -> bool:
        if self._sub is _Sub.POSVEL:
            v, age = self._target_vel, self._limits.setpoint_timeout_s
            tp = self._target_pos
            self._target_pos = (tp[0] + v[0] * age, tp[1] + v[1] * age, tp[2] + v[2] * age)
            self._sub = _Sub.POS
            return self._goto(s, self._target_pos)
        self._brake()
        return self._hold_cmd(s)

    def _hold_cmd(self, s: MultirotorState) -> bool:
        if self._hold is None:
            v = s.velocity_ned_m_s
            if math.hypot(v[0], v[1], v[2]) > HOLD_CAPTURE_M_S and not self.landed:
                self._model.command_velocity(_ZERO)
                return False
            self._hold = s.position_ned_m
        return self._goto(s, self._hold)

    def _velocity(self, v: Vec3) -> bool:
        lim = self._limits
        vx, vy = _clip_xy(v[0], v[1], lim.speed_xy_m_s)
        vz = min(max(v[2], -lim.speed_up_m_s), lim.speed_down_m_s)
        self._model.command_velocity((vx, vy, vz))
        return vz < -0.05

    def _acceleration(self, s: MultirotorState, a: Vec3) -> bool:
        lim = self._limits
        ax, ay = _clip_xy(a[0], a[1], lim.accel_xy_m_s2)
        az = min(max(a[2], -ACCEL_Z_M_S2), ACCEL_Z_M_S2)
        v = s.velocity_ned_m_s
        h = math.hypot(v[0], v[1])
        if h >= lim.speed_xy_m_s and ax * v[0] + ay * v[1] > 0.0:
            along = (ax * v[0] + ay * v[1]) / (h * h)
            ax, ay = ax - along * v[0], ay - along * v[1]
        if (v[2] <= -lim.speed_up_m_s and az < 0.0) or (v[2] >= lim.speed_down_m_s and az > 0.0):
            az = 0.0
        self._model.command_acceleration((ax, ay, az))
        return az < -0.05

    def _goto(self, s: MultirotorState, target: Vec3, feedforward: Vec3 = _ZERO) -> bool:
        lim = self._limits
        p = s.position_ned_m
        ex, ey, ez = target[0] - p[0], target[1] - p[1], target[2] - p[2]
        dist = math.hypot(ex, ey)
        vx, vy = feedforward[0], feedforward[1]
        if dist > 1e-9:
            speed = _sqrt_ctrl(dist, 0.5 * lim.accel_xy_m_s2)
            vx, vy = vx + ex / dist * speed, vy + ey / dist * speed
        vz = feedforward[2] + _sqrt_ctrl(ez, 0.5 * ACCEL_Z_M_S2)
        return self._velocity((vx, vy, vz))

    def _land_cmd(self, s: MultirotorState, xy: tuple[float, float]) -> bool:
        lim = self._limits
        p = s.position_ned_m
        alt = -p[2]
        descent = lim.land_speed_high_m_s if alt > lim.land_alt_low_m else lim.land_speed_m_s
        ex, ey = xy[0] - p[0], xy[1] - p[1]
        dist = math.hypot(ex, ey)
        vx = vy = 0.0
        if dist > 1e-9:
            speed = _sqrt_ctrl(dist, 0.5 * lim.accel_xy_m_s2)
            vx, vy = ex / dist * speed, ey / dist * speed
        self._velocity((vx, vy, descent))
        return False

    def _rtl_cmd(self, s: MultirotorState) -> bool:
        lim = self._limits
        p = s.position_ned_m
        if self._rtl_phase == 0:
            self._target_pos = (p[0], p[1], -max(lim.rtl_alt_m, -p[2]))
            self._rtl_phase = 1 if not self.landed else 2
        if self._rtl_phase == 1:
            climb_done = -p[2] >= -self._target_pos[2] - 0.2
            home = (0.0, 0.0, self._target_pos[2])
            target = home if climb_done else self._target_pos
            if climb_done and math.hypot(p[0], p[1]) < 0.3:
                self._rtl_phase = 2
            return self._goto(s, target)
        return self._land_cmd(s, (0.0, 0.0))

    def _detect_landing(self, dt_s: float, climbing: bool) -> None:
        s = self._model.state
        if not self.landed:
            if s.on_ground and not climbing:
                self._ground_s += dt_s
                if self._ground_s >= LAND_DETECT_S:
                    self.landed = True
                    self._landed_s = 0.0
                    self._hold = None
            else:
                self._ground_s = 0.0
            return
        self._landed_s += dt_s
        lim = self._limits
        landing = self.mode.behaviour in (Behaviour.LAND, Behaviour.RTL)
        auto_disarm = lim.disarm_delay_s > 0 and self._landed_s >= lim.disarm_delay_s
        if auto_disarm or (landing and self._landed_s >= lim.land_disarm_delay_s):
            self._disarm()

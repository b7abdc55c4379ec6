"""The simulated flight controller's guidance: from the active target to a velocity or
acceleration command for :class:`~sim_plant.multirotor.Multirotor`, one step at a time.

:class:`Guidance` is the first of two layers of :class:`sim_plant._autopilot.Autopilot`:
this one holds the targets (position, velocity, acceleration, take-off, land, RTL, hold,
PX4's failsafe descent) and turns them into model commands; the autopilot above it owns
modes, arming, boot, failsafes and landing detection. Positions are the vehicle's own
*estimate* (what a real autopilot controls: :attr:`Multirotor.estimate`), local NED metres
from home; altitude is ``-z``.

The take-off follows what was measured: ArduCopter's NAV_TAKEOFF waits for its motors to
spool up (1.75 s), then climbs with limited acceleration and eases into the altitude; PX4
lifts off only after its spool-up time since arming, and ramps the first climb setpoints
in over MPC_TKO_RAMP_T (3 s) from a downward start, as its takeoff handling does.

Threading: owned by the simulator's loop thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum

from sim_plant._params import ParamTable
from sim_plant._personality import Behaviour, Limits, ModeSpec, Personality
from sim_plant.multirotor import Multirotor, MultirotorState, Vec3

__all__ = ["Guidance", "PositionTarget", "Sub"]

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


class Sub(Enum):
    """What the offboard target is (GUIDED / OFFBOARD), or a hold."""

    HOLD = "hold"
    POS = "pos"
    POSVEL = "posvel"
    VEL = "vel"
    ACCEL = "accel"
    TAKEOFF = "takeoff"


def sqrt_ctrl(error: float, accel: float, kp: float = KP_POS) -> float:
    """ArduPilot's square-root controller: linear near zero, constant decel far away."""
    linear = accel / (kp * kp)
    if abs(error) <= linear:
        return kp * error
    return math.copysign(math.sqrt(2.0 * accel * (abs(error) - 0.5 * linear)), error)


def clip_xy(vx: float, vy: float, limit: float) -> tuple[float, float]:
    h = math.hypot(vx, vy)
    if h > limit > 0.0:
        return vx * limit / h, vy * limit / h
    return vx, vy


class Guidance:
    """Targets and the commands they give the model (see the module docstring)."""

    def __init__(self, personality: Personality, params: ParamTable, model: Multirotor) -> None:
        self._pers = personality
        self._params = params
        self._model = model
        self._limits = personality.limits(params)
        self.time_s = 0.0
        boot = personality.mode(personality.boot_mode)
        assert boot is not None
        self.mode: ModeSpec = boot
        self.armed = False
        self.landed = True
        self._sub = Sub.HOLD
        self._hold: Vec3 | None = None
        self._target_pos: Vec3 = _ZERO
        self._target_vel: Vec3 = _ZERO
        self._target_acc: Vec3 = _ZERO
        self._target_s = 0.0
        self._takeoff_alt_m = 0.0
        self._takeoff_from_s = 0.0  # ArduCopter NAV_TAKEOFF accepted at
        self._armed_s = 0.0
        self._climb_from_s: float | None = None  # PX4: the first climb setpoint's ramp start
        self._land_xy: tuple[float, float] = (0.0, 0.0)
        self._rtl_phase = 0
        self._descend_from: tuple[float, Vec3] | None = None  # PX4 failsafe: (since, velocity)
        # The position loop's gain suits the vehicle's response: a P loop over a lagged
        # velocity response is damped for gains up to about 1 / (3 x its lag); an integral
        # term, which lives as long as the flight (a velocity loop's does), takes out what a
        # biased velocity estimate would leave (PX4 SIH's sink).
        mp = model.params
        lag = mp.delay_s + mp.tau_pre_xy_s + mp.tau_xy_s
        self._kp = min(KP_POS, 1.0 / (3.0 * lag))
        self._ki = 0.5 * self._kp * self._kp
        self._integral: list[float] = [0.0, 0.0, 0.0]
        self._dt_s = 0.0

    @property
    def limits(self) -> Limits:
        return self._limits

    @property
    def estimate(self) -> MultirotorState:
        """The state the autopilot controls: its estimate (true state plus the drift)."""
        return self._model.estimate

    # -- targets ---------------------------------------------------------------------

    def _brake(self) -> None:
        self._sub = Sub.HOLD
        self._hold = None

    def _apply_target(self, t: PositionTarget) -> None:
        self._target_s = self.time_s
        if t.yaw_rad is not None:
            self._model.command_yaw(t.yaw_rad)
        elif t.yaw_rate_rad_s is not None:
            self._model.command_yaw_rate(t.yaw_rate_rad_s)
        pos, vel, acc = t.position_ned_m, t.velocity_ned_m_s, t.acceleration_ned_m_s2
        self._target_vel = vel if vel is not None else _ZERO
        self._target_acc = acc if acc is not None else _ZERO
        if pos is not None and vel is not None:
            self._sub, self._target_pos = Sub.POSVEL, pos
        elif pos is not None:
            self._sub, self._target_pos = Sub.POS, pos
        elif vel is not None:
            self._sub = Sub.VEL
        elif acc is not None:
            self._sub = Sub.ACCEL
        else:
            self._brake()

    def _start_takeoff(self, alt_m: float) -> None:
        p = self.estimate.position_ned_m
        self._sub = Sub.TAKEOFF
        self._takeoff_alt_m = alt_m
        self._takeoff_from_s = self.time_s
        self._target_pos = (p[0], p[1], -alt_m)

    # -- one step --------------------------------------------------------------------

    def _guide(self, dt_s: float) -> bool:
        """Command the model for this step; True if the command would lift off the ground."""
        beh = self.mode.behaviour
        s = self.estimate
        self._dt_s = dt_s
        if self._descend_from is not None:
            return self._descend_cmd(s)
        if beh is Behaviour.MANUAL:
            self._model.command_velocity(_ZERO)
            return False
        if beh is Behaviour.LAND:
            return self._land_cmd(s, self._land_xy)
        if beh is Behaviour.RTL:
            return self._rtl_cmd(s)
        if beh is Behaviour.TAKEOFF:
            if -s.position_ned_m[2] >= self._takeoff_alt_m - 0.1:
                self._takeoff_done()
                return False
            return self._goto(s, self._target_pos)
        if beh is Behaviour.HOLD or self._sub is Sub.HOLD:
            return self._hold_cmd(s)
        if self._sub is Sub.TAKEOFF:
            return self._takeoff_cmd(s)
        if self._sub is Sub.POS:
            return self._goto(s, self._target_pos)
        age = self.time_s - self._target_s
        if age > self._limits.setpoint_timeout_s and not self._pers.is_px4:
            return self._on_timeout(s)
        if self._sub is Sub.POSVEL:
            v = self._target_vel
            tp = self._target_pos
            moving = (tp[0] + v[0] * age, tp[1] + v[1] * age, tp[2] + v[2] * age)
            return self._goto(s, moving, feedforward=v)
        if self._sub is Sub.VEL:
            v, a = self._target_vel, self._target_acc
            return self._velocity((v[0] + a[0] * age, v[1] + a[1] * age, v[2] + a[2] * age))
        return self._acceleration(s, self._target_acc)

    def _takeoff_done(self) -> None:
        """PX4 AUTO.TAKEOFF reached its altitude (the autopilot switches to Hold)."""

    def _takeoff_cmd(self, s: MultirotorState) -> bool:
        """ArduCopter NAV_TAKEOFF: spool up, climb with limited acceleration, ease in."""
        f = self._pers.flight
        since = self.time_s - self._takeoff_from_s - f.takeoff_spool_s
        if since < 0.0:
            self._model.command_velocity(_ZERO)
            return False
        alt = -s.position_ned_m[2]
        remaining = self._takeoff_alt_m - alt
        if remaining < 0.02:
            self._sub = Sub.POS
            return self._goto(s, self._target_pos)
        up = min(f.takeoff_accel_m_s2 * since, sqrt_ctrl(remaining, f.takeoff_decel_m_s2),
                 self._limits.speed_up_m_s)
        p, tp = s.position_ned_m, self._target_pos
        ex, ey = tp[0] - p[0], tp[1] - p[1]
        self._model.command_velocity((KP_POS * ex, KP_POS * ey, -up))
        return up > 0.05

    def _on_timeout(self, s: MultirotorState) -> bool:
        if self._sub is Sub.POSVEL:
            v, age = self._target_vel, self._limits.setpoint_timeout_s
            tp = self._target_pos
            self._target_pos = (tp[0] + v[0] * age, tp[1] + v[1] * age, tp[2] + v[2] * age)
            self._sub = Sub.POS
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
        vx, vy = clip_xy(v[0], v[1], lim.speed_xy_m_s)
        vz = min(max(v[2], -lim.speed_up_m_s), lim.speed_down_m_s)
        if self._pers.flight.takeoff_ramp_s > 0.0:
            vz = self._liftoff_ramp(vz)
        self._model.command_velocity((vx, vy, vz))
        return vz < -0.05

    def _liftoff_ramp(self, vz: float) -> float:
        """PX4 from the ground: no lift-off before the spool-up time since arming, then the
        climb setpoint ramps in from a downward speed over MPC_TKO_RAMP_T."""
        f = self._pers.flight
        if vz >= 0.0:
            self._climb_from_s = None
            return vz
        if self._climb_from_s is None:
            if not self.landed:
                return vz
            if self.time_s - self._armed_s < f.takeoff_spool_s:
                return 0.0
            self._climb_from_s = self.time_s
        share = (self.time_s - self._climb_from_s) / f.takeoff_ramp_s
        if share >= 1.0:
            self._climb_from_s = None
            return vz
        return f.takeoff_ramp_from_m_s + (vz - f.takeoff_ramp_from_m_s) * share

    def _acceleration(self, s: MultirotorState, a: Vec3) -> bool:
        lim = self._limits
        ax, ay = clip_xy(a[0], a[1], lim.accel_xy_m_s2)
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
        kp = self._kp
        if dist > 1e-9:
            speed = sqrt_ctrl(dist, 0.5 * lim.accel_xy_m_s2, kp)
            vx, vy = vx + ex / dist * speed, vy + ey / dist * speed
        vz = feedforward[2] + sqrt_ctrl(ez, 0.5 * ACCEL_Z_M_S2, kp)
        i = self._integral
        if not self.landed:  # near the target only: far away the square root rules
            for axis, err in enumerate((ex, ey, ez)):
                if abs(err) < 1.0:
                    i[axis] = max(-0.5, min(0.5, i[axis] + self._ki * err * self._dt_s))
        return self._velocity((vx + i[0], vy + i[1], vz + i[2]))

    def _land_cmd(self, s: MultirotorState, xy: tuple[float, float]) -> bool:
        lim = self._limits
        p = s.position_ned_m
        alt = -p[2]
        descent = lim.land_speed_high_m_s if alt > lim.land_alt_low_m else lim.land_speed_m_s
        ex, ey = xy[0] - p[0], xy[1] - p[1]
        dist = math.hypot(ex, ey)
        vx = vy = 0.0
        if dist > 1e-9:
            speed = sqrt_ctrl(dist, 0.5 * lim.accel_xy_m_s2)
            vx, vy = ex / dist * speed, ey / dist * speed
        self._velocity((vx, vy, descent * self._pers.flight.land_speed_scale))
        return False

    def _descend_cmd(self, s: MultirotorState) -> bool:
        """PX4's offboard-loss failsafe without RC: brake horizontally, descend in place."""
        assert self._descend_from is not None
        since, v0 = self._descend_from
        f = self._pers.flight
        speed0 = math.hypot(v0[0], v0[1])
        left = max(0.0, speed0 - f.failsafe_brake_m_s2 * (self.time_s - since))
        scale = left / speed0 if speed0 > 1e-9 else 0.0
        self._model.command_velocity((v0[0] * scale, v0[1] * scale, f.failsafe_descent_m_s))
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

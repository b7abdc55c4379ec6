"""A multirotor good enough for swarm control: a 3-D point mass behind a velocity loop.

Frames and units
----------------
* Positions, velocities and accelerations are in a local **NED** frame (x north, y east,
  z down) in metres, m/s and m/s². The origin is wherever the caller puts it; the
  MAVLink simulator uses home (the EKF origin), so altitude above home is ``-z``.
* Yaw is in radians, 0 = facing north, positive clockwise seen from above (NED right
  hand rule about z down), wrapped to ``(-pi, pi]``.
* Roll and pitch are not states: they are the tilt a real multirotor would need to
  produce the current horizontal acceleration (``pitch = -atan(a_forward / g)``,
  ``roll = atan(a_right / g)``), reported for ATTITUDE messages and plots.

Model
-----
Thrust and gravity are abstracted away: the airframe is a point mass whose velocity
follows the commanded velocity through a first-order lag per axis (time constants
``tau_xy_s`` and ``tau_z_s``, discretised exactly so any ``dt_s`` is stable), with
acceleration and velocity limits. An acceleration setpoint bypasses the lag and is
integrated directly.

The response can be shaped after a real autopilot's (:mod:`sim_plant._tracking` holds
the presets fitted to ArduCopter SITL and PX4 SIH): a dead time ``delay_s`` on every
command; a second lag ``tau_pre_xy_s`` / ``tau_pre_z_s`` in front of the velocity loop
(a smooth S-shaped step response); a steady-state gain ``gain_xy`` / ``gain_z`` below 1,
part of it (``creep_xy``) reached only through a slow lag ``creep_tau_s`` (PX4 SIH's
slow creep towards the commanded speed). The defaults (no delay, no second lag, gain 1)
give the plain first-order lag.

The velocity *estimate* (:attr:`Multirotor.estimate`, what an autopilot controls and
reports) may be biased, as PX4 SIH's EKF is: a seeded Ornstein-Uhlenbeck bias per
horizontal axis (``drift_std_m_s``, correlation ``drift_tau_s``) and a steady
``sink_m_s`` downwards, while airborne. The velocity loop tracks the estimate, so the
vehicle truly moves at the command plus the bias -- it drifts sideways and sinks while
its reported velocity says it follows the command; a position loop (hold, land, goto)
sees the drift in position and corrects it. Wind enters as a drag-like disturbance acceleration
``drag_per_s * (wind - v)`` that the velocity loop only partly rejects; gusts are an
Ornstein-Uhlenbeck process. Sensor noise is added only by :meth:`Multirotor.measure`.
A ground plane at ``z = ground_down_m`` stops descent; on the ground the vehicle does not
slide. With motors disabled (disarmed) it falls at g until it reaches the ground.

All randomness comes from three ``random.Random`` streams seeded from ``seed``, so a run
is a deterministic function of the seed and the sequence of calls.

Threading: a :class:`Multirotor` is not thread-safe; one owner calls it.

One concept, the model, though over 400 lines: its parameters (validated, with units), its
setpoints and state, and the step that integrates them (lags, bias, wind, limits, ground);
the fitted presets are :mod:`sim_plant._tracking`'s.

Over ~400 lines as one concept: one airframe's state and step; the frames, limits and
response shaping above are parts of that step.
"""

from __future__ import annotations

import math
import random
from collections import deque
from dataclasses import dataclass, field

from sim_plant._errors import SimConfigError

__all__ = [
    "AccelerationSetpoint",
    "Multirotor",
    "MultirotorParams",
    "MultirotorState",
    "Vec3",
    "VelocitySetpoint",
    "wrap_pi",
]

Vec3 = tuple[float, float, float]
GRAVITY_M_S2 = 9.80665  # standard gravity; module constant, not re-exported
_ZERO: Vec3 = (0.0, 0.0, 0.0)


def wrap_pi(angle_rad: float) -> float:
    """Wrap an angle to ``(-pi, pi]``."""
    wrapped = math.remainder(angle_rad, 2.0 * math.pi)
    return math.pi if wrapped == -math.pi else wrapped


def _finite_vec(value: Vec3, name: str) -> Vec3:
    if len(value) != 3:
        raise SimConfigError(f"{name}: expected 3 components, found {len(value)}")
    out = (float(value[0]), float(value[1]), float(value[2]))
    if not all(math.isfinite(c) for c in out):
        raise SimConfigError(f"{name}: expected finite components, found {value!r}")
    return out


@dataclass(frozen=True)
class MultirotorParams:
    """Physical limits, loop time constants, wind and noise. All fields validated."""

    tau_xy_s: float = 0.3
    tau_z_s: float = 0.4
    tau_yaw_s: float = 0.2
    max_speed_xy_m_s: float = 15.0
    max_speed_up_m_s: float = 5.0
    max_speed_down_m_s: float = 3.0
    max_accel_xy_m_s2: float = 5.0
    max_accel_z_m_s2: float = 4.0
    max_yaw_rate_rad_s: float = math.radians(90.0)
    wind_ned_m_s: Vec3 = _ZERO
    gust_std_m_s: float = 0.0
    gust_tau_s: float = 2.0
    drag_per_s: float = 0.2
    position_noise_std_m: float = 0.0
    velocity_noise_std_m_s: float = 0.0
    seed: int = 0
    delay_s: float = 0.0
    tau_pre_xy_s: float = 0.0
    tau_pre_z_s: float = 0.0
    gain_xy: float = 1.0
    gain_z: float = 1.0
    creep_xy: float = 0.0
    creep_tau_s: float = 2.0
    drift_std_m_s: float = 0.0
    drift_tau_s: float = 10.0
    sink_m_s: float = 0.0

    def __post_init__(self) -> None:
        positive = {
            "tau_xy_s": self.tau_xy_s,
            "tau_z_s": self.tau_z_s,
            "tau_yaw_s": self.tau_yaw_s,
            "max_speed_xy_m_s": self.max_speed_xy_m_s,
            "max_speed_up_m_s": self.max_speed_up_m_s,
            "max_speed_down_m_s": self.max_speed_down_m_s,
            "max_accel_xy_m_s2": self.max_accel_xy_m_s2,
            "max_accel_z_m_s2": self.max_accel_z_m_s2,
            "max_yaw_rate_rad_s": self.max_yaw_rate_rad_s,
            "gust_tau_s": self.gust_tau_s,
            "gain_xy": self.gain_xy,
            "gain_z": self.gain_z,
            "creep_tau_s": self.creep_tau_s,
            "drift_tau_s": self.drift_tau_s,
        }
        for name, value in positive.items():
            if not (math.isfinite(value) and value > 0.0):
                raise SimConfigError(f"{name}: expected a finite value > 0, found {value!r}")
        non_negative = {
            "gust_std_m_s": self.gust_std_m_s,
            "drag_per_s": self.drag_per_s,
            "position_noise_std_m": self.position_noise_std_m,
            "velocity_noise_std_m_s": self.velocity_noise_std_m_s,
            "delay_s": self.delay_s,
            "tau_pre_xy_s": self.tau_pre_xy_s,
            "tau_pre_z_s": self.tau_pre_z_s,
            "creep_xy": self.creep_xy,
            "drift_std_m_s": self.drift_std_m_s,
        }
        for name, value in non_negative.items():
            if not (math.isfinite(value) and value >= 0.0):
                raise SimConfigError(f"{name}: expected a finite value >= 0, found {value!r}")
        if not (math.isfinite(self.sink_m_s) and abs(self.sink_m_s) <= 5.0):
            raise SimConfigError(f"sink_m_s: expected a finite value in -5..5, found {self.sink_m_s!r}")
        if self.delay_s > 2.0:
            raise SimConfigError(f"delay_s: expected at most 2 s, found {self.delay_s!r}")
        if self.creep_xy > self.gain_xy:
            raise SimConfigError(f"creep_xy: expected at most gain_xy ({self.gain_xy}), "
                                 f"found {self.creep_xy!r}")
        object.__setattr__(self, "wind_ned_m_s", _finite_vec(self.wind_ned_m_s, "wind_ned_m_s"))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise SimConfigError(f"seed: expected an integer, found {type(self.seed).__name__}")


@dataclass(frozen=True)
class VelocitySetpoint:
    """Follow this NED velocity (m/s) through the velocity loop."""

    velocity_ned_m_s: Vec3


@dataclass(frozen=True)
class AccelerationSetpoint:
    """Apply this NED acceleration (m/s²) directly; velocity integrates it."""

    acceleration_ned_m_s2: Vec3


Setpoint = VelocitySetpoint | AccelerationSetpoint


@dataclass(frozen=True)
class MultirotorState:
    """One sample of the true (or, from :meth:`Multirotor.measure`, measured) state."""

    time_s: float
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    acceleration_ned_m_s2: Vec3
    yaw_rad: float
    yaw_rate_rad_s: float
    roll_rad: float
    pitch_rad: float
    on_ground: bool
    motors_enabled: bool = field(default=True)


class Multirotor:
    """Point-mass multirotor with a first-order velocity loop; see the module docstring.

    ``step(dt_s)`` advances time; setpoints hold until replaced. The initial setpoint is
    zero velocity and the initial yaw target is the initial yaw.
    """

    def __init__(
        self,
        params: MultirotorParams | None = None,
        *,
        position_ned_m: Vec3 = _ZERO,
        yaw_rad: float = 0.0,
        ground_down_m: float | None = 0.0,
        motors_enabled: bool = True,
    ) -> None:
        self._p = params if params is not None else MultirotorParams()
        self._pos = _finite_vec(position_ned_m, "position_ned_m")
        if not math.isfinite(yaw_rad):
            raise SimConfigError(f"yaw_rad: expected a finite angle, found {yaw_rad!r}")
        if ground_down_m is not None and not math.isfinite(ground_down_m):
            raise SimConfigError(f"ground_down_m: expected finite or None, found {ground_down_m!r}")
        self._ground = ground_down_m
        self._vel: Vec3 = _ZERO
        self._acc: Vec3 = _ZERO
        self._yaw = wrap_pi(yaw_rad)
        self._yaw_rate = 0.0
        self._yaw_target: float | None = self._yaw
        self._yaw_rate_cmd = 0.0
        self._setpoint: Setpoint = VelocitySetpoint(_ZERO)
        self._motors = motors_enabled
        self._time = 0.0
        seeds = random.Random(self._p.seed)
        self._wind_rng = random.Random(seeds.getrandbits(64))
        self._noise_rng = random.Random(seeds.getrandbits(64))
        self._drift_rng = random.Random(f"{self._p.seed}:drift")  # its own stream, by name
        self._gust: list[float] = [0.0, 0.0, 0.0]
        # the response shaping: commands waiting out the dead time (due time, setpoint), the
        # pre-lag and creep states, and the velocity estimate's bias
        self._queue: deque[tuple[float, Setpoint]] = deque()
        self._active: Setpoint = self._setpoint
        self._pre: list[float] = [0.0, 0.0, 0.0]
        self._creep: list[float] = [0.0, 0.0]
        self._bias: list[float] = [0.0, 0.0, 0.0]
        if self._ground is not None and self._pos[2] > self._ground:
            self._pos = (self._pos[0], self._pos[1], self._ground)

    @property
    def params(self) -> MultirotorParams:
        return self._p

    @property
    def state(self) -> MultirotorState:
        """The true state now."""
        return self._snapshot(self._pos, self._vel)

    @property
    def estimate(self) -> MultirotorState:
        """The state as the vehicle's estimator has it: the true position, the true
        velocity less the bias (no sensor noise). Equal to :attr:`state` without bias."""
        b = self._bias
        if b == [0.0, 0.0, 0.0] or self._touching_ground():
            return self.state
        v = self._vel
        return self._snapshot(self._pos, (v[0] - b[0], v[1] - b[1], v[2] - b[2]))

    @property
    def setpoint(self) -> Setpoint:
        return self._setpoint

    def command_velocity(self, velocity_ned_m_s: Vec3) -> None:
        """Track this NED velocity (m/s); components are clipped to the limits at step."""
        self._command(VelocitySetpoint(_finite_vec(velocity_ned_m_s, "velocity_ned_m_s")))

    def command_acceleration(self, acceleration_ned_m_s2: Vec3) -> None:
        """Apply this NED acceleration (m/s²), clipped to the acceleration limits."""
        self._command(AccelerationSetpoint(
            _finite_vec(acceleration_ned_m_s2, "acceleration_ned_m_s2")))

    def _command(self, sp: Setpoint) -> None:
        if sp == self._setpoint:
            return
        self._setpoint = sp
        if self._p.delay_s > 0.0:
            self._queue.append((self._time + self._p.delay_s, sp))
        else:
            self._active = sp

    def command_yaw(self, yaw_rad: float) -> None:
        """Turn to this heading (rad) through the yaw lag, at most the yaw-rate limit."""
        if not math.isfinite(yaw_rad):
            raise SimConfigError(f"yaw_rad: expected a finite angle, found {yaw_rad!r}")
        self._yaw_target = wrap_pi(yaw_rad)

    def command_yaw_rate(self, yaw_rate_rad_s: float) -> None:
        """Turn at this rate (rad/s, positive clockwise), clipped to the limit."""
        if not math.isfinite(yaw_rate_rad_s):
            raise SimConfigError(f"yaw_rate_rad_s: expected finite, found {yaw_rate_rad_s!r}")
        self._yaw_target = None
        self._yaw_rate_cmd = yaw_rate_rad_s

    def set_motors(self, enabled: bool) -> None:
        """Enable or cut the motors; cut motors in the air mean free fall."""
        self._motors = enabled
        if not enabled:
            self._setpoint = self._active = VelocitySetpoint(_ZERO)
            self._queue.clear()
            self._pre = [0.0, 0.0, 0.0]
            self._creep = [0.0, 0.0]
            self._yaw_target = self._yaw

    def step(self, dt_s: float) -> MultirotorState:
        """Advance by ``dt_s`` seconds (> 0) and return the new true state."""
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise SimConfigError(f"dt_s: expected a finite value > 0, found {dt_s!r}")
        v0 = self._vel
        on_ground = self._touching_ground()
        queue = self._queue
        while queue and queue[0][0] <= self._time + 1e-12:
            self._active = queue.popleft()[1]
        if self._motors:
            accel = self._loop_acceleration(v0, dt_s)
            dist = self._wind_disturbance(v0, dt_s)
            accel = self._limit_accel((accel[0] + dist[0], accel[1] + dist[1], accel[2] + dist[2]))
            v1 = self._limit_velocity(
                (v0[0] + accel[0] * dt_s, v0[1] + accel[1] * dt_s, v0[2] + accel[2] * dt_s)
            )
            self._step_yaw(dt_s)
        else:
            v1 = (0.0, 0.0, v0[2] + GRAVITY_M_S2 * dt_s) if not on_ground else _ZERO
            self._yaw_rate = 0.0
        pos = (
            self._pos[0] + 0.5 * (v0[0] + v1[0]) * dt_s,
            self._pos[1] + 0.5 * (v0[1] + v1[1]) * dt_s,
            self._pos[2] + 0.5 * (v0[2] + v1[2]) * dt_s,
        )
        self._acc = ((v1[0] - v0[0]) / dt_s, (v1[1] - v0[1]) / dt_s, (v1[2] - v0[2]) / dt_s)
        if self._ground is not None and pos[2] >= self._ground and v1[2] >= 0.0:
            # Touchdown or resting: the ground stops all motion, so no sliding either.
            resting = (self._pos[0], self._pos[1]) if on_ground else (pos[0], pos[1])
            pos = (resting[0], resting[1], self._ground)
            v1 = _ZERO
            self._acc = _ZERO
        self._vel = v1
        self._pos = pos
        self._time += dt_s
        if self._motors and not self._touching_ground():
            self._step_bias(dt_s)
        elif self._bias[2]:
            self._bias[2] = 0.0  # nothing sinks on the ground
        return self.state

    def measure(self) -> MultirotorState:
        """The state as a sensor sees it: true state plus seeded Gaussian noise."""
        p = self._p
        rng = self._noise_rng
        sp, sv = p.position_noise_std_m, p.velocity_noise_std_m_s
        est = self.estimate
        pos = est.position_ned_m
        vel = est.velocity_ned_m_s
        if sp > 0.0:
            pos = (
                pos[0] + rng.gauss(0.0, sp),
                pos[1] + rng.gauss(0.0, sp),
                pos[2] + rng.gauss(0.0, sp),
            )
        if sv > 0.0:
            vel = (
                vel[0] + rng.gauss(0.0, sv),
                vel[1] + rng.gauss(0.0, sv),
                vel[2] + rng.gauss(0.0, sv),
            )
        return self._snapshot(pos, vel)

    # -- internals -------------------------------------------------------------------

    def _touching_ground(self) -> bool:
        return self._ground is not None and self._pos[2] >= self._ground - 1e-6

    def _snapshot(self, pos: Vec3, vel: Vec3) -> MultirotorState:
        a_n, a_e, _ = self._acc
        c, s = math.cos(self._yaw), math.sin(self._yaw)
        a_fwd = a_n * c + a_e * s
        a_right = -a_n * s + a_e * c
        return MultirotorState(
            time_s=self._time,
            position_ned_m=pos,
            velocity_ned_m_s=vel,
            acceleration_ned_m_s2=self._acc,
            yaw_rad=self._yaw,
            yaw_rate_rad_s=self._yaw_rate,
            roll_rad=math.atan2(a_right, GRAVITY_M_S2),
            pitch_rad=-math.atan2(a_fwd, GRAVITY_M_S2),
            on_ground=self._touching_ground(),
            motors_enabled=self._motors,
        )

    def _loop_acceleration(self, v0: Vec3, dt_s: float) -> Vec3:
        sp = self._active
        if isinstance(sp, AccelerationSetpoint):
            return sp.acceleration_ned_m_s2
        target = self._shape(self._limit_velocity(sp.velocity_ned_m_s), dt_s)
        b = self._bias
        if b != [0.0, 0.0, 0.0]:
            target = (target[0] + b[0], target[1] + b[1], target[2] + b[2])
        k_xy = 1.0 - math.exp(-dt_s / self._p.tau_xy_s)
        k_z = 1.0 - math.exp(-dt_s / self._p.tau_z_s)
        return (
            (target[0] - v0[0]) * k_xy / dt_s,
            (target[1] - v0[1]) * k_xy / dt_s,
            (target[2] - v0[2]) * k_z / dt_s,
        )

    def _shape(self, cmd: Vec3, dt_s: float) -> Vec3:
        """The velocity loop's reference for command ``cmd``: the pre-lag, the gains and the
        creep (the identity with the default parameters)."""
        p = self._p
        pre = self._pre
        for i, tau in ((0, p.tau_pre_xy_s), (1, p.tau_pre_xy_s), (2, p.tau_pre_z_s)):
            pre[i] = pre[i] + (cmd[i] - pre[i]) * (1.0 - math.exp(-dt_s / tau)) if tau > 0.0 \
                else cmd[i]
        if self._touching_ground() and pre[2] > 0.0:
            pre[2] = 0.0  # pressed into the ground: nothing to unwind when the climb comes
        fast = p.gain_xy - p.creep_xy
        if p.creep_xy > 0.0:
            k = 1.0 - math.exp(-dt_s / p.creep_tau_s)
            creep = self._creep
            creep[0] += (cmd[0] - creep[0]) * k
            creep[1] += (cmd[1] - creep[1]) * k
            return (fast * pre[0] + p.creep_xy * creep[0], fast * pre[1] + p.creep_xy * creep[1],
                    p.gain_z * pre[2])
        return (fast * pre[0], fast * pre[1], p.gain_z * pre[2])

    def _step_bias(self, dt_s: float) -> None:
        """Advance the velocity estimate's bias (airborne only)."""
        p = self._p
        b = self._bias
        if p.drift_std_m_s > 0.0:
            decay = math.exp(-dt_s / p.drift_tau_s)
            spread = p.drift_std_m_s * math.sqrt(1.0 - decay * decay)
            b[0] = b[0] * decay + spread * self._drift_rng.gauss(0.0, 1.0)
            b[1] = b[1] * decay + spread * self._drift_rng.gauss(0.0, 1.0)
        b[2] = p.sink_m_s

    def _wind_disturbance(self, v0: Vec3, dt_s: float) -> Vec3:
        p = self._p
        if p.drag_per_s == 0.0:
            return _ZERO
        if p.gust_std_m_s > 0.0:
            decay = math.exp(-dt_s / p.gust_tau_s)
            spread = p.gust_std_m_s * math.sqrt(1.0 - decay * decay)
            for i in range(3):
                self._gust[i] = self._gust[i] * decay + spread * self._wind_rng.gauss(0.0, 1.0)
        w = p.wind_ned_m_s
        g = self._gust
        if w == _ZERO and p.gust_std_m_s == 0.0:
            return _ZERO
        return (
            p.drag_per_s * (w[0] + g[0] - v0[0]),
            p.drag_per_s * (w[1] + g[1] - v0[1]),
            p.drag_per_s * (w[2] + g[2] - v0[2]),
        )

    def _limit_accel(self, a: Vec3) -> Vec3:
        p = self._p
        h = math.hypot(a[0], a[1])
        ax, ay = a[0], a[1]
        if h > p.max_accel_xy_m_s2:
            scale = p.max_accel_xy_m_s2 / h
            ax, ay = ax * scale, ay * scale
        az = min(max(a[2], -p.max_accel_z_m_s2), p.max_accel_z_m_s2)
        return (ax, ay, az)

    def _limit_velocity(self, v: Vec3) -> Vec3:
        p = self._p
        h = math.hypot(v[0], v[1])
        vx, vy = v[0], v[1]
        if h > p.max_speed_xy_m_s:
            scale = p.max_speed_xy_m_s / h
            vx, vy = vx * scale, vy * scale
        vz = min(max(v[2], -p.max_speed_up_m_s), p.max_speed_down_m_s)
        return (vx, vy, vz)

    def _step_yaw(self, dt_s: float) -> None:
        p = self._p
        if self._yaw_target is not None:
            desired = wrap_pi(self._yaw_target - self._yaw) / p.tau_yaw_s
        else:
            k = 1.0 - math.exp(-dt_s / p.tau_yaw_s)
            desired = self._yaw_rate + (self._yaw_rate_cmd - self._yaw_rate) * k
        rate = min(max(desired, -p.max_yaw_rate_rad_s), p.max_yaw_rate_rad_s)
        if self._yaw_target is not None and abs(rate * dt_s) > abs(
            wrap_pi(self._yaw_target - self._yaw)
        ):
            self._yaw = self._yaw_target
        else:
            self._yaw = wrap_pi(self._yaw + rate * dt_s)
        self._yaw_rate = rate

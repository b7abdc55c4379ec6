"""From the controller's numbers to a vehicle's setpoints and back: pure functions.

Frames: everything here is NED in metres (x north, y east, z down) in the *swarm* frame,
the scenario's common frame; a vehicle's own LOCAL_POSITION_NED is shifted into it by a
constant north/east offset (its EKF origin in the swarm frame). Altitude is ``-down``.
ENU, where something is shown to people, is a conversion at that edge, not here.

The state map (``vehicle.state``) says which NED component each entry of ``x`` is; the
input map (``vehicle.input``) which velocity (type mask 0x0DC7) or acceleration (0x0C3F)
component each entry of ``u`` is. Axes the controller does not command are held by a
proportional law towards a hold point (the follower's altitude, for containment in the
horizontal plane).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Final

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.vehicle import GeofenceSpec, VehicleSpec

__all__ = [
    "ACCELERATION_MASK",
    "VELOCITY_MASK",
    "FenceCheck",
    "Setpoint",
    "StateMap",
    "Vec3",
    "fence_distances",
    "flat_ne",
    "limit_to_fence",
]

Arr = NDArray[np.float64]
Vec3 = tuple[float, float, float]
_IGNORE_POSITION: Final[int] = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
                                 | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
                                 | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_IGNORE_VELOCITY: Final[int] = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
                                 | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
                                 | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_IGNORE_ACCELERATION: Final[int] = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
                                     | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
                                     | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_IGNORE_YAW: Final[int] = (mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
                            | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE)
#: use vx, vy, vz; ignore position, acceleration, yaw, yaw rate (0x0DC7)
VELOCITY_MASK: Final = _IGNORE_POSITION | _IGNORE_ACCELERATION | _IGNORE_YAW
#: use afx, afy, afz; ignore position, velocity, yaw, yaw rate (0x0C3F)
ACCELERATION_MASK: Final = _IGNORE_POSITION | _IGNORE_VELOCITY | _IGNORE_YAW
_AXIS = {"north": 0, "east": 1, "down": 2}
EARTH_RADIUS_M = 6378137.0


def flat_ne(lat_deg: float, lon_deg: float, origin: tuple[float, float]) -> tuple[float, float]:
    """North and east metres of a point from ``origin`` (flat earth; fine over a field)."""
    north = math.radians(lat_deg - origin[0]) * EARTH_RADIUS_M
    east = math.radians(lon_deg - origin[1]) * EARTH_RADIUS_M * math.cos(math.radians(origin[0]))
    return north, east


@dataclass(frozen=True)
class Setpoint:
    """One SET_POSITION_TARGET_LOCAL_NED: ``vector`` is a velocity (m/s) or an
    acceleration (m/s²) in NED, per ``type_mask``."""

    type_mask: int
    vector: Vec3

    @property
    def is_velocity(self) -> bool:
        return self.type_mask == VELOCITY_MASK


@dataclass(frozen=True)
class FenceCheck:
    """Which fence constraint limited the command (``""``: none) and by how much."""

    limited: str
    outside: bool


class StateMap:
    """The scenario's state and input maps for one vehicle."""

    def __init__(self, vehicle: VehicleSpec) -> None:
        self.vehicle = vehicle
        self._state = [(_AXIS[c.removeprefix("v_")], c.startswith("v_")) for c in vehicle.state]
        self.input_axes = tuple(_AXIS[c[2:]] for c in vehicle.input)
        self.velocity = vehicle.input_kind == "velocity"
        self.limits = np.array(vehicle.max_velocity_m_s if self.velocity
                               else vehicle.max_acceleration_m_s2)
        self.free_axes = tuple(a for a in range(3) if a not in self.input_axes)

    def x(self, position: Vec3, velocity: Vec3) -> Arr:
        """The controller's state (n,) from a swarm-frame position and velocity."""
        return np.array([velocity[a] if vel else position[a] for a, vel in self._state])

    def input_fault(self, u: Arr) -> str | None:
        """Why ``u`` must not be sent (non-finite, or beyond reject_factor x the limit)."""
        if u.shape != (len(self.input_axes),):
            return f"expected {len(self.input_axes)} inputs, found shape {u.shape}"
        if not np.all(np.isfinite(u)):
            return f"controller output is not finite ({u.tolist()})"
        bound = self.vehicle.reject_factor * self.limits[list(self.input_axes)]
        if np.any(np.abs(u) > bound):
            return f"controller output {np.round(u, 3).tolist()} beyond {bound.tolist()}"
        return None

    def setpoint(self, u: Arr, position: Vec3, velocity: Vec3, hold: Vec3) -> Setpoint:
        """The saturated setpoint for input ``u`` (m,): commanded axes from ``u``, the
        others towards ``hold`` (velocity: ``k (hold - p)``; acceleration: critically
        damped, ``k² (hold - p) - 2 k v``)."""
        k = self.vehicle.hold_gain_per_s
        out = [0.0, 0.0, 0.0]
        for j, a in enumerate(self.input_axes):
            out[a] = float(u[j])
        for a in self.free_axes:
            err = hold[a] - position[a]
            out[a] = k * err if self.velocity else k * k * err - 2.0 * k * velocity[a]
        return self._saturate(out)

    def hold_setpoint(self, position: Vec3, velocity: Vec3, hold: Vec3) -> Setpoint:
        """A velocity setpoint that brings the vehicle to ``hold`` and keeps it there."""
        k = self.vehicle.hold_gain_per_s
        vmax = self.vehicle.max_velocity_m_s
        v = tuple(max(-vmax[a], min(vmax[a], k * (hold[a] - position[a]))) for a in range(3))
        return Setpoint(VELOCITY_MASK, (v[0], v[1], v[2]))

    def _saturate(self, vec: list[float]) -> Setpoint:
        lim = self.limits
        v = tuple(max(-lim[a], min(lim[a], vec[a])) for a in range(3))
        return Setpoint(VELOCITY_MASK if self.velocity else ACCELERATION_MASK,
                        (float(v[0]), float(v[1]), float(v[2])))


def fence_distances(fence: GeofenceSpec, position: Vec3) -> list[tuple[str, Vec3, float]]:
    """Each fence constraint as (name, outward unit normal, distance inside it, m);
    a negative distance is outside."""
    if fence.shape == "none":
        return []
    n, e, d = position
    alt = -d
    out: list[tuple[str, Vec3, float]] = []
    if fence.shape == "box":
        out += [("north max", (1.0, 0.0, 0.0), fence.north_m[1] - n),
                ("north min", (-1.0, 0.0, 0.0), n - fence.north_m[0]),
                ("east max", (0.0, 1.0, 0.0), fence.east_m[1] - e),
                ("east min", (0.0, -1.0, 0.0), e - fence.east_m[0])]
    else:
        dn, de = n - fence.center_m[0], e - fence.center_m[1]
        r = math.hypot(dn, de)
        if r > 1e-9:
            out.append(("radius", (dn / r, de / r, 0.0), fence.radius_m - r))
    out += [("altitude max", (0.0, 0.0, -1.0), fence.altitude_m[1] - alt),
            ("altitude min", (0.0, 0.0, 1.0), alt - fence.altitude_m[0])]
    return out


def limit_to_fence(sp: Setpoint, fence: GeofenceSpec, position: Vec3, velocity: Vec3,
                   brake_m_s2: Vec3, gain_per_s: float, vertical: bool = True) -> tuple[Setpoint, FenceCheck]:
    """Limit ``sp`` so the vehicle stops at the fence (less ``margin_m``) instead of
    crossing it: a velocity's outward component to ``sqrt(2 a d)``, where ``d`` is the
    distance left and ``a`` the braking acceleration of that axis; an acceleration to
    full braking once the stopping distance reaches ``d``. Outside, it is commanded back
    in (``gain · d``). ``vertical=False`` skips the altitude band (take-off, landing)."""
    vec = list(sp.vector)
    limited, outside = "", False
    for name, normal, dist in fence_distances(fence, position):
        if not vertical and name.startswith("altitude"):
            continue
        d = dist - fence.margin_m
        outside = outside or dist < 0
        a_brake = brake_m_s2[2] if normal[2] else min(brake_m_s2[0], brake_m_s2[1])
        if sp.is_velocity:
            s = sum(vec[i] * normal[i] for i in range(3))
            s_max = math.sqrt(2.0 * a_brake * d) if d > 0 else gain_per_s * d
            if s > s_max + 1e-9:
                for i in range(3):
                    vec[i] -= (s - s_max) * normal[i]
                limited = limited or name
        else:
            s = sum(velocity[i] * normal[i] for i in range(3))
            a_out = sum(vec[i] * normal[i] for i in range(3))
            want = a_out
            if s > 0 and s * s >= 2.0 * a_brake * max(d, 0.0):
                want = min(a_out, -a_brake)
            elif d < 0:
                want = min(a_out, gain_per_s * gain_per_s * d - 2.0 * gain_per_s * s)
            elif d < 2.0 * fence.margin_m:
                want = min(a_out, 0.0)
            if want < a_out - 1e-9:
                for i in range(3):
                    vec[i] += (want - a_out) * normal[i]
                limited = limited or name
    return Setpoint(sp.type_mask, (vec[0], vec[1], vec[2])), FenceCheck(limited, outside)

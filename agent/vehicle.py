"""The vehicle vocabulary, defined once: what the runtime, the wire records and the
MAVLink bridge say about a vehicle follower.

* :class:`Lifecycle` -- a vehicle follower's states in the order of a normal flight, and
  :data:`TRANSITIONS`, the steps between them a bridge may take (each published as a
  ``corral/<swarm>/lifecycle/<id>`` record, so a session holds every one), and
  :data:`ONLY_BY`, those only one procedure may take (held -> engaged: resume).
* :func:`wall_limit_s` -- a limit given in vehicle seconds (the scenario's timeouts) as
  wall seconds on a simulator running ``speed`` times faster than the wall clock.
* :class:`VehicleSpec` -- the scenario file's ``[vehicle]`` table (with its
  :class:`GeofenceSpec`): how followers map onto vehicles, declared once, and the checks
  of what its types cannot say (:meth:`VehicleSpec.problems`); :mod:`agent.scenario`
  decodes it with the other tables.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Iterator, Mapping
from typing import TYPE_CHECKING, Annotated, Any, Final, Literal

import numpy as np
from msgspec import Meta

from agent._validation import NonNegative, Pair, Positive, Table, one_of, said, says

__all__ = [  # noqa: RUF022 (plain sorted())
    "FLYING", "GeofenceSpec", "INPUT_COMPONENTS", "LIFECYCLE_STATES", "Lifecycle",
    "LifecycleState", "ONLY_BY", "STATE_COMPONENTS", "TRANSITIONS", "VehicleSpec",
    "wall_limit_s",
]


class Lifecycle(enum.Enum):
    """A vehicle follower's lifecycle (docs/flying.md), in the order of a normal flight."""

    CONNECTING = "connecting"
    READY = "ready"
    ARMED = "armed"
    AIRBORNE = "airborne"
    ENGAGED = "engaged"
    HOLDING = "holding"
    LANDING = "landing"
    DONE = "done"


#: the states' names, in flight order; ``LifecycleState``: one of them (records' field type)
LIFECYCLE_STATES: Final = tuple(s.value for s in Lifecycle)
if TYPE_CHECKING:  # to mypy a str; msgspec checks it against the enum's values
    LifecycleState = str
else:
    LifecycleState = Literal[LIFECYCLE_STATES]


#: state -> the states a bridge may go to from it
TRANSITIONS: Final[dict[Lifecycle, frozenset[Lifecycle]]] = {
    Lifecycle.CONNECTING: frozenset({Lifecycle.READY, Lifecycle.DONE}),
    Lifecycle.READY: frozenset({Lifecycle.ARMED, Lifecycle.DONE}),
    Lifecycle.ARMED: frozenset({Lifecycle.AIRBORNE, Lifecycle.LANDING, Lifecycle.DONE}),
    Lifecycle.AIRBORNE: frozenset({Lifecycle.ENGAGED, Lifecycle.HOLDING, Lifecycle.LANDING,
                                   Lifecycle.DONE}),
    Lifecycle.ENGAGED: frozenset({Lifecycle.HOLDING, Lifecycle.LANDING, Lifecycle.DONE}),
    Lifecycle.HOLDING: frozenset({Lifecycle.ENGAGED, Lifecycle.LANDING, Lifecycle.DONE}),
    Lifecycle.LANDING: frozenset({Lifecycle.DONE}),
    Lifecycle.DONE: frozenset(),
}
#: the transitions only one procedure may take: (from, to) -> the procedure. A held
#: follower goes back to engaged only through ``resume`` (an operator's command), never by
#: itself.
ONLY_BY: Final[dict[tuple[Lifecycle, Lifecycle], str]] = {
    (Lifecycle.HOLDING, Lifecycle.ENGAGED): "resume",
}
#: the states in which the vehicle may be off the ground
FLYING: Final = frozenset({Lifecycle.ARMED, Lifecycle.AIRBORNE, Lifecycle.ENGAGED,
                           Lifecycle.HOLDING, Lifecycle.LANDING})


def wall_limit_s(vehicle_s: float, speed: float, floor_s: float = 1.0) -> float:
    """Wall seconds for a duration of ``vehicle_s`` vehicle seconds: divided by ``speed``
    (a faster-than-real-time simulator), but not below ``floor_s`` (or the duration
    itself, if shorter), so that a loaded machine running simulators does not trip short
    limits. At speed 1, the duration as it is."""
    return max(vehicle_s / speed, min(vehicle_s, floor_s))


#: what an entry of ``vehicle.state`` may name: a NED position or velocity component
STATE_COMPONENTS: Final = ("north", "east", "down", "v_north", "v_east", "v_down")
#: what an entry of ``vehicle.input`` may name: all velocity or all acceleration setpoints
INPUT_COMPONENTS: Final = ("v_north", "v_east", "v_down", "a_north", "a_east", "a_down")


class GeofenceSpec(Table, frozen=True):
    """The companion-side fence, in the swarm's NED frame (altitudes above the vehicle's
    own origin). ``shape`` "none" disables it; a box uses ``north_m`` and ``east_m``, a
    cylinder ``center_m`` and ``radius_m``, both ``altitude_m`` and ``margin_m``. Another
    shape's key is an unknown key; a key with an unbounded default is required."""

    shape: Annotated[str, one_of("none", "box", "cylinder")] = "none"
    north_m: Annotated[Pair, says(shapes=("box",), interval=1)] = (-math.inf, math.inf)
    east_m: Annotated[Pair, says(shapes=("box",), interval=1)] = (-math.inf, math.inf)
    center_m: Annotated[Pair, says(shapes=("cylinder",))] = (0.0, 0.0)
    radius_m: Annotated[float, Meta(gt=0), says(shapes=("cylinder",))] = math.inf
    altitude_m: Annotated[tuple[NonNegative, NonNegative],
                          says(shapes=("box", "cylinder"), interval=1)] = (0.5, 120.0)
    margin_m: Annotated[float, Meta(ge=0), says(shapes=("box", "cylinder"))] = 1.0


class VehicleSpec(Table, frozen=True):
    """How a follower's controller maps onto a MAVLink vehicle (the ``[vehicle]`` table).

    ``state[i]`` names the NED component that is ``x[i]``; ``input[j]`` the setpoint
    component that is ``u[j]`` (all velocities: type mask 0x0DC7, or all accelerations:
    0x0C3F). Axes not in ``input`` are held by the bridge (altitude at the follower's
    ``altitude_m``). Frame "gps" places vehicles by GLOBAL_POSITION_INT around ``origin``,
    "local" by each follower's ``origin_ned_m``. Times are in the vehicle's seconds.
    """

    state: tuple[Annotated[str, one_of(*STATE_COMPONENTS)], ...]  # n of them
    input: tuple[Annotated[str, one_of(*INPUT_COMPONENTS)], ...]  # m of them
    frame: Annotated[str, one_of("gps", "local")] = "gps"
    origin: tuple[Annotated[float, Meta(ge=-90, le=90)],  # latitude, longitude (deg)
                  Annotated[float, Meta(ge=-180, le=180)]] | None = None
    max_velocity_m_s: tuple[Positive, Positive, Positive] = (3.0, 3.0, 1.0)  # N, E, D
    max_acceleration_m_s2: tuple[Positive, Positive, Positive] = (2.0, 2.0, 1.0)
    reject_factor: Annotated[float, Meta(ge=1)] = 20.0  # |u| above this x its limit: hold
    hold_gain_per_s: Positive = 1.0  # P gain of the bridge's hold of axes not in `input`
    telemetry_timeout_s: Positive = 1.0
    bus_timeout_s: Positive = 3.0
    connect_timeout_s: Positive = 120.0
    arm_timeout_s: Positive = 60.0
    takeoff_timeout_s: Positive = 60.0
    land_timeout_s: Positive = 120.0
    exit_action: Annotated[str, one_of("land", "hold")] = "land"  # on leaving the plant
    telemetry_hz: Annotated[float, Meta(gt=0, le=50)] = 5.0
    geofence: GeofenceSpec = GeofenceSpec()

    @property
    def input_kind(self) -> str:
        """``"velocity"`` or ``"acceleration"``."""
        return "acceleration" if self.input[0].startswith("a_") else "velocity"

    def problems(self, n: int, m: int, fence_keys: Mapping[str, Any], silence_s: float | None,
                 altitudes: Mapping[str, float | None]) -> Iterator[str]:
        """What the types cannot say, each as ``vehicle.KEY: …`` (or ``unknown key …``,
        ``followers.ID.altitude_m: …``): ``n`` state and ``m`` input components, the origin
        with the frame, the fence's keys with its shape (``fence_keys``: the
        ``[vehicle.geofence]`` table as given), the bus timeout past the trigger's
        ``max_silence_s`` (``silence_s``), each follower's ``altitude_m`` inside the fence."""
        for key, names, size in (("state", self.state, n), ("input", self.input, m)):
            if len(names) != size:
                yield (f"vehicle.{key}: expected {size} components (one per {key} entry), "
                       f"found {len(names)}")
            if len(set(names)) != size:
                yield f"vehicle.{key}: expected distinct components, found {list(names)}"
        if len({c[:2] for c in self.input}) != 1:
            yield ("vehicle.input: expected all velocity (v_...) or all acceleration (a_...) "
                   f"setpoints, found {list(self.input)}")
        if self.frame == "gps" and self.origin is None:
            yield ("vehicle.origin: required with frame = \"gps\" (the swarm frame's latitude, "
                   "longitude in degrees)")
        if self.frame != "gps" and self.origin is not None:
            yield ("vehicle.origin: only with frame = \"gps\" (frame \"local\" places each "
                   "vehicle by its followers.<id>.origin_ned_m)")
        fence = self.geofence
        for key, shapes in said(GeofenceSpec, "shapes").items():
            where, value = f"vehicle.geofence.{key}", getattr(fence, key)
            if key in fence_keys and fence.shape not in shapes:
                yield f"unknown key '{where}' (not with shape {fence.shape!r})"
            if fence.shape in shapes and not np.isfinite(value).all():
                yield f"{where}: required with shape {fence.shape!r}"
            if key in said(GeofenceSpec, "interval") and not (lo := value[0]) < (hi := value[1]):
                yield f"{where}: expected [low, high] with low < high, found [{lo:g}, {hi:g}]"
        if silence_s is not None and self.bus_timeout_s <= silence_s:
            yield (f"vehicle.bus_timeout_s: expected more than trigger.max_silence_s ({silence_s} "
                   f"s: a quiet neighbour is not a lost bus), found {self.bus_timeout_s:g}")
        lo, hi = fence.altitude_m
        for fid, alt in altitudes.items():
            if fence.shape != "none" and alt is not None and not lo <= alt <= hi:
                yield (f"followers.{fid}.altitude_m: expected within vehicle.geofence.altitude_m "
                       f"{[lo, hi]}, found {alt}")

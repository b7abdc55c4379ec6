"""The vehicle vocabulary, defined once: what the runtime, the wire records and the
MAVLink bridge say about a vehicle follower.

* :class:`Lifecycle` -- a vehicle follower's states in the order of a normal flight, and
  :data:`TRANSITIONS`, the steps between them a bridge may take (each published as a
  ``corral/<swarm>/lifecycle/<id>`` record, so a session holds every one), and
  :data:`ONLY_BY`, those only one procedure may take (held -> engaged: resume).
* :func:`wall_limit_s` -- a limit given in vehicle seconds (the scenario's timeouts) as
  wall seconds on a simulator running ``speed`` times faster than the wall clock.
"""

from __future__ import annotations

import enum
from typing import Final

__all__ = ["FLYING", "ONLY_BY", "TRANSITIONS", "Lifecycle", "wall_limit_s"]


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

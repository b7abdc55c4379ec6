"""The MAVLink plant's state and its lifecycle: what both of its threads share, the
checked transitions, and the record each transition publishes.

:class:`PlantBase` is the first of three layers of :class:`bridge.mavlink.MavlinkPlant`:
this one holds the state and the lifecycle (:class:`~agent.vehicle.Lifecycle`, its
``TRANSITIONS``); :class:`bridge._mavlink_watch.PlantWatch` adds stopping the vehicle
without blocking and the I/O thread's watch; :class:`~bridge.mavlink.MavlinkPlant` the
procedures the follower's loop runs (connect, prepare, engage, apply, finish, close).

Every transition is published (``corral/<swarm>/lifecycle/<id>``, a lifecycle record) and
kept in :attr:`PlantBase.transitions`; one that ``TRANSITIONS`` does not allow, or that
``ONLY_BY`` keeps for another procedure (held -> engaged: resume), raises
:class:`LifecycleError`. The state is guarded by ``_lock`` (reentrant): the follower's loop
and the link's I/O thread both change it.
"""

from __future__ import annotations

import logging
import math
import threading
import time

from agent.errors import PlantError
from agent.plant import PlantPort
from agent.scenario import FollowerSpec
from agent.vehicle import ONLY_BY, TRANSITIONS, Lifecycle, VehicleSpec, wall_limit_s
from agent.wire import EventKind, VehicleEvent
from agent.wire import LifecycleChange as LifecycleRecord
from bridge._mavlink_autopilot import Autopilot, Dialect
from bridge._mavlink_control import StateMap, Vec3
from bridge._mavlink_link import MavLink
from bridge._mavlink_uri import LinkSpec

__all__ = ["LifecycleError", "PlantBase"]

_log = logging.getLogger("corral.mavlink")


class LifecycleError(PlantError):
    """A lifecycle step asked for in the wrong state (e.g. engage before take-off)."""


class PlantBase:
    """One follower's vehicle over MAVLink: its state and lifecycle (see the module
    docstring). Raises PlantError for a scenario the bridge cannot fly, before anything
    is opened or sent."""

    wall_clock = True

    def __init__(self, link: LinkSpec, spec: FollowerSpec, dt_s: float, port: PlantPort) -> None:
        if spec.vehicle is None:
            raise PlantError(f"{spec.id}: plant {link.uri!r} needs the scenario's [vehicle] "
                             f"table (state map, input map, limits)")
        if spec.altitude_m is None:
            raise PlantError(f"{spec.id}: plant {link.uri!r} needs followers.{spec.id}.altitude_m")
        if spec.vehicle.frame == "gps" and spec.vehicle.origin is None:
            raise PlantError(f"{spec.id}: vehicle.frame gps needs vehicle.origin")
        if not (math.isfinite(port.speed) and port.speed > 0):
            raise PlantError(f"{spec.id}: speed must be positive, found {port.speed}")
        self.link_spec, self.spec, self.dt_s, self.port = link, spec, dt_s, port
        self.vehicle: VehicleSpec = spec.vehicle
        self.altitude_m = spec.altitude_m
        self.map = StateMap(spec.vehicle)
        self.id = spec.id
        self.state_ = Lifecycle.CONNECTING
        self.dialect: Dialect | None = None
        self.autopilot: Autopilot | None = None  # set with dialect, once the vehicle is heard
        self.uid = ""
        self._lock = threading.RLock()
        self._link: MavLink | None = None
        self._offset = (0.0, 0.0)
        self._hold_point: Vec3 = (0.0, 0.0, -self.altitude_m)
        self._stream = False  # the I/O thread streams hold setpoints towards _hold_point
        self._pending: tuple[str, int, float, float] | None = None  # what, mode, first, last
        self._silent = False
        self._hands_off = ""  # why the bridge no longer commands anything (a pilot took over)
        # the mode the vehicle should be in since (monotonic) the bridge saw it confirmed;
        # None while the bridge is changing it. Another mode after that: taken away.
        self._expected: tuple[int, float] | None = None
        self._armed_since: float | None = None  # armed confirmed; disarmed after that: taken
        self._resume_reason = ""
        self._last_apply = 0.0
        self._read_locals = 0  # the LOCAL_POSITION_NED count when state() last read one
        self._engaged_at = 0.0
        self._fence_limited = ""
        self._next_state_pub = 0.0
        self._warned: set[str] = set()
        self.transitions: list[tuple[Lifecycle, str]] = []

    def _w(self, vehicle_s: float, floor: float = 1.0) -> float:
        """Wall seconds for a duration in vehicle seconds (:func:`agent.vehicle.wall_limit_s`)."""
        return wall_limit_s(vehicle_s, self.port.speed, floor)

    @property
    def lifecycle(self) -> Lifecycle:
        return self.state_

    @property
    def engaged(self) -> bool:
        return self.state_ is Lifecycle.ENGAGED

    @property
    def link(self) -> MavLink:
        if self._link is None:
            raise LifecycleError(f"{self.id}: not connected (use the plant as a context manager)")
        return self._link

    def _emit_event(self, event: EventKind, detail: str) -> None:
        self.port.emit(VehicleEvent(self.id, time.time_ns(), event, detail[:200]))
        (_log.warning if event in ("failsafe", "fence", "warning") else _log.info)(
            "%s: %s: %s", self.id, event, detail)

    def _warn_once(self, key: str, detail: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._emit_event("warning", detail)

    def _go(self, new: Lifecycle, reason: str = "", by: str = "") -> None:
        with self._lock:
            old = self.state_
            if new is old:
                return
            if new not in TRANSITIONS[old]:
                raise LifecycleError(f"{self.id}: lifecycle {old.value} -> {new.value} is not a "
                                     f"transition (allowed: {sorted(s.value for s in TRANSITIONS[old])})")
            only = ONLY_BY.get((old, new))
            if only is not None and by != only:
                raise LifecycleError(f"{self.id}: lifecycle {old.value} -> {new.value} is "
                                     f"only taken by {only}")
            self.state_ = new
            self.transitions.append((new, reason))
        _log.info("%s: %s -> %s%s", self.id, old.value, new.value, f" ({reason})" if reason else "")
        self.port.emit(LifecycleRecord(self.id, time.time_ns(), new.value, old.value, reason[:200]))

    def _require(self, *states: Lifecycle) -> None:
        if self.state_ not in states:
            raise LifecycleError(f"{self.id}: expected lifecycle {'/'.join(s.value for s in states)}, "
                                 f"found {self.state_.value}")

    def _position(self) -> tuple[Vec3, Vec3]:
        """Swarm-frame position and velocity from the newest LOCAL_POSITION_NED."""
        link = self.link
        with link.cond:
            p, v = link.view.position_ned_m, link.view.velocity_ned_m_s
        if p is None:
            raise PlantError(f"{self.id}: no LOCAL_POSITION_NED from the vehicle yet")
        return (p[0] + self._offset[0], p[1] + self._offset[1], p[2]), v

"""Operator commands to a flying swarm: ``corral fleet land|hold|kill|resume|status``.

A command is a :class:`~agent.wire.Command` record published on
``corral/<swarm>/cmd/<id>`` for each follower named (default: every follower of the
scenario). Each vehicle follower acts on it within one control period: ``hold`` stops and
holds where it is (BRAKE / Hold), ``resume`` takes a held follower back to its controller
(GUIDED / OFFBOARD), ``land`` lands where it is, ``kill`` disarms at once, in the air too
(an emergency stop: the vehicle falls).

:func:`send_commands` publishes them; :class:`CommandWatch` waits until every
follower's ``event/<id>`` says it acted (its ``command`` event), so the CLI can report who
did not answer, and who refused (``resume``: a held follower goes back to engaged, unless
its vehicle has left the hold mode, disarmed or landed). :class:`StatusWatch` listens to
the followers' ``vehicle/<id>``, ``lifecycle/<id>`` and ``telemetry/<id>`` records for
``corral fleet status``.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

from agent.bus import Bus
from agent.errors import CorralError, WireError
from agent.wire import (
    COMMAND_ACTIONS,
    Action,
    Command,
    LifecycleChange,
    Telemetry,
    VehicleEvent,
    VehicleState,
    decode_keyed,
    encode,
    key,
)

__all__ = ["CommandWatch", "FollowerStatus", "StatusWatch", "send_commands"]


def send_commands(bus: Bus, swarm: str, followers: Iterable[str], action: Action,
                  source: str = "operator") -> list[Command]:
    """Publish ``action`` to each follower; returns the records sent."""
    if action not in COMMAND_ACTIONS:
        raise CorralError(f"fleet: expected one of {', '.join(COMMAND_ACTIONS)}, found {action!r}")
    sent = []
    for fid in followers:
        cmd = Command(fid, time.time_ns(), action, source)
        bus.publish(key(swarm, "cmd", fid), encode(cmd))
        sent.append(cmd)
    return sent


class CommandWatch:
    """Subscribe to the followers' events before sending, then :meth:`wait` for each
    one's ``command`` event. Thread-safe; callbacks only record."""

    def __init__(self, bus: Bus, swarm: str, followers: Sequence[str]) -> None:
        self.pending = set(followers)
        self.acted: dict[str, int] = {}  # follower -> stamp_ns of its command event
        self.refused: dict[str, str] = {}  # follower -> why it refused
        self._cond = threading.Condition()
        self._sub = bus.subscribe(f"corral/{swarm}/event/*", self._on_event)

    def _on_event(self, k: str, payload: bytes) -> None:
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return
        if isinstance(rec, VehicleEvent) and rec.event == "command":
            with self._cond:
                if rec.agent_id in self.pending:
                    self.pending.discard(rec.agent_id)
                    self.acted[rec.agent_id] = rec.stamp_ns
                    _done, _sep, why = rec.detail.partition("; refused: ")
                    if why:
                        self.refused[rec.agent_id] = why
                    self._cond.notify_all()

    def wait(self, timeout_s: float) -> set[str]:
        """Wait until every follower acted or ``timeout_s``; the followers still silent."""
        with self._cond:
            self._cond.wait_for(lambda: not self.pending, timeout=timeout_s)
            return set(self.pending)

    def __enter__(self) -> CommandWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self._sub.close()


@dataclass
class FollowerStatus:
    """What was heard of one follower: its newest vehicle state and lifecycle, and when
    (``time.monotonic()``) its controller's telemetry last arrived."""

    vehicle: VehicleState | None = None
    lifecycle: str | None = None
    telemetry_at: float | None = None
    tick: int | None = None

    def row(self, now: float) -> tuple[str, str, str]:
        """(lifecycle, vehicle, telemetry age) for people."""
        v = self.vehicle
        vehicle = "-" if v is None else (
            f"{v.autopilot} sysid {v.sysid}, {v.mode}, {'armed' if v.armed else 'disarmed'}, "
            f"alt {-v.position_ned_m[2]:.1f} m" if len(v.position_ned_m) > 2 else
            f"{v.autopilot} sysid {v.sysid}, {v.mode}")
        if self.telemetry_at is None:
            age = "not heard"
        else:
            age = f"{now - self.telemetry_at:.2f} s ago (period {self.tick})"
            if v is not None:
                age += f"; the vehicle's {v.telemetry_age_s:.2f} s old"
        return self.lifecycle or ("-" if v is None else v.lifecycle), vehicle, age


class StatusWatch:
    """Subscribe to what the followers publish; :meth:`wait` until each was heard.
    Thread-safe; callbacks only record."""

    def __init__(self, bus: Bus, swarm: str, followers: Sequence[str]) -> None:
        self.status = {f: FollowerStatus() for f in followers}
        self._cond = threading.Condition()
        self._subs = [bus.subscribe(f"corral/{swarm}/{kind}/*", self._on)
                      for kind in ("vehicle", "lifecycle", "telemetry")]

    def _on(self, k: str, payload: bytes) -> None:
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return
        with self._cond:
            st = self.status.get(getattr(rec, "agent_id", ""))
            if st is None:
                return
            if isinstance(rec, VehicleState):
                st.vehicle = rec
                st.lifecycle = rec.lifecycle
            elif isinstance(rec, LifecycleChange):
                st.lifecycle = rec.state
            elif isinstance(rec, Telemetry):
                st.telemetry_at, st.tick = time.monotonic(), rec.tick
            self._cond.notify_all()

    def wait(self, timeout_s: float, vehicle_grace_s: float = 1.0) -> dict[str, FollowerStatus]:
        """Until every follower's telemetry has arrived and, for at most
        ``vehicle_grace_s`` more, its vehicle state (a follower without a vehicle sends
        none), or ``timeout_s``; a copy of what was heard."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            self._cond.wait_for(lambda: all(s.telemetry_at for s in self.status.values()),
                                timeout=timeout_s)
            grace = min(deadline, time.monotonic() + vehicle_grace_s) - time.monotonic()
            self._cond.wait_for(lambda: all(s.vehicle for s in self.status.values()),
                                timeout=max(0.0, grace))
            return {f: FollowerStatus(s.vehicle, s.lifecycle, s.telemetry_at, s.tick)
                    for f, s in self.status.items()}

    def __enter__(self) -> StatusWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        for sub in self._subs:
            sub.close()

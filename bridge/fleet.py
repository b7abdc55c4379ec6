"""Operator commands to a flying swarm: ``corral fleet land|hold|kill``.

A command is a :class:`~agent.wire.Command` record published on
``corral/<swarm>/cmd/<id>`` for each follower named (default: every follower of the
scenario). Each vehicle follower acts on it within one control period: ``hold`` stops and
holds where it is for the rest of the run (BRAKE / Hold), ``land`` lands where it is,
``kill`` disarms at once, in the air too (an emergency stop: the vehicle falls).

:func:`send_commands` publishes them; :class:`CommandWatch` waits until every
follower's ``event/<id>`` says it acted (its ``command`` event), so the CLI can report who
did not answer.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterable, Sequence

from agent.bus import Bus
from agent.errors import CorralError, WireError
from agent.wire import COMMAND_ACTIONS, Command, VehicleEvent, decode_keyed, encode, key

__all__ = ["CommandWatch", "send_commands"]


def send_commands(bus: Bus, swarm: str, followers: Iterable[str], action: str,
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

"""The inbox: what bus callbacks hand to an agent's one owning loop.

Zenoh runs subscriber and liveliness callbacks on its own threads, and they must not
block: :meth:`Inbox.on_message` and :meth:`Inbox.on_alive` (the callbacks) decode, store
and, when what the loop waits for now holds, notify -- holding the inbox's lock only
for that, never raising (a payload that does not decode is counted and dropped). One
loop per process owns the agent's state: only it calls :meth:`Inbox.wait` and
:meth:`Inbox.next_clock`, which block (up to their timeout). :meth:`Inbox.peer_vehicles`
and :meth:`Inbox.take_commands` may be called from any thread. The owning loop reads the
stored fields directly, holding ``cond``.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable

from agent.errors import CorralError, WireError
from agent.wire import (
    Ack,
    Beacon,
    ClockTick,
    Command,
    Dims,
    LeaderState,
    Record,
    VehicleEvent,
    VehicleState,
    decode_keyed,
)

__all__ = ["WAIT_S", "Inbox", "Poll", "RuntimeFault"]

_log = logging.getLogger("corral.runtime")

#: how long an agent waits for the clock or for a beacon before giving up
WAIT_S = 30.0

#: what a waiting loop runs now and then (a vehicle follower's plant check and commands)
Poll = Callable[[], object]


class RuntimeFault(CorralError, RuntimeError):
    """The run cannot go on (clock gone, a beacon never came)."""



class Inbox:
    """Records from bus callbacks, for one owning loop. Thread-safe.

    Keeps the last few beacons of each sender by sequence number (lockstep asks for an
    exact one), the newest state of each leader, clock messages in order, acks, and
    liveliness changes. Payloads that do not decode are counted and dropped.
    """

    def __init__(self, dims: Dims | None = None, keep: int = 4) -> None:
        self.dims, self.keep = dims, keep
        self.cond = threading.Condition()
        self.beacons: dict[str, dict[int, Beacon]] = {}
        self.leaders: dict[str, dict[int, LeaderState]] = {}
        self.clock: deque[ClockTick] = deque()
        self.acks: dict[str, Ack] = {}
        self.alive: set[str] = set()
        self.gone: set[str] = set()  # seen alive, then left (and not back)
        self.left: deque[str] = deque()
        self.vehicles: dict[str, VehicleState] = {}
        self.commands: deque[Command] = deque()
        self.last_heard: dict[str, float] = {}  # sender -> time.monotonic() of its last record
        self.rejected = 0
        self.last_rejection = ""
        # what the owning loop waits for: a record wakes it only once that holds (a
        # wake-up costs tens of microseconds of CPU; a period brings several records)
        self._awaited: Callable[[], bool] | None = None

    def _wake(self) -> None:
        """Wake the owning loop if what it waits for now holds; ``cond`` held."""
        awaited = self._awaited
        try:
            if awaited is not None and not awaited():
                return
        except Exception:  # the loop re-evaluates it and sees the error
            pass
        self.cond.notify_all()

    def _decode(self, k: str, payload: bytes) -> tuple[str | None, Record] | None:
        try:
            _kind, sender, rec = decode_keyed(k, payload, self.dims)
            return sender, rec
        except WireError as exc:
            with self.cond:
                self.rejected += 1
                self.last_rejection = f"{k}: {exc}"
            return None

    def on_message(self, k: str, payload: bytes) -> None:
        got = self._decode(k, payload)
        if got is None:
            return
        sender, rec = got
        with self.cond:
            if isinstance(rec, Beacon):
                per = self.beacons.setdefault(rec.agent_id, {})
                per[rec.seq] = rec
                while len(per) > self.keep:
                    del per[min(per)]
                self.last_heard[rec.agent_id] = time.monotonic()
            elif isinstance(rec, LeaderState):
                per_l = self.leaders.setdefault(rec.agent_id, {})
                per_l[rec.tick] = rec
                while len(per_l) > self.keep:
                    del per_l[min(per_l)]
                self.last_heard[rec.agent_id] = time.monotonic()
            elif isinstance(rec, VehicleState):
                self.vehicles[rec.agent_id] = rec
            elif isinstance(rec, Command):
                self.commands.append(rec)
            elif isinstance(rec, ClockTick):
                self.clock.append(rec)
            elif isinstance(rec, Ack) and sender is not None:
                self.acks[sender] = rec
            self._wake()

    def on_alive(self, k: str, joined: bool) -> None:
        agent_id = k.rsplit("/", 1)[-1]
        with self.cond:
            if joined:
                self.alive.add(agent_id)
                if agent_id in self.gone and agent_id in self.acks:
                    # back after leaving: a new process, whose word so far is as good as
                    # hello (its predecessor's last ack no longer speaks for it)
                    self.acks[agent_id] = Ack(agent_id, 0, 0, "hello")
                self.gone.discard(agent_id)
            else:
                self.alive.discard(agent_id)
                self.gone.add(agent_id)
                self.left.append(agent_id)
                # a restarted agent numbers its beacons from 1 again
                self.beacons.pop(agent_id, None)
                self.leaders.pop(agent_id, None)
                self.vehicles.pop(agent_id, None)
                _log.warning("%s left (liveliness) at %d ns", agent_id, time.time_ns())
            self.cond.notify_all()

    def on_exit(self, k: str, payload: bytes) -> None:
        """An ``exit`` event (``corral swarm`` saw the agent's process exit): the agent has
        left, as if its liveliness had gone (it may have gone before anyone saw it)."""
        got = self._decode(k, payload)
        if got is None or not isinstance(got[1], VehicleEvent) or got[1].event != "exit":
            return
        agent_id = got[1].agent_id
        with self.cond:
            if agent_id not in self.gone:
                self.alive.discard(agent_id)
                self.gone.add(agent_id)
                self.left.append(agent_id)
                _log.warning("%s left (its process exited) at %d ns", agent_id, time.time_ns())
            self.cond.notify_all()

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` (evaluated with ``cond`` held) or the timeout; only
        the owning loop waits."""
        with self.cond:
            self._awaited = predicate
            try:
                return self.cond.wait_for(predicate, timeout=timeout_s)
            finally:
                self._awaited = None

    def next_clock(self, timeout_s: float = WAIT_S, poll: Poll | None = None) -> ClockTick:
        """The next clock message; ``poll`` (if any) runs at least every 0.2 s meanwhile."""
        deadline = time.monotonic() + timeout_s
        while True:
            step = min(0.2, max(0.0, deadline - time.monotonic())) if poll else timeout_s
            if self.wait(lambda: bool(self.clock), step):
                with self.cond:
                    return self.clock.popleft()
            if time.monotonic() >= deadline:
                raise RuntimeFault(f"no word from the clock for {timeout_s:g} s")
            if poll is not None:
                poll()

    def peer_vehicles(self) -> dict[str, VehicleState]:
        """The newest VehicleState of every follower heard (any thread)."""
        with self.cond:
            return dict(self.vehicles)

    def take_commands(self) -> list[Command]:
        with self.cond:
            out = list(self.commands)
            self.commands.clear()
            return out

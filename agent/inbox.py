"""The inbox: what bus callbacks hand to a process's one owning loop.

Zenoh runs subscriber and liveliness callbacks on its own threads, and they must not
block: :meth:`Inbox.on_message` and :meth:`Inbox.on_alive` (the callbacks) decode, store
and, when what the loop waits for has all arrived, notify -- holding the inbox's lock only
for that, never raising (a payload that does not decode is counted, per subscription, and
dropped). One loop per process owns the agents' state: only it calls :meth:`Inbox.wait`,
:meth:`Inbox.wait_needs` and :meth:`Inbox.next_clock`, which block (up to their timeout).
:meth:`Inbox.peer_vehicles` and :meth:`Inbox.take_commands` may be called from any
thread. The owning loop reads the stored fields directly, holding ``cond``.

What the lockstep loop waits for is a set of *needs* (:class:`Needs`): a beacon by
number, a telemetry record, a leader state or a pose by period, or a follower's progress
(its telemetry up to a period). A callback that stores a record strikes it off and wakes the
loop only once nothing is missing: a wake-up costs tens of microseconds of CPU, and a
period brings many records.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from agent.errors import CorralError, WireError
from agent.wire import (
    Ack,
    Beacon,
    ClockTick,
    Command,
    Dims,
    LeaderState,
    Pose,
    Record,
    Telemetry,
    VehicleEvent,
    VehicleState,
    decode_keyed,
)

__all__ = ["WAIT_S", "Inbox", "Needs", "Poll", "RuntimeFault"]

_log = logging.getLogger("corral.runtime")

#: how long an agent waits for the clock or for a record before giving up
WAIT_S = 30.0

#: what a waiting loop runs now and then (a vehicle follower's plant check and commands)
Poll = Callable[[], object]


class RuntimeFault(CorralError, RuntimeError):
    """The run cannot go on (clock gone, a record never came)."""


@dataclass
class Needs:
    """What the owning loop waits for: ``beacons`` (sender, seq), ``telemetry`` (sender,
    tick), ``leaders`` (leader, tick), ``poses`` (follower, tick), ``progress`` (follower ->
    the tick its telemetry must reach) and ``heard_from`` (any record of these agents).
    Callbacks strike off what arrives."""

    beacons: set[tuple[str, int]] = field(default_factory=set)
    telemetry: set[tuple[str, int]] = field(default_factory=set)
    leaders: set[tuple[str, int]] = field(default_factory=set)
    poses: set[tuple[str, int]] = field(default_factory=set)
    progress: dict[str, int] = field(default_factory=dict)
    heard_from: set[str] = field(default_factory=set)

    def __bool__(self) -> bool:
        return bool(self.beacons or self.telemetry or self.leaders or self.poses
                    or self.progress or self.heard_from)

    def describe(self) -> str:
        parts = [f"beacon #{q} of {s}" for s, q in sorted(self.beacons)]
        parts += [f"telemetry {t} of {s}" for s, t in sorted(self.telemetry)]
        parts += [f"state {t} of {s}" for s, t in sorted(self.leaders)]
        parts += [f"pose {t} of {s}" for s, t in sorted(self.poses)]
        parts += [f"{s} to reach period {t}" for s, t in sorted(self.progress.items())]
        parts += [f"a word from {s}" for s in sorted(self.heard_from)]
        return ", ".join(parts)


class Inbox:
    """Records from bus callbacks, for one owning loop. Thread-safe.

    Keeps each sender's beacons by sequence number, leader states and poses by period
    (with ``keep``, only the newest few: what realtime needs; without, until the loop
    prunes what it used, :meth:`prune`), of each follower's telemetry the beacon number it names
    by period, its first and newest period heard, clock messages in order, every agent's
    last word (:class:`~agent.wire.Ack`), and liveliness changes. Payloads that do not
    decode are counted, by the subscription that received them, and dropped.
    """

    def __init__(self, dims: Dims | None = None, keep: int | None = 4) -> None:
        self.dims, self.keep = dims, keep
        self.cond = threading.Condition()
        self.beacons: dict[str, dict[int, Beacon]] = {}
        self.leaders: dict[str, dict[int, LeaderState]] = {}
        self.poses: dict[str, dict[int, Pose]] = {}  # follower -> tick -> its pose
        self.named: dict[str, dict[int, int]] = {}  # follower -> tick -> Telemetry.seq
        self.first_tele: dict[str, tuple[int, int]] = {}  # follower -> (tick, seq) first heard
        self.progress: dict[str, int] = {}  # follower -> newest telemetry tick
        self.first_leader: dict[str, int] = {}  # leader -> first tick heard
        self.first_pose: dict[str, int] = {}  # follower -> tick of its first pose heard
        self.clock: deque[ClockTick] = deque()
        self.acks: dict[str, Ack] = {}
        self.said: dict[str, set[str]] = {}  # ack phase -> the agents whose last word it is
        self.joined: deque[tuple[str, int]] = deque()  # (agent, period) from join acks
        self.alive: set[str] = set()
        self.gone: set[str] = set()  # seen alive, then left (and not back)
        self.rejoined: set[str] = set()  # back after leaving, not joined again yet
        self.left: deque[str] = deque()
        self.vehicles: dict[str, VehicleState] = {}
        self.commands: deque[Command] = deque()
        self.last_heard: dict[str, float] = {}  # sender -> time.monotonic() of its last record
        self.rejected = 0
        self.rejected_on: Counter[str] = Counter()  # subscription key expression -> count
        self.last_rejection = ""
        # what the owning loop waits for: a record wakes it only once that holds
        self._awaited: Callable[[], bool] | None = None
        self._needs: Needs | None = None

    def _wake(self) -> None:
        """Wake the owning loop if what it waits for now holds; ``cond`` held."""
        if self._needs is not None:
            if not self._needs:
                self.cond.notify_all()
            return
        awaited = self._awaited
        try:
            if awaited is not None and not awaited():
                return
        except Exception:  # the loop re-evaluates it and sees the error
            pass
        self.cond.notify_all()

    def subscriber(self, key_expr: str) -> Callable[[str, bytes], None]:
        """The callback for a subscription to ``key_expr``: :meth:`on_message`, with its
        rejections counted under ``key_expr``."""
        def on_message(k: str, payload: bytes) -> None:
            self.on_message(k, payload, key_expr)

        return on_message

    def _decode(self, k: str, payload: bytes, sub: str) -> tuple[str | None, Record] | None:
        try:
            _kind, sender, rec = decode_keyed(k, payload, self.dims)
            return sender, rec
        except WireError as exc:
            with self.cond:
                self.rejected += 1
                self.rejected_on[sub or k] += 1
                self.last_rejection = f"{k}: {exc}"
            return None

    def on_message(self, k: str, payload: bytes, sub: str = "") -> None:
        got = self._decode(k, payload, sub)
        if got is None:
            return
        with self.cond:
            self._store(*got)
            self._wake()

    def _store(self, sender: str | None, rec: Record) -> None:
        needs = self._needs
        if isinstance(rec, Beacon):
            per = self.beacons.setdefault(rec.agent_id, {})
            per[rec.seq] = rec
            if self.keep is not None:
                while len(per) > self.keep:
                    del per[min(per)]
            self.last_heard[rec.agent_id] = time.monotonic()
            if needs is not None:
                needs.beacons.discard((rec.agent_id, rec.seq))
                needs.heard_from.discard(rec.agent_id)
        elif isinstance(rec, Telemetry):
            a = rec.agent_id
            self.named.setdefault(a, {})[rec.tick] = rec.seq
            self.first_tele.setdefault(a, (rec.tick, rec.seq))
            self.progress[a] = max(self.progress.get(a, -1), rec.tick)
            if needs is not None:
                needs.telemetry.discard((a, rec.tick))
                if needs.progress.get(a, rec.tick + 1) <= rec.tick:
                    del needs.progress[a]
                needs.heard_from.discard(a)
        elif isinstance(rec, LeaderState):
            per_l = self.leaders.setdefault(rec.agent_id, {})
            per_l[rec.tick] = rec
            self.first_leader.setdefault(rec.agent_id, rec.tick)
            if self.keep is not None:
                while len(per_l) > self.keep:
                    del per_l[min(per_l)]
            self.last_heard[rec.agent_id] = time.monotonic()
            if needs is not None:
                needs.leaders.discard((rec.agent_id, rec.tick))
                needs.heard_from.discard(rec.agent_id)
        elif isinstance(rec, Pose):
            per_p = self.poses.setdefault(rec.agent_id, {})
            per_p[rec.tick] = rec
            self.first_pose.setdefault(rec.agent_id, rec.tick)
            if self.keep is not None:
                while len(per_p) > self.keep:
                    del per_p[min(per_p)]
            if needs is not None:
                needs.poses.discard((rec.agent_id, rec.tick))
                needs.heard_from.discard(rec.agent_id)
        elif isinstance(rec, VehicleState):
            self.vehicles[rec.agent_id] = rec
        elif isinstance(rec, Command):
            self.commands.append(rec)
        elif isinstance(rec, ClockTick):
            self.clock.append(rec)
            self.cond.notify_all()  # the loop looks at the clock between periods
        elif isinstance(rec, Ack) and sender is not None:
            self._said(sender, rec)
            if rec.phase == "join":
                self.joined.append((sender, rec.tick))
                self.rejoined.discard(sender)
            if rec.phase in ("join", "done"):
                self.cond.notify_all()  # a change of who is in the run

    def _said(self, agent: str, ack: Ack) -> None:
        old = self.acks.get(agent)
        if old is not None:
            self.said.get(old.phase, set()).discard(agent)
        self.acks[agent] = ack
        self.said.setdefault(ack.phase, set()).add(agent)

    def on_alive(self, k: str, joined: bool) -> None:
        agent_id = k.rsplit("/", 1)[-1]
        with self.cond:
            if joined:
                self.alive.add(agent_id)
                if agent_id in self.gone:
                    # back after leaving: a new process, whose word so far is as good as
                    # hello (its predecessor's last ack no longer speaks for it)
                    self.rejoined.add(agent_id)
                    if agent_id in self.acks:
                        self._said(agent_id, Ack(agent_id, 0, 0, "hello"))
                self.gone.discard(agent_id)
            else:
                self._left(agent_id, "liveliness")
            self.cond.notify_all()

    def _left(self, agent_id: str, how: str) -> None:
        """``agent_id`` has left; ``cond`` held."""
        self.alive.discard(agent_id)
        self.gone.add(agent_id)
        self.rejoined.discard(agent_id)
        self.left.append(agent_id)
        # a restarted agent numbers its beacons from 1 again, and runs from its join
        for table in (self.beacons, self.leaders, self.named, self.first_tele,
                      self.progress, self.first_leader, self.poses, self.first_pose,
                      self.vehicles):
            table.pop(agent_id, None)  # type: ignore[attr-defined]
        _log.warning("%s left (%s) at %d ns", agent_id, how, time.time_ns())

    def on_exit(self, k: str, payload: bytes) -> None:
        """An ``exit`` event (``corral swarm`` saw the agent's process exit): the agent has
        left, as if its liveliness had gone (it may have gone before anyone saw it)."""
        got = self._decode(k, payload, k)
        if got is None or not isinstance(got[1], VehicleEvent) or got[1].event != "exit":
            return
        agent_id = got[1].agent_id
        with self.cond:
            if agent_id not in self.gone:
                self._left(agent_id, "its process exited")
            self.cond.notify_all()

    def prune(self, agent_id: str, beacons_below: int | None = None,
              ticks_below: int | None = None, poses_below: int | None = None) -> None:
        """Forget ``agent_id``'s beacons numbered below ``beacons_below``, its telemetry
        and states of periods below ``ticks_below`` and its poses of periods below
        ``poses_below`` (the lockstep loop, once used); ``cond`` held."""
        if beacons_below is not None and (per := self.beacons.get(agent_id)):
            for q in [q for q in per if q < beacons_below]:
                del per[q]
        if poses_below is not None and (per_p := self.poses.get(agent_id)):
            for t in [t for t in per_p if t < poses_below]:
                del per_p[t]
        if ticks_below is not None:
            for table in (self.named.get(agent_id), self.leaders.get(agent_id)):
                if table:
                    for t in [t for t in table if t < ticks_below]:
                        del table[t]

    def wait(self, predicate: Callable[[], bool], timeout_s: float) -> bool:
        """Wait until ``predicate()`` (evaluated with ``cond`` held) or the timeout; only
        the owning loop waits."""
        with self.cond:
            self._awaited = predicate
            try:
                return self.cond.wait_for(predicate, timeout=timeout_s)
            finally:
                self._awaited = None

    def wait_needs(self, needs: Needs, timeout_s: float) -> bool:
        """Wait, ``cond`` held (the caller's), until everything in ``needs`` arrived, the
        clock spoke or who is in the run changed (a join, a done, a liveliness change), or
        the timeout; whether all of ``needs`` arrived. ``needs`` must hold only what is
        missing now."""
        self._needs = needs
        try:
            self.cond.wait(timeout_s)
        finally:
            self._needs = None
        return not needs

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

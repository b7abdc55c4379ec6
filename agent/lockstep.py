"""The lockstep protocol: a conservative, clock-free lockstep (docs/design.md, "Lockstep").

Every agent publishes one record per period, and runs period k as soon as it holds
period k's word of every agent it may hear, as in conservative parallel discrete-event
simulation (a lookahead of one period):

* a leader publishes its state ``v(t_k)`` (``LeaderState``, tick k);
* a follower checks the trigger of period k + 1 right after it advanced period k -- the
  trigger depends on its own state only -- and publishes its beacon of period k + 1 if it
  fired, and period k's ``Telemetry`` whose ``seq`` is the number of its newest beacon
  after that check: the beacon its receivers use in period k + 1. A period's initial
  broadcast (period 0, or a joiner's first) always fires and is number 1;
* with the safety filter, a follower publishes its pose of period k + 1, if that is a pose
  period, right after it advanced period k (its pose of period 0, or a joiner's first, at
  the start).

So follower i runs period k once it holds, of each sender j of period k's graph, the
telemetry of period k - 1 and the beacon it names (period 0: beacon 1), or the leader's
state of period k (a sender whose edge is off is not waited for: its newest beacon is
heard, propagated from its own period, when the edge is on again); and, when k is a pose
period, every other follower's pose of period k, which the periods up to the next pose
period use, as the engine does. What it uses is named by numbers the senders chose
deterministically, not by the order in which records arrive, so a lockstep run equals
``corral sim``. No agent runs
more than :data:`~agent.host.LOOKAHEAD` periods ahead of a follower that hears it (it
waits for that follower's telemetry of period k - LOOKAHEAD), so inboxes stay bounded.

The clock only starts and stops the run: ``start`` once every agent and the recorder
said hello; ``stop`` once every agent in the run said done. An agent that leaves (its
liveliness token goes) is no longer waited for and its edges are skipped; a restarted
one joins at a period it announces (a ``join`` ack) and is waited for from there.

:func:`host_lockstep` is a host's loop (:class:`~agent.host.Host`: one agent or many),
:func:`clock_lockstep` the clock's; each blocks until the run ends, and raises
:class:`~agent.inbox.RuntimeFault` when what it waits for never comes.
"""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from agent.batch import FollowerBatch, HostPlants
from agent.core import LeaderCore
from agent.host import LOOKAHEAD, Host
from agent.inbox import WAIT_S, Inbox, Needs, RuntimeFault
from agent.plant import Plant
from agent.scenario import Scenario
from agent.topology import active_graph_name, stamp_ns
from agent.wire import Beacon, ClockTick, LeaderState, Pose

__all__ = ["Schedule", "clock_lockstep", "host_lockstep"]

_log = logging.getLogger("corral.runtime")

#: a host's records go out together: every so many periods, records, and whenever it is
#: about to wait (what it waits for may wait on them)
FLUSH_PERIODS = 16
FLUSH_RECORDS = 256


@dataclass
class _Member:
    """A remote agent in the run, as a host sees it: from which period (-1: from before
    this host joined), and whether the host heard all it said from then (it did unless
    it joined after that agent: what was said before it subscribed never comes)."""

    since: int
    complete: bool


class _Lockstep:
    """One host's lockstep run from period ``start``."""

    def __init__(self, host: Host, plants: dict[str, Plant], start: int) -> None:
        self.host, self.sc, self.inbox = host, host.sc, host.inbox
        self.start = start
        sc = self.sc
        self.batch = host.batch = (FollowerBatch(sc, host.gains, host.followers, start_tick=start)
                                   if host.followers else None)
        self.plants = host.plants = (HostPlants(host.followers, plants, sc.n)
                                     if host.followers else None)
        host.leaders = {ld: LeaderCore(sc, ld, start_tick=start) for ld in host.leader_ids}
        complete = start == 0
        with self.inbox.cond:
            alive = set(self.inbox.alive)
        self.members = {a: _Member(0 if complete else -1, complete)
                        for a in host.remote_senders | host.remote_receivers | host.remote_poses
                        if complete or a in alive}
        self.leader_ids = set(sc.leader_ids)
        self.resubscribe, self.started, self.k = False, False, start
        self._deps()
        self.started = True

    def _deps(self) -> None:
        """Whom the active hosted agents hear elsewhere, and whose progress bounds theirs
        (subscribed to, if that changed)."""
        h = self.host
        active = set(h.active)
        self.senders = sorted({s for f in h.followers if f in active for s in h.senders[f]}
                              - active)
        # by graph: whom the active hosted followers hear in it (a period waits only for
        # the senders of its graph; the others' words are used when their edges are on)
        sc = self.sc
        self.heard_in = {g: sorted({e.sender for e in es if e.receiver in active} - active)
                         for g, es in sc.topology.graphs.items()}
        watch = h.flow_watch(set(self.members))
        new = watch - h.watch
        if new and self.started:
            # its telemetry so far was not subscribed to; what it says from now on is. Until
            # then it is taken to be just within the window of this host's next period
            # (subscribed to before that period's records go out): whoever waits on this
            # host waits for those records at most, so they come, and so does its next
            # telemetry. (Within the window of this period only, a telemetry sent before the
            # subscription took effect could leave the next period waiting for one that
            # was already sent: two hosts waiting on each other.)
            with self.inbox.cond:
                for r in new:
                    self.inbox.progress[r] = max(self.inbox.progress.get(r, -1),
                                                 self.k + 1 - LOOKAHEAD)
        self.resubscribe |= bool(new)  # done by the loop, the inbox released
        h.watch = watch
        self.receivers = sorted(watch)
        # whose poses a pose period waits for: every follower elsewhere (the filter's)
        self.posers = [f for f in sc.follower_ids if f in h.remote_poses or f in h.out] \
            if self.batch is not None and self.batch.guard is not None else []

    # -- who is in the run ----------------------------------------------------------

    def _membership(self) -> None:
        """Apply liveliness changes and joins; ``cond`` held."""
        inbox, h = self.inbox, self.host
        changed = False
        while inbox.left:
            a = inbox.left.popleft()
            if a in h.ids and a not in h.out:
                continue  # our own token, as we took an agent out (already forgotten)
            self.members.pop(a, None)
            if self.batch is not None:
                self.batch.forget(a)
            changed = True
        while inbox.joined:
            a, since = inbox.joined.popleft()
            if a in h.ids and a not in h.out:
                continue
            self.members[a] = _Member(since, True)
            if self.batch is not None:
                self.batch.forget(a)  # a new process: its numbers start again
            changed = True
        if changed:
            self._deps()

    def _done(self, a: str, period: int | None = None) -> bool:
        """Whether ``a`` said done -- with ``period``: and said nothing of that period,
        having run its last before it (its done names how many periods it ran; what it
        said of them may still be on its way, behind the done)."""
        ack = self.inbox.acks.get(a)
        if ack is None or ack.phase != "done":
            return False
        m = self.members.get(a)
        if period is None or m is None or m.since < 0:
            return True
        return period >= m.since + ack.tick

    # -- what period k needs ----------------------------------------------------------

    def _plan(self, k: int) -> tuple[Needs, list[Beacon], list[LeaderState], list[Pose]]:
        """What is still missing for period k, and what to hear once nothing is; ``cond``
        held."""
        inbox, batch, needs = self.inbox, self.batch, Needs()
        hear: list[Beacon] = []
        states: list[LeaderState] = []
        poses: list[Pose] = []
        floor = k - LOOKAHEAD  # the window, on those whose progress bounds everyone's
        if floor >= 0:
            for r in self.receivers:
                m = self.members.get(r)
                if (m is not None and (m.since <= floor) and inbox.progress.get(r, -1) < floor
                        and not self._done(r)):
                    needs.progress[r] = floor
        if batch is None:
            return needs, hear, states, poses
        if batch.guard is not None and k % batch.guard.every == 0:
            self._poses(k, needs, poses)
        sc = self.sc
        graph = sc.topology.graph if sc.topology.switching != "schedule" else \
            active_graph_name(sc, k)
        for j in self.heard_in[graph]:
            m = self.members.get(j)
            if m is None or k < m.since:
                continue
            if j in self.leader_ids:
                per_l = inbox.leaders.get(j, {})
                ls = per_l.get(k)
                first = inbox.first_leader.get(j)
                if ls is not None:
                    states.append(ls)
                elif self._done(j, k):
                    pass
                elif m.complete or (first is not None and k >= first):
                    needs.leaders.add((j, k))
                elif first is None:
                    needs.heard_from.add(j)
                # else it said period k before this host subscribed: skipped until it is heard
                continue
            per = inbox.beacons.get(j, {})
            heard = batch.heard_seq(j)
            if m.complete and k == m.since:
                b = per.get(1)
                if b is not None:
                    if heard != 1:
                        hear.append(b)
                elif not self._done(j, k):
                    needs.beacons.add((j, 1))
                continue
            first_t = inbox.first_tele.get(j)
            if not m.complete and first_t is None:
                if not self._done(j):
                    needs.heard_from.add(j)
                continue
            if m.complete or k - 1 >= first_t[0]:  # type: ignore[index]
                q = inbox.named.get(j, {}).get(k - 1)
                if q is None:
                    if not self._done(j, k - 1):
                        needs.telemetry.add((j, k - 1))
                    continue
                if q == heard or q == 0:
                    continue
                b = per.get(q)
                if b is not None:
                    hear.append(b)
                elif m.complete or q > first_t[1]:  # type: ignore[index]
                    needs.beacons.add((j, q))  # sent after we subscribed: it comes
                continue  # else sent before we subscribed: skipped until the next one
            # joined after its telemetry of period k - 1: its newest beacon up to k
            newer = [b for b in per.values() if b.tick <= k and b.seq > heard]
            if newer:
                hear.append(max(newer, key=lambda b: b.seq))
        return needs, hear, states, poses

    def _poses(self, k: int, needs: Needs, poses: list[Pose]) -> None:
        """Pose period k: every follower elsewhere's pose of period k (sent as its period
        k - 1 ended, or at its join), as the engine takes them; ``cond`` held. Not waited
        for: one that left, or joined after k, or ran its last period before k - 1; and,
        of one already running when this host joined, a pose sent before this host
        subscribed."""
        inbox = self.inbox
        for j in self.posers:
            m = self.members.get(j)
            if m is None or k < m.since:
                continue
            p = inbox.poses.get(j, {}).get(k)
            first = inbox.first_pose.get(j)
            if p is not None:
                poses.append(p)
            elif self._done(j, k - 1):
                pass
            elif m.complete or (first is not None and k >= first):
                needs.poses.add((j, k))
            elif first is None:
                needs.heard_from.add(j)
    def _wait(self, k: int) -> tuple[list[Beacon], list[LeaderState], list[Pose]] | None:
        """Wait until period k has all it needs; what to hear, or None if the clock said
        stop. Raises RuntimeFault if nothing comes for WAIT_S."""
        inbox = self.inbox
        deadline: float | None = None
        with inbox.cond:
            while True:
                if any(m.phase == "stop" for m in inbox.clock):
                    return None
                self._membership()
                if self.resubscribe:  # someone's progress to watch now (another left)
                    self.resubscribe = False
                    inbox.cond.release()  # subscribing waits on the bus, never under it
                    try:
                        self.host.subscribe()
                    finally:
                        inbox.cond.acquire()
                    continue
                needs, hear, states, poses = self._plan(k)
                if not needs:
                    self._prune(k, hear)
                    return hear, states, poses
                if self.host.held:  # what others may be waiting for goes before we wait
                    inbox.cond.release()
                    try:
                        self.host.flush()
                    finally:
                        inbox.cond.acquire()
                    continue
                now = time.monotonic()
                if deadline is None:
                    deadline = now + WAIT_S
                elif now > deadline:
                    raise RuntimeFault(f"{', '.join(self.host.active)}: period {k}: "
                                       f"waited {WAIT_S:g} s for {needs.describe()}")
                inbox.wait_needs(needs, deadline - now)

    def _prune(self, k: int, hear: list[Beacon]) -> None:
        """Forget what period k used, and anything older that no later period can use (a
        sender's beacons older than the newest its telemetry named); ``cond`` held."""
        inbox, batch = self.inbox, self.batch
        using = {b.agent_id: b.seq for b in hear}
        for j in self.senders:
            if j in self.leader_ids:
                inbox.prune(j, ticks_below=k + 1)
            elif batch is not None:
                named = inbox.named.get(j, {}).get(k - 1, 0)
                inbox.prune(j, beacons_below=max(using.get(j, batch.heard_seq(j)), named),
                            ticks_below=k - 1)
        for r in self.receivers:
            inbox.prune(r, ticks_below=k - 1)
        for j in self.posers:
            inbox.prune(j, poses_below=k + 1)

    # -- the run ----------------------------------------------------------------------

    def _failed(self, failed: dict[str, Exception]) -> None:
        for a, exc in failed.items():
            self.host.leave(a, exc)
        if failed:
            self._deps()

    def run(self) -> None:
        try:
            self._run()
        except BaseException:  # what was said so far still goes out (the recorder keeps it)
            with contextlib.suppress(Exception):
                self.host.flush()
            raise

    def _run(self) -> None:
        h, sc, batch, plants = self.host, self.sc, self.batch, self.plants
        K = sc.ticks
        t0 = time.perf_counter()
        x = None
        pending: list[Beacon] = []
        poses: list[Pose] = []
        if batch is not None and plants is not None:
            x, failed = plants.state()
            self._failed(failed)
            if self.start < K:
                pending, poses = batch.trigger(self.start, x), batch.poses(self.start, x)
        for p in poses:
            h.publish(p.agent_id, p)
        for b in pending:
            h.stats[b.agent_id].broadcasts += 1
            h.publish(b.agent_id, b)
        h.hold()
        for k in range(self.start, K):
            self.k = k
            if (k - self.start) % FLUSH_PERIODS == 0 or len(h.held or ()) >= FLUSH_RECORDS:
                h.flush()
            got = self._wait(k)
            if got is None:
                h.flush()
                return
            hear, states, heard_poses = got
            if h.speed:
                delay = t0 + (k - self.start) * sc.dt_s / h.speed - time.perf_counter()
                if delay > 0:
                    h.flush()
                    time.sleep(delay)
            for lid, core in list(h.leaders.items()):
                st = core.state(k)
                if h.publish(lid, st) and batch is not None:
                    batch.hear_leader(st)
            if batch is None or plants is None or x is None:
                for lid, core in h.leaders.items():
                    core.advance()
                    h.stats[lid].ticks += 1
                continue
            for ls in states:
                batch.hear_leader(ls)
            for b in hear:
                batch.hear(b, k)
            for p in heard_poses:
                batch.hear_pose(p)
            u = batch.update(k, x)
            self._failed(plants.apply(u, batch.m))
            # a follower whose next state cannot be read still says how its period went
            x, failing = plants.state()
            pending = batch.trigger(k + 1, x, skip=failing) if k + 1 < K else []
            poses = batch.poses(k + 1, x, skip=failing) if k + 1 < K else []
            for tele in batch.telemetry():
                if h.publish(tele.agent_id, tele):
                    h.stats[tele.agent_id].ticks += 1
            for rec in [*batch.safety_records(), *poses]:
                h.publish(rec.agent_id, rec)
            self._failed(failing)
            for b in pending:
                if b.agent_id not in h.out and h.publish(b.agent_id, b):
                    h.stats[b.agent_id].broadcasts += 1
            for lid, core in h.leaders.items():
                core.advance()
                h.stats[lid].ticks += 1
        h.flush()
        h.say("done")
        _wait_stop(self.inbox)


def _wait_stop(inbox: Inbox) -> None:
    """Until the clock's stop: everyone's last records have then been used, and this
    process's tokens may go."""
    with contextlib.suppress(RuntimeFault):
        while inbox.next_clock(timeout_s=WAIT_S).phase != "stop":
            pass


def host_lockstep(host: Host, plants: dict[str, Plant], start: int) -> None:
    """Run ``host``'s agents (subscribed, joined) from period ``start`` until the run
    ends (the clock's stop). ``plants``: the hosted followers' plants, entered. Blocks."""
    _Lockstep(host, plants, start).run()


class Schedule(Protocol):
    """What the clock publishes as the run goes (the graph schedule's records,
    :class:`agent.runtime._TopologyRecords`): the clock's thread calls :meth:`watch` and
    :meth:`publish_due`; :meth:`due` is evaluated with the inbox's ``cond`` held."""

    def watch(self) -> None: ...

    def due(self) -> bool: ...

    def publish_due(self) -> None: ...


def clock_lockstep(sc: Scenario, inbox: Inbox, send: Callable[[ClockTick], None],
                   live: Callable[[], set[str]], schedule: Schedule | None = None) -> float:
    """The clock's side, once every agent said hello: ``start``; then, once every live
    agent in the run said done, ``stop``; the seconds from the start to the stop. An agent
    back after leaving is in the run once it said join. ``live()`` is the agents still
    alive. Meanwhile ``schedule`` publishes what falls due as the run goes. Blocks."""
    t0 = time.perf_counter()
    send(ClockTick(0, 0, "start"))

    agents = set(sc.follower_ids) | set(sc.leader_ids)
    done = inbox.said.setdefault("done", set())

    def over() -> bool:  # evaluated on every record: the full check only once it may hold
        if len(done) + len(inbox.rejoined) < len(agents) - len(inbox.gone):
            return False
        return all(inbox.acks[a].phase == "done" or a in inbox.rejoined for a in live())

    def woken() -> bool:
        return over() or (schedule is not None and schedule.due())

    while True:
        if schedule is not None:
            schedule.watch()
        inbox.wait(woken, WAIT_S)
        if schedule is not None:
            schedule.publish_due()
        with inbox.cond:
            if over():
                break
    send(ClockTick(sc.ticks, stamp_ns(sc.ticks, sc.dt_s), "stop"))
    return time.perf_counter() - t0

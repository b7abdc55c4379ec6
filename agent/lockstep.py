"""The lockstep protocol: the clock, the leaders and the followers, period by period.

Lockstep protocol (docs/design.md, "Lockstep"), one clock and N agents::

    agent  -> ack/<id>  hello                      subscribed, alive token declared
    clock  -> clock     trigger(0)                 once every expected agent said hello
    agent  -> beacon/leader, then ack trigger(k, seq)
    clock  -> clock     update(k, seqs)            once every live agent acked trigger(k)
    agent  waits for exactly the beacons numbered seqs, advances period k, publishes
           telemetry, checks the trigger of period k+1 and acks it (or acks done)
    clock  -> clock     stop                       once every live agent is done

What an agent uses in period k is fixed by ``seqs`` -- numbers its senders chose
deterministically -- not by the order in which messages arrive, so a lockstep run is
deterministic and equals ``corral sim``. The hellos (both clocks) are
:mod:`agent.runtime`'s; this module runs the protocol from ``trigger(0)`` on.

Each function here is one party's loop, run by its process's one owning loop (the thread
that called :func:`agent.runtime.run_follower`, ``run_leader`` or ``run_clock``) on an
:class:`~agent.inbox.Inbox` the bus callbacks fill; each blocks until the run ends, and
raises :class:`~agent.inbox.RuntimeFault` when a message it waits for never comes.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from agent.core import FollowerCore, LeaderCore
from agent.inbox import WAIT_S, Inbox, RuntimeFault
from agent.plant import Plant, check_input
from agent.scenario import Scenario
from agent.synthesis import Gains
from agent.topology import stamp_ns
from agent.wire import Ack, ClockTick, encode, key

if TYPE_CHECKING:
    from agent.runtime import Publish, RunStats

__all__ = ["JOIN_WAIT_S", "clock_lockstep", "follower_lockstep", "leader_lockstep"]

_log = logging.getLogger("corral.runtime")

#: how long a (re)joining follower waits for beacons that may predate its subscription
JOIN_WAIT_S = 0.2


def follower_lockstep(sc: Scenario, fid: str, gains: Gains, plant: Plant, inbox: Inbox,
                      publish: Publish, stats: RunStats) -> None:
    """Follower ``fid``'s side, from its hello until the clock says stop. Blocks."""
    swarm = sc.swarm
    core: FollowerCore | None = None
    senders = FollowerCore(sc, gains, fid).senders
    leaders = set(sc.leader_ids)

    def trigger(k: int) -> None:
        assert core is not None
        b = core.trigger(k, plant.state())
        if b is not None:
            stats.broadcasts += 1
            publish(key(swarm, "beacon", fid), encode(b))
        publish(key(swarm, "ack", fid), encode(Ack(fid, k, core.seq, "trigger")))

    while True:
        msg = inbox.next_clock()
        if msg.phase == "stop":
            return
        if msg.phase == "trigger":
            core = FollowerCore(sc, gains, fid)
            trigger(msg.tick)
            continue
        if msg.phase != "update":
            continue
        if core is None:  # joining a run in progress: start with the next period
            if msg.tick + 1 < sc.ticks:
                _log.warning("%s: joining at period %d", fid, msg.tick + 1)
                core = FollowerCore(sc, gains, fid, start_tick=msg.tick + 1)
                trigger(msg.tick + 1)
            continue
        k, seqs = msg.tick, dict(msg.seqs)
        for gone in senders - seqs.keys():
            core.forget(gone)
        need = [(s, q) for s, q in seqs.items() if s in senders and s not in leaders
                and q > 0 and core.heard_seq(s) != q]
        lead = [s for s in seqs if s in leaders and s in senders]
        if core.start_tick > 0:
            # (re)joined mid-run: beacons sent before we subscribed will never come; a
            # sender not heard yet is skipped until its next event or heartbeat
            if k == core.start_tick:
                def arrived(first: tuple[tuple[str, int], ...] = tuple(need)) -> bool:
                    return all(q in inbox.beacons.get(s, {}) for s, q in first)

                inbox.wait(arrived, JOIN_WAIT_S)
            with inbox.cond:
                need = [(s, q) for s, q in need
                        if q in inbox.beacons.get(s, {}) or core.heard_seq(s) > 0]

        def ready(k: int = k, need: list[tuple[str, int]] = need, lead: list[str] = lead) -> bool:
            return (all(q in inbox.beacons.get(s, {}) for s, q in need)
                    and all(k in inbox.leaders.get(s, {}) for s in lead))

        if not inbox.wait(ready, WAIT_S):
            raise RuntimeFault(f"{fid}: period {k}: beacons {need} did not arrive in {WAIT_S:g} s")
        with inbox.cond:
            beacons = [inbox.beacons[s][q] for s, q in need]
            states = [inbox.leaders[s][k] for s in lead]
        for b in beacons:
            core.hear(b)
        for ls in states:
            core.hear_leader(ls)
        x = plant.state()
        u, tele = core.update(k, x)
        check_input(fid, u)
        plant.apply(u)
        publish(key(swarm, "telemetry", fid), encode(tele))
        stats.ticks += 1
        if k + 1 < sc.ticks:
            trigger(k + 1)
        else:
            publish(key(swarm, "ack", fid), encode(Ack(fid, k, core.seq, "done")))


def leader_lockstep(sc: Scenario, lid: str, inbox: Inbox, publish: Publish,
                    stats: RunStats) -> None:
    """Leader ``lid``'s side (the exosystem), from its hello until the clock says stop.
    Blocks."""
    swarm = sc.swarm
    core = LeaderCore(sc, lid)
    started = False

    def announce(k: int) -> None:
        publish(key(swarm, "leader", lid), encode(core.state(k)))
        publish(key(swarm, "ack", lid), encode(Ack(lid, k, k + 1, "trigger")))

    while True:
        msg = inbox.next_clock()
        if msg.phase == "stop":
            break
        if msg.phase == "trigger":
            started = True
            announce(msg.tick)
        elif msg.phase == "update" and not started:  # restarted mid-run
            started = True
            if msg.tick + 1 < sc.ticks:
                core = LeaderCore(sc, lid, start_tick=msg.tick + 1)
                announce(msg.tick + 1)
        elif msg.phase == "update":
            core.advance()
            stats.ticks += 1
            if msg.tick + 1 < sc.ticks:
                announce(msg.tick + 1)
            else:
                publish(key(swarm, "ack", lid), encode(Ack(lid, msg.tick, msg.tick + 1, "done")))


def clock_lockstep(sc: Scenario, inbox: Inbox, send: Callable[[ClockTick], None],
                   live: Callable[[], set[str]], speed: float | None) -> float:
    """The clock's side, once every agent said hello: release the periods (no faster than
    ``speed`` times real time, if given), then stop; the seconds from the first release
    to the stop. ``live()`` is the agents still alive. Blocks."""
    t0 = time.perf_counter()
    send(ClockTick(0, 0, "trigger"))
    for k in range(sc.ticks):
        def members(k: int = k) -> set[str]:
            """Whom period k waits for: every live agent; once running, not those whose
            last word is hello (restarted; they join at the next update)."""
            return {a for a in live() if k == 0 or inbox.acks[a].phase != "hello"}

        def acked(k: int = k) -> bool:
            return all(inbox.acks[a].phase != "hello" and inbox.acks[a].tick >= k
                       for a in members())

        if not inbox.wait(acked, WAIT_S):
            late = sorted(a for a in members() if inbox.acks[a].tick < k)
            raise RuntimeFault(f"clock: period {k}: no ack from {', '.join(late)}")
        if speed:
            delay = t0 + k * sc.dt_s / speed - time.perf_counter()
            if delay > 0:
                time.sleep(delay)
        with inbox.cond:
            seqs = dict(sorted((a, inbox.acks[a].seq) for a in members()))
        send(ClockTick(k, stamp_ns(k, sc.dt_s), "update", seqs))
    inbox.wait(lambda: all(inbox.acks[a].phase in ("done", "hello") for a in live()), WAIT_S)
    send(ClockTick(sc.ticks, stamp_ns(sc.ticks, sc.dt_s), "stop"))
    return time.perf_counter() - t0

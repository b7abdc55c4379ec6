"""The realtime clock: every agent runs period k at ``epoch + k dt / speed``.

The clock publishes ``start`` with a wall-clock epoch half a second ahead, and ``stop``
once every live agent said done (docs/design.md, "Realtime"); in between each agent runs
its periods on its own, using whatever it has heard by then (the newest beacon of each
sender, the newest leader state). A follower flying a vehicle (a
:class:`~agent.plant.VehiclePlant`) runs each period on its vehicle's next position
(:class:`VehiclePeriods`), acts on operator commands as they arrive, and holds when
nothing is heard from any neighbour for the vehicle's bus timeout.

Each ``*_realtime`` function is one party's loop, run by its process's one owning loop
(the thread that called :func:`agent.runtime.run_follower`, ``run_leader`` or
``run_clock``) on an :class:`~agent.inbox.Inbox` the bus callbacks fill; each blocks
until the run ends. A period whose work ends after its deadline counts as a deadline
miss.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TYPE_CHECKING

from agent.batch import FollowerBatch, HostPlants
from agent.core import FollowerCore, LeaderCore
from agent.host import Host, RunStats
from agent.inbox import Inbox, Poll, RuntimeFault
from agent.plant import Plant, VehiclePlant, check_input
from agent.scenario import Scenario
from agent.synthesis import Gains
from agent.vehicle import wall_limit_s
from agent.wire import Ack, ClockTick, Record, VehicleEvent, encode, key

if TYPE_CHECKING:
    from agent.runtime import Publish

__all__ = ["DONE_WAIT_S", "VehiclePeriods", "clock_realtime", "follower_realtime",
           "host_realtime", "operator_commands", "sleep_until", "wait_start"]

#: how long the realtime clock waits, beyond the run, for every agent's done (a vehicle
#: follower lands before it says done)
DONE_WAIT_S = 180.0


def sleep_until(t_ns: int) -> None:
    """Sleep until wall time ``t_ns``: one nanosleep (Linux wakes within ~0.1 ms), again
    only if woken early. Spinning would steal the CPU other agents' periods need."""
    while (left := t_ns - time.time_ns()) > 0:
        time.sleep(left / 1e9)


class VehiclePeriods:
    """When a vehicle follower runs its periods: on its vehicle's positions.

    The autopilot streams LOCAL_POSITION_NED at the control rate but at a phase of its
    own, so a period run when it is due would compute its setpoint from a position up
    to a whole period old. Instead each period has a window one period wide, centred
    where positions are expected, and runs on the first position to arrive in it -- at
    the latest when it closes, then on the newest it has (late or lost telemetry). One
    arrives in every window, since they come once a period. Where they arrive relative
    to the due times, ``phase_ns``, is learnt from each one (a quarter of each error), so
    that they sit mid-window, away from the edges where jitter would put two in one
    window and none in the next. The phase is kept within three quarters of a period of
    due, and moved by a whole period past that (a drifting vehicle clock): that once
    skips a position or runs one period on an old one. The deadline moves with the
    phase. A control rate above the telemetry's (the bridge asks for at most 50 Hz) leaves
    windows without a position: those periods run when their window closes, on the
    newest. ``period_ns`` is the wall period (dt / speed); ``clock`` gives wall ns.
    Used by the follower's loop only."""

    def __init__(self, period_ns: int, clock: Callable[[], int] = time.time_ns) -> None:
        self.period_ns, self.clock = period_ns, clock
        self.phase_ns = 0
        #: when the newest position waited for arrived (wall ns; None: none yet)
        self.arrived_ns: int | None = None

    def opens(self, due_ns: int) -> int:
        return due_ns + self.phase_ns - self.period_ns // 2

    def deadline(self, due_ns: int) -> int:
        """The period's work is late if it ends after this."""
        return due_ns + self.phase_ns + self.period_ns

    def wait(self, plant: VehiclePlant, due_ns: int) -> bool:
        """Wait, until the window closes, for the first position to arrive in it; whether
        one did. Blocks (until the window closes at the latest)."""
        opens = self.opens(due_ns)
        arrived = plant.await_fresh(opens, max(0.0, (opens + self.period_ns - self.clock()) / 1e9))
        if arrived is None:
            return False
        self.arrived_ns = arrived
        p = self.period_ns
        error = max(-p // 2, min(p // 2, arrived - due_ns - self.phase_ns))
        self.phase_ns += error // 4
        if abs(self.phase_ns) > 3 * p // 4:
            self.phase_ns -= p if self.phase_ns > 0 else -p
        return True


def operator_commands(fid: str, vehicle: VehiclePlant, inbox: Inbox,
                      emit: Callable[[Record], None]) -> None:
    """Act on operator commands at once (called by the follower's loop at least once a
    control period, also while it waits for the clock)."""
    for cmd in inbox.take_commands():
        reason = f"operator {cmd.action} ({cmd.source})"
        refused: str | None = None
        if cmd.action == "hold":
            vehicle.hold(reason)
        elif cmd.action == "land":
            vehicle.land(reason)
        elif cmd.action == "resume":
            refused = vehicle.resume(reason)
        else:
            vehicle.kill(reason)
        emit(VehicleEvent(fid, time.time_ns(), "command",
                          f"{cmd.action} from {cmd.source} (sent {cmd.stamp_ns} ns)"
                          + (f"; refused: {refused}" if refused else "")))


def wait_start(inbox: Inbox, poll: Poll | None = None) -> ClockTick:
    """The clock's ``start`` (or ``stop``, if the run ended before it began). Blocks;
    ``poll`` runs meanwhile."""
    while True:
        msg = inbox.next_clock(poll=poll)
        if msg.phase in ("start", "stop"):
            return msg


def _wait_stop(inbox: Inbox) -> None:
    while True:
        try:
            if inbox.next_clock(timeout_s=10.0).phase == "stop":
                return
        except RuntimeFault:
            return


def follower_realtime(sc: Scenario, fid: str, gains: Gains, plant: Plant,
                      vehicle: VehiclePlant | None, inbox: Inbox, publish: Publish,
                      stats: RunStats, speed: float, poll: Poll | None = None,
                      emit: Callable[[Record], None] | None = None) -> None:
    """Follower ``fid``'s periods from the clock's start, then done, until the stop.
    ``vehicle`` is ``plant`` if it is a vehicle (engaged at the start, landed before
    done), else None; ``poll`` and ``emit`` are a vehicle's. Blocks."""
    swarm = sc.swarm
    start = wait_start(inbox, poll)
    if start.phase == "stop":
        if vehicle is not None:
            vehicle.finish()
        return
    epoch, period_ns = start.stamp_ns, round(sc.dt_s * 1e9 / speed)
    core = FollowerCore(sc, gains, fid, epoch_ns=epoch)
    if core.guard is not None:  # on the wall clock: the [vehicle]'s setpoints as such
        if vehicle is not None:
            core.guard.fly_vehicle(speed)  # and its poses as old as its measurements
        else:
            core.guard.use_setpoints()
    spec = next(f for f in sc.followers if f.id == fid)
    bus_limit_s = wall_limit_s(spec.vehicle.bus_timeout_s if spec.vehicle else 3.0, speed)
    senders = core.senders
    if vehicle is not None:
        sleep_until(epoch)
        vehicle.engage()
    engaged_at = time.monotonic()
    periods = VehiclePeriods(period_ns)
    for k in range(sc.ticks):
        due = epoch + k * period_ns
        opens = periods.opens(due) if vehicle is not None else due
        if vehicle is not None:  # an operator's command is acted on when it arrives, not next period
            assert emit is not None
            while (left := opens - time.time_ns()) > 0 and inbox.wait(
                    lambda: bool(inbox.commands), left / 1e9):
                operator_commands(fid, vehicle, inbox, emit)
        sleep_until(opens)
        if vehicle is not None:
            periods.wait(vehicle, due)
        if inbox.clock and any(m.phase == "stop" for m in inbox.clock):
            break
        with inbox.cond:
            for gone in list(inbox.left):
                core.forget(gone)
            inbox.left.clear()
            fresh = [max(per.values(), key=lambda b: b.seq) for s, per in inbox.beacons.items()
                     if per and s != fid]
            states = [per_l[max(per_l)] for per_l in inbox.leaders.values() if per_l]
            # the newest of each of period k or before (one sent ahead waits its period)
            poses = [per_p[max(t for t in per_p if t <= k or vehicle is not None)]
                     for s, per_p in inbox.poses.items()
                     if s != fid and any(t <= k or vehicle is not None for t in per_p)]
            heard = max([inbox.last_heard.get(s, 0.0) for s in senders] + [engaged_at])
        if vehicle is not None:
            assert emit is not None
            operator_commands(fid, vehicle, inbox, emit)
            silent = time.monotonic() - heard
            if vehicle.engaged and silent > bus_limit_s:
                reason = f"nothing heard from any neighbour for {silent:.2f} s (bus lost?)"
                emit(VehicleEvent(fid, time.time_ns(), "failsafe", f"{reason}; holding"))
                vehicle.hold(reason)
        for b in fresh:
            if b.seq != core.heard_seq(b.agent_id) and b.tick <= k:
                core.hear(b, k)
        for ls in states:
            if ls.tick <= k:
                core.hear_leader(ls)
        for pose in poses:  # aged by whole periods (agent.guard)
            core.hear_pose(pose)
        x = plant.state()
        if vehicle is not None and core.guard is not None:  # how old x is (the filter's)
            core.guard.measured(periods.arrived_ns)
        mine = core.trigger(k, x)
        if mine is not None:
            stats.broadcasts += 1
            publish(key(swarm, "beacon", fid), encode(mine))
        if (vehicle is not None or k == 0) and (own := core.pose(k, x)) is not None:
            publish(key(swarm, "pose", fid), encode(own))
        u, tele = core.update(k, x, stats.deadline_misses)
        if vehicle is None:
            check_input(fid, u)
            plant.apply(u)
            # a plant that is a model is at x(t_{k+1}) now: its pose of period k + 1 goes
            # out at once, so the others' period k + 1 has it fresh, as in lockstep
            if k + 1 < sc.ticks and (nxt := core.pose(k + 1, plant.state())) is not None:
                publish(key(swarm, "pose", fid), encode(nxt))
        elif vehicle.engaged:
            vehicle.apply(u)  # a vehicle checks u itself: a bad one holds, never sent
        publish(key(swarm, "telemetry", fid), encode(tele))
        if core.safety is not None:
            publish(key(swarm, "safety", fid), encode(core.safety))
        stats.ticks += 1
        if time.time_ns() > (periods.deadline(due) if vehicle is not None else due + period_ns):
            stats.deadline_misses += 1  # the period's work ended after its deadline
    if vehicle is not None:
        vehicle.finish()  # a vehicle lands before the follower says done, so that is recorded
    publish(key(swarm, "ack", fid), encode(Ack(fid, stats.ticks, core.seq, "done", 0,
                                               stats.deadline_misses)))
    _wait_stop(inbox)


def host_realtime(host: Host, plants: dict[str, Plant]) -> None:
    """A host's agents' periods from the clock's start, all from this one loop, then done,
    until the stop: at each period's due time the hosted leaders publish their states,
    the followers hear the newest records that have arrived (older ones propagated to the
    period by the hold model; the newest pose of every follower elsewhere, for the safety
    filter), check their triggers and advance together (the batch).
    Each agent's deadline misses are its own (its telemetry's, or a leader's period's,
    work ended more than a period after it was due). ``plants``: the hosted followers'
    plants, entered; no vehicle (:func:`follower_realtime` flies one). Blocks."""
    sc, inbox = host.sc, host.inbox
    start = wait_start(inbox)
    if start.phase == "stop":
        return
    epoch, period_ns = start.stamp_ns, round(sc.dt_s * 1e9 / (host.speed or 1.0))
    batch = host.batch = (FollowerBatch(sc, host.gains, host.followers, epoch_ns=epoch,
                                        wall_speed=host.speed or 1.0)
                          if host.followers else None)
    hp = host.plants = HostPlants(host.followers, plants, sc.n) if host.followers else None
    host.leaders = {ld: LeaderCore(sc, ld, epoch_ns=epoch) for ld in host.leader_ids}
    stats, misses = host.stats, [0] * len(host.followers)
    for k in range(sc.ticks):
        due = epoch + k * period_ns
        sleep_until(due)
        if inbox.clock and any(m.phase == "stop" for m in inbox.clock):
            break
        for lid, core in list(host.leaders.items()):
            st = core.state(k)
            if host.publish(lid, st) and batch is not None:
                batch.hear_leader(st)
        if batch is None or hp is None:
            for lid, core in host.leaders.items():
                core.advance()
                stats[lid].ticks += 1
                if time.time_ns() > due + period_ns:
                    stats[lid].deadline_misses += 1
            continue
        with inbox.cond:
            for gone in list(inbox.left):
                if gone not in host.ids or gone in host.out:
                    batch.forget(gone)
            inbox.left.clear()
            fresh = [max(per.values(), key=lambda b: b.seq) for per in inbox.beacons.values()
                     if per]
            states = [per_l[max(per_l)] for per_l in inbox.leaders.values() if per_l]
            # every follower elsewhere's newest pose, aged by the wall clock (agent.guard)
            poses = [per_p[max(per_p)] for per_p in inbox.poses.values() if per_p]
        for b in fresh:
            if b.seq != batch.heard_seq(b.agent_id) and b.tick <= k:
                batch.hear(b, k)
        for pose in poses:
            batch.hear_pose(pose)
        for ls in states:
            if ls.tick <= k and ls.tick != batch.leader_tick(ls.agent_id):
                batch.hear_leader(ls)
        x, failed = hp.state()
        for a, exc in failed.items():
            host.leave(a, exc)
        for b in batch.trigger(k, x):
            if host.publish(b.agent_id, b):
                stats[b.agent_id].broadcasts += 1
        u = batch.update(k, x)
        for a, exc in hp.apply(u, batch.m).items():
            host.leave(a, exc)
        for rec in batch.safety_records():
            host.publish(rec.agent_id, rec)
        for tele in batch.telemetry(misses):
            if host.publish(tele.agent_id, tele):
                i = batch.row[tele.agent_id]
                stats[tele.agent_id].ticks += 1
                if time.time_ns() > due + period_ns:
                    misses[i] += 1  # this follower's period ended after its deadline
                stats[tele.agent_id].deadline_misses = misses[i]
        for lid, core in host.leaders.items():
            core.advance()
            stats[lid].ticks += 1
            if time.time_ns() > due + period_ns:
                stats[lid].deadline_misses += 1
    host.say("done")
    _wait_stop(inbox)


def clock_realtime(sc: Scenario, inbox: Inbox, send: Callable[[ClockTick], None],
                   live: Callable[[], set[str]], speed: float | None) -> float:
    """The clock's side, once every agent said hello: publish the start, wait for every
    live agent's done (at most the run's wall time plus :data:`DONE_WAIT_S`), publish the
    stop; the seconds from the start to the stop. Blocks."""
    t0 = time.perf_counter()
    epoch = time.time_ns() + 500_000_000
    send(ClockTick(0, epoch, "start"))
    limit = sc.duration_s / (speed or 1.0) + DONE_WAIT_S
    inbox.wait(lambda: all(inbox.acks[a].phase == "done" for a in live()), limit)
    send(ClockTick(sc.ticks, time.time_ns(), "stop"))
    return time.perf_counter() - t0

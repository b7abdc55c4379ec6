"""Agents and the clock as processes on a bus: what ``corral agent`` and ``corral clock`` run.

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
deterministic and equals ``corral sim``. Realtime: the clock publishes ``start`` with a
wall-clock epoch and every agent runs period k at ``epoch + k dt``, using whatever it has
heard by then.

Bus callbacks only hand records to an :class:`Inbox`; one loop per process owns the
agent's state.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent.bus import Bus
from agent.core import FollowerCore, LeaderCore
from agent.errors import CorralError, PlantError, WireError
from agent.plant import Plant, PlantPort, open_plant
from agent.scenario import Scenario
from agent.synthesis import Gains, synthesise_follower
from agent.topology import stamp_ns
from agent.vehicle import wall_limit_s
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
    encode,
    key,
)

__all__ = ["Inbox", "RunStats", "VehiclePeriods", "run_clock", "run_follower", "run_leader"]

_log = logging.getLogger("corral.runtime")

Publish = Callable[[str, bytes], None]

#: how long an agent waits for the clock or for a beacon before giving up
WAIT_S = 30.0
#: how long a (re)joining follower waits for beacons that may predate its subscription
JOIN_WAIT_S = 0.2
#: how long the realtime clock waits, beyond the run, for every agent's done (a vehicle
#: follower lands before it says done)
DONE_WAIT_S = 180.0


class RuntimeFault(CorralError, RuntimeError):
    """The run cannot go on (clock gone, a beacon never came)."""


@dataclass
class RunStats:
    ticks: int = 0
    broadcasts: int = 0
    deadline_misses: int = 0
    rejected: int = 0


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


Poll = Callable[[], object]


def _join(bus: Bus, swarm: str, inbox: Inbox, agent_id: str, hello_timeout_s: float = 120.0,
          poll: Poll | None = None) -> None:
    """Subscribe to the clock, declare liveliness, and say hello until the clock speaks
    (the clock may start after us, and a hello sent before it subscribed is lost).
    ``poll`` runs between hellos (a vehicle follower's plant check and commands)."""
    bus.subscribe(key(swarm, "clock"), inbox.on_message)
    bus.watch_alive(f"corral/{swarm}/alive/*", inbox.on_alive)
    bus.declare_alive(key(swarm, "alive", agent_id))
    hello = encode(Ack(agent_id, 0, 0, "hello"))
    deadline = time.monotonic() + hello_timeout_s
    while True:
        bus.publish(key(swarm, "ack", agent_id), hello)
        if inbox.wait(lambda: bool(inbox.clock), 0.2):
            return
        if poll is not None:
            poll()
        if time.monotonic() > deadline:
            raise RuntimeFault(f"{agent_id}: no clock appeared in {hello_timeout_s:g} s")


def run_follower(sc: Scenario, fid: str, bus: Bus, plant_uri: str | None = None,
                 clock: str = "lockstep", speed: float = 1.0) -> RunStats:
    """Run follower ``fid`` until the clock says stop. Blocks; owns the plant.

    A plant on the wall clock (a vehicle) is prepared (armed, airborne) before the
    follower says hello, engaged when the run starts, and landed before it says done;
    meanwhile operator commands (``cmd/<fid>``) and the bus watch apply to it."""
    spec = next(f for f in sc.followers if f.id == fid)
    gains = synthesise_follower(spec, sc.S)
    swarm, stats = sc.swarm, RunStats()
    inbox = Inbox(Dims(eta=sc.n, position=len(sc.position)))
    uri = plant_uri or spec.plant

    def emit(rec: Record) -> None:
        bus.publish(key(swarm, rec.kind, fid), encode(rec))

    plant = open_plant(uri, spec, sc.dt_s, PlantPort(fid, speed, emit, inbox.peer_vehicles))
    if plant.wall_clock and clock != "realtime":
        raise PlantError(f"{fid}: plant {uri!r} runs on the wall clock; use --clock realtime")
    # only the agents it may hear in some graph: O(degree) messages per period, not O(N)
    for sender in sorted(FollowerCore(sc, gains, fid).senders):
        kind = "leader" if sender in sc.leader_ids else "beacon"
        bus.subscribe(key(swarm, kind, sender), inbox.on_message)
    if plant.wall_clock:
        bus.subscribe(f"corral/{swarm}/vehicle/*", inbox.on_message)
        bus.subscribe(key(swarm, "cmd", fid), inbox.on_message)
    with plant:
        poll = None
        if plant.wall_clock:
            plant.prepare()

            def poll() -> None:
                plant.state()  # raises once the vehicle's telemetry has gone silent
                _operator_commands(fid, plant, inbox, emit)

        _join(bus, swarm, inbox, fid, poll=poll)
        publish = bus.publish
        if clock == "lockstep":
            _follower_lockstep(sc, fid, gains, plant, inbox, publish, stats)
        else:
            _follower_realtime(sc, fid, gains, plant, inbox, publish, stats, speed, poll, emit)
    stats.rejected = inbox.rejected
    return stats


def _operator_commands(fid: str, plant: Plant, inbox: Inbox, emit: Callable[[Record], None]) -> None:
    """Act on operator commands at once (called at least once a control period)."""
    for cmd in inbox.take_commands():
        emit(VehicleEvent(fid, time.time_ns(), "command",
                          f"{cmd.action} from {cmd.source} (sent {cmd.stamp_ns} ns)"))
        reason = f"operator {cmd.action} ({cmd.source})"
        if cmd.action == "hold":
            plant.hold(reason)
        elif cmd.action == "land":
            plant.land(reason)
        else:
            plant.kill(reason)


def _follower_lockstep(sc: Scenario, fid: str, gains: Gains, plant: Plant, inbox: Inbox,
                       publish: Publish, stats: RunStats) -> None:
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
        _check_input(fid, u)
        plant.apply(u)
        publish(key(swarm, "telemetry", fid), encode(tele))
        stats.ticks += 1
        if k + 1 < sc.ticks:
            trigger(k + 1)
        else:
            publish(key(swarm, "ack", fid), encode(Ack(fid, k, core.seq, "done")))


def _check_input(fid: str, u: NDArray[np.float64]) -> None:
    if not np.all(np.isfinite(u)):
        raise PlantError(f"{fid}: controller output is not finite ({u.tolist()}); not applied")


def _wait_start(inbox: Inbox, poll: Poll | None = None) -> ClockTick:
    while True:
        msg = inbox.next_clock(poll=poll)
        if msg.phase in ("start", "stop"):
            return msg


def _sleep_until(t_ns: int) -> None:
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
    newest. ``period_ns`` is the wall period (dt / speed); ``clock`` gives wall ns."""

    def __init__(self, period_ns: int, clock: Callable[[], int] = time.time_ns) -> None:
        self.period_ns, self.clock = period_ns, clock
        self.phase_ns = 0

    def opens(self, due_ns: int) -> int:
        return due_ns + self.phase_ns - self.period_ns // 2

    def deadline(self, due_ns: int) -> int:
        """The period's work is late if it ends after this."""
        return due_ns + self.phase_ns + self.period_ns

    def wait(self, plant: Plant, due_ns: int) -> bool:
        """Wait, until the window closes, for the first position to arrive in it; whether
        one did."""
        opens = self.opens(due_ns)
        arrived = plant.await_fresh(opens, max(0.0, (opens + self.period_ns - self.clock()) / 1e9))
        if arrived is None:
            return False
        p = self.period_ns
        error = max(-p // 2, min(p // 2, arrived - due_ns - self.phase_ns))
        self.phase_ns += error // 4
        if abs(self.phase_ns) > 3 * p // 4:
            self.phase_ns -= p if self.phase_ns > 0 else -p
        return True


def _follower_realtime(sc: Scenario, fid: str, gains: Gains, plant: Plant, inbox: Inbox,
                       publish: Publish, stats: RunStats, speed: float,
                       poll: Poll | None = None,
                       emit: Callable[[Record], None] | None = None) -> None:
    swarm = sc.swarm
    start = _wait_start(inbox, poll)
    if start.phase == "stop":
        plant.finish()
        return
    epoch, period_ns = start.stamp_ns, round(sc.dt_s * 1e9 / speed)
    core = FollowerCore(sc, gains, fid, epoch_ns=epoch)
    vehicle = plant.wall_clock
    spec = next(f for f in sc.followers if f.id == fid)
    bus_limit_s = wall_limit_s(spec.vehicle.bus_timeout_s if spec.vehicle else 3.0, speed)
    senders = core.senders
    if vehicle:
        _sleep_until(epoch)
        plant.engage()
    engaged_at = time.monotonic()
    periods = VehiclePeriods(period_ns)
    for k in range(sc.ticks):
        due = epoch + k * period_ns
        opens = periods.opens(due) if vehicle else due
        if vehicle:  # an operator's command is acted on when it arrives, not next period
            assert emit is not None
            while (left := opens - time.time_ns()) > 0 and inbox.wait(
                    lambda: bool(inbox.commands), left / 1e9):
                _operator_commands(fid, plant, inbox, emit)
        _sleep_until(opens)
        if vehicle:
            periods.wait(plant, due)
        if inbox.clock and any(m.phase == "stop" for m in inbox.clock):
            break
        with inbox.cond:
            for gone in list(inbox.left):
                core.forget(gone)
            inbox.left.clear()
            fresh = [max(per.values(), key=lambda b: b.seq) for s, per in inbox.beacons.items()
                     if per and s != fid]
            states = [per_l[max(per_l)] for per_l in inbox.leaders.values() if per_l]
            heard = max([inbox.last_heard.get(s, 0.0) for s in senders] + [engaged_at])
        if vehicle:
            assert emit is not None
            _operator_commands(fid, plant, inbox, emit)
            silent = time.monotonic() - heard
            if plant.engaged and silent > bus_limit_s:
                reason = f"nothing heard from any neighbour for {silent:.2f} s (bus lost?)"
                emit(VehicleEvent(fid, time.time_ns(), "failsafe", f"{reason}; holding"))
                plant.hold(reason)
        for b in fresh:
            if b.seq != core.heard_seq(b.agent_id) and b.tick <= k:
                core.hear(b, k)
        for ls in states:
            if ls.tick <= k:
                core.hear_leader(ls)
        x = plant.state()
        mine = core.trigger(k, x)
        if mine is not None:
            stats.broadcasts += 1
            publish(key(swarm, "beacon", fid), encode(mine))
        u, tele = core.update(k, x, stats.deadline_misses)
        if not vehicle:
            _check_input(fid, u)
        if plant.engaged:
            plant.apply(u)  # a vehicle plant checks u itself: a bad one holds, never sent
        publish(key(swarm, "telemetry", fid), encode(tele))
        stats.ticks += 1
        if time.time_ns() > (periods.deadline(due) if vehicle else due + period_ns):
            stats.deadline_misses += 1  # the period's work ended after its deadline
    plant.finish()  # a vehicle lands before the follower says done, so that is recorded
    publish(key(swarm, "ack", fid), encode(Ack(fid, stats.ticks, core.seq, "done", 0,
                                               stats.deadline_misses)))
    _wait_stop(inbox)


def _wait_stop(inbox: Inbox) -> None:
    while True:
        try:
            if inbox.next_clock(timeout_s=10.0).phase == "stop":
                return
        except RuntimeFault:
            return


def run_leader(sc: Scenario, lid: str, bus: Bus, clock: str = "lockstep",
               speed: float = 1.0) -> RunStats:
    """Run leader ``lid`` (the exosystem) until the clock says stop. Blocks."""
    swarm, stats = sc.swarm, RunStats()
    inbox = Inbox()
    _join(bus, swarm, inbox, lid)
    publish = bus.publish
    if clock == "lockstep":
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
        stats.rejected = inbox.rejected
        return stats
    start = _wait_start(inbox)
    if start.phase == "stop":
        return stats
    core = LeaderCore(sc, lid, epoch_ns=start.stamp_ns)
    period_ns = round(sc.dt_s * 1e9 / speed)
    for k in range(sc.ticks):
        due = start.stamp_ns + k * period_ns
        _sleep_until(due)
        publish(key(swarm, "leader", lid), encode(core.state(k)))
        core.advance()
        stats.ticks += 1
        if time.time_ns() > due + period_ns:
            stats.deadline_misses += 1
    publish(key(swarm, "ack", lid), encode(Ack(lid, stats.ticks, stats.ticks, "done", 0,
                                               stats.deadline_misses)))
    _wait_stop(inbox)
    stats.rejected = inbox.rejected
    return stats


def run_clock(sc: Scenario, bus: Bus, clock: str = "lockstep", expect: tuple[str, ...] = (),
              speed: float | None = None, on_tick: Callable[[ClockTick], None] | None = None,
              hello_timeout_s: float = 120.0) -> tuple[int, int, float]:
    """Drive a swarm: wait for every agent (and ``expect``, e.g. the recorder) to say
    hello, then release periods (lockstep) or publish the start (realtime); return the
    number of periods run, of payloads rejected, and the seconds from the first release
    (or the start) to the stop. An agent whose liveliness goes is no longer waited for."""
    swarm = sc.swarm
    agents = set(sc.follower_ids) | set(sc.leader_ids)
    inbox = Inbox()
    bus.subscribe(f"corral/{swarm}/ack/*", inbox.on_message)
    bus.watch_alive(f"corral/{swarm}/alive/*", inbox.on_alive)
    bus.declare_alive(key(swarm, "alive", "clock"))
    everyone = agents | set(expect)
    if not inbox.wait(lambda: everyone <= {a for a, r in inbox.acks.items() if r.phase == "hello"},
                      hello_timeout_s):
        missing = sorted(everyone - set(inbox.acks))
        raise RuntimeFault(f"clock: no hello from {', '.join(missing)} in {hello_timeout_s:g} s")
    chan = key(swarm, "clock")

    def send(msg: ClockTick) -> None:
        bus.publish(chan, encode(msg))
        if on_tick is not None:
            on_tick(msg)

    def live() -> set[str]:
        with inbox.cond:
            return agents - inbox.gone

    if clock == "realtime":
        t0 = time.perf_counter()
        epoch = time.time_ns() + 500_000_000
        send(ClockTick(0, epoch, "start"))
        limit = sc.duration_s / (speed or 1.0) + DONE_WAIT_S
        inbox.wait(lambda: all(inbox.acks[a].phase == "done" for a in live()), limit)
        send(ClockTick(sc.ticks, time.time_ns(), "stop"))
        return sc.ticks, inbox.rejected, time.perf_counter() - t0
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
            seqs = tuple(sorted((a, inbox.acks[a].seq) for a in members()))
        send(ClockTick(k, stamp_ns(k, sc.dt_s), "update", seqs))
    inbox.wait(lambda: all(inbox.acks[a].phase in ("done", "hello") for a in live()), WAIT_S)
    send(ClockTick(sc.ticks, stamp_ns(sc.ticks, sc.dt_s), "stop"))
    return sc.ticks, inbox.rejected, time.perf_counter() - t0

"""Agents and the clock as processes on a bus: what ``corral agent`` and ``corral clock`` run.

:func:`run_host` runs one process's agents -- one, as on a companion computer, or many
(an agent host, :mod:`agent.host`) -- and :func:`run_clock` the clock. Each is called on
one thread and blocks until the run ends; that thread is the one loop that owns the
agents' state (their cores, their plants). Bus callbacks only hand records to an
:class:`~agent.inbox.Inbox`. Each starts the same way -- a host subscribes, declares its
agents' liveliness and says their hellos until the clock speaks; the clock waits for
every hello -- and then runs a clock's protocol: :mod:`agent.lockstep` (deterministic,
equals ``corral sim``) or :mod:`agent.realtime` (on the wall clock, and what a vehicle
needs). A follower flying a vehicle runs alone (:func:`run_follower`).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Mapping, Sequence

from agent.bus import Bus, Subscription
from agent.core import FollowerCore
from agent.errors import CorralError, PlantError
from agent.host import Host, RunStats
from agent.inbox import Inbox, Poll, RuntimeFault
from agent.lockstep import clock_lockstep, host_lockstep
from agent.plant import PlantPort, open_plant, vehicle_of
from agent.realtime import clock_realtime, follower_realtime, host_realtime, operator_commands
from agent.scenario import Scenario
from agent.synthesis import synthesise_follower
from agent.topology import graph_switches, stamp_ns
from agent.wire import Ack, ClockTick, Dims, Record, TopologyEvent, encode, key

__all__ = ["Publish", "RunStats", "run_clock", "run_follower", "run_host", "run_leader"]

#: how a loop publishes: ``publish(key, payload)`` (the bus's, thread-safe)
Publish = Callable[[str, bytes], None]


def run_host(sc: Scenario, ids: Sequence[str], bus: Bus, plants: Mapping[str, str] | None = None,
             clock: str = "lockstep", speed: float | None = None,
             stop_on_leave: bool = False) -> dict[str, RunStats]:
    """Run agents ``ids`` of ``sc`` in this process until the clock says stop; each
    agent's counts. Blocks; owns their plants. ``plants``: a URI per follower (default:
    the scenario's). A follower flying a vehicle must be the only one (it runs
    :func:`run_follower`); raises :class:`~agent.errors.CorralError` otherwise."""
    host = Host(sc, ids, bus, plants, clock, speed, stop_on_leave)
    opened = host.open_plants()
    vehicles = [f for f, p in opened.items() if p.wall_clock]
    if vehicles:
        if len(ids) > 1:
            raise CorralError(f"{', '.join(vehicles)}: a follower flying a vehicle runs in a "
                              f"process of its own (its periods lock onto its vehicle's "
                              f"telemetry); host it alone")
        f = vehicles[0]
        return {f: run_follower(sc, f, bus, host.uris[f], clock, speed or 1.0)}
    host.subscribe()
    with contextlib.ExitStack() as stack:
        entered = {f: stack.enter_context(p) for f, p in opened.items()}
        start = host.join()
        if start is not None and clock == "lockstep":
            host_lockstep(host, dict(entered), start)
        elif start is not None:
            host_realtime(host, dict(entered))
    with host.inbox.cond:
        rejected = dict(host.inbox.rejected_on)
    for a in ids:
        host.stats[a].rejected = sum(rejected.get(k, 0) for k in host.keys_of(a))
    return host.stats


def _join(bus: Bus, swarm: str, inbox: Inbox, agent_id: str, hello_timeout_s: float = 120.0,
          poll: Poll | None = None, alive: bool = False) -> None:
    """Subscribe to the clock, declare liveliness (unless ``alive``: already declared),
    and say hello until the clock speaks (the clock may start after us, and a hello sent
    before it subscribed is lost). ``poll`` runs between hellos (a vehicle follower's plant
    check and commands)."""
    bus.subscribe(key(swarm, "clock"), inbox.subscriber(key(swarm, "clock")))
    bus.watch_alive(f"corral/{swarm}/alive/*", inbox.on_alive)
    if not alive:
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
    """Run follower ``fid`` alone until the clock says stop. Blocks; owns the plant.

    A plant on the wall clock (a vehicle) is prepared (armed, airborne) before the
    follower says hello, engaged when the run starts, and landed before it says done;
    meanwhile operator commands (``cmd/<fid>``) and the bus watch apply to it. Such a
    follower declares its liveliness before it connects to its vehicle: if it cannot
    start (no HEARTBEAT, the wrong sysid, a refusal), its liveliness goes with it and the
    clock does not wait for its hello. Any other plant runs as a host of one
    (:func:`run_host`)."""
    spec = next(f for f in sc.followers if f.id == fid)
    uri = plant_uri or spec.plant
    inbox = Inbox(Dims(eta=sc.n, position=len(sc.position)))

    def emit(rec: Record) -> None:
        bus.publish(key(sc.swarm, rec.kind, fid), encode(rec))

    plant = open_plant(uri, spec, sc.dt_s, PlantPort(fid, speed, emit, inbox.peer_vehicles))
    vehicle = vehicle_of(plant)
    if vehicle is None:
        return run_host(sc, [fid], bus, {fid: uri}, clock, speed)[fid]
    if clock != "realtime":
        raise PlantError(f"{fid}: plant {uri!r} runs on the wall clock; use --clock realtime")
    gains = synthesise_follower(spec, sc.S)
    stats = RunStats()
    swarm = sc.swarm
    # only the agents it may hear in some graph: O(degree) messages per period, not O(N)
    for sender in sorted(FollowerCore(sc, gains, fid).senders):
        kind = "leader" if sender in sc.leader_ids else "beacon"
        k = key(swarm, kind, sender)
        bus.subscribe(k, inbox.subscriber(k))
    for k in (f"corral/{swarm}/vehicle/*", key(swarm, "cmd", fid),
              *([f"corral/{swarm}/pose/*"] if sc.safety.enabled else [])):  # the filter's
        bus.subscribe(k, inbox.subscriber(k))
    bus.declare_alive(key(swarm, "alive", fid))
    with plant:
        vehicle.prepare()

        def poll() -> None:
            assert vehicle is not None
            vehicle.state()  # raises once the vehicle's telemetry has gone silent
            operator_commands(fid, vehicle, inbox, emit)

        _join(bus, swarm, inbox, fid, poll=poll, alive=True)
        follower_realtime(sc, fid, gains, plant, vehicle, inbox, bus.publish, stats, speed,
                          poll, emit)
    stats.rejected = inbox.rejected
    return stats


def run_leader(sc: Scenario, lid: str, bus: Bus, clock: str = "lockstep",
               speed: float | None = None) -> RunStats:
    """Run leader ``lid`` (the exosystem) alone until the clock says stop. Blocks."""
    return run_host(sc, [lid], bus, None, clock, speed)[lid]


class _TopologyRecords:
    """The graph schedule as ``TopologyEvent`` records, from the clock, which knows it:
    the records the engine writes, so that a swarm's session has them too, each stamped
    with its period's start. Realtime: each at its period's start on the wall clock, from
    a thread started with the start and stopped with the stop. Lockstep (the clock sees no
    period go by: agents advance on each other's records): the first with the start, each
    next one once the run reached its period -- once the telemetry of the period before
    came from a follower the clock watches (one: the first alive, the next once it left),
    so that the records come in their place among the others (a recorder writes in
    arrival order; a replay paces by it). A range topology is one graph by name."""

    def __init__(self, sc: Scenario, bus: Bus, clock: str, speed: float | None,
                 inbox: Inbox, live: Callable[[], set[str]]) -> None:
        self.sc, self.bus, self.clock = sc, bus, clock
        self.inbox, self.live = inbox, live
        self.switches = dict(graph_switches(sc))
        self.period_ns = round(sc.dt_s * 1e9 / (speed or 1.0))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._pending = sorted(self.switches)  # lockstep: not published yet
        self._watched: str | None = None
        self._sub: Subscription | None = None

    def _publish(self, k: int, epoch_ns: int) -> None:
        ts = epoch_ns + stamp_ns(k, self.sc.dt_s)
        self.bus.publish(key(self.sc.swarm, "topology"),
                         encode(TopologyEvent(k, ts, self.switches[k])))

    def _on_wall_clock(self, epoch_ns: int) -> None:
        for k in sorted(self.switches):
            wait_s = (epoch_ns + k * self.period_ns - time.time_ns()) / 1e9
            if wait_s > 0 and self._stop.wait(wait_s):
                return
            self._publish(k, epoch_ns)

    def before(self, msg: ClockTick) -> None:
        """Called with every clock message, before it is sent."""
        if msg.phase == "start" and self.clock == "lockstep":
            self._pending = [k for k in self._pending if k > 0]
            if 0 in self.switches:
                self._publish(0, 0)
        elif msg.phase == "start":
            self._thread = threading.Thread(target=self._on_wall_clock, args=(msg.stamp_ns,),
                                            name="clock-topology", daemon=True)
            self._thread.start()
        elif msg.phase == "stop":
            self.close()

    # lockstep (agent.lockstep.Schedule), on the clock's thread

    def watch(self) -> None:
        """Watch the first follower alive, if the one watched left (or none is yet)."""
        if not self._pending or (self._watched is not None and self._watched in self.live()):
            return
        if self._sub is not None:
            self._sub.close()
            self._sub = None
        alive = self.live()
        self._watched = next((f for f in self.sc.follower_ids if f in alive), None)
        if self._watched is not None:
            k = key(self.sc.swarm, "telemetry", self._watched)
            self._sub = self.bus.subscribe(k, self.inbox.subscriber(k))

    def _reached(self) -> int:
        """The period the watched follower's telemetry says the run reached; ``cond`` held."""
        w = self._watched
        return -1 if w is None else self.inbox.progress.get(w, -2) + 1

    def due(self) -> bool:
        return bool(self._pending) and (self._reached() >= self._pending[0]
                                        or self._watched in self.inbox.gone)

    def publish_due(self) -> None:
        with self.inbox.cond:
            reached = self._reached()
            if self._watched is not None:
                self.inbox.prune(self._watched, ticks_below=reached)
        while self._pending and self._pending[0] <= reached:
            self._publish(self._pending.pop(0), 0)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        if self._sub is not None:
            self._sub.close()
            self._sub = None


def run_clock(sc: Scenario, bus: Bus, clock: str = "lockstep", expect: tuple[str, ...] = (),
              speed: float | None = None, on_tick: Callable[[ClockTick], None] | None = None,
              hello_timeout_s: float = 120.0) -> tuple[int, int, float]:
    """Drive a swarm: wait for every agent (and ``expect``, e.g. the recorder) to say
    hello, then publish the start, and the graph schedule's records as the run reaches
    them (:class:`_TopologyRecords`); the stop once the run is over. Returns the number of periods, of payloads rejected, and the
    seconds from the start to the stop. An agent whose liveliness goes, or whose process
    ``corral swarm`` saw exit (an ``exit`` event), is no longer waited for -- its hello
    either: a follower that cannot start does not hold the start back. Blocks;
    ``on_tick`` is called on this thread with every clock message sent."""
    swarm = sc.swarm
    agents = set(sc.follower_ids) | set(sc.leader_ids)
    inbox = Inbox()
    acks = f"corral/{swarm}/ack/*"
    bus.subscribe(acks, inbox.subscriber(acks))
    bus.subscribe(f"corral/{swarm}/event/*", inbox.on_exit)
    bus.watch_alive(f"corral/{swarm}/alive/*", inbox.on_alive)
    bus.declare_alive(key(swarm, "alive", "clock"))
    everyone = agents | set(expect)
    hello = inbox.said.setdefault("hello", set())

    def all_said_hello() -> bool:  # evaluated on every record: the full check only once due
        return (len(hello) + len(inbox.gone) >= len(everyone)
                and everyone - inbox.gone <= hello)

    if not inbox.wait(all_said_hello, hello_timeout_s):
        missing = sorted(everyone - inbox.gone - set(inbox.acks))
        raise RuntimeFault(f"clock: no hello from {', '.join(missing)} in {hello_timeout_s:g} s")
    if agents <= inbox.gone:
        raise RuntimeFault("clock: every agent left before the run")
    chan = key(swarm, "clock")

    def send(msg: ClockTick) -> None:
        topology.before(msg)
        bus.publish(chan, encode(msg))
        if on_tick is not None:
            on_tick(msg)

    def live() -> set[str]:
        with inbox.cond:
            return agents - inbox.gone

    topology = _TopologyRecords(sc, bus, clock, speed, inbox, live)

    try:
        if clock == "realtime":
            run_s = clock_realtime(sc, inbox, send, live, speed)
        else:
            run_s = clock_lockstep(sc, inbox, send, live, topology)
    finally:
        topology.close()
    return sc.ticks, inbox.rejected, run_s

"""Agents and the clock as processes on a bus: what ``corral agent`` and ``corral clock`` run.

:func:`run_follower`, :func:`run_leader` and :func:`run_clock` each own their process's
run: called on one thread, they block until the run ends, and that thread is the one
loop that owns the agent's state (its core, its plant). Bus callbacks only hand records
to an :class:`~agent.inbox.Inbox`. Each starts the same way -- an agent subscribes,
declares its liveliness and says hello until the clock speaks; the clock waits for every
hello -- and then runs a clock's protocol: :mod:`agent.lockstep` (period by period,
deterministic, equals ``corral sim``) or :mod:`agent.realtime` (on the wall clock, and
what a vehicle needs).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

from agent.bus import Bus
from agent.core import FollowerCore
from agent.errors import PlantError
from agent.inbox import Inbox, Poll, RuntimeFault
from agent.lockstep import clock_lockstep, follower_lockstep, leader_lockstep
from agent.plant import PlantPort, open_plant, vehicle_of
from agent.realtime import clock_realtime, follower_realtime, leader_realtime, operator_commands
from agent.scenario import Scenario
from agent.synthesis import synthesise_follower
from agent.topology import graph_switches, stamp_ns
from agent.wire import Ack, ClockTick, Dims, Record, TopologyEvent, encode, key

__all__ = ["Publish", "RunStats", "run_clock", "run_follower", "run_leader"]

#: how a loop publishes: ``publish(key, payload)`` (the bus's, thread-safe)
Publish = Callable[[str, bytes], None]


@dataclass
class RunStats:
    """What an agent's run counts (its loop's; read once the run is over)."""

    ticks: int = 0
    broadcasts: int = 0
    deadline_misses: int = 0
    rejected: int = 0


def _join(bus: Bus, swarm: str, inbox: Inbox, agent_id: str, hello_timeout_s: float = 120.0,
          poll: Poll | None = None, alive: bool = False) -> None:
    """Subscribe to the clock, declare liveliness (unless ``alive``: already declared),
    and say hello until the clock speaks (the clock may start after us, and a hello sent
    before it subscribed is lost). ``poll`` runs between hellos (a vehicle follower's plant
    check and commands)."""
    bus.subscribe(key(swarm, "clock"), inbox.on_message)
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
    """Run follower ``fid`` until the clock says stop. Blocks; owns the plant.

    A plant on the wall clock (a vehicle) is prepared (armed, airborne) before the
    follower says hello, engaged when the run starts, and landed before it says done;
    meanwhile operator commands (``cmd/<fid>``) and the bus watch apply to it. Such a
    follower declares its liveliness before it connects to its vehicle: if it cannot
    start (no HEARTBEAT, the wrong sysid, a refusal), its liveliness goes with it and the
    clock does not wait for its hello."""
    spec = next(f for f in sc.followers if f.id == fid)
    gains = synthesise_follower(spec, sc.S)
    swarm, stats = sc.swarm, RunStats()
    inbox = Inbox(Dims(eta=sc.n, position=len(sc.position)))
    uri = plant_uri or spec.plant

    def emit(rec: Record) -> None:
        bus.publish(key(swarm, rec.kind, fid), encode(rec))

    plant = open_plant(uri, spec, sc.dt_s, PlantPort(fid, speed, emit, inbox.peer_vehicles))
    vehicle = vehicle_of(plant)
    if vehicle is not None and clock != "realtime":
        raise PlantError(f"{fid}: plant {uri!r} runs on the wall clock; use --clock realtime")
    # only the agents it may hear in some graph: O(degree) messages per period, not O(N)
    for sender in sorted(FollowerCore(sc, gains, fid).senders):
        kind = "leader" if sender in sc.leader_ids else "beacon"
        bus.subscribe(key(swarm, kind, sender), inbox.on_message)
    if vehicle is not None:
        bus.subscribe(f"corral/{swarm}/vehicle/*", inbox.on_message)
        bus.subscribe(key(swarm, "cmd", fid), inbox.on_message)
    if vehicle is not None:
        bus.declare_alive(key(swarm, "alive", fid))
    with plant:
        poll = None
        if vehicle is not None:
            vehicle.prepare()

            def poll() -> None:
                assert vehicle is not None
                vehicle.state()  # raises once the vehicle's telemetry has gone silent
                operator_commands(fid, vehicle, inbox, emit)

        _join(bus, swarm, inbox, fid, poll=poll, alive=vehicle is not None)
        publish = bus.publish
        if clock == "lockstep":
            follower_lockstep(sc, fid, gains, plant, inbox, publish, stats)
        else:
            follower_realtime(sc, fid, gains, plant, vehicle, inbox, publish, stats, speed,
                              poll, emit)
    stats.rejected = inbox.rejected
    return stats


def run_leader(sc: Scenario, lid: str, bus: Bus, clock: str = "lockstep",
               speed: float = 1.0) -> RunStats:
    """Run leader ``lid`` (the exosystem) until the clock says stop. Blocks."""
    stats = RunStats()
    inbox = Inbox()
    _join(bus, sc.swarm, inbox, lid)
    if clock == "lockstep":
        leader_lockstep(sc, lid, inbox, bus.publish, stats)
    else:
        leader_realtime(sc, lid, inbox, bus.publish, stats, speed)
    stats.rejected = inbox.rejected
    return stats


class _TopologyRecords:
    """The graph schedule as ``TopologyEvent`` records, from the clock, which knows it:
    the records the engine writes, so that a swarm's session has them too. Lockstep:
    each one just before the clock releases its period (trigger(0) or update(k));
    realtime: each at its period's start on the wall clock, from a thread started with
    the start and stopped with the stop. A range topology is one graph by name."""

    def __init__(self, sc: Scenario, bus: Bus, speed: float | None) -> None:
        self.sc, self.bus = sc, bus
        self.switches = dict(graph_switches(sc))
        self.period_ns = round(sc.dt_s * 1e9 / (speed or 1.0))
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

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
        if msg.phase == "trigger" or (msg.phase == "update" and msg.tick > 0):
            if msg.tick in self.switches:
                self._publish(msg.tick, 0)
        elif msg.phase == "start":
            self._thread = threading.Thread(target=self._on_wall_clock, args=(msg.stamp_ns,),
                                            name="clock-topology", daemon=True)
            self._thread.start()
        elif msg.phase == "stop":
            self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()


def run_clock(sc: Scenario, bus: Bus, clock: str = "lockstep", expect: tuple[str, ...] = (),
              speed: float | None = None, on_tick: Callable[[ClockTick], None] | None = None,
              hello_timeout_s: float = 120.0) -> tuple[int, int, float]:
    """Drive a swarm: wait for every agent (and ``expect``, e.g. the recorder) to say
    hello, then release periods (lockstep) or publish the start (realtime); return the
    number of periods run, of payloads rejected, and the seconds from the first release
    (or the start) to the stop. An agent whose liveliness goes, or whose process
    ``corral swarm`` saw exit (an ``exit`` event), is no longer waited for -- its hello
    either: a follower that cannot start does not hold the start back. Blocks;
    ``on_tick`` is called on this thread with every clock message sent."""
    swarm = sc.swarm
    agents = set(sc.follower_ids) | set(sc.leader_ids)
    inbox = Inbox()
    bus.subscribe(f"corral/{swarm}/ack/*", inbox.on_message)
    bus.subscribe(f"corral/{swarm}/event/*", inbox.on_exit)
    bus.watch_alive(f"corral/{swarm}/alive/*", inbox.on_alive)
    bus.declare_alive(key(swarm, "alive", "clock"))
    everyone = agents | set(expect)

    def all_said_hello() -> bool:
        return everyone - inbox.gone <= {a for a, r in inbox.acks.items() if r.phase == "hello"}

    if not inbox.wait(all_said_hello, hello_timeout_s):
        missing = sorted(everyone - inbox.gone - set(inbox.acks))
        raise RuntimeFault(f"clock: no hello from {', '.join(missing)} in {hello_timeout_s:g} s")
    if agents <= inbox.gone:
        raise RuntimeFault("clock: every agent left before the run")
    chan = key(swarm, "clock")
    topology = _TopologyRecords(sc, bus, speed)

    def send(msg: ClockTick) -> None:
        topology.before(msg)
        bus.publish(chan, encode(msg))
        if on_tick is not None:
            on_tick(msg)

    def live() -> set[str]:
        with inbox.cond:
            return agents - inbox.gone

    try:
        if clock == "realtime":
            run_s = clock_realtime(sc, inbox, send, live, speed)
        else:
            run_s = clock_lockstep(sc, inbox, send, live, speed)
    finally:
        topology.close()
    return sc.ticks, inbox.rejected, run_s

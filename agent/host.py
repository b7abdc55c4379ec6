"""An agent host: one OS process running several agents on one bus, each as itself.

``corral agent SCENARIO --id F1 --id F2 ...`` runs one :class:`Host`. Each hosted agent
keeps its own identity on the bus: it publishes under its own keys
(``beacon/<id>``, ``leader/<id>``, ``telemetry/<id>``, ``ack/<id>``), holds its own
liveliness token ``alive/<id>``, says its own hello, join and done, and has its own core
(a row of the host's :class:`~agent.batch.FollowerBatch`, or a
:class:`~agent.core.LeaderCore`) and its own plant. What travels on Zenoh is the same as
with one process per agent, so a subscriber or recorder elsewhere cannot tell the
difference. The host differs only inside: its agents' periods run together from one loop
(the followers' cores vectorised), their records go out back to back (Zenoh batches what
queues up; in lockstep, several periods' records together: :meth:`Host.hold`), and a
record between two of its agents is handed over in-process -- still published for
everyone else, but not received back. It subscribes once per key to what its agents need
from agents elsewhere (:meth:`Host.subscribe`).

An exception in one hosted agent (its plant fails, its input is not finite) takes only
that agent out (:meth:`Host.leave`): its token goes, as when a process is killed, the
host's other agents forget it, and the host carries on. Killing the host is all of its
agents leaving.

:mod:`agent.lockstep` and :mod:`agent.realtime` run a host's periods; :mod:`agent.runtime`
starts them. Not thread-safe: the thread that runs the host owns it.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

from agent.batch import FollowerBatch, HostPlants
from agent.bus import Bus, Token
from agent.core import LeaderCore
from agent.errors import CorralError
from agent.inbox import Inbox, RuntimeFault
from agent.plant import Plant, PlantPort, open_plant
from agent.scenario import Scenario
from agent.synthesis import Gains, synthesise_follower
from agent.topology import graphs_in_use
from agent.wire import Ack, AckPhase, Dims, Record, encode, key

__all__ = ["JOIN_WAIT_S", "LOOKAHEAD", "AgentFailed", "Host", "RunStats", "check_agent_ids",
           "receivers_of", "senders_of"]

_log = logging.getLogger("corral.runtime")

#: how long a host that finds a run in progress watches it before it picks its period
JOIN_WAIT_S = 0.2
#: how many periods an agent may run ahead of the followers that hear it (lockstep's
#: window, agent.lockstep): about the most records of one sender an inbox holds
LOOKAHEAD = 8


class AgentFailed(CorralError):
    """A hosted agent was taken out, and its host was asked to stop then
    (``stop_on_leave``: ``corral agent --on-agent-exit stop``)."""


def check_agent_ids(sc: Scenario, ids: Sequence[str]) -> None:
    """Raise :class:`CorralError` unless every id in ``ids`` names an agent of ``sc``, once."""
    agents = set(sc.follower_ids) | set(sc.leader_ids)
    for a in ids:
        if a not in agents:
            raise CorralError(f"--id {a}: not an agent of {sc.source} (followers "
                              f"{', '.join(sc.follower_ids)}; leaders "
                              f"{', '.join(sc.leader_ids)})")
    twice = sorted({a for a in ids if list(ids).count(a) > 1})
    if twice:
        raise CorralError(f"--id {twice[0]}: given twice")

@dataclass
class RunStats:
    """What an agent's run counts (its loop's; read once the run is over)."""

    ticks: int = 0
    broadcasts: int = 0
    deadline_misses: int = 0
    rejected: int = 0
    failed: str = ""  # why it was taken out, if it was


def senders_of(sc: Scenario) -> dict[str, set[str]]:
    """Every follower's possible senders: the agents it hears in some graph the run uses."""
    out: dict[str, set[str]] = {f: set() for f in sc.follower_ids}
    for g in graphs_in_use(sc):
        for e in sc.topology.graphs[g]:
            out[e.receiver].add(e.sender)
    return out


def receivers_of(sc: Scenario) -> dict[str, set[str]]:
    """Every agent's possible receivers: the followers that hear it in some graph the run
    uses."""
    out: dict[str, set[str]] = {a: set() for a in (*sc.follower_ids, *sc.leader_ids)}
    for g in graphs_in_use(sc):
        for e in sc.topology.graphs[g]:
            out[e.sender].add(e.receiver)
    return out


class Host:
    """Agents ``ids`` of scenario ``sc`` on ``bus``, run by one loop (see the module
    docstring). ``plants``: a plant URI per follower (default: the scenario's). ``clock``
    is ``lockstep`` or ``realtime``; ``speed`` the realtime speed-up, or lockstep's cap.

    Raises :class:`~agent.errors.CorralError` for an id that is no agent of ``sc``, given
    twice, or a vehicle follower hosted with other agents (a vehicle's periods lock onto
    its own telemetry: it runs in a process of its own, as on its companion computer).
    """

    def __init__(self, sc: Scenario, ids: Sequence[str], bus: Bus,
                 plants: Mapping[str, str] | None = None, clock: str = "lockstep",
                 speed: float | None = None, stop_on_leave: bool = False) -> None:
        check_agent_ids(sc, ids)
        self.sc, self.bus, self.clock, self.speed = sc, bus, clock, speed
        #: an agent taken out ends the host's run (AgentFailed) instead of leaving alone
        self.stop_on_leave = stop_on_leave
        self.swarm = sc.swarm
        hosted = set(ids)
        self.ids = list(ids)
        self.followers = [f for f in sc.follower_ids if f in hosted]
        self.leader_ids = [ld for ld in sc.leader_ids if ld in hosted]
        self.uris = {f: (plants or {}).get(f) or next(s.plant for s in sc.followers if s.id == f)
                     for f in self.followers}
        self.stats = {a: RunStats() for a in self.ids}
        self.inbox = Inbox(Dims(x=sc.n, eta=sc.n, position=len(sc.position)),
                           keep=None if clock == "lockstep" else 4)
        sends, recvs = senders_of(sc), receivers_of(sc)
        #: what each hosted agent hears and who hears it
        self.senders = {f: sends[f] for f in self.followers}
        self.receivers = {a: recvs[a] for a in self.ids}
        remote = (set(sc.follower_ids) | set(sc.leader_ids)) - hosted
        self.remote_senders = {s for f in self.followers for s in sends[f]} & remote
        self.remote_receivers = {r for a in self.ids for r in recvs[a]} & remote
        #: the followers elsewhere whose poses the hosted followers' safety filters use
        self.remote_poses = (set(sc.follower_ids) & remote
                             if self.followers and sc.safety.enabled else set())
        #: follower -> the followers that hear it (the union of the graphs)
        self._out = {f: recvs[f] & set(sc.follower_ids) for f in sc.follower_ids}
        #: the remote receivers whose progress bounds this host's (lockstep's window)
        self.watch: set[str] = set()
        self.out: set[str] = set()  # hosted agents taken out
        self.tokens: dict[str, Token] = {}
        self._gains: dict[str, Gains] = {}
        self._subscribed: set[str] = set()
        self._keys: dict[tuple[str, str], str] = {}
        #: records held back to go out together (lockstep: :meth:`hold`, :meth:`flush`)
        self.held: list[tuple[str, bytes]] | None = None
        self.batch: FollowerBatch | None = None
        self.plants: HostPlants | None = None
        self.leaders: dict[str, LeaderCore] = {}

    # -- set-up ---------------------------------------------------------------------

    @property
    def gains(self) -> dict[str, Gains]:
        """The hosted followers' gains (synthesised once; followers with the same plant
        and gains share the work)."""
        if not self._gains:
            specs = {f.id: f for f in self.sc.followers}
            done: dict[bytes, Gains] = {}
            for f in self.followers:
                spec = specs[f]
                k = spec.A.tobytes() + spec.B.tobytes() + bytes(spec.B.shape) + (
                    b"" if spec.K1 is None else spec.K1.tobytes())
                if k not in done:
                    done[k] = synthesise_follower(spec, self.sc.S)
                self._gains[f] = done[k]
        return self._gains

    def open_plants(self) -> dict[str, Plant]:
        """Every hosted follower's plant, opened (not entered: entering connects)."""
        specs = {f.id: f for f in self.sc.followers}
        out = {}
        for f in self.followers:
            port = PlantPort(f, self.speed or 1.0, self.emitter(f), self.inbox.peer_vehicles)
            out[f] = open_plant(self.uris[f], specs[f], self.sc.dt_s, port)
        return out

    def _reach(self, f: str) -> set[str]:
        """The followers that depend on follower ``f``, directly or not (hear it, hear one
        that hears it, ...), in the union of the graphs."""
        seen, todo = set(), [f]
        while todo:
            for r in self._out[todo.pop()]:
                if r not in seen:
                    seen.add(r)
                    todo.append(r)
        return seen

    def flow_watch(self, present: set[str]) -> set[str]:
        """Whose progress this host's must wait for so that it runs at most
        :data:`LOOKAHEAD` periods (plus a path's length) ahead of every remote follower
        that hears one of its agents: not a receiver that a hosted follower depends on
        (it cannot fall behind the host by more than the path from it), and of the others
        one in each group that depend on each other and on no other (everyone else's
        progress is bounded through one of them). ``present``: the remote agents in the
        run. In the paper's graphs a leader alone on a process watches one follower of
        four, a follower alone none."""
        hosted = {f for f in self.followers if f not in self.out}
        heard_by = sorted({r for a in self.ids if a not in self.out for r in self.receivers[a]}
                          & self.remote_receivers & present)
        reach = {r: self._reach(r) for r in heard_by}
        need = [r for r in heard_by if not reach[r] & hosted]
        inside = {r: reach[r] & set(need) for r in need}
        watch: list[str] = []
        for r in need:
            sink = all(r in inside[x] for x in inside[r] if x != r)
            if sink and not any(w in inside[r] and r in inside[w] for w in watch):
                watch.append(r)
        return set(watch)

    def keys_of(self, agent: str) -> list[str]:
        """The keys a process of ``agent``'s own would subscribe to (its neighbours'; with
        the safety filter, a follower also every other follower's poses)."""
        sc, lockstep = self.sc, self.clock == "lockstep"
        out = [key(self.swarm, "clock")]
        if agent in self.senders:
            for s in sorted(self.senders[agent]):
                out.append(key(self.swarm, "leader" if s in sc.leader_ids else "beacon", s))
        if lockstep:  # the beacon each period uses, joins and progress (telemetry, ack)
            near = sorted((self.senders.get(agent, set()) - set(sc.leader_ids))
                          | (self.receivers[agent] & self.watch))
            out += [key(self.swarm, "telemetry", a) for a in near]
            out += [key(self.swarm, "ack", a) for a in sorted(self.senders.get(agent, set())
                                                              | self.receivers[agent])]
            if agent in self.senders and sc.safety.enabled:  # every other's poses
                others = sorted(set(sc.follower_ids) - {agent})
                out += [key(self.swarm, kind, f) for kind in ("pose", "ack") for f in others]
        elif agent in self.senders and sc.safety.enabled:  # realtime: the newest poses
            out += [key(self.swarm, "pose", f) for f in sorted(set(sc.follower_ids) - {agent})]
        return out

    def subscribe(self) -> None:
        """Subscribe once per key to what the hosted agents need from agents elsewhere,
        watch liveliness, and declare each hosted agent's token."""
        hosted = set(self.ids) - self.out
        if self.clock == "lockstep" and not self._subscribed:
            self.watch = self.flow_watch(self.remote_receivers)  # everyone, at the start
        wanted = {k for a in self.ids for k in self.keys_of(a)}
        for k in sorted(wanted):
            owner = k.rsplit("/", 1)[-1]
            if owner in hosted or k in self._subscribed:
                continue
            self.bus.subscribe(k, self.inbox.subscriber(k))
            self._subscribed.add(k)
        if not self.tokens:
            self.bus.watch_alive(f"corral/{self.swarm}/alive/*", self.inbox.on_alive)
            for a in self.ids:
                self.tokens[a] = self.bus.declare_alive(key(self.swarm, "alive", a))

    def emitter(self, agent: str) -> Callable[[Record], None]:
        def emit(rec: Record) -> None:
            self.bus.publish(key(self.swarm, rec.kind, agent), encode(rec))

        return emit

    def publish(self, agent: str, rec: Record) -> bool:
        """Publish ``rec`` under ``agent``'s key; False (and ``agent`` taken out) if it
        does not encode (a non-finite value)."""
        try:
            payload = encode(rec)
        except (ValueError, TypeError) as exc:
            self.leave(agent, exc)
            return False
        k = self._keys.get((rec.kind, agent))
        if k is None:
            k = self._keys[(rec.kind, agent)] = key(self.swarm, rec.kind, agent)
        if self.held is not None:
            self.held.append((k, payload))
        else:
            self.bus.publish(k, payload)
        return True

    def hold(self) -> None:
        """From now on :meth:`publish` keeps records until :meth:`flush` (in order)."""
        if self.held is None:
            self.held = []

    def flush(self) -> None:
        """Send the records held back to back, in the order published; keep holding."""
        held = self.held
        if held:
            self.held = []
            publish = self.bus.publish
            for k, payload in held:
                publish(k, payload)

    def say(self, phase: AckPhase, tick: int = 0) -> None:
        """Every active hosted agent's ``phase`` ack (hello, join, done)."""
        for a in self.active:
            st = self.stats[a]
            seq = self.batch.seq_of(a) if self.batch is not None and a in self.batch.row else 0
            self.bus.publish(key(self.swarm, "ack", a), encode(
                Ack(a, tick if phase != "done" else st.ticks, seq, phase, 0,
                    st.deadline_misses)))

    @property
    def active(self) -> list[str]:
        return [a for a in self.ids if a not in self.out]

    # -- joining ----------------------------------------------------------------------

    def join(self, hello_timeout_s: float = 120.0) -> int | None:
        """Say hello (every hosted agent) until the clock speaks, or a run is found in
        progress; the period to run from: 0 at the clock's start, the period picked to
        join a run in progress (announced with a join ack), or None if the clock said
        stop. A run is in progress when records from neighbours keep coming for
        :data:`JOIN_WAIT_S` with no word from the clock (they never come before its
        start)."""
        inbox = self.inbox
        deadline = time.monotonic() + hello_timeout_s
        flowing_since: float | None = None
        while True:
            self.say("hello")
            with inbox.cond:
                inbox.cond.wait_for(lambda: bool(inbox.clock), 0.2 if flowing_since is None
                                    else max(0.0, flowing_since + JOIN_WAIT_S - time.monotonic()))
                while inbox.clock:
                    msg = inbox.clock.popleft()
                    if msg.phase == "stop":
                        return None
                    if msg.phase == "start":
                        inbox.clock.appendleft(msg)  # the loop reads the start (epoch)
                        return 0
                heard = max([*inbox.progress.values(), *(max(per) for per in
                                                         inbox.leaders.values() if per)],
                            default=None)
            now = time.monotonic()
            if heard is not None and self.clock == "lockstep":
                if flowing_since is None:
                    flowing_since = now
                elif now - flowing_since >= JOIN_WAIT_S:
                    start = min(heard + 2 + LOOKAHEAD, self.sc.ticks)
                    _log.warning("%s: joining at period %d", ", ".join(self.active), start)
                    self.say("join", start)
                    return start
            if now > deadline:
                raise RuntimeFault(f"{', '.join(self.ids)}: no clock appeared in "
                                   f"{hello_timeout_s:g} s")

    # -- leaving ----------------------------------------------------------------------

    def leave(self, agent: str, exc: BaseException) -> None:
        """Take hosted ``agent`` out: it raised ``exc``. Its token goes (its neighbours
        drop it, as a killed agent), the host's other agents forget it, and from now on
        the host hears it as any agent elsewhere (a restarted one may come back)."""
        if agent in self.out:
            return
        self.out.add(agent)
        self.stats[agent].failed = f"{type(exc).__name__}: {exc}"
        _log.error("%s: taken out of the run: %s: %s", agent, type(exc).__name__, exc)
        token = self.tokens.get(agent)
        if token is not None:
            token.close()
        if self.batch is not None and agent in self.batch.row:
            self.batch.drop(agent)
        if self.plants is not None and agent in self.plants.ids:
            self.plants.drop(agent)
        self.leaders.pop(agent, None)
        if self.stop_on_leave:
            raise AgentFailed(f"{agent}: taken out of the run: {type(exc).__name__}: {exc}")
        self.subscribe()  # its keys are someone else's now


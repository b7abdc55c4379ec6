"""``corral swarm``: the agents on their hosts, a clock and a recorder, on loopback.

The launcher validates the scenario first (nothing starts on bad input), then opens
its own Zenoh session in router mode on ``tcp/127.0.0.1:<free port>`` -- the embedded
hub, so no router or configuration is needed -- and starts the children as Zenoh
clients of it, multicast scouting off: nothing leaves loopback and a second swarm on
the same machine has its own hub. The hub's endpoint is written to a per-user runtime
file named after the swarm (:mod:`corral.hubs`) while the swarm runs, which is how
``corral fleet`` finds it. Each child's output goes to ``DIR/logs/<name>.log``;
``DIR/logs/hosts.txt`` lists the hosts and the agents on each.

Where the agents run is the *layout* (:func:`layout`, ``--hosts``): ``per-agent``, one
process per agent (the deployment layout: one agent per companion computer); ``N``, N
agent hosts (``corral agent --id ...``, agent/host.py), the agents shared out in order;
``auto``, the layout measured fastest on this kind of machine (BENCHMARKS.md): one host for
every agent, the recorder apart. A follower flying a vehicle always has a process of its
own. What travels on the bus is the same in every layout.

An agent that exits during the run leaves it, and the others go on without it (the
clock stops waiting for it, its neighbours drop its edges: the graph as heard); the
launcher records why (an ``exit`` event on ``corral/<swarm>/event/<id>``: exit code
and the last ``error:`` line of its log), and :class:`SwarmResult` lists the
departures. ``on_agent_exit="stop"`` stops every child instead. An agent that fails
before the run has started (a follower whose vehicle refused, or never answered) is such
a departure too, at once: the clock no longer waits for its hello and starts the run
without it (or, with "stop", everyone stops). The clock or the recorder failing stops
the swarm. Ctrl-C stops every child (the
recorder closes its file first); no child is left running on any path out of
:func:`run_swarm`.

One module of some 570 lines: the layout, the children, their supervision and the
progress display are one launcher, sharing its children's names and the hub they talk
through; what could stand apart (the hubs file, :mod:`corral.hubs`) does.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING

if TYPE_CHECKING:
    from agent.bus import ZenohBus

from agent.errors import CorralError, WireError
from agent.scenario import Scenario
from agent.wire import (
    ClockTick,
    LeaderState,
    Telemetry,
    VehicleEvent,
    decode,
    decode_keyed,
    encode,
    key,
)
from corral.hubs import HubRecord, register_hub

__all__ = [
    "HOSTS_AUTO",
    "MAVLINK_SIM",
    "ON_AGENT_EXIT",
    "PER_AGENT",
    "Child",
    "Departure",
    "SwarmProcesses",
    "SwarmResult",
    "free_port",
    "hub_configs",
    "layout",
    "run_swarm",
]

STOP_TIMEOUT_S = 10.0
#: the plant "URI" that asks for a simulated vehicle: one per such follower, in one
#: ``vehicles`` child (bridge._mavlink_sims), each follower pointed at its own over TCP
MAVLINK_SIM = "mavlink-sim"
#: what an agent's exit during the run does: the others go on, or everyone stops
ON_AGENT_EXIT = ("continue", "stop")
#: ``--hosts`` values besides a number
PER_AGENT, HOSTS_AUTO = "per-agent", "auto"


def _auto_hosts(sc: Scenario) -> int:
    """How many agent hosts ``auto`` runs: one (BENCHMARKS.md, "Layouts": on two cores,
    with the recorder apart, one host beat two in every pair of runs but one at a load
    the runs themselves had raised, from the paper's 7 agents to 1,000, because a second
    host pays for every record it takes from the first, and its periods wait for them)."""
    return 1


def layout(sc: Scenario, hosts: str | int, vehicles: Sequence[str] = ()) -> dict[str, list[str]]:
    """Where the agents run: process name -> the agents it hosts, in the order they are
    given to it. ``hosts``: :data:`PER_AGENT` (each agent a process named by its id),
    :data:`HOSTS_AUTO`, or a number of hosts (``host1``, ``host2``, ...; leaders first,
    then followers, shared out in order, as evenly as they go). ``vehicles`` (followers
    flying one) each get a process of their own, named by their id. Raises CorralError
    for a bad ``hosts``."""
    agents = [a for a in (*sc.leader_ids, *sc.follower_ids) if a not in vehicles]
    if hosts == PER_AGENT:
        return {a: [a] for a in (*sc.leader_ids, *sc.follower_ids)}
    if hosts == HOSTS_AUTO:
        n = _auto_hosts(sc)
    else:
        try:
            n = int(hosts)
        except ValueError:
            raise CorralError(f"--hosts {hosts!r}: expected a number of hosts, "
                              f"{HOSTS_AUTO} or {PER_AGENT}") from None
        if n < 1:
            raise CorralError(f"--hosts {n}: expected at least one host")
    n = max(1, min(n, len(agents)))
    out: dict[str, list[str]] = {}
    for h in range(n):
        lo, hi = h * len(agents) // n, (h + 1) * len(agents) // n
        if hi > lo:
            out[f"host{h + 1}"] = agents[lo:hi]
    for f in vehicles:
        out[f] = [f]
    return out


@dataclass
class Child:
    name: str
    argv: list[str]
    log_path: Path
    proc: subprocess.Popen[bytes] | None = None
    log: IO[bytes] | None = None

    def start(self, env: dict[str, str]) -> None:
        self.log = open(self.log_path, "wb")  # noqa: SIM115 (closed in finish)
        self.proc = subprocess.Popen(self.argv, stdout=self.log, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, env=env)

    def tail(self, lines: int = 8) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return ""
        return "\n".join(f"    {line}" for line in text[-lines:])

    def finish(self) -> None:
        if self.log is not None:
            self.log.close()

    def why(self, code: int) -> str:
        """The exit in words: the code (or signal) and the last ``error:`` line logged."""
        how = (f"killed by {signal.Signals(-code).name}" if code < 0 and -code in
               signal.valid_signals() else f"exited with code {code}")
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            lines = []
        error = next((ln[len("error: "):] for ln in reversed(lines) if ln.startswith("error: ")), "")
        return f"{how}: {error}" if error else how


@dataclass(frozen=True)
class Departure:
    """A child that exited before the end of the run (or failed at its end)."""

    name: str
    code: int | None  # None: did not exit when it should have, and was stopped
    reason: str
    wall_ns: int

    @property
    def failed(self) -> bool:
        return self.code != 0


@dataclass
class SwarmResult:
    """What a run of the swarm did: ``ticks`` periods the watched followers reached,
    ``run_s`` seconds from the clock's start to its stop as the launcher heard them (the
    run proper; ``wall_s`` includes start-up and the recorder's last writes),
    ``startup_s`` from launch to the start."""

    session: Path
    ticks: int = 0
    wall_s: float = 0.0
    run_s: float = 0.0
    startup_s: float = 0.0
    hosts: dict[str, list[str]] = field(default_factory=dict)
    exit_codes: dict[str, int] = field(default_factory=dict)
    departures: list[Departure] = field(default_factory=list)

    @property
    def failed(self) -> list[Departure]:
        return [d for d in self.departures if d.failed]


def free_port() -> int:
    """A TCP port of 127.0.0.1 free just now (for a hub, a vehicle, a test router)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def hub_configs(out: Path, port: int) -> tuple[Path, Path]:
    """Write the hub's (router) and the children's (client) Zenoh configs into ``out``."""
    endpoint = f"tcp/127.0.0.1:{port}"
    no_scouting = {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    router = {"mode": "router", "listen": {"endpoints": [endpoint]}, "scouting": no_scouting}
    client = {"mode": "client", "connect": {"endpoints": [endpoint]}, "scouting": no_scouting}
    rp, cp = out / "zenoh-hub.json5", out / "zenoh-client.json5"
    rp.write_text(json.dumps(router, indent=2) + "\n")
    cp.write_text(json.dumps(client, indent=2) + "\n")
    return rp, cp


class SwarmProcesses:
    """The processes of one swarm around an embedded hub: a context manager that
    starts the hub on entry and leaves no child running on exit."""

    def __init__(self, sc: Scenario, scenario_path: str, overrides: Sequence[str], out: Path,
                 clock: str = "lockstep", speed: float | None = None,
                 plants: dict[str, str] | None = None, on_agent_exit: str = "continue",
                 hosts: str | int = HOSTS_AUTO) -> None:
        if on_agent_exit not in ON_AGENT_EXIT:
            raise CorralError(f"--on-agent-exit: expected one of {', '.join(ON_AGENT_EXIT)}, "
                              f"found {on_agent_exit!r}")
        self.sc, self.out, self.clock, self.speed = sc, out, clock, speed or 1.0
        self.on_agent_exit = on_agent_exit
        self.port = free_port()
        self.logs = out / "logs"
        self.logs.mkdir(parents=True, exist_ok=True)
        self.hub_cfg, self.client_cfg = hub_configs(out, self.port)
        self.session = out / "session.mcap"
        common = [scenario_path, *[a for o in overrides for a in ("--set", o)],
                  "--clock", clock, "--config", str(self.client_cfg)]
        if speed:
            common += ["--speed", repr(speed)]
        cli = [sys.executable, "-m", "corral"]
        argv: dict[str, list[str]] = {}
        plants = dict(plants or {})
        sims = [f.id for f in sc.followers if plants.get(f.id) == MAVLINK_SIM]
        if sims:  # started first; their followers retry connecting until they listen
            ports = {fid: free_port() for fid in sims}
            argv["vehicles"] = [sys.executable, "-m", "bridge._mavlink_sims", scenario_path,
                                *[a for o in overrides for a in ("--set", o)],
                                *[a for fid in sims for a in ("--port", f"{fid}={ports[fid]}")],
                                "--speedup", repr(speed or 1.0)]
            for fid in sims:
                sysid = sc.follower_ids.index(fid) + 1
                plants[fid] = f"mavlink+tcp://127.0.0.1:{ports[fid]}?sysid={sysid}"
        #: children that run until stopped (not waited for at the end of the run)
        self.services = frozenset(argv)
        argv["recorder"] = [*cli, "record", *common, "--out", str(self.session)]
        vehicles = [f for f, uri in plants.items() if uri.startswith("mavlink")]
        #: process name -> the agents it hosts
        self.hosts = layout(sc, hosts, vehicles)
        self._cli, self._common = cli, common
        for name, ids in self.hosts.items():
            argv[name] = self._agent_argv(ids, plants)
        argv["clock"] = [*cli, "clock", *common, "--expect", "recorder"]
        (self.logs / "hosts.txt").write_text(
            "".join(f"{name}: {' '.join(ids)}\n" for name, ids in self.hosts.items()))
        self.plants = plants
        self.children = {name: Child(name, a, self.logs / f"{name}.log") for name, a in argv.items()}
        self.env = dict(os.environ, PYTHONUNBUFFERED="1")
        self.hub: ZenohBus | None = None
        #: where ``corral fleet`` finds the swarm of this name (set on entry)
        self.registered: HubRecord | None = None
        self._registration: contextlib.ExitStack | None = None
        self._run_ns = 0  # the run's time of the last clock message (lockstep)
        self._epoch_ns = 0  # realtime: the run's start

    def __enter__(self) -> SwarmProcesses:
        from agent.bus import ZenohBus, ZenohOptions

        self.hub = ZenohBus(ZenohOptions(config_file=self.hub_cfg))
        self.hub.subscribe(key(self.sc.swarm, "clock"), self._on_clock)
        self._registration = contextlib.ExitStack()
        try:
            self.registered = self._registration.enter_context(register_hub(HubRecord(
                self.sc.swarm, f"tcp/127.0.0.1:{self.port}", str(self.client_cfg.resolve()),
                os.getpid(), str(self.out.resolve()))))
        except (CorralError, OSError) as exc:  # the swarm runs; fleet needs --config then
            print(f"warning: corral fleet will not find this swarm by name: {exc}",
                  file=sys.stderr)
        return self

    def __exit__(self, *exc: object) -> None:
        try:
            # vehicles last: a follower leaving by SIGINT still lands its vehicle
            _stop_all([c for n, c in self.children.items() if n not in self.services])
            _stop_all([c for n, c in self.children.items() if n in self.services])
        finally:
            for c in self.children.values():
                c.finish()
            if self._registration is not None:
                self._registration.close()
            if self.hub is not None:
                self.hub.close()

    def _on_clock(self, _k: str, payload: bytes) -> None:
        try:
            msg = decode("clock", payload)
        except WireError:
            return
        if isinstance(msg, ClockTick) and msg.phase == "start":
            self._epoch_ns = msg.stamp_ns

    def heard(self, stamp_ns: int) -> None:
        """A record of the run at ``stamp_ns`` was heard (lockstep's time goes by in the
        agents' records; the clock only starts and stops it). Any thread."""
        self._run_ns = max(self._run_ns, stamp_ns)

    def run_ns(self) -> int:
        """The run's time now, in its records' terms (lockstep: simulated, the newest
        period heard; realtime: the epoch plus wall time elapsed times the speed)."""
        if self.clock == "realtime":
            if not self._epoch_ns:  # before the start: the wall clock, as the records have it
                return time.time_ns()
            return self._epoch_ns + max(0, round((time.time_ns() - self._epoch_ns) * self.speed))
        return self._run_ns

    def _left(self, c: Child, code: int) -> Departure:
        """Record ``c``'s exit in the session (an ``exit`` event) and return it."""
        d = Departure(c.name, code, c.why(code), time.time_ns())
        if self.hub is not None:
            detail = d.reason if len(d.reason) <= 200 else d.reason[:199] + "…"
            for agent in self.hosts.get(c.name, ()):  # a host's exit is all of its agents'
                self.hub.publish(key(self.sc.swarm, "event", agent),
                                 encode(VehicleEvent(agent, self.run_ns(), "exit", detail)))
        return d

    def start(self, names: Sequence[str] | None = None) -> None:
        for name in names or list(self.children):
            self.children[name].start(self.env)

    def _agent_argv(self, ids: Sequence[str], plants: dict[str, str]) -> list[str]:
        extra = [a for f in ids if f in plants for a in ("--plant", f"{f}={plants[f]}")]
        which = [f"--ids={','.join(ids)}"] if len(ids) > 1 else ["--id", ids[0]]
        stop = ["--on-agent-exit", "stop"] if self.on_agent_exit == "stop" else []
        return [*self._cli, "agent", *self._common, *which, *extra, *stop]

    def spawn(self, name: str, ids: Sequence[str], plants: dict[str, str] | None = None) -> None:
        """Start one more agent host ``name`` for ``ids`` (e.g. an agent restarted on a
        process of its own after its host took it out), logging to ``logs/<name>.log``."""
        c = Child(name, self._agent_argv(ids, dict(plants or {})), self.logs / f"{name}.log")
        self.children[name] = c
        self.hosts[name] = list(ids)
        c.start(self.env)

    def host_of(self, agent: str) -> str:
        """The name of the process that hosts ``agent``."""
        return next(name for name, ids in self.hosts.items() if agent in ids)

    def kill(self, name: str) -> None:
        """SIGKILL one child and reap it."""
        proc = self.children[name].proc
        assert proc is not None
        proc.kill()
        proc.wait()

    def restart(self, name: str) -> None:
        c = self.children[name]
        c.finish()
        c.log_path = self.logs / f"{name}.restarted.log"
        c.start(self.env)

    def supervise(self, ignore: Sequence[str] = ()) -> list[Departure]:
        """Run to the end: wait for the clock and the recorder to finish, then for the
        agents; the children (other than ``ignore``) that left on the way, in order.
        Raises CorralError (after stopping every child) if the clock or the recorder
        fails, or if an agent exits (before the run started, or during it) while
        ``on_agent_exit`` is "stop". ``services`` (simulated vehicles) are not waited
        for at the end: they run until stopped."""
        watched = [c for n, c in self.children.items() if n not in ignore]
        clock, recorder = self.children["clock"], self.children["recorder"]
        departed: dict[str, Departure] = {}

        def fail(c: Child, code: int) -> CorralError:
            _stop_all(watched)
            return CorralError(f"{c.name} exited with code {code}; last lines of "
                               f"{c.log_path}:\n{c.tail()}")

        while True:
            for c in watched:
                assert c.proc is not None
                code = c.proc.poll()
                if code is None or code == 0 or c.name in departed:  # 0: its part is done
                    continue
                if c in (clock, recorder):  # the run's own: no run without them
                    raise fail(c, code)
                if self.on_agent_exit == "stop":
                    raise fail(c, code)
                departed[c.name] = self._left(c, code)
                _log_departure(departed[c.name])
            assert clock.proc is not None and recorder.proc is not None
            if clock.proc.returncode == 0 and recorder.proc.poll() == 0:
                break
            time.sleep(0.05)  # polling child processes; there is no portable wait-for-any
        # the run is over: give the agents their moment to exit after the stop
        deadline = time.monotonic() + STOP_TIMEOUT_S
        for c in watched:
            assert c.proc is not None
            if c.name in self.services or c.name in departed:
                continue
            try:
                code = c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                departed[c.name] = Departure(c.name, None, "did not exit after the clock's "
                                             "stop (stopped)", time.time_ns())
                _log_departure(departed[c.name])
                continue
            if code != 0:
                if self.on_agent_exit == "stop":
                    raise fail(c, code)
                departed[c.name] = Departure(c.name, code, c.why(code), time.time_ns())
                _log_departure(departed[c.name])
        return list(departed.values())

    def exit_codes(self) -> dict[str, int | None]:
        return {n: (c.proc.returncode if c.proc else None) for n, c in self.children.items()}


def run_swarm(sc: Scenario, scenario_path: str, overrides: Sequence[str], out: Path,
              clock: str = "lockstep", speed: float | None = None,
              plants: dict[str, str] | None = None, progress: bool = False,
              foxglove_port: int | None = None, on_agent_exit: str = "continue",
              hosts: str | int = HOSTS_AUTO) -> SwarmResult:
    """Run the swarm to the end; the agents that left on the way are in the result's
    ``departures`` (see :meth:`SwarmProcesses.supervise` for what raises CorralError,
    after stopping every child). The session is at ``out/session.mcap``. ``hosts``: the
    layout (:func:`layout`). ``foxglove_port``: also serve the swarm live over Foxglove's
    WebSocket protocol on 127.0.0.1 (0: any free port)."""
    result = SwarmResult(out / "session.mcap")
    lock = threading.Lock()
    t0 = time.perf_counter()
    marks: dict[str, float] = {}

    def on_clock(_k: str, payload: bytes) -> None:
        try:
            msg = decode("clock", payload)
        except WireError:
            return
        if isinstance(msg, ClockTick) and msg.phase in ("start", "stop"):
            with lock:
                marks.setdefault(msg.phase, time.perf_counter())

    try:
        with SwarmProcesses(sc, scenario_path, overrides, out, clock, speed, plants,
                            on_agent_exit, hosts) as sw:
            assert sw.hub is not None
            result.hosts = sw.hosts
            # progress: the first follower of each host (its telemetry), or its first
            # leader (its states): that agent's periods are its host's; one process per
            # agent: the first follower's, for all (one subscription, as before hosts)
            shown = sw.hosts
            if all(len(ids) == 1 for ids in shown.values()):
                shown = {"swarm": [*sc.follower_ids, *sc.leader_ids]}
            bar = _Bar(sc, shown, progress)
            watched = {name: next((a for a in ids if a in sc.follower_ids), ids[0])
                       for name, ids in shown.items()}
            host_of = {a: name for name, a in watched.items()}

            def on_record(k: str, payload: bytes) -> None:
                try:
                    _kind, sender, rec = decode_keyed(k, payload)
                except WireError:
                    return
                if isinstance(rec, Telemetry | LeaderState) and sender in host_of:
                    if isinstance(rec, Telemetry):
                        with lock:
                            result.ticks = max(result.ticks, rec.tick + 1)
                        sw.heard(rec.stamp_ns)
                    bar.update(host_of[sender], rec.tick + 1)

            sw.hub.subscribe(key(sc.swarm, "clock"), on_clock)
            for a in host_of:
                kind = "telemetry" if a in sc.follower_ids else "leader"
                sw.hub.subscribe(key(sc.swarm, kind, a), on_record)
            with contextlib.ExitStack() as live:
                if foxglove_port is not None:
                    from corral.foxglove import serve_live  # bridge: only when asked for

                    view = live.enter_context(serve_live(sw.hub, sc.swarm, foxglove_port,
                                                         position=sc.position))
                    print(f"foxglove: live view on ws://127.0.0.1:{view.port}", flush=True)
                try:
                    sw.start()
                    result.departures = sw.supervise()
                finally:
                    bar.close()
            result.exit_codes = {n: c for n, c in sw.exit_codes().items() if c is not None}
    finally:
        result.wall_s = time.perf_counter() - t0
    with lock:
        if "start" in marks:
            result.startup_s = marks["start"] - t0
            result.run_s = marks.get("stop", marks["start"]) - marks["start"]
    return result


def _log_departure(d: Departure) -> None:
    print(f"swarm: {d.name} left the run: {d.reason}", file=sys.stderr, flush=True)


def _stop_all(children: list[Child]) -> None:
    """SIGINT to every child still running (the recorder last, so it records the rest),
    then SIGKILL whatever has not exited in time."""
    running = [c for c in children if c.proc is not None and c.proc.poll() is None]
    order = [c for c in running if c.name != "recorder"] + [c for c in running if c.name == "recorder"]
    for c in order:
        assert c.proc is not None
        c.proc.send_signal(signal.SIGINT)
    deadline = time.monotonic() + STOP_TIMEOUT_S
    for c in order:
        assert c.proc is not None
        try:
            c.proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            c.proc.kill()
            c.proc.wait()


class _Bar:
    """A rich progress display: a bar of simulated time per host (up to
    :attr:`SHOWN`; the rest summed in one line), its agents and its periods per second."""

    SHOWN = 8

    def __init__(self, sc: Scenario, hosts: dict[str, list[str]], enabled: bool) -> None:
        self.prog = None
        self.dt_s, self.total = sc.dt_s, sc.ticks
        if not enabled:
            return
        from rich.progress import BarColumn, Progress, TextColumn

        self.prog = Progress(TextColumn("{task.description}"), BarColumn(),
                             TextColumn("{task.fields[sim_s]:7.2f} s simulated"),
                             TextColumn("{task.completed}/{task.total} periods"),
                             TextColumn("{task.fields[rate]:.0f} periods/s"), transient=True)
        names = list(hosts)
        self.tasks = {}
        for name in names[:self.SHOWN]:
            self.tasks[name] = self.prog.add_task(f"{name}: {_agents_text(hosts[name])}",
                                                  total=sc.ticks, rate=0.0, sim_s=0.0)
        if len(names) > self.SHOWN:
            rest = self.prog.add_task(f"and {len(names) - self.SHOWN} more hosts",
                                      total=sc.ticks, rate=0.0, sim_s=0.0)
            self.tasks |= dict.fromkeys(names[self.SHOWN:], rest)
        self.t0: float | None = None
        self.prog.start()

    def update(self, host: str, ticks: int) -> None:
        """Called on the hub's callback thread with a host's newest period count."""
        if self.prog is None or (ticks % 20 and ticks != self.total):
            return
        now = time.perf_counter()
        if self.t0 is None:
            self.t0 = now
        rate = ticks / max(1e-9, now - self.t0)
        self.prog.update(self.tasks[host], completed=ticks, rate=rate, sim_s=ticks * self.dt_s)

    def close(self) -> None:
        if self.prog is not None:
            self.prog.stop()


def _agents_text(ids: list[str], most: int = 6) -> str:
    return " ".join(ids) if len(ids) <= most else f"{' '.join(ids[:most])} … ({len(ids)} agents)"

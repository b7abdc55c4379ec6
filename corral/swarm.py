"""``corral swarm``: one OS process per agent, a clock and a recorder, on loopback.

The launcher validates the scenario first (nothing starts on bad input), then opens
its own Zenoh session in router mode on ``tcp/127.0.0.1:<free port>`` -- the embedded
hub, so no router or configuration is needed -- and starts the children as Zenoh
clients of it, multicast scouting off: nothing leaves loopback and a second swarm on
the same machine has its own hub. The hub's endpoint is written to a per-user runtime
file named after the swarm (:mod:`corral.hubs`) while the swarm runs, which is how
``corral fleet`` finds it. Each child's output goes to ``DIR/logs/<name>.log``.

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
    Beacon,
    ClockTick,
    Telemetry,
    VehicleEvent,
    decode,
    decode_keyed,
    encode,
    key,
)
from corral.hubs import HubRecord, register_hub

__all__ = [
    "MAVLINK_SIM",
    "ON_AGENT_EXIT",
    "Child",
    "Departure",
    "SwarmProcesses",
    "SwarmResult",
    "free_port",
    "hub_configs",
    "run_swarm",
]

STOP_TIMEOUT_S = 10.0
#: the plant "URI" that asks for a simulated vehicle: one per such follower, in one
#: ``vehicles`` child (bridge._mavlink_sims), each follower pointed at its own over TCP
MAVLINK_SIM = "mavlink-sim"
#: what an agent's exit during the run does: the others go on, or everyone stops
ON_AGENT_EXIT = ("continue", "stop")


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
    session: Path
    ticks: int = 0
    broadcasts: int = 0
    wall_s: float = 0.0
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
                 plants: dict[str, str] | None = None, on_agent_exit: str = "continue") -> None:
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
        for ld in sc.leaders:
            argv[ld.id] = [*cli, "agent", *common, "--id", ld.id]
        for f in sc.followers:
            extra = ["--plant", plants[f.id]] if f.id in plants else []
            argv[f.id] = [*cli, "agent", *common, "--id", f.id, *extra]
        argv["clock"] = [*cli, "clock", *common, "--expect", "recorder"]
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
        if isinstance(msg, ClockTick) and msg.phase in ("trigger", "update", "start"):
            self._run_ns = msg.stamp_ns
            if msg.phase == "start":
                self._epoch_ns = msg.stamp_ns

    def run_ns(self) -> int:
        """The run's time now, in its records' terms (lockstep: simulated; realtime: the
        epoch plus wall time elapsed times the speed)."""
        if self.clock == "realtime":
            if not self._epoch_ns:  # before the start: the wall clock, as the records have it
                return time.time_ns()
            return self._epoch_ns + max(0, round((time.time_ns() - self._epoch_ns) * self.speed))
        return self._run_ns

    def _left(self, c: Child, code: int) -> Departure:
        """Record ``c``'s exit in the session (an ``exit`` event) and return it."""
        d = Departure(c.name, code, c.why(code), time.time_ns())
        if self.hub is not None and c.name in self.sc.follower_ids + self.sc.leader_ids:
            detail = d.reason if len(d.reason) <= 200 else d.reason[:199] + "…"
            self.hub.publish(key(self.sc.swarm, "event", c.name),
                             encode(VehicleEvent(c.name, self.run_ns(), "exit", detail)))
        return d

    def start(self, names: Sequence[str] | None = None) -> None:
        for name in names or list(self.children):
            self.children[name].start(self.env)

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
              foxglove_port: int | None = None, on_agent_exit: str = "continue") -> SwarmResult:
    """Run the swarm to the end; the agents that left on the way are in the result's
    ``departures`` (see :meth:`SwarmProcesses.supervise` for what raises CorralError,
    after stopping every child). The session is at ``out/session.mcap``. ``foxglove_port``: also serve
    the swarm live over Foxglove's WebSocket protocol on 127.0.0.1 (0: any free port)."""
    result = SwarmResult(out / "session.mcap")
    lock = threading.Lock()
    followers = set(sc.follower_ids)
    bar = _Bar(sc.ticks, progress, sc.dt_s)

    def on_clock(_k: str, payload: bytes) -> None:
        try:
            msg = decode("clock", payload)
        except WireError:
            return
        if isinstance(msg, ClockTick) and msg.phase == "update":
            with lock:
                result.ticks = msg.tick + 1
                result.broadcasts = sum(q for a, q in msg.seqs.items() if a in followers)
            bar.update(result.ticks, result.broadcasts)

    def on_realtime(k: str, payload: bytes) -> None:
        """Realtime has no update messages: count periods from one follower's telemetry
        and broadcasts from the beacons."""
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return
        with lock:
            if isinstance(rec, Beacon):
                result.broadcasts += 1
            elif isinstance(rec, Telemetry):
                result.ticks = max(result.ticks, rec.tick + 1)
        bar.update(result.ticks, result.broadcasts)

    t0 = time.perf_counter()
    try:
        with SwarmProcesses(sc, scenario_path, overrides, out, clock, speed, plants,
                            on_agent_exit) as sw:
            assert sw.hub is not None
            if clock == "lockstep":
                sw.hub.subscribe(key(sc.swarm, "clock"), on_clock)
            else:
                sw.hub.subscribe(f"corral/{sc.swarm}/beacon/*", on_realtime)
                # one follower's telemetry is enough to count periods (if it leaves, the
                # bar stops; the run goes on)
                sw.hub.subscribe(key(sc.swarm, "telemetry", sc.follower_ids[0]), on_realtime)
            with contextlib.ExitStack() as live:
                if foxglove_port is not None:
                    from corral.foxglove import serve_live  # bridge: only when asked for

                    view = live.enter_context(serve_live(sw.hub, sc.swarm, foxglove_port,
                                                         position=sc.position))
                    print(f"foxglove: live view on ws://127.0.0.1:{view.port}", flush=True)
                sw.start()
                result.departures = sw.supervise()
            result.exit_codes = {n: c for n, c in sw.exit_codes().items() if c is not None}
    finally:
        bar.close()
    result.wall_s = time.perf_counter() - t0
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
    """A rich progress bar of simulated time, ticks per second and broadcasts."""

    def __init__(self, total: int, enabled: bool, dt_s: float = 0.01) -> None:
        self.prog = None
        self.dt_s = dt_s
        if not enabled:
            return
        from rich.progress import BarColumn, Progress, TextColumn

        self.prog = Progress(TextColumn("swarm"), BarColumn(),
                             TextColumn("{task.fields[sim_s]:7.2f} s simulated"),
                             TextColumn("{task.completed}/{task.total} ticks"),
                             TextColumn("{task.fields[rate]:.0f} ticks/s"),
                             TextColumn("{task.fields[bcast]} broadcasts"), transient=True)
        self.task = self.prog.add_task("swarm", total=total, rate=0.0, bcast=0, sim_s=0.0)
        self.t0 = time.perf_counter()
        self.prog.start()

    def update(self, ticks: int, broadcasts: int) -> None:
        if self.prog is not None and (ticks % 20 == 0):
            rate = ticks / max(1e-9, time.perf_counter() - self.t0)
            self.prog.update(self.task, completed=ticks, rate=rate, bcast=broadcasts,
                             sim_s=ticks * self.dt_s)

    def close(self) -> None:
        if self.prog is not None:
            self.prog.stop()

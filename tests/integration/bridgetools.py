"""Helpers for the MAVLink bridge tests: simulated vehicles, a tap on the link, plants.

:class:`Tap` is a TCP relay between a bridge and a simulated vehicle on 127.0.0.1: it
decodes what the bridge sends (so a test can check what was commanded, and in which
order), and can mute the vehicle (telemetry silent), cut the bridge off (the vehicle hears
nothing), swallow a bridge message, or forge a vehicle message. Every wait has a wall-clock bound; nothing sleeps to synchronise.
"""

from __future__ import annotations

import contextlib
import selectors
import socket
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.plant import PlantPort
from agent.scenario import FollowerSpec, Scenario, load_scenario
from agent.wire import Record
from bridge._mavlink_sims import sim_config
from bridge.mavlink import MavlinkPlant, open_mavlink_plant
from sim_plant.vehicle_sim import VehicleSim

ROOT = Path(__file__).resolve().parents[2]
QUAD = ROOT / "scenarios" / "quad-swarm.toml"
SPEED = 10.0
WAIT_S = 20.0
GUIDED, LAND, BRAKE, STABILIZE = 4, 9, 17, 0
PX4_OFFBOARD, PX4_HOLD, PX4_LAND = 0x00060000, 0x03040000, 0x06040000


@dataclass(frozen=True)
class Sent:
    """One message the bridge sent, as the tap decoded it."""

    wall: float
    type: str
    fields: dict[str, Any]


class Tap:
    """A relay bridge <-> vehicle on 127.0.0.1 that records the bridge's messages."""

    def __init__(self, vehicle_port: int) -> None:
        self.vehicle_port = vehicle_port
        self.listener = socket.create_server(("127.0.0.1", 0))
        self.port = int(self.listener.getsockname()[1])
        self.sent: list[Sent] = []
        self.cond = threading.Condition()
        self.mute = threading.Event()  # drop everything the vehicle says
        self.cut = threading.Event()  # drop everything the bridge says (recorded as swallowed)
        self.swallow: Callable[[Any], bool] | None = None  # drop a bridge message (once)
        self.on_swallow: Callable[[Any], list[Any]] | None = None  # forged replies
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self._forger = mavlink2.MAVLink(None, 1, 1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tap", daemon=True)

    def __enter__(self) -> Tap:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.listener.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.listener, selectors.EVENT_READ)
        bridge: socket.socket | None = None
        vehicle: socket.socket | None = None
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(0.05):
                    if key.fileobj is self.listener:
                        bridge, _addr = self.listener.accept()
                        vehicle = socket.create_connection(("127.0.0.1", self.vehicle_port))
                        sel.register(bridge, selectors.EVENT_READ)
                        sel.register(vehicle, selectors.EVENT_READ)
                        continue
                    assert bridge is not None and vehicle is not None
                    sock = key.fileobj
                    assert isinstance(sock, socket.socket)
                    try:  # either side closing ends the relay
                        data = sock.recv(65536)
                        if not data:
                            return
                        if sock is vehicle:
                            if not self.mute.is_set():
                                bridge.sendall(data)
                        else:
                            self._uplink(data, vehicle, bridge)
                    except OSError:
                        return
        finally:
            for s in (bridge, vehicle):
                if s is not None:
                    s.close()
            sel.close()

    def _uplink(self, data: bytes, vehicle: socket.socket, bridge: socket.socket) -> None:
        for msg in self._parser.parse_buffer(data) or []:
            kind = msg.get_type()
            if kind == "BAD_DATA":
                continue
            if self.cut.is_set():
                self._record(msg, swallowed=True)
                continue
            if self.swallow is not None and self.swallow(msg):
                self.swallow = None
                for forged in (self.on_swallow(msg) if self.on_swallow else []):
                    bridge.sendall(forged.pack(self._forger))
                self._record(msg, swallowed=True)
                continue
            vehicle.sendall(msg.get_msgbuf())
            self._record(msg)

    def _record(self, msg: Any, swallowed: bool = False) -> None:
        fields = msg.to_dict()
        fields["swallowed"] = swallowed
        with self.cond:
            self.sent.append(Sent(time.monotonic(), msg.get_type(), fields))
            self.cond.notify_all()

    def commands(self, command: int, after: float = 0.0) -> list[Sent]:
        with self.cond:
            return [s for s in self.sent if s.type == "COMMAND_LONG"
                    and s.fields["command"] == command and s.wall > after]

    def setpoints(self, after: float = 0.0) -> list[Sent]:
        with self.cond:
            return [s for s in self.sent if s.type == "SET_POSITION_TARGET_LOCAL_NED"
                    and s.wall > after]

    def wait(self, predicate: Callable[[list[Sent]], bool], timeout_s: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: predicate(self.sent), timeout=timeout_s)


class Records:
    """What a plant emitted (its PlantPort's emit), waitable."""

    def __init__(self) -> None:
        self.items: list[Record] = []
        self.cond = threading.Condition()

    def emit(self, rec: Record) -> None:
        with self.cond:
            self.items.append(rec)
            self.cond.notify_all()

    def of(self, kind: str) -> list[Any]:
        with self.cond:
            return [r for r in self.items if r.kind == kind]

    def wait(self, predicate: Callable[[Records], bool], timeout_s: float = WAIT_S) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: predicate(self), timeout=timeout_s)

    def states(self) -> list[str]:
        return [r.state for r in self.of("lifecycle")]


def quad(overrides: list[str] | None = None) -> Scenario:
    return load_scenario(QUAD, overrides or [])


def follower(sc: Scenario, fid: str = "F1") -> FollowerSpec:
    return next(f for f in sc.followers if f.id == fid)


@contextlib.contextmanager
def vehicle(spec: FollowerSpec, personality: str = "arducopter", sysid: int = 1,
            speed: float = SPEED, params: tuple[tuple[str, float], ...] = ()
            ) -> Iterator[VehicleSim]:
    """A simulated vehicle at ``spec``'s start, on a free TCP port.

    PX4's COM_OF_LOSS_T (1 s) is 0.1 s of wall time at the tests' 10x: a stall of this VM
    that long (they reach 70 ms and more) would drop the vehicle out of OFFBOARD, into
    Position, in the middle of a take-off. The PX4 vehicle here waits 5 s of its time
    (0.5 s of wall time) instead; what these tests check does not depend on the figure."""
    config = sim_config(spec, sysid, 0, speed, 1.0, personality)
    if personality == "px4":
        config = replace(config, params=(*config.params, ("COM_OF_LOSS_T", 5.0)))
    config = replace(config, params=(*config.params, *params))
    with VehicleSim(config) as sim:
        yield sim


def plant(sc: Scenario, spec: FollowerSpec, port: int, records: Records,
          sysid: int = 1, peers: Callable[[], dict[str, Any]] | None = None,
          speed: float = SPEED) -> MavlinkPlant:
    uri = f"mavlink+tcp://127.0.0.1:{port}?sysid={sysid}"
    return open_mavlink_plant(uri, spec, sc.dt_s, PlantPort(spec.id, speed, records.emit,
                                                           peers or dict))


def fly(p: MavlinkPlant, u: tuple[float, ...], periods: int, dt_s: float,
        speed: float = SPEED) -> np.ndarray:
    """``periods`` control periods of ``u`` on the wall clock; the last state."""
    x = p.state()
    due = time.monotonic()
    for _ in range(periods):
        x = p.state()
        p.apply(np.array(u, dtype=float))
        due += dt_s / speed
        time.sleep(max(0.0, due - time.monotonic()))  # the control period, not a sync
    return x

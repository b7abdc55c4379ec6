"""The other transports against corral vehicle-sim: UDP (udpout) and serial (a pty
relayed to the simulator's TCP port). Each connects, identifies the vehicle and gets to
READY with telemetry flowing."""

from __future__ import annotations

import os
import selectors
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import replace

import pytest

from agent.plant import PlantPort
from agent.vehicle import Lifecycle
from bridge._mavlink_sims import sim_config
from bridge.mavlink import open_mavlink_plant
from sim_plant.vehicle_sim import Endpoint, VehicleSim
from tests.integration.bridgetools import SPEED, Records, follower, quad, vehicle


def _ready(uri: str) -> Records:
    sc = quad()
    spec = follower(sc)
    records = Records()
    with open_mavlink_plant(uri, spec, sc.dt_s, PlantPort("F1", SPEED, records.emit)) as p:
        assert p.lifecycle is Lifecycle.READY
        x = p.state()
        assert x[0] == pytest.approx(-8.0, abs=0.05) and x[1] == pytest.approx(-8.0, abs=0.05)
    return records


def test_udpout_to_the_simulator() -> None:
    spec = follower(quad())
    cfg = replace(sim_config(spec, 1, 0, SPEED, 1.0, "arducopter"),
                  listen=(Endpoint("udp", "127.0.0.1", 0),))
    with VehicleSim(cfg) as sim:
        _ready(f"mavlink+udp://127.0.0.1:{sim.udp_port}?mode=udpout&sysid=1")


@contextmanager
def _pty_to_tcp(port: int) -> Iterator[str]:
    """A pseudo-terminal whose other side is relayed to 127.0.0.1:port."""
    master, slave = os.openpty()
    path = os.ttyname(slave)
    sock = socket.create_connection(("127.0.0.1", port))
    stop = threading.Event()

    def relay() -> None:
        sel = selectors.DefaultSelector()
        sel.register(master, selectors.EVENT_READ)
        sel.register(sock, selectors.EVENT_READ)
        while not stop.is_set():
            for key, _ in sel.select(0.05):
                try:
                    if key.fileobj is sock:
                        data = sock.recv(65536)
                        if not data:
                            return
                        os.write(master, data)
                    else:
                        os.write(sock.fileno(), os.read(master, 65536))
                except OSError:
                    return

    t = threading.Thread(target=relay, daemon=True)
    t.start()
    try:
        yield path
    finally:
        stop.set()
        t.join(timeout=5)
        sock.close()
        os.close(master)
        os.close(slave)


def test_serial_through_a_pty() -> None:
    pytest.importorskip("serial")
    spec = follower(quad())
    with vehicle(spec) as sim, _pty_to_tcp(sim.tcp_port) as device:
        _ready(f"mavlink+serial://{device}?baud=921600")

"""MAVLink 2 signing between the bridge and ``corral vehicle-sim``: with the vehicle's key
the bridge flies it; unsigned or wrongly signed commands are rejected by the vehicle,
and nothing arms."""

from __future__ import annotations

import dataclasses
import os
import socket
from collections.abc import Iterator
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mav

from agent.errors import PlantError
from agent.plant import PlantPort
from bridge._mavlink_sims import sim_config
from bridge.mavlink import open_mavlink_plant
from sim_plant.vehicle_sim import VehicleSim
from tests.integration.bridgetools import SPEED, Records, follower, quad

pytestmark = pytest.mark.slow


@pytest.fixture
def keys(tmp_path: Path) -> tuple[Path, Path]:
    good, bad = tmp_path / "vehicle.key", tmp_path / "other.key"
    good.write_bytes(os.urandom(32))
    bad.write_bytes(os.urandom(32))
    return good, bad


@pytest.fixture
def signed_vehicle(keys: tuple[Path, Path]) -> Iterator[VehicleSim]:
    spec = follower(quad())
    cfg = dataclasses.replace(sim_config(spec, 1, 0, SPEED, 1.0, "arducopter"),
                              signing_key=keys[0].read_bytes())
    with VehicleSim(cfg) as sim:
        yield sim


def _open(sim: VehicleSim, key: Path | None):  # type: ignore[no-untyped-def]
    sc = quad()
    spec = follower(sc)
    uri = f"mavlink+tcp://127.0.0.1:{sim.tcp_port}?sysid=1" + (f"&key={key}" if key else "")
    return open_mavlink_plant(uri, spec, sc.dt_s, PlantPort(spec.id, SPEED, Records().emit, dict))


def test_the_vehicles_key_flies_it(signed_vehicle: VehicleSim, keys: tuple[Path, Path]) -> None:
    with _open(signed_vehicle, keys[0]) as p:
        p.prepare()
        assert signed_vehicle.snapshot().armed
        p.finish()
    snap = signed_vehicle.snapshot()
    assert snap.counts.bad_signature == 0 and not snap.armed


def test_unsigned_commands_are_rejected(signed_vehicle: VehicleSim) -> None:
    with pytest.raises(PlantError), _open(signed_vehicle, None) as p:
        p.prepare()
    snap = signed_vehicle.snapshot()
    assert snap.counts.bad_signature > 0
    assert not snap.armed


def test_wrongly_signed_link_is_refused(signed_vehicle: VehicleSim, keys: tuple[Path, Path]) -> None:
    """The bridge drops the vehicle's heartbeats (their signatures do not verify with its
    key), so it never gets as far as commanding; a wrongly signed command sent anyway is
    rejected by the vehicle."""
    with pytest.raises(PlantError, match="HEARTBEAT"), _open(signed_vehicle, keys[1]) as p:
        p.prepare()
    assert not signed_vehicle.snapshot().armed
    conn = mav.MAVLink(None, srcSystem=250, srcComponent=191)
    conn.signing.secret_key = keys[1].read_bytes()
    conn.signing.sign_outgoing = True
    conn.signing.link_id = 1
    conn.signing.timestamp = 1
    arm = conn.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(conn)
    before = signed_vehicle.snapshot().counts.bad_signature
    with socket.create_connection(("127.0.0.1", signed_vehicle.tcp_port), timeout=5) as s:
        s.sendall(arm)
        signed_vehicle.wait_for(lambda snap: snap.counts.bad_signature > before, 10.0)
    assert not signed_vehicle.snapshot().armed

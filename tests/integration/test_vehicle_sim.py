"""corral vehicle-sim over real sockets on 127.0.0.1, driven by pymavlink (and MAVSDK).

Every simulator here listens on port 0 (a free port), runs 20x faster than the wall
clock, boots as its autopilot does (ArduCopter: BOOT until 2.45 s) and gets its EKF
position estimate after 2 simulated seconds (or once booted). These tests check the
protocol and the autopilot's logic, so they fly the ``ideal`` tracking model (a plain
first-order lag: exact figures); tests/integration/test_conformance.py checks the fitted
models against the real autopilots. Tests wait on MAVLink messages or on
:meth:`VehicleSim.wait_for`, never on sleeps; every wait has a wall-clock bound. Rates and
durations are checked in simulated time (``time_boot_ms``).
"""

from __future__ import annotations

import contextlib
import math
import os
import selectors
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_plant.vehicle_sim import Endpoint, Fleet, SimConfig, VehicleSim, main

SPEEDUP = 20.0
EKF_DELAY_S = 2.0
WAIT_S = 15.0  # wall-clock bound on any single wait
ANY_TCP = Endpoint("tcp", "127.0.0.1", 0)
ANY_UDP = Endpoint("udp", "127.0.0.1", 0)
GUIDED, LOITER, RTL, LAND = 4, 5, 6, 9
VEL_ONLY, ACC_ONLY, POS_ONLY = 0x0DC7, 0x0C3F, 0x0DF8
MAV_FRAME_LOCAL_NED = 1
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
PX4_POSCTL, PX4_OFFBOARD, PX4_HOLD = 0x00030000, 0x00060000, 0x03040000
REPO = Path(__file__).resolve().parents[2]


class Gcs:
    """A minimal ground station on pymavlink's MAVLink 2 codec (no mavutil globals)."""

    def __init__(self, endpoint: Endpoint, key: bytes | None = None) -> None:
        if endpoint.scheme == "tcp":
            self.sock = socket.create_connection((endpoint.host, endpoint.port), timeout=WAIT_S)
        else:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            self.sock.connect((endpoint.host, endpoint.port))
        self.mav = mavlink2.MAVLink(self, 255, 190)
        self.mav.robust_parsing = True
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.sign_outgoing = True
            self.mav.signing.link_id = 7
            self.mav.signing.timestamp = int((time.time() - 1420070400) * 1e5)
        self._queue: deque[Any] = deque()
        self.texts: list[str] = []  # every STATUSTEXT seen, even while waiting for others
        self.acks: list[tuple[int, int]] = []  # every COMMAND_ACK seen: (command, result)

    def write(self, data: bytes) -> None:
        self.sock.sendall(data)

    def close(self) -> None:
        self.sock.close()

    def recv(
        self, kind: str, where: Callable[[Any], bool] | None = None, timeout_s: float = WAIT_S
    ) -> Any:
        """The next message of type ``kind`` (satisfying ``where``), skipping others."""
        deadline = time.monotonic() + timeout_s
        while True:
            while self._queue:
                msg = self._queue.popleft()
                if msg.get_type() == kind and (where is None or where(msg)):
                    return msg
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no {kind} within {timeout_s} s")
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65536)
            except TimeoutError:
                continue
            if not data:
                raise ConnectionError("simulator closed the connection")
            msgs = self.mav.parse_buffer(data) or []
            self.texts += [m.text for m in msgs if m.get_type() == "STATUSTEXT"]
            self.acks += [(m.command, m.result) for m in msgs if m.get_type() == "COMMAND_ACK"]
            self._queue.extend(msgs)

    def command(self, command: int, *params: float, target: int = 1) -> Any:
        """Send COMMAND_LONG and return its COMMAND_ACK."""
        p = [*params, *[0.0] * (7 - len(params))]
        self.mav.command_long_send(target, 1, command, 0, *p)
        return self.recv("COMMAND_ACK", lambda m: m.command == command)

    def command_text(self, command: int, *params: float) -> tuple[list[str], Any]:
        """Send COMMAND_LONG that the vehicle explains: its STATUSTEXTs (all that came
        between sending and the ack, the vehicle's other news too) and the ack."""
        p = [*params, *[0.0] * (7 - len(params))]
        seen = len(self.texts)
        self.mav.command_long_send(1, 1, command, 0, *p)
        ack = self.recv("COMMAND_ACK", lambda m: m.command == command)
        return self.texts[seen:], ack

    def stream(self, msg_id: int, hz: float) -> None:
        assert self.command(511, msg_id, 1e6 / hz).result == ACCEPTED

    def setpoint(self, mask: int, p: tuple[float, float, float] = (0, 0, 0),
                 v: tuple[float, float, float] = (0, 0, 0),
                 a: tuple[float, float, float] = (0, 0, 0), frame: int = MAV_FRAME_LOCAL_NED,
                 target: int = 1) -> None:  # fmt: skip
        self.mav.set_position_target_local_ned_send(0, target, 1, frame, mask, *p, *v, *a, 0, 0)

    def position(self, where: Callable[[Any], bool] | None = None) -> Any:
        return self.recv("LOCAL_POSITION_NED", where)


@pytest.fixture(autouse=True)
def no_leftover_sim_threads() -> Iterator[None]:
    yield
    left = [t.name for t in threading.enumerate() if t.name.startswith("vehicle-sim")]
    assert not left, f"simulator threads still running: {left}"


def config(**overrides: Any) -> SimConfig:
    base: dict[str, Any] = {
        "listen": (ANY_TCP, ANY_UDP),
        "speedup": SPEEDUP,
        "ekf_delay_s": EKF_DELAY_S,
        "tracking": "ideal",
        "push": (),  # PX4 would push to 127.0.0.1:14540, where another run may listen
    }
    return SimConfig(**{**base, **overrides})


@pytest.fixture
def sim() -> Iterator[VehicleSim]:
    with VehicleSim(config()) as running:
        yield running


@pytest.fixture
def gcs(sim: VehicleSim) -> Iterator[Gcs]:
    client = Gcs(sim.endpoint("tcp"))
    try:
        yield client
    finally:
        client.close()


def ready(sim: VehicleSim) -> None:
    sim.wait_for(lambda s: s.ekf_ready, WAIT_S)


def fly_to(gcs: Gcs, sim: VehicleSim, alt_m: float) -> Any:
    """GUIDED, arm, take off to ``alt_m``; returns the first LOCAL_POSITION_NED there."""
    ready(sim)
    gcs.stream(32, 20)
    assert gcs.command(176, 1, GUIDED).result == ACCEPTED
    assert gcs.command(400, 1).result == ACCEPTED
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, alt_m).result == ACCEPTED
    return gcs.position(lambda m: -m.z >= alt_m - 0.15)


def follow(gcs: Gcs, send: Callable[[Any], None], until: Callable[[Any], bool]) -> Any:
    """Call ``send(msg)`` on every LOCAL_POSITION_NED (so at its rate in simulated time)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        msg = gcs.position()
        if until(msg):
            return msg
        send(msg)
    raise TimeoutError(f"condition not met within {WAIT_S} s")


def _named(name: str) -> Callable[[Any], bool]:
    return lambda m: m.param_id == name


# -- identity and streams ----------------------------------------------------------------


def test_heartbeat_identifies_an_arducopter_quad_on_mavlink2(gcs: Gcs) -> None:
    hb = gcs.recv("HEARTBEAT")
    assert (hb.type, hb.autopilot, hb.custom_mode) == (2, 3, 0)
    assert hb.base_mode & 128 == 0  # disarmed
    assert hb.get_header().srcSystem == 1
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 framing


def test_sysid_is_instance_plus_one() -> None:
    with VehicleSim(config(instance=2)) as sim:
        client = Gcs(sim.endpoint("tcp"))
        try:
            assert client.recv("HEARTBEAT").get_header().srcSystem == 3
        finally:
            client.close()


def test_default_ports_follow_arducopter_sitl() -> None:
    cfg = SimConfig(instance=3)
    assert [str(e) for e in cfg.resolved_listen] == ["tcp:127.0.0.1:5790", "udp:127.0.0.1:5790"]


def test_streams_only_heartbeats_until_asked(sim: VehicleSim, gcs: Gcs) -> None:
    """ArduCopter streams HEARTBEAT alone; what else comes is news (texts, parameters it
    changed, TIMESYNC requests, home and origin once set), as the real one sends."""
    ready(sim)
    first = gcs.recv("HEARTBEAT")
    gcs.recv("HEARTBEAT")
    gcs.recv("HEARTBEAT")  # two simulated seconds of traffic after the first
    kinds = {m.get_type() for m in gcs._queue} | {first.get_type()}
    assert kinds <= {"HEARTBEAT", "STATUSTEXT", "PARAM_VALUE", "TIMESYNC", "HOME_POSITION",
                     "GPS_GLOBAL_ORIGIN", "BAD_DATA"}
    assert "LOCAL_POSITION_NED" not in kinds and "ATTITUDE" not in kinds


def test_local_position_streams_at_50hz_in_simulated_time(sim: VehicleSim, gcs: Gcs) -> None:
    ready(sim)
    gcs.stream(32, 50)
    first = gcs.position()
    last = first
    for _ in range(200):
        last = gcs.position()
    span_s = (last.time_boot_ms - first.time_boot_ms) / 1000.0
    assert 200 / span_s == pytest.approx(50.0, rel=0.01)


def test_get_message_interval_reads_back_the_rate(gcs: Gcs) -> None:
    gcs.stream(33, 25)
    for msg_id, interval_us in ((33, 40000), (30, -1)):  # 30 (ATTITUDE) is not streaming
        gcs.mav.command_long_send(1, 1, 510, 0, msg_id, 0, 0, 0, 0, 0, 0)
        assert gcs.recv("MESSAGE_INTERVAL").interval_us == interval_us  # comes before the ack
        assert gcs.recv("COMMAND_ACK").result == ACCEPTED


def test_200hz_is_honoured_and_faster_is_denied(gcs: Gcs) -> None:
    assert gcs.command(511, 30, 5000).result == ACCEPTED
    assert gcs.command(511, 30, 4000).result == DENIED
    assert gcs.command(511, 30, -1).result == ACCEPTED


def test_unstreamable_message_id_fails(gcs: Gcs) -> None:
    assert gcs.command(511, 9999, 100000).result == FAILED


def test_request_data_stream_position_group(sim: VehicleSim, gcs: Gcs) -> None:
    ready(sim)
    gcs.mav.request_data_stream_send(1, 1, 6, 10, 1)
    gcs.recv("GLOBAL_POSITION_INT")
    msg = gcs.position()
    lat, lon, alt = -35.363261, 149.165230, 584.0
    pos = gcs.recv("GLOBAL_POSITION_INT", lambda m: m.time_boot_ms > msg.time_boot_ms)
    assert (pos.lat / 1e7, pos.lon / 1e7, pos.alt / 1000) == pytest.approx((lat, lon, alt))


def test_statustext_comes_unrequested(sim: VehicleSim, gcs: Gcs) -> None:
    """Boot news comes unasked, in ArduCopter SITL's words and order; the console text SITL
    writes to its first port before MAVLink takes it arrives first, as bad data."""
    gcs.recv("STATUSTEXT", lambda m: m.text == "Calibrating barometer")
    texts, ack = gcs.command_text(400, 1)  # refused while booting
    assert ack.result == FAILED and "Arm: Need Alt Estimate" in texts
    gcs.recv("STATUSTEXT", lambda m: m.text == "ArduPilot Ready")
    assert gcs.texts[:2] == ["RCInput: decoding UDP (Pulses)", "Calibrating barometer"]
    assert sim.snapshot().booted


def test_pymavlink_mavutil_sees_an_arducopter(
    sim: VehicleSim, monkeypatch: pytest.MonkeyPatch
) -> None:
    """mavutil (what most bridges use) decodes modes and arming as it does for ArduCopter."""
    from pymavlink import mavutil

    saved = (mavutil.mavlink, mavutil.current_dialect)
    monkeypatch.setenv("MAVLINK20", "1")
    conn = mavutil.mavlink_connection(
        f"tcp:127.0.0.1:{sim.tcp_port}", source_system=255, dialect="ardupilotmega"
    )
    try:
        assert conn.wait_heartbeat(timeout=WAIT_S) is not None and conn.mavlink20()
        ready(sim)
        conn.set_mode(conn.mode_mapping()["GUIDED"])
        conn.arducopter_arm()
        deadline = time.monotonic() + WAIT_S
        while not (conn.flightmode == "GUIDED" and conn.motors_armed()):
            assert time.monotonic() < deadline, "mavutil never saw GUIDED and armed"
            conn.recv_match(type="HEARTBEAT", blocking=True, timeout=1.0)
    finally:
        conn.close()
        mavutil.mavlink, mavutil.current_dialect = saved


# -- modes and arming ---------------------------------------------------------------------


def test_arming_is_refused_until_the_ekf_has_a_position(sim: VehicleSim, gcs: Gcs) -> None:
    assert gcs.command(400, 1).result == FAILED
    ready(sim)
    assert gcs.command(176, 1, GUIDED).result == ACCEPTED
    gcs.stream(193, 5)
    assert gcs.recv("EKF_STATUS_REPORT").flags & 0x18 == 0x18  # horizontal position ok
    assert gcs.command(400, 1).result == ACCEPTED
    assert gcs.recv("HEARTBEAT", lambda m: m.base_mode & 128).custom_mode == GUIDED


@pytest.mark.parametrize(("mode", "name"), [(LAND, "LAND"), (RTL, "RTL"), (17, "BRAKE")])
def test_arming_is_refused_in_modes_that_cannot_arm(
    sim: VehicleSim, gcs: Gcs, mode: int, name: str
) -> None:
    ready(sim)
    assert gcs.command(176, 1, mode).result == ACCEPTED
    texts, ack = gcs.command_text(400, 1)
    assert ack.result == FAILED and f"Arm: {name} mode not armable" in texts


def test_set_mode_message_is_acknowledged(gcs: Gcs) -> None:
    gcs.mav.set_mode_send(1, 1, LOITER)
    assert gcs.recv("COMMAND_ACK", lambda m: m.command == 11).result == ACCEPTED
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == LOITER)


def test_unknown_mode_fails(gcs: Gcs) -> None:
    assert gcs.command(176, 1, 99).result == FAILED


def test_disarm_in_flight_is_refused_unless_forced(sim: VehicleSim, gcs: Gcs) -> None:
    fly_to(gcs, sim, 3.0)
    assert gcs.command(400, 0).result == FAILED
    assert gcs.command(400, 0, 21196).result == ACCEPTED


# -- GUIDED flight ------------------------------------------------------------------------


def test_takeoff_reaches_the_commanded_altitude(sim: VehicleSim, gcs: Gcs) -> None:
    top = fly_to(gcs, sim, 10.0)
    later = gcs.position(lambda m: m.time_boot_ms >= top.time_boot_ms + 3000)
    assert -later.z == pytest.approx(10.0, abs=0.1)
    assert abs(later.vz) < 0.05


def test_takeoff_needs_guided_and_armed(sim: VehicleSim, gcs: Gcs) -> None:
    ready(sim)
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == FAILED  # STABILIZE, disarmed
    gcs.command(176, 1, GUIDED)
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, 5.0).result == FAILED  # disarmed


def test_velocity_setpoints_reach_the_commanded_velocity(sim: VehicleSim, gcs: Gcs) -> None:
    start = fly_to(gcs, sim, 5.0)
    msg = follow(
        gcs,
        lambda _: gcs.setpoint(VEL_ONLY, v=(3.0, -1.0, 0.0)),
        lambda m: m.time_boot_ms >= start.time_boot_ms + 5000,
    )
    assert (msg.vx, msg.vy, msg.vz) == pytest.approx((3.0, -1.0, 0.0), abs=0.05)


def test_acceleration_setpoints_integrate(sim: VehicleSim, gcs: Gcs) -> None:
    start = fly_to(gcs, sim, 5.0)
    gcs.setpoint(ACC_ONLY, a=(1.0, 0.0, 0.0))
    first = gcs.position(lambda m: m.vx > 0.05)
    msg = follow(
        gcs,
        lambda _: gcs.setpoint(ACC_ONLY, a=(1.0, 0.0, 0.0)),
        lambda m: m.time_boot_ms >= first.time_boot_ms + 2000,
    )
    assert start.vx == pytest.approx(0.0, abs=0.05)
    assert msg.vx - first.vx == pytest.approx(2.0, abs=0.1)  # 1 m/s² for 2 s


def test_position_setpoint_flies_to_the_point(sim: VehicleSim, gcs: Gcs) -> None:
    fly_to(gcs, sim, 5.0)
    gcs.setpoint(POS_ONLY, p=(8.0, 4.0, -6.0))
    msg = gcs.position(lambda m: math.dist((m.x, m.y, m.z), (8.0, 4.0, -6.0)) < 0.05)
    assert math.hypot(msg.vx, msg.vy) < 0.3


def test_setpoint_timeout_brakes_and_holds_in_guided(sim: VehicleSim, gcs: Gcs) -> None:
    fly_to(gcs, sim, 5.0)
    gcs.setpoint(VEL_ONLY, v=(2.0, 0.0, 0.0))
    sent = gcs.position()
    before = gcs.position(lambda m: m.time_boot_ms >= sent.time_boot_ms + 2500)
    assert before.vx == pytest.approx(2.0, abs=0.1)  # still flying: GUID_TIMEOUT is 3 s
    stopped = gcs.position(lambda m: m.time_boot_ms >= sent.time_boot_ms + 6500)
    held = gcs.position(lambda m: m.time_boot_ms >= stopped.time_boot_ms + 3000)
    assert math.hypot(stopped.vx, stopped.vy, stopped.vz) < 0.05
    assert math.dist((held.x, held.y, held.z), (stopped.x, stopped.y, stopped.z)) < 0.05
    assert gcs.recv("HEARTBEAT").custom_mode == GUIDED


def test_unsupported_type_mask_brakes(sim: VehicleSim, gcs: Gcs) -> None:
    start = fly_to(gcs, sim, 5.0)
    follow(gcs, lambda _: gcs.setpoint(VEL_ONLY, v=(3.0, 0.0, 0.0)), lambda m: m.vx > 2.9)
    gcs.setpoint(0x0C38, p=(50.0, 0, -5), a=(1.0, 0, 0))  # position + acceleration
    stopped = gcs.position(lambda m: abs(m.vx) < 0.05 and m.x > start.x + 1)
    assert stopped.x < 40.0
    assert sim.snapshot().counts.unsupported_setpoint == 1


def test_setpoints_outside_guided_are_ignored(sim: VehicleSim, gcs: Gcs) -> None:
    top = fly_to(gcs, sim, 5.0)
    assert gcs.command(176, 1, LOITER).result == ACCEPTED
    msg = follow(
        gcs,
        lambda _: gcs.setpoint(VEL_ONLY, v=(3.0, 0.0, 0.0)),
        lambda m: m.time_boot_ms >= top.time_boot_ms + 3000,
    )
    assert abs(msg.vx) < 0.05
    assert sim.snapshot().counts.ignored_setpoint > 0


def test_land_descends_and_disarms_after_touchdown(sim: VehicleSim, gcs: Gcs) -> None:
    fly_to(gcs, sim, 4.0)
    assert gcs.command(176, 1, LAND).result == ACCEPTED
    mid = gcs.position(lambda m: -m.z < 2.0)
    assert mid.vz == pytest.approx(0.5, abs=0.05)  # LAND_SPEED below LAND_ALT_LOW
    gcs.recv("STATUSTEXT", lambda m: m.text == "Disarming motors")
    assert any(t.startswith("SIM Hit ground at 0.5") for t in gcs.texts)
    hb = gcs.recv("HEARTBEAT")
    assert hb.base_mode & 128 == 0 and hb.custom_mode == LAND
    assert gcs.position().z == pytest.approx(0.0, abs=0.01)


def test_scripted_guided_takeoff_velocity_leg_land(sim: VehicleSim, gcs: Gcs) -> None:
    """The issue's acceptance flight: takeoff -> velocity leg -> land, all over MAVLink."""
    top = fly_to(gcs, sim, 6.0)
    leg = follow(
        gcs,
        lambda _: gcs.setpoint(VEL_ONLY, v=(0.0, 2.0, 0.0)),
        lambda m: m.y >= 10.0,
    )
    assert leg.vy == pytest.approx(2.0, abs=0.05) and -leg.z == pytest.approx(6.0, abs=0.1)
    assert gcs.command(176, 1, LAND).result == ACCEPTED
    gcs.recv("HEARTBEAT", lambda m: m.base_mode & 128 == 0)
    down = gcs.position()
    assert down.z == pytest.approx(0.0, abs=0.01) and down.y == pytest.approx(leg.y, abs=1.5)
    assert down.time_boot_ms > top.time_boot_ms


def test_fence_breach_switches_to_rtl(sim: VehicleSim, gcs: Gcs) -> None:
    for name, value in (("FENCE_RADIUS", 30.0), ("FENCE_ENABLE", 1.0)):
        gcs.mav.param_set_send(1, 1, name.encode(), value, 9)
        assert gcs.recv("PARAM_VALUE", _named(name)).param_value == value
    fly_to(gcs, sim, 5.0)
    follow(gcs, lambda _: gcs.setpoint(VEL_ONLY, v=(8.0, 0.0, 0.0)), lambda m: m.x > 31.0)
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == RTL)
    assert "Fence Breached" in gcs.texts
    gcs.position(lambda m: m.x < 1.0)  # RTL brings it home


# -- parameters ---------------------------------------------------------------------------


def test_param_read_by_name_and_index(gcs: Gcs) -> None:
    gcs.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
    msg = gcs.recv("PARAM_VALUE", _named("GUID_TIMEOUT"))
    assert (msg.param_value, msg.param_type) == (3.0, 9)
    gcs.mav.param_request_read_send(1, 1, b"", msg.param_index)
    assert gcs.recv("PARAM_VALUE", lambda m: m.param_index == msg.param_index)


def test_param_set_changes_guid_timeout(gcs: Gcs) -> None:
    gcs.mav.param_set_send(1, 1, b"GUID_TIMEOUT", 1.5, 9)
    assert gcs.recv("PARAM_VALUE", _named("GUID_TIMEOUT")).param_value == 1.5


def test_param_set_out_of_range_is_refused(gcs: Gcs) -> None:
    gcs.mav.param_set_send(1, 1, b"MAV_SYSID", 300, 4)
    assert gcs.recv("STATUSTEXT", lambda m: m.text.startswith("Param set refused"))
    assert gcs.recv("PARAM_VALUE", _named("MAV_SYSID")).param_value == 1.0


def test_unsolicited_parameters_are_announced_with_index_65535(gcs: Gcs) -> None:
    """ArduCopter announces parameters it sets itself (sensor ids, calibrations) unasked,
    with param_index 65535, as the real one does at boot."""
    msg = gcs.recv("PARAM_VALUE", _named("INS_GYROFFS_X"))
    assert msg.param_index == 65535 and msg.param_type == 9


def test_param_list_sends_every_parameter(gcs: Gcs) -> None:
    gcs.mav.param_request_list_send(1, 1)
    first = gcs.recv("PARAM_VALUE", lambda m: m.param_index != 65535)
    names = {first.param_id} | {
        gcs.recv("PARAM_VALUE", lambda m: m.param_index != 65535).param_id
        for _ in range(first.param_count - 1)
    }
    assert {"GUID_TIMEOUT", "MAV_SYSID", "FENCE_RADIUS", "FENCE_ALT_MAX"} <= names
    assert len(names) == first.param_count


def test_initial_param_from_config() -> None:
    with VehicleSim(config(params=(("GUID_TIMEOUT", 1.0),))) as sim:
        client = Gcs(sim.endpoint("tcp"))
        try:
            client.mav.param_request_read_send(1, 1, b"GUID_TIMEOUT", -1)
            assert client.recv("PARAM_VALUE", _named("GUID_TIMEOUT")).param_value == 1.0
        finally:
            client.close()


# -- bad input ----------------------------------------------------------------------------


def test_garbage_truncated_and_corrupt_frames_are_survived(sim: VehicleSim, gcs: Gcs) -> None:
    good = gcs.mav.command_long_encode(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0).pack(gcs.mav)
    corrupt = bytearray(good)
    corrupt[-1] ^= 0xFF
    gcs.write(b"\x00\x11garbage\x7f" * 20)
    gcs.write(bytes(corrupt))
    gcs.write(good[: len(good) // 2])  # truncated: swallows what follows, fails its CRC
    gcs.write(b"\x01" * 300)
    assert gcs.command(520).result == ACCEPTED  # the vehicle still answers
    counts = sim.snapshot().counts
    assert counts.garbage >= 2 and counts.bad_crc >= 2 and counts.handler_error == 0


def test_unknown_message_id_is_counted(sim: VehicleSim, gcs: Gcs) -> None:
    frame = bytearray(gcs.mav.heartbeat_encode(6, 8, 0, 0, 0).pack(gcs.mav))
    frame[7:10] = (60000).to_bytes(3, "little")  # an id no dialect defines
    gcs.write(bytes(frame))
    gcs.command(520)
    assert sim.snapshot().counts.unknown_message == 1


def test_wrong_target_system_is_ignored(sim: VehicleSim, gcs: Gcs) -> None:
    gcs.mav.command_long_send(42, 1, 176, 0, 1, LOITER, 0, 0, 0, 0, 0)
    gcs.setpoint(VEL_ONLY, v=(1.0, 0, 0), target=42)
    assert gcs.command(520).result == ACCEPTED
    assert gcs.recv("HEARTBEAT").custom_mode == 0
    assert sim.snapshot().counts.wrong_target == 2


def test_nan_setpoint_is_ignored(sim: VehicleSim, gcs: Gcs) -> None:
    top = fly_to(gcs, sim, 5.0)
    gcs.setpoint(VEL_ONLY, v=(math.nan, 0.0, 0.0))
    msg = gcs.position(lambda m: m.time_boot_ms >= top.time_boot_ms + 2000)
    assert math.isfinite(msg.x) and abs(msg.vx) < 0.05
    assert sim.snapshot().counts.invalid_setpoint == 1


@pytest.mark.parametrize(
    ("params", "result"),
    [
        ((400, 5.0), UNSUPPORTED),  # arm with param1 = 5
        ((176, 1, math.nan), DENIED),  # mode NaN
        ((176, 1, -7), DENIED),
        ((22, 0, 0, 0, 0, 0, 0, math.inf), DENIED),  # takeoff to infinity
        ((511, 32, math.nan), DENIED),
        ((31337,), UNSUPPORTED),  # no such command
    ],
)
def test_out_of_range_commands_are_nacked(
    sim: VehicleSim, gcs: Gcs, params: tuple[float, ...], result: int
) -> None:
    assert gcs.command(int(params[0]), *params[1:]).result == result
    assert sim.snapshot().counts.nacked_command == 1


# -- signing ------------------------------------------------------------------------------

KEY = bytes(range(32))


def test_signing_rejects_unsigned_commands_but_not_heartbeats() -> None:
    with VehicleSim(config(signing_key=KEY)) as sim:
        client = Gcs(sim.endpoint("tcp"), key=KEY)
        try:
            client.mav.signing.sign_outgoing = False
            client.mav.heartbeat_send(6, 8, 0, 0, 0)
            client.mav.command_long_send(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0)
            client.mav.signing.sign_outgoing = True
            client.mav.command_long_send(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0)
            ack = client.recv("COMMAND_ACK", lambda m: m.command in (512, 520))
            assert ack.command == 520 and ack._signed  # the unsigned 512 got no answer
            assert sim.snapshot().counts.bad_signature == 1
        finally:
            client.close()


def test_signing_rejects_a_wrong_key() -> None:
    with VehicleSim(config(signing_key=KEY)) as sim:
        client = Gcs(sim.endpoint("tcp"), key=bytes(32))
        client.mav.signing.allow_unsigned_callback = lambda _mav, _id: True
        try:
            client.mav.command_long_send(1, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0)
            sim.wait_for(lambda s: s.counts.bad_signature == 1, WAIT_S)
        finally:
            client.close()


def test_keyless_client_still_reads_signed_heartbeats() -> None:
    with VehicleSim(config(signing_key=KEY)) as sim:
        client = Gcs(sim.endpoint("tcp"))
        try:
            hb = client.recv("HEARTBEAT")
            assert hb.get_msgbuf()[2] & 1  # MAVLINK_IFLAG_SIGNED
        finally:
            client.close()


# -- transports, fleets, command line -----------------------------------------------------


def test_udp_peer_is_served(sim: VehicleSim) -> None:
    client = Gcs(sim.endpoint("udp"))
    try:
        client.mav.heartbeat_send(6, 8, 0, 0, 0)
        assert client.recv("HEARTBEAT").autopilot == 3
        assert client.command(520).result == ACCEPTED
    finally:
        client.close()


def test_second_tcp_client_gets_its_own_streams(sim: VehicleSim, gcs: Gcs) -> None:
    other = Gcs(sim.endpoint("tcp"))
    try:
        ready(sim)
        other.stream(32, 10)
        other.position()
        gcs.command(520)  # round trip: anything streamed to gcs would have come by now
        assert not [m for m in gcs._queue if m.get_type() == "LOCAL_POSITION_NED"]
    finally:
        other.close()


def test_fleet_runs_vehicles_with_distinct_sysids_and_ports() -> None:
    with Fleet(Fleet.configs(config(listen=(ANY_TCP,)), 3)) as fleet:
        ports = {sim.tcp_port for sim in fleet.sims}
        assert len(ports) == 3
        for expected, sim in enumerate(fleet.sims, start=1):
            client = Gcs(sim.endpoint("tcp"))
            try:
                assert client.recv("HEARTBEAT").get_header().srcSystem == expected
            finally:
                client.close()


def test_fleet_ports_step_by_ten() -> None:
    base = SimConfig(listen=(Endpoint("tcp", "127.0.0.1", 6000),))
    assert [c.listen[0].port for c in Fleet.configs(base, 3)] == [6000, 6010, 6020]


def test_vehicle_sim_runs_once(sim: VehicleSim) -> None:
    with pytest.raises(RuntimeError, match="runs once"):
        sim.start()


def _read_lines(proc: subprocess.Popen[bytes], count: int, timeout_s: float) -> list[str]:
    """The first ``count`` lines of stdout, reading the pipe without blocking past the bound."""
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    data = b""
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(fd, selectors.EVENT_READ)
        while data.count(b"\n") < count:
            left = deadline - time.monotonic()
            if left <= 0 or not sel.select(left):
                raise TimeoutError(f"vehicle-sim printed {data!r}")
            chunk = os.read(fd, 4096)
            if not chunk:
                raise ConnectionError(f"vehicle-sim exited after printing {data!r}")
            data += chunk
    return data.decode().splitlines()[:count]


@contextlib.contextmanager
def _subprocess(*args: str) -> Iterator[subprocess.Popen[bytes]]:
    cmd = [sys.executable, "-m", "sim_plant.vehicle_sim", *args]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    try:
        yield proc
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=WAIT_S)
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()


def test_cli_subprocess_serves_and_exits_cleanly_on_sigterm() -> None:
    with _subprocess("--listen", "tcp:127.0.0.1:0", "--count", "2", "--speedup", "5") as proc:
        lines = _read_lines(proc, 2, WAIT_S)
        ports = [int(line.split("tcp:127.0.0.1:")[1].split()[0]) for line in lines]
        assert "sysid 1" in lines[0] and "sysid 2" in lines[1]
        for sysid, port in enumerate(ports, start=1):
            client = Gcs(Endpoint("tcp", "127.0.0.1", port))
            try:
                assert client.recv("HEARTBEAT").get_header().srcSystem == sysid
            finally:
                client.close()
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=WAIT_S) == 0
        assert proc.stderr is not None and b"Traceback" not in proc.stderr.read()


@pytest.mark.parametrize(
    "argv",
    [
        ["--speedup", "0"],
        ["--listen", "ftp:127.0.0.1:1"],
        ["--home", "1,2"],
        ["--no-such-flag"],
        ["--signing-key", "/nonexistent/key"],
        ["--param", "GUID_TIMEOUT=99"],
        ["--param", "NOT_A_PARAM=1"],
        ["--instance", "-1"],
        ["--tracking", "perfect"],
        ["--push", "tcp:127.0.0.1:14540"],
        ["--ekf-delay", "-1"],
    ],
)
def test_cli_bad_arguments_give_one_line_and_exit_2(
    argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


def test_cli_port_in_use_is_an_error(capsys: pytest.CaptureFixture[str]) -> None:
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        assert main(["--listen", f"tcp:127.0.0.1:{busy.getsockname()[1]}"]) == 2
    assert "cannot listen" in capsys.readouterr().err


def test_cli_help_exits_0(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--help"]) == 0
    assert "corral vehicle-sim" in capsys.readouterr().out


# -- PX4 personality ----------------------------------------------------------------------


@pytest.fixture
def px4() -> Iterator[tuple[VehicleSim, Gcs]]:
    with VehicleSim(config(personality="px4")) as sim:
        client = Gcs(sim.endpoint("tcp"))
        try:
            yield sim, client
        finally:
            client.close()


def test_px4_heartbeat_and_default_mode(px4: tuple[VehicleSim, Gcs]) -> None:
    _, gcs = px4
    hb = gcs.recv("HEARTBEAT")
    assert (hb.autopilot, hb.custom_mode) == (12, PX4_HOLD)


def test_px4_offboard_needs_a_setpoint_stream_before_arming(px4: tuple[VehicleSim, Gcs]) -> None:
    sim, gcs = px4
    ready(sim)
    assert gcs.command(176, 1, 6, 0).result == ACCEPTED
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == PX4_OFFBOARD)
    assert gcs.command(400, 1).result == TEMPORARILY_REJECTED
    gcs.stream(32, 10)
    msg = follow(gcs, _climb_and_arm_after(gcs, 3), lambda m: -m.z > 2.0)
    assert (400, ACCEPTED) in gcs.acks
    assert msg.vz == pytest.approx(-1.0, abs=0.05)


def _climb_and_arm_after(gcs: Gcs, setpoints: int, mode: bool = False) -> Callable[[Any], None]:
    """Stream a 1 m/s climb; after ``setpoints`` of them, (switch to OFFBOARD and) arm."""
    sent: list[int] = []

    def send(_: Any) -> None:
        gcs.setpoint(VEL_ONLY, v=(0.0, 0.0, -1.0))
        sent.append(1)
        if len(sent) == setpoints:
            if mode:
                gcs.mav.command_long_send(1, 1, 176, 0, 1, 6, 0, 0, 0, 0, 0)
            gcs.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)

    return send


def test_px4_offboard_loss_switches_to_position_mode(px4: tuple[VehicleSim, Gcs]) -> None:
    sim, gcs = px4
    ready(sim)
    gcs.stream(32, 10)
    last = follow(gcs, _climb_and_arm_after(gcs, 3, mode=True), lambda m: -m.z > 2.0)
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == PX4_POSCTL)
    assert "Failsafe activated\t" in gcs.texts
    after = gcs.position()
    # The last setpoint went out right after the message before ``last`` (100 ms earlier).
    assert after.time_boot_ms - (last.time_boot_ms - 100) >= 1000  # COM_OF_LOSS_T


def test_px4_takeoff_and_land(px4: tuple[VehicleSim, Gcs]) -> None:
    sim, gcs = px4
    ready(sim)
    gcs.stream(32, 10)
    assert gcs.command(400, 1).result == ACCEPTED
    assert gcs.command(22, 0, 0, 0, 0, 0, 0, math.nan).result == ACCEPTED
    gcs.position(lambda m: -m.z > 2.4)  # MIS_TAKEOFF_ALT 2.5 m
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == PX4_HOLD)
    assert gcs.command(176, 1, 4, 6).result == ACCEPTED  # AUTO.LAND
    assert gcs.recv("HEARTBEAT", lambda m: m.custom_mode == 0x06040000)
    gcs.recv("STATUSTEXT", lambda m: m.text == "Disarmed by landing\t")
    # then Hold (AUTO.LOITER), disarmed, as PX4 SITL reports after AUTO.LAND
    assert gcs.recv("HEARTBEAT", lambda m: m.base_mode & 128 == 0).custom_mode == PX4_HOLD


def test_px4_params_use_bytewise_integers(px4: tuple[VehicleSim, Gcs]) -> None:
    _, gcs = px4
    gcs.mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)
    msg = gcs.recv("PARAM_VALUE", _named("MAV_SYS_ID"))
    raw = msg.get_msgbuf()[10:14]  # param_value is the first payload field
    assert (int.from_bytes(raw, "little"), msg.param_type) == (1, 6)


# -- a ground-station stack that is not pymavlink ---------------------------------------


def test_mavsdk_flies_takeoff_velocity_leg_land(sim: VehicleSim) -> None:
    mavsdk = pytest.importorskip("mavsdk")
    from mavsdk.plugins.action import Action  # type: ignore[import-untyped]
    from mavsdk.plugins.offboard import Offboard, VelocityNedYaw  # type: ignore[import-untyped]
    from mavsdk.plugins.telemetry import Telemetry  # type: ignore[import-untyped]

    conf = mavsdk.Configuration.create_with_component_type(mavsdk.ComponentType.GROUND_STATION)
    drone = mavsdk.Mavsdk(conf)
    try:
        drone.add_any_connection(f"tcpout://127.0.0.1:{sim.tcp_port}")
        system = drone.first_autopilot(WAIT_S)
        assert system is not None and system.autopilot_type() == mavsdk.Autopilot.ARDUPILOT
        telemetry, action, offboard = Telemetry(system), Action(system), Offboard(system)
        ready(sim)
        telemetry.set_rate_position(10.0)
        action.set_takeoff_altitude(5.0)
        action.arm()
        action.takeoff()
        sim.wait_for(lambda s: -s.position_ned_m[2] > 4.9, WAIT_S)
        offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
        offboard.start()
        offboard.set_velocity_ned(VelocityNedYaw(2.0, 0.0, 0.0, 0.0))
        leg = sim.wait_for(lambda s: s.position_ned_m[0] > 6.0, WAIT_S)
        assert leg.velocity_ned_m_s[0] == pytest.approx(2.0, abs=0.05)
        assert telemetry.position().relative_altitude_m == pytest.approx(5.0, abs=0.3)
        assert telemetry.in_air()
        offboard.stop()
        action.land()
        down = sim.wait_for(lambda s: not s.armed, WAIT_S)
        assert down.mode_name == "LAND" and down.position_ned_m[2] == pytest.approx(0.0)
        c = down.counts
        assert c.garbage == c.bad_crc == c.malformed == c.unknown_message == c.handler_error == 0
    finally:
        drone.destroy()

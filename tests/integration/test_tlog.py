"""``corral import-tlog``: a MAVLink telemetry log into a session.

The good log is written by pymavlink's own logging (``mavfile.setup_logfile``, what
MAVProxy does) while a ground station flies the project's vehicle simulator over TCP on
127.0.0.1; the bad ones are made by hand from pymavlink's encoder and then damaged.
"""

from __future__ import annotations

import math
import struct
import time
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from agent.bus import MemoryBus
from agent.errors import SessionError
from agent.wire import Telemetry
from corral.replay import replay
from corral.report import write_report
from corral.session import read_session
from corral.summary import summarize
from corral.tlog import import_tlog, read_tlog
from sim_plant.vehicle_sim import Endpoint, SimConfig, VehicleSim
from tests.integration.sessiontools import run

WAIT_S = 15.0
GUIDED, ACCEPTED = 4, 0
LOCAL_POSITION_NED, GLOBAL_POSITION_INT = 32, 33
VEL_ONLY, MAV_FRAME_LOCAL_NED = 0x0DC7, 1


def _ack(conn: Any, command: int) -> int:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        msg = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if msg is not None and msg.command == command:
            return int(msg.result)
    raise TimeoutError(f"no COMMAND_ACK for {command}")


def _command(conn: Any, command: int, *params: float) -> None:
    p = [*params, *[0.0] * (7 - len(params))]
    conn.mav.command_long_send(1, 1, command, 0, *p)
    assert _ack(conn, command) == ACCEPTED, command


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """GUIDED, arm, take off to 5 m, fly north at 3 m/s; logged by mavutil as a tlog."""
    from pymavlink import mavutil

    tlog = tmp_path_factory.mktemp("flight") / "flight.tlog"
    saved = (mavutil.mavlink, mavutil.current_dialect)
    cfg = SimConfig(listen=(Endpoint("tcp", "127.0.0.1", 0),), speedup=10.0, ekf_delay_s=1.0)
    try:
        with VehicleSim(cfg) as sim:
            conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{sim.tcp_port}",
                                              source_system=255, dialect="ardupilotmega")
            try:
                conn.setup_logfile(str(tlog))
                assert conn.wait_heartbeat(timeout=WAIT_S) is not None
                sim.wait_for(lambda s: s.ekf_ready, WAIT_S)
                _command(conn, 511, LOCAL_POSITION_NED, 1e5)  # 10 Hz, simulated time
                _command(conn, 511, GLOBAL_POSITION_INT, 2e5)
                _command(conn, 176, 1, GUIDED)
                _command(conn, 400, 1)
                _command(conn, 22, 0, 0, 0, 0, 0, 0, 5.0)
                deadline = time.monotonic() + WAIT_S
                flown = False
                after = 0  # LOCAL_POSITION_NED messages logged past 6 m (1 s simulated)
                while time.monotonic() < deadline:
                    msg = conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)
                    if msg is None:
                        continue
                    if -msg.z >= 4.8:
                        flown = True
                        conn.mav.set_position_target_local_ned_send(
                            0, 1, 1, MAV_FRAME_LOCAL_NED, VEL_ONLY, 0, 0, 0, 3.0, 0, 0,
                            0, 0, 0, 0, 0)
                    if flown and msg.x >= 6.0:
                        after += 1
                        if after > 10:  # every stream's newest sample is past 4 m too
                            break
                else:
                    raise TimeoutError("the vehicle never flew 6 m north at 5 m")
            finally:
                conn.close()
                if conn.logfile is not None:  # mavutil's close() leaves the log open and
                    conn.logfile.close()  # its tail in a buffer: flush it to the file
    finally:
        mavutil.mavlink, mavutil.current_dialect = saved
    return tlog


def test_a_simulated_flight_imports_replays_and_reports(flight: Path, tmp_path: Path) -> None:
    out = tmp_path / "flight.mcap"
    code, text, err = run(["import-tlog", str(flight), "-o", str(out), "--dt", "0.05",
                           "--name", "1=F1"])
    assert code == 0, err
    assert "1 vehicles (F1 (sysid 1))" in text and "0 bad frames" in text
    s = read_session(out)
    assert (s.meta.clock, s.meta.followers, s.meta.leaders) == ("realtime", ("F1",), ())
    tele = [m.record for m in s.messages if isinstance(m.record, Telemetry)]
    assert len(tele) > 10 and [r.tick for r in tele] == sorted(r.tick for r in tele)
    up = [r.x[2] for r in tele]
    north = [r.x[1] for r in tele]
    assert up[-1] > 4.5 and north[-1] > 4.0 > north[0]  # ENU: z up, y north
    assert all(math.isclose(r.x[2], r.eta[2]) for r in tele) and all(r.u == () for r in tele)
    assert s.n_foxglove > 0 and s.n_undecodable == 0  # the scene channels came along
    summary = summarize(out)
    assert summary["ticks"] == len(tele) and summary["followers"] == ["F1"]
    write_report(out, tmp_path / "report")  # corral report on an imported flight
    assert (tmp_path / "report" / "report.html").is_file()
    bus = MemoryBus()
    seen: list[str] = []
    bus.subscribe("corral/flight/**", lambda k, _p: seen.append(k))
    stats = replay(out, bus, speed=None)
    assert stats.published == len(tele) == len(seen)


def _frame(mav: Any, t_s: float, north: float, up: float) -> bytes:
    msg = mav.local_position_ned_encode(int(t_s * 1000), north, 0.0, -up, 1.0, 0.0, 0.0)
    return struct.pack(">Q", int((1_700_000_000 + t_s) * 1e6)) + msg.pack(mav)


def test_a_damaged_tlog_imports_what_is_whole(tmp_path: Path) -> None:
    mav = mavlink2.MAVLink(None, srcSystem=3, srcComponent=1)
    frames = [_frame(mav, 0.1 * i, 0.5 * i, 10.0) for i in range(50)]
    bad = bytearray(frames[10])
    bad[20] ^= 0x5A  # a payload byte: the CRC no longer checks
    data = (b"".join(frames[:10]) + bytes(bad) + b"\x00garbage\xfd\xfe" + b"".join(frames[11:])
            + frames[0][:15])  # and the log ends in the middle of a frame
    tlog = tmp_path / "corrupt.tlog"
    tlog.write_bytes(data)
    samples, stats = read_tlog(tlog)
    assert len(samples) == stats.frames == 49
    assert stats.bad_frames >= 1 and stats.garbage_bytes > 0 and stats.truncated_tail
    result = import_tlog(tlog, tmp_path / "out.mcap", dt_s=0.1)
    assert result.vehicles == {"V3": 3}
    s = read_session(tmp_path / "out.mcap")
    ticks = [m.record.tick for m in s.messages if isinstance(m.record, Telemetry)]
    assert ticks == list(range(50))  # the lost sample's tick holds the one before it
    assert "bad frames" in result.describe() and "cut off" in result.describe()


def test_a_file_that_is_no_tlog_is_one_line(tmp_path: Path) -> None:
    junk = tmp_path / "junk.tlog"
    junk.write_bytes(bytes(range(256)) * 8)
    code, out, err = run(["import-tlog", str(junk), "-o", str(tmp_path / "o.mcap")])
    assert (code, out) == (2, "") and "not a MAVLink telemetry log" in err and err.count("\n") == 1
    assert not (tmp_path / "o.mcap").exists()
    mav = mavlink2.MAVLink(None, srcSystem=1)
    hb = mav.heartbeat_encode(2, 3, 0, 0, 0).pack(mav)
    only_hb = tmp_path / "hb.tlog"
    only_hb.write_bytes(struct.pack(">Q", 1_700_000_000_000_000) + hb)
    with pytest.raises(SessionError, match="no position messages"):
        import_tlog(only_hb, tmp_path / "o.mcap")
    code, _out, err = run(["import-tlog", str(only_hb), "-o", str(tmp_path / "o.mcap"),
                           "--name", "x"])
    assert code == 2 and "expected SYSID=ID" in err

"""The recorder under load: a real ``corral record`` process on a Zenoh hub on loopback,
fed as fast as a publisher can go (it is held back, never dropped), or killed with
SIGKILL while recording at a high rate (it loses at most the last second)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from agent import wire
from agent.bus import ZenohBus
from agent.wire import Ack, Beacon, ClockTick, LeaderState, Telemetry, decode, encode, key
from corral.scan import RawMessage, RawScan
from corral.session import read_session
from tests.conftest import PAPER, ROOT
from tests.integration.sessiontools import client, hub

TIMEOUT_S = 60.0
TICKS = 1500  # the paper scenario's periods: its last follower telemetry is tick 1499
FOLLOWERS = ("F1", "F2", "F3", "F4")


def _traffic(n_ticks: int) -> list[tuple[str, bytes]]:
    """A paper swarm's records, tick by tick: 4 telemetry, 3 leader states, 1 beacon."""
    out = []
    for tick in range(n_ticks):
        stamp = tick * 10_000_000
        for i, fid in enumerate(FOLLOWERS):
            rec: wire.Record = Telemetry(fid, tick, stamp, (tick * 0.01, -i), (0.5,),
                                         (1.0, 2.0), "G1", {"L5": 1.0, "F4": 0.25 * i})
            out.append((key("paper", "telemetry", fid), encode(rec)))
        for lid in ("L5", "L6", "L7"):
            rec = LeaderState(lid, tick, tick, stamp, (1.0, tick * 0.5), (1.0, 2.0))
            out.append((key("paper", "leader", lid), encode(rec)))
        fid = FOLLOWERS[tick % 4]
        rec = Beacon(fid, tick, tick, stamp, (0.5, 0.25), (0.5, 0.25), "event")
        out.append((key("paper", "beacon", fid), encode(rec)))
    return out


def _last_telemetry() -> list[tuple[str, bytes]]:
    return [(key("paper", "telemetry", fid),
             encode(Telemetry(fid, TICKS - 1, (TICKS - 1) * 10_000_000, (0.0, 0.0), (0.0,),
                              (0.0, 0.0), "G1", {"L5": 1.0})))
            for fid in FOLLOWERS]


@contextmanager
def _recorder(tmp_path: Path, out: Path) -> Iterator[tuple[ZenohBus, subprocess.Popen[str]]]:
    """A ``corral record`` of the paper swarm on a hub here, once it said hello; and a
    client bus of the hub to publish on."""
    with hub(tmp_path) as (router, client_cfg), client(client_cfg) as bus:
        hello = threading.Event()

        def on_ack(_k: str, payload: bytes) -> None:
            rec = decode("ack", payload)
            if isinstance(rec, Ack) and rec.phase == "hello":
                hello.set()

        router.subscribe("corral/paper/ack/recorder", on_ack)
        proc = subprocess.Popen(
            [sys.executable, "-m", "corral", "record", str(PAPER), "--config",
             str(client_cfg), "--out", str(out)],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            assert hello.wait(TIMEOUT_S), "the recorder never said hello"
            yield bus, proc
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=TIMEOUT_S)


def _by_topic(items: list[tuple[str, bytes]]) -> dict[str, list[bytes]]:
    out: dict[str, list[bytes]] = {}
    for k, payload in items:
        out.setdefault(k, []).append(payload)
    return out


def test_overload_loses_nothing_and_the_file_opens_in_the_mcap_reader(tmp_path: Path) -> None:
    """60,000 records published back to back, faster than the recorder takes them (what
    it has not taken waits in Zenoh's bounded buffers, and a publisher finding them full
    is held back): the finished file holds every record, byte for byte and in order on
    each topic, readable by the ``mcap`` package with the JSON Schemas of the msgspec
    declarations."""
    out = tmp_path / "session.mcap"
    traffic = _traffic(7500)
    sent = [(key("paper", "clock"), encode(ClockTick(0, 0, "trigger"))), *traffic,
            *_last_telemetry()]
    with _recorder(tmp_path, out) as (bus, proc):
        t0 = time.monotonic()
        for k, payload in sent:
            bus.publish(k, payload)
        send_s = time.monotonic() - t0
        bus.publish(key("paper", "clock"), encode(ClockTick(TICKS - 1, 0, "stop")))
        output, _ = proc.communicate(timeout=TIMEOUT_S)
        assert proc.returncode == 0, output
    assert f"recorder: {len(sent) + 1} messages written, 0 rejected" in output
    print(f"\n{len(sent)} records sent in {send_s:.2f} s ({len(sent) / send_s:.0f}/s)")
    with open(out, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        n_messages = summary.statistics.message_count
        got: dict[str, list[bytes]] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            assert schema is not None and channel.message_encoding == "json"
            kind = wire.KIND_OF_SCHEMA[schema.name]
            assert schema.encoding == "jsonschema"
            assert json.loads(schema.data) == wire.json_schema(kind)
            assert message.log_time == message.publish_time == decode(kind,
                                                                      message.data).stamp_ns
            got.setdefault(channel.topic, []).append(message.data)
        (meta,) = list(reader.iter_metadata())
        assert meta.name == "corral" and meta.metadata["swarm"] == "paper"
    clock = got.pop(key("paper", "clock"))
    presence = got.pop(key("paper", "alive", "recorder"))  # its own liveliness token
    assert len(clock) == 2 and len(presence) == 1
    assert n_messages == len(sent) + 1 + len(presence)
    assert got == _by_topic(sent[1:])
    assert not read_session(out).truncated


def test_sigkill_at_a_high_rate_loses_at_most_the_last_second(tmp_path: Path) -> None:
    """Records offered at 10,000 a second, SIGKILL after 2 s: the mcap package refuses
    the cut-off file, and Corral's scan finds every record sent more than a second
    before the kill, each complete chunk whole."""
    out = tmp_path / "session.mcap"
    traffic = _traffic(4_000)  # 32,000 records: more than the run sends before the kill
    rate = 10_000.0
    sent_at: list[float] = []
    with _recorder(tmp_path, out) as (bus, proc):
        bus.publish(key("paper", "clock"), encode(ClockTick(0, 0, "trigger")))
        t0 = time.monotonic()
        for i, (k, payload) in enumerate(traffic):
            now = time.monotonic()
            if now - t0 > 2.0:
                break
            if i > rate * (now - t0):  # ahead of the rate: wait (bounded by the 2 s above)
                time.sleep(i / rate - (now - t0))
            bus.publish(k, payload)
            sent_at.append(time.monotonic())
        proc.kill()
        killed_at = time.monotonic()
        proc.wait(TIMEOUT_S)
    with open(out, "rb") as f, pytest.raises(McapError):
        sum(1 for _ in make_reader(f).iter_messages())
    scan = RawScan(out)
    got = [(m.channel.topic, m.data) for m in scan if isinstance(m, RawMessage)]
    assert scan.status.truncated and scan.status.chunks > 0 and not scan.status.chunks_damaged
    recorded = [(k, p) for k, p in got if k.split("/")[2] not in ("clock", "alive")]
    assert recorded == traffic[:len(recorded)], "the file holds a prefix of what was sent"
    old = sum(1 for t in sent_at if t <= killed_at - 1.0)
    print(f"\n{len(sent_at)} records sent, {len(recorded)} on disk; the last "
          f"{killed_at - sent_at[len(recorded) - 1] if recorded else 0:.3f} s lost")
    assert len(recorded) >= old > 2_000

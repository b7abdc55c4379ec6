"""The MCAP session format: round trips, metadata, and reading cut-off files."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.reader import make_reader

from agent import wire
from agent.errors import SessionError
from agent.wire import Ack, Beacon, ClockTick, LeaderState, Telemetry, TopologyEvent
from corral.session import SessionMeta, SessionWriter, read_session

META = SessionMeta(
    swarm="s1", clock="lockstep", scenario={"name": "t", "graphs": {"g": [[0, 1]]}, "k": 1.5},
    followers=("F1", "F2"), leaders=("L1",), position=(0, 1), dt_s=0.02,
)
RECORDS: tuple[wire.Record, ...] = (
    Beacon(agent_id="F1", seq=3, tick=7, stamp_ns=140_000_000, eta=(0.1, -2.0, 3e-9),
           position=(0.1, -2.0), reason="event"),
    LeaderState(agent_id="L1", seq=7, tick=7, stamp_ns=140_000_000, v=(1.0, 2.0, 0.5),
                position=(1.0, 2.0)),
    Telemetry(agent_id="F2", tick=7, stamp_ns=140_000_000, x=(1.0, 2.0, 3.0), u=(0.25,),
              eta=(0.9, 1.9, 2.9), graph="g", weights={"F1": 1.0, "L1": 0.5},
              deadline_misses=2),
    TopologyEvent(tick=7, stamp_ns=140_000_000, graph="ring"),
    ClockTick(tick=8, stamp_ns=160_000_000, phase="update", seqs={"F1": 3, "F2": 0}),
    Ack(agent_id="F2", tick=8, seq=0, phase="trigger", stamp_ns=160_000_000, deadline_misses=1),
)


def _many(path: Path, n: int, chunk_size: int = 2048) -> list[wire.Record]:
    written: list[wire.Record] = []
    with SessionWriter(path, metadata=META, chunk_size=chunk_size) as out:
        for k in range(n):
            rec = Telemetry(agent_id="F1", tick=k, stamp_ns=k * 20_000_000, x=(k, 1.0, 2.0),
                            u=(0.0,), eta=(k, 0.0, 0.0), graph="g", weights={"L1": 1.0})
            out.write_record("s1", rec)
            written.append(rec)
    return written


@pytest.mark.parametrize("rec", RECORDS, ids=lambda r: r.kind)
def test_round_trip_each_kind(tmp_path: Path, rec: wire.Record) -> None:
    path = tmp_path / "one.mcap"
    with SessionWriter(path, metadata=META) as out:
        out.write_record("s1", rec)
    session = read_session(path)
    assert session.truncated is False and session.n_read == 1 and session.n_undecodable == 0
    (msg,) = session.messages
    assert msg.record == rec and msg.kind == rec.kind and msg.log_time_ns == rec.stamp_ns
    assert msg.topic == wire.key("s1", rec.kind, getattr(rec, "agent_id", None))


def test_metadata_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "m.mcap"
    with SessionWriter(path, metadata=META):
        pass
    assert read_session(path).meta == META


def test_file_is_standard_mcap_with_json_schemas(tmp_path: Path) -> None:
    path = tmp_path / "std.mcap"
    with SessionWriter(path, metadata=META) as out:
        for rec in RECORDS:
            out.write_record("s1", rec)
    with open(path, "rb") as f:
        reader = make_reader(f)
        seen = {
            (s.name, s.encoding, c.message_encoding)
            for s, c, _ in reader.iter_messages()
            if s is not None
        }
        summary = reader.get_summary()
    assert ("corral.Telemetry", "jsonschema", "json") in seen and len(seen) == len(RECORDS)
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count == len(RECORDS)
    schema = next(s for s in summary.schemas.values() if s.name == "corral.Beacon")
    assert json.loads(schema.data) == wire.json_schema("beacon")


def test_write_raw_bytes_as_received(tmp_path: Path) -> None:
    path = tmp_path / "raw.mcap"
    payload = wire.encode(RECORDS[0])
    with SessionWriter(path, metadata=META) as out:
        out.write("corral/s1/beacon/F1", "beacon", 5, payload)
    (msg,) = read_session(path).messages
    assert msg.log_time_ns == 5 and msg.record == RECORDS[0]


def test_undecodable_payload_is_counted_and_skipped(tmp_path: Path) -> None:
    path = tmp_path / "bad.mcap"
    with SessionWriter(path, metadata=META) as out:
        out.write("corral/s1/beacon/F1", "beacon", 1, b'{"schema": 99}')
        out.write_record("s1", RECORDS[0])
    session = read_session(path)
    assert session.n_read == 1 and session.n_undecodable == 1
    assert "schema version" in session.undecodable_examples[0]


def test_topic_kind_mismatch_is_an_error(tmp_path: Path) -> None:
    with SessionWriter(tmp_path / "k.mcap", metadata=META) as out:
        out.write("corral/s1/beacon/F1", "beacon", 1, wire.encode(RECORDS[0]))
        with pytest.raises(SessionError, match="carries 'beacon'"):
            out.write("corral/s1/beacon/F1", "leader", 1, wire.encode(RECORDS[1]))


def test_write_after_close_is_an_error(tmp_path: Path) -> None:
    out = SessionWriter(tmp_path / "c.mcap", metadata=META)
    out.write_record("s1", RECORDS[0])  # on a channel known before the close, and not
    out.close()
    out.close()
    for rec in RECORDS[:2]:
        with pytest.raises(SessionError, match="closed"):
            out.write_record("s1", rec)


@pytest.mark.skipif(not Path("/dev/full").exists(), reason="needs /dev/full")
def test_a_file_that_cannot_be_written_is_a_session_error() -> None:
    """The SDK's writer raises FoxgloveError (a RuntimeError): said as a SessionError."""
    with pytest.raises(SessionError, match="/dev/full: cannot write session header"):
        SessionWriter("/dev/full", metadata=META)


def test_bad_meta_is_rejected() -> None:
    with pytest.raises(SessionError, match="clock"):
        SessionMeta(swarm="s", clock="wall", scenario={}, followers=(), leaders=(),
                    position=(0,), dt_s=0.1)


def test_missing_metadata_is_a_clear_error(tmp_path: Path) -> None:
    from mcap.writer import Writer

    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()  # type: ignore[no-untyped-call]
    with pytest.raises(SessionError, match="no 'corral' metadata"):
        read_session(path)


def test_not_mcap_is_a_clear_error(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not mcap")
    with pytest.raises(SessionError, match="not an MCAP file"):
        read_session(path)
    with pytest.raises(SessionError, match="cannot read"):
        read_session(tmp_path / "missing.mcap")


def test_writer_flushes_on_interval(tmp_path: Path) -> None:
    """A live file holds everything written before the last interval flush."""
    now = [0.0]
    path = tmp_path / "live.mcap"
    out = SessionWriter(path, metadata=META, flush_interval_s=0.5, monotonic=lambda: now[0])
    recs = _records_f1(5)
    for rec in recs[:3]:
        out.write_record("s1", rec)
    assert read_session(path).n_read == 0
    now[0] = 0.6
    out.write_record("s1", recs[3])
    live = read_session(path)
    assert live.truncated and [m.record for m in live.messages] == recs[:4]
    out.write_record("s1", recs[4])
    out.close()
    assert read_session(path).n_read == 5


def _records_f1(n: int) -> list[wire.Record]:
    return [
        Beacon(agent_id="F1", seq=k, tick=k, stamp_ns=k, eta=(1.0,), position=(1.0,),
               reason="event")
        for k in range(n)
    ]


@dataclass(frozen=True)
class Full:
    data: bytes
    written: list[wire.Record]
    metadata_end: int
    chunks: list[tuple[int, int]]


@pytest.fixture(scope="module")
def full(tmp_path_factory: pytest.TempPathFactory) -> Full:
    path = tmp_path_factory.mktemp("full") / "full.mcap"
    written = _many(path, 400)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    (meta_index,) = summary.metadata_indexes
    chunks = [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]
    assert len(chunks) > 10
    return Full(path.read_bytes(), written, meta_index.offset + meta_index.length, chunks)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(frac=st.floats(0.0, 0.999))
def test_truncated_file_reads_a_prefix(tmp_path: Path, full: Full, frac: float) -> None:
    cut = full.metadata_end + int(frac * (len(full.data) - full.metadata_end))
    path = tmp_path / "cut.mcap"
    path.write_bytes(full.data[:cut])
    session = read_session(path)
    assert session.truncated and session.problem
    assert session.meta == META
    got = [m.record for m in session.messages]
    assert got == full.written[: len(got)]
    if frac > 0.9:
        assert len(got) > 300


def test_cut_inside_metadata_is_a_clear_error(tmp_path: Path, full: Full) -> None:
    path = tmp_path / "cut.mcap"
    path.write_bytes(full.data[: full.metadata_end - 1])
    with pytest.raises(SessionError, match="no 'corral' metadata"):
        read_session(path)


def test_damaged_chunk_is_skipped(tmp_path: Path, full: Full) -> None:
    start, length = full.chunks[len(full.chunks) // 2]
    damaged = bytearray(full.data)
    damaged[start + length - 12 : start + length - 4] = b"\xff" * 8
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(damaged))
    session = read_session(path)
    assert session.truncated and "damaged chunk" in (session.problem or "")
    got = [m.record for m in session.messages]
    assert 0 < len(got) < len(full.written) - 1
    assert got == [r for r in full.written if r in got]
    assert got[-1] == full.written[-1]


_CHILD = """
import sys, time
from agent.wire import Beacon
from corral.session import SessionWriter
from tests.unit.test_session import META
with SessionWriter(sys.argv[1], metadata=META, flush_interval_s=0.1) as out:
    for k in range(10**6):
        out.write_record("s1", Beacon(agent_id="F1", seq=k, tick=k, stamp_ns=k, eta=(1.0,),
                                      position=(1.0,), reason="event"))
        print(k, time.monotonic(), flush=True)
        time.sleep(0.001)
"""


def test_sigkilled_writer_loses_at_most_the_flush_interval(tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    root = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-c", _CHILD, str(path)], cwd=root, stdout=subprocess.PIPE, text=True
    )
    assert child.stdout is not None
    written: list[float] = []
    try:
        for line in child.stdout:
            written.append(float(line.split()[1]))
            if written[-1] - written[0] > 0.6:
                break
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
        child.stdout.close()
    killed_at = time.monotonic()
    session = read_session(path)
    assert session.truncated
    ticks = [m.record.tick for m in session.messages if isinstance(m.record, Beacon)]
    assert ticks == list(range(len(ticks)))
    # everything written more than one interval (plus slack) before the kill survived
    must_have = sum(1 for t in written if t < killed_at - 0.1 - 0.15)
    assert len(ticks) >= must_have > 0

"""corral.scan, the one MCAP scanner: what it reads is what the ``mcap`` package's own
readers read -- for Corral's files and other writers', whole, cut anywhere, or with a
damaged chunk. The package is the independent check here; Corral does not read with it.
"""

from __future__ import annotations

import io
import struct
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.exceptions import McapError
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Channel, Chunk, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from agent import wire
from agent.errors import SessionError
from corral.scan import RawMessage, RawMetadata, RawScan
from corral.session import SessionWriter
from tests.unit.test_session import META, RECORDS

# what the mcap package, zstd or lz4 (RuntimeError) raise on a cut or damaged file
_LIBRARY_DAMAGE = (McapError, zstandard.ZstdError, struct.error, ValueError, KeyError,
                   IndexError, EOFError, RuntimeError)

Row = tuple[Any, ...]


def _corral(path: Path) -> None:
    with SessionWriter(path, metadata=META, chunk_size=2048) as w:
        for i in range(300):
            rec = RECORDS[i % len(RECORDS)]
            w.write(f"corral/s1/{rec.kind}/x{i % 3}", rec.kind, i * 1000, wire.encode(rec))


def _foreign(compression: CompressionType, chunked: bool = True) -> Callable[[Path], None]:
    """Another writer's file: a schemaless channel, channel metadata, a second metadata
    record between messages, an attachment, data-section CRCs, a profile."""

    def write(path: Path) -> None:
        with open(path, "wb") as f:
            w = Writer(f, chunk_size=1024, compression=compression, use_chunking=chunked,
                       enable_data_crcs=True)
            w.start(profile="x-test", library="test")
            w.add_metadata("first", {"a": "1", "é": "ü"})
            schema = w.register_schema(name="S", encoding="jsonschema", data=b'{"type":"object"}')
            typed = w.register_channel(topic="/typed", message_encoding="json", schema_id=schema,
                                       metadata={"k": "v"})
            bare = w.register_channel(topic="/bare", message_encoding="raw", schema_id=0)
            for i in range(400):
                w.add_message(channel_id=typed if i % 3 else bare, log_time=10**9 + i,
                              publish_time=i, sequence=i % 7, data=b"m%d" % i * (i % 5))
                if i == 200:
                    w.add_metadata("second", {})
                    w.add_attachment(log_time=1, create_time=2, name="a.bin",
                                     media_type="application/octet-stream", data=b"\0" * 50)
            w.finish()  # type: ignore[no-untyped-call]

    return write


WRITERS: dict[str, Callable[[Path], None]] = {
    "corral": _corral,
    "lz4": _foreign(CompressionType.LZ4),
    "zstd": _foreign(CompressionType.ZSTD),
    "uncompressed": _foreign(CompressionType.NONE),
    "unchunked": _foreign(CompressionType.NONE, chunked=False),
}


def _row(topic: str, encoding: str, metadata: dict[str, str], schema: Row | None,
         log_time: int, publish_time: int, sequence: int, data: bytes) -> Row:
    return (topic, encoding, tuple(sorted(metadata.items())), schema, log_time, publish_time,
            sequence, bytes(data))


def _ours(path: Path) -> tuple[list[Row], list[Row], RawScan]:
    scan = RawScan(path)
    messages, metadata = [], []
    for item in scan:
        if isinstance(item, RawMessage):
            ch, s = item.channel, item.channel.schema
            messages.append(_row(ch.topic, ch.message_encoding, dict(ch.metadata),
                                 (s.name, s.encoding, s.data) if s is not None else None,
                                 item.log_time, item.publish_time, item.sequence, item.data))
        else:
            assert isinstance(item, RawMetadata)
            metadata.append((item.name, dict(item.entries)))
    return messages, metadata, scan


@pytest.mark.parametrize("writer", WRITERS)
def test_a_whole_file_reads_as_the_mcap_readers_read_it(tmp_path: Path, writer: str) -> None:
    path = tmp_path / "f.mcap"
    WRITERS[writer](path)
    ours, meta, scan = _ours(path)
    with open(path, "rb") as f:
        theirs = [_row(c.topic, c.message_encoding, c.metadata,
                       (s.name, s.encoding, bytes(s.data)) if s is not None else None,
                       m.log_time, m.publish_time, m.sequence, m.data)
                  for s, c, m in NonSeekingReader(f, validate_crcs=True)
                  .iter_messages(log_time_order=False)]
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        their_meta = [(m.name, m.metadata) for m in reader.iter_metadata()]
        header, summary = reader.get_header(), reader.get_summary()
    assert ours == theirs and len(ours) >= 300
    assert meta == their_meta and meta
    assert summary is not None and summary.statistics is not None
    st_ = scan.status
    assert st_.complete and not st_.truncated and st_.problems == []
    assert st_.bytes_used == st_.size_bytes == path.stat().st_size
    assert st_.messages == summary.statistics.message_count == len(ours)
    assert st_.chunks == len(summary.chunk_indexes) and st_.profile == header.profile
    assert st_.describe() == f"{len(ours)} messages, file complete"


def _library_linear(data: bytes) -> tuple[list[Row], int, int]:
    """What the mcap package's stream reader reads of ``data`` record by record, keeping
    every chunk it can break up and stopping where it cannot read on: the messages, the
    damaged chunks, and the messages on channels it never saw."""
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    out: list[Row] = []
    damaged = orphaned = 0
    records = StreamReader(io.BytesIO(data), emit_chunks=True, validate_crcs=True,
                           record_size_limit=len(data)).records
    while True:
        try:
            rec = next(records)
        except (StopIteration, *_LIBRARY_DAMAGE):
            return out, damaged, orphaned
        try:
            inner = breakup_chunk(rec, validate_crc=True) if isinstance(rec, Chunk) else [rec]
        except _LIBRARY_DAMAGE:
            damaged += 1
            continue
        for r in inner:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                c = channels.get(r.channel_id)
                if c is None:
                    orphaned += 1
                    continue
                s = schemas.get(c.schema_id)
                out.append(_row(c.topic, c.message_encoding, c.metadata,
                                (s.name, s.encoding, bytes(s.data)) if s is not None else None,
                                r.log_time, r.publish_time, r.sequence, r.data))


@dataclass(frozen=True)
class Files:
    raw: dict[str, bytes]
    chunks: dict[str, list[Chunk]]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> Files:
    raw, chunks = {}, {}
    for name in ("corral", "lz4"):
        path = tmp_path_factory.mktemp("files") / f"{name}.mcap"
        WRITERS[name](path)
        raw[name] = path.read_bytes()
        with path.open("rb") as f:
            chunks[name] = [r for r in StreamReader(f, emit_chunks=True).records
                            if isinstance(r, Chunk)]
        assert len(chunks[name]) > 5
    return Files(raw, chunks)


@settings(max_examples=80, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(writer=st.sampled_from(["corral", "lz4"]), frac=st.floats(0.0, 1.0))
def test_a_file_cut_anywhere_reads_as_far_as_the_mcap_stream_reader(
        tmp_path: Path, files: Files, writer: str, frac: float) -> None:
    data = files.raw[writer]
    cut = int(frac * len(data))
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[:cut])
    if cut < 8:
        with pytest.raises(SessionError, match="not an MCAP file"):
            list(RawScan(path))
        return
    ours, _meta, scan = _ours(path)
    theirs, damaged, orphaned = _library_linear(data[:cut])
    assert ours == theirs
    assert (scan.status.chunks_damaged, scan.status.messages_orphaned) == (damaged, orphaned)
    assert scan.status.complete == (cut == len(data))
    assert scan.status.bytes_used <= cut == scan.status.size_bytes
    if cut < len(data):
        assert scan.status.problem and "unreadable record" in scan.status.describe()


@pytest.mark.parametrize("writer", ["corral", "lz4"])
@pytest.mark.parametrize("which", ["first", "middle", "last", "frame header"])
def test_a_damaged_chunk_is_skipped_as_a_whole(tmp_path: Path, files: Files, writer: str,
                                               which: str) -> None:
    chunks = files.chunks[writer]
    chunk = chunks[{"first": 0, "middle": len(chunks) // 2, "last": -1}.get(which, 1)]
    at = 6 if which == "frame header" else len(chunk.data) // 2  # the frame's sizes
    data = bytearray(files.raw[writer])
    data[data.index(chunk.data) + at] ^= 0x40
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))
    ours, _meta, scan = _ours(path)
    theirs, damaged, orphaned = _library_linear(bytes(data))
    assert ours == theirs and damaged == 1 == scan.status.chunks_damaged
    assert scan.status.messages_orphaned == orphaned
    assert "damaged chunk skipped" in (scan.status.problem or "")
    whole, _, _ = _library_linear(files.raw[writer])
    assert len(ours) < len(whole) and len(ours) + orphaned > 0
    if which == "first":  # the channels were defined in it: later messages are orphans
        assert orphaned > 0


def test_what_is_not_mcap_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.mcap"
    path.write_bytes(b"hello world, not mcap")
    with pytest.raises(SessionError, match="not an MCAP file"):
        list(RawScan(path))
    with pytest.raises(SessionError, match="cannot read"):
        list(RawScan(tmp_path / "missing.mcap"))

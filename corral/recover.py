"""Reading what survives of an MCAP file, and rebuilding a readable one from it.

A recorder killed with SIGKILL leaves a file without its summary section and footer,
often ending in the middle of a chunk; the mcap package's default (indexed) reader
refuses it. :class:`RawScan` reads any MCAP file linearly, record by record (one read
per record, message indexes skipped, chunks sliced rather than read field by field: it
gives what the package's ``StreamReader`` gives, several times faster), keeps every
record of every chunk whose CRC checks, skips a damaged chunk, and stops at the first
record that cannot be parsed (a cut-off file ends in one).
:func:`recover` writes what survived to a new, complete file: the same metadata,
schemas, channels and messages in the same order.

The same scan serves every reader here that needs the raw bytes rather than decoded
records (:mod:`corral.replay`, :mod:`corral.foxglove`): records are translated into the
small frozen types below, so ``mcap.records`` never leave this module.
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any, Final

import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer

from agent.errors import SessionError

__all__ = [
    "RawChannel",
    "RawMessage",
    "RawMetadata",
    "RawScan",
    "RawSchema",
    "RawWriter",
    "RecoverReport",
    "ScanStatus",
    "recover",
]

_MAGIC: Final = b"\x89MCAP0\r\n"
# What a damaged file can make the mcap reader, zstd or lz4 (RuntimeError) raise.
_DAMAGE: Final = (
    McapError, zstandard.ZstdError, ValueError, KeyError, IndexError, EOFError, RuntimeError,
    struct.error,
)


_CHUNK_HEAD: Final = struct.Struct("<QQQI")  # start, end, uncompressed size and CRC
_MESSAGE_HEAD: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
#: the records a scan reads at the top level (message indexes and the summary's indexes
#: are skipped unparsed); each class reads itself from a stream of its body
_TOP: Final[dict[int, Any]] = {Opcode.HEADER: Header, Opcode.FOOTER: Footer,
                               Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel,
                               Opcode.DATA_END: DataEnd, Opcode.METADATA: Metadata}


def _message(data: bytes, at: int, length: int) -> Message:
    """The message record of ``length`` bytes whose body starts at ``data[at]``."""
    if length < _MESSAGE_HEAD.size:
        raise McapError(f"message record of {length} bytes")
    channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(data, at)
    return Message(channel_id=channel_id, sequence=sequence, log_time=log_time,
                   publish_time=publish_time, data=data[at + _MESSAGE_HEAD.size:at + length])


def _file_records(stream: IO[bytes], size: int) -> Iterator[Any]:
    """The top-level records of an MCAP file, in order, to the footer and the closing
    magic, with the data section's CRC checked at DataEnd -- what the ``mcap`` package's
    ``StreamReader(emit_chunks=True, validate_crcs=True)`` gives, read with one call per
    record rather than one per field, and message indexes skipped unparsed (a replay
    spent a fifth of its time parsing them). Raises ``_DAMAGE`` errors where the file is
    cut or damaged."""
    magic = stream.read(len(_MAGIC))
    if magic != _MAGIC:
        raise McapError("no MCAP magic")
    crc = zlib.crc32(magic)
    in_data = True
    while True:
        head = stream.read(_RECORD_HEAD.size)
        if len(head) < _RECORD_HEAD.size:
            raise EOFError("the file ends inside a record header")
        opcode, length = _RECORD_HEAD.unpack(head)
        if length > size:
            raise McapError(f"record of {length} bytes in a file of {size}")
        body = stream.read(length)
        if len(body) < length:
            raise EOFError(f"the file ends inside a record of {length} bytes")
        if opcode == Opcode.DATA_END:
            (expected,) = struct.unpack_from("<I", body)
            if expected and expected != crc:
                raise McapError(f"data section CRC {crc:#x}, expected {expected:#x}")
            in_data = False
        elif in_data:
            crc = zlib.crc32(body, zlib.crc32(head, crc))
        if opcode == Opcode.CHUNK:
            start, end, raw_size, raw_crc = _CHUNK_HEAD.unpack_from(body)
            i = _CHUNK_HEAD.size
            (n,) = struct.unpack_from("<I", body, i)
            compression = body[i + 4:i + 4 + n].decode()
            (m,) = struct.unpack_from("<Q", body, i + 4 + n)
            data = body[i + 12 + n:i + 12 + n + m]
            if len(data) < m:
                raise McapError("chunk records run past the chunk")
            yield Chunk(message_start_time=start, message_end_time=end,
                        uncompressed_size=raw_size, uncompressed_crc=raw_crc,
                        compression=compression, data=data)
        elif opcode == Opcode.MESSAGE:  # outside a chunk (other writers)
            yield _message(body, 0, length)
        elif opcode in _TOP:
            record = _TOP[opcode].read(ReadDataStream(io.BytesIO(body)))
            yield record
            if opcode == Opcode.FOOTER:
                if stream.read(len(_MAGIC)) != _MAGIC:
                    raise McapError("no MCAP magic after the footer")
                return
_RECORD_HEAD: Final = struct.Struct("<BQ")  # opcode, length


def _chunk_records(chunk: Chunk) -> list[Any]:
    """The records of one chunk, as ``mcap.stream_reader.breakup_chunk`` gives them
    (decompressed, CRC checked), with messages sliced straight out of the chunk's bytes:
    the library reads every field through a stream object, which made reading most of
    the time a replay took. Raises what a damaged chunk raises (``_DAMAGE``)."""
    stream, size = get_chunk_data_stream(chunk, validate_crc=True)
    data = stream.read(size) if size else b""
    out: list[Any] = []
    i = 0
    while i < size:
        opcode, length = _RECORD_HEAD.unpack_from(data, i)
        body, end = i + _RECORD_HEAD.size, i + _RECORD_HEAD.size + length
        if end > size:
            raise McapError(f"record of {length} bytes runs past the end of its chunk")
        if opcode == Opcode.MESSAGE:
            out.append(_message(data, body, length))
        elif opcode in (Opcode.CHANNEL, Opcode.SCHEMA):
            record = ReadDataStream(io.BytesIO(data[body:end]))
            out.append(Channel.read(record) if opcode == Opcode.CHANNEL else Schema.read(record))
        i = end
    return out


@dataclass(frozen=True, slots=True)
class RawSchema:
    """An MCAP schema record (``encoding`` e.g. ``jsonschema``, ``data`` its bytes)."""

    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class RawChannel:
    """An MCAP channel: a topic, its message encoding and its schema (None: schemaless)."""

    topic: str
    message_encoding: str
    schema: RawSchema | None
    metadata: tuple[tuple[str, str], ...] = ()


@dataclass(frozen=True, slots=True)
class RawMessage:
    """One message as stored: times in integer nanoseconds, ``data`` the payload bytes."""

    channel: RawChannel
    log_time: int
    publish_time: int
    sequence: int
    data: bytes


@dataclass(frozen=True, slots=True)
class RawMetadata:
    """An MCAP metadata record (Corral's is named ``corral``)."""

    name: str
    entries: tuple[tuple[str, str], ...]


RawItem = RawMessage | RawMetadata


@dataclass
class ScanStatus:
    """What a :class:`RawScan` found; complete once the iteration has ended.

    ``complete``: the file ends in a footer and the closing magic. ``bytes_used`` is the
    offset just past the last record that was read whole; the rest of the file
    (``size_bytes - bytes_used``) was lost. ``problem`` says what stopped the scan or
    which chunk was skipped.
    """

    size_bytes: int = 0
    bytes_used: int = 0
    complete: bool = False
    chunks: int = 0
    chunks_damaged: int = 0
    messages: int = 0
    messages_orphaned: int = 0  # on a channel whose record was lost with a damaged chunk
    profile: str = ""
    problems: list[str] = field(default_factory=list)

    @property
    def truncated(self) -> bool:
        return not self.complete

    @property
    def problem(self) -> str | None:
        return "; ".join(self.problems) or None

    def describe(self) -> str:
        """One line: how much of the file could be read."""
        if self.complete and not self.problems:
            return f"{self.messages} messages, file complete"
        lost = self.size_bytes - self.bytes_used
        return (f"{self.messages} messages from {self.chunks} complete chunks "
                f"({self.bytes_used} of {self.size_bytes} bytes; {lost} lost"
                + (f", {self.chunks_damaged} damaged chunks skipped" if self.chunks_damaged else "")
                + f"): {self.problem or 'file ends without the MCAP footer'}")


class RawScan:
    """Iterate the metadata and messages of an MCAP file in file order, tolerating a
    cut-off or damaged tail; :attr:`status` is filled in as the iteration goes.

    Raises :class:`SessionError` (when iterating) if the file cannot be opened or does
    not start with the MCAP magic. Iterate once; not thread-safe.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.status = ScanStatus()

    def __iter__(self) -> Iterator[RawItem]:
        try:
            stream = open(self.path, "rb")  # noqa: SIM115 (closed in the finally below)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        try:
            yield from self._scan(stream)
        finally:
            stream.close()

    def _scan(self, stream: IO[bytes]) -> Iterator[RawItem]:
        st = self.status
        st.size_bytes = stream.seek(0, io.SEEK_END)
        stream.seek(0)
        if stream.read(len(_MAGIC)) != _MAGIC:
            raise SessionError(f"{self.path}: not an MCAP file (expected the MCAP magic at "
                               f"its start)")
        schemas: dict[int, RawSchema] = {}
        channels: dict[int, RawChannel] = {}
        stream.seek(0)
        records = _file_records(stream, st.size_bytes)
        in_data = True  # after DataEnd come the summary's repeated schemas and channels
        while True:
            try:
                rec = next(records)
            except StopIteration:
                st.complete = True
                st.bytes_used = st.size_bytes
                return
            except _DAMAGE as exc:
                st.problems.append(f"unreadable record near byte {st.bytes_used}: "
                                   f"{str(exc) or type(exc).__name__}")
                return
            if isinstance(rec, Footer):
                st.bytes_used = stream.tell()
                continue
            st.bytes_used = stream.tell()
            if isinstance(rec, Header):
                st.profile = rec.profile
                continue
            if isinstance(rec, DataEnd):
                in_data = False
                continue
            if not in_data:
                continue
            if isinstance(rec, Chunk):
                try:
                    inner = _chunk_records(rec)
                except _DAMAGE as exc:
                    st.chunks_damaged += 1
                    st.problems.append(f"damaged chunk skipped: {str(exc) or type(exc).__name__}")
                    continue
                st.chunks += 1
                yield from self._records(inner, schemas, channels)
            else:
                yield from self._records([rec], schemas, channels)

    def _records(self, recs: list[Any], schemas: dict[int, RawSchema],
                 channels: dict[int, RawChannel]) -> Iterator[RawItem]:
        for rec in recs:
            if isinstance(rec, Schema):
                schemas[rec.id] = RawSchema(rec.name, rec.encoding, bytes(rec.data))
            elif isinstance(rec, Channel):
                channels[rec.id] = RawChannel(rec.topic, rec.message_encoding,
                                              schemas.get(rec.schema_id),
                                              tuple(sorted(rec.metadata.items())))
            elif isinstance(rec, Message):
                channel = channels.get(rec.channel_id)
                if channel is None:
                    self.status.messages_orphaned += 1
                    continue
                self.status.messages += 1
                yield RawMessage(channel, rec.log_time, rec.publish_time, rec.sequence,
                                 bytes(rec.data))
            elif isinstance(rec, Metadata):
                yield RawMetadata(rec.name, tuple(rec.metadata.items()))


class RawWriter:
    """Writes an MCAP file from raw records: a context manager; leaving it finishes the
    file (summary and indexes), even on an exception. Schemas and channels are
    registered on first use. Small zstd chunks, like :class:`corral.session.SessionWriter`.
    Not thread-safe.
    """

    def __init__(self, path: str | os.PathLike[str], *, profile: str = "",
                 library: str = "corral", chunk_size: int = 256 * 1024) -> None:
        self.path = Path(path)
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (closed in close)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot create: {exc.strerror or exc}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=profile, library=library)
        self._schemas: dict[RawSchema, int] = {}
        self._channels: dict[RawChannel, int] = {}
        self._closed = False
        self.n_messages = 0

    def __enter__(self) -> RawWriter:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _channel_id(self, ch: RawChannel) -> int:
        known = self._channels.get(ch)
        if known is not None:
            return known
        schema_id = 0
        if ch.schema is not None:
            schema_id = self._schemas.get(ch.schema, 0)
            if not schema_id:
                schema_id = self._writer.register_schema(
                    name=ch.schema.name, encoding=ch.schema.encoding, data=ch.schema.data)
                self._schemas[ch.schema] = schema_id
        cid: int = self._writer.register_channel(
            topic=ch.topic, message_encoding=ch.message_encoding, schema_id=schema_id,
            metadata=dict(ch.metadata))
        self._channels[ch] = cid
        return cid

    def write(self, item: RawItem) -> None:
        """Append a message or a metadata record."""
        if self._closed:
            raise SessionError(f"{self.path}: writer is closed")
        try:
            if isinstance(item, RawMetadata):
                self._writer.add_metadata(item.name, dict(item.entries))
                return
            self._writer.add_message(channel_id=self._channel_id(item.channel),
                                     log_time=item.log_time, data=item.data,
                                     publish_time=item.publish_time, sequence=item.sequence)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot write: {exc.strerror or exc}") from None
        self.n_messages += 1  # metadata returned above

    def close(self) -> None:
        """Finish and close the file; closing twice is a no-op."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot finish: {exc.strerror or exc}") from None
        finally:
            self._file.close()


@dataclass(frozen=True, slots=True)
class RecoverReport:
    """What :func:`recover` read from the broken file and wrote to the new one."""

    source: Path
    output: Path
    status: ScanStatus
    metadata: int
    messages: int

    def describe(self) -> str:
        return (f"recovered {self.messages} messages and {self.metadata} metadata records "
                f"from {self.source} into {self.output} ({self.status.describe()})")


def recover(source: str | os.PathLike[str], output: str | os.PathLike[str]) -> RecoverReport:
    """Rebuild a readable MCAP file at ``output`` from what survives of ``source``.

    Every metadata record and every message of every complete chunk is copied, in file
    order. Raises :class:`SessionError` if ``source`` is not MCAP, cannot be read, or is
    ``output`` itself; the output is not created then.
    """
    src, dst = Path(source), Path(output)
    if dst.exists() and src.exists() and os.path.samefile(src, dst):
        raise SessionError(f"{dst}: the output would overwrite the file being recovered")
    scan = RawScan(src)
    items = iter(scan)
    first = next(items, None)  # a SessionError here comes before the output exists
    tmp = dst.with_name(dst.name + ".part")
    n_meta = 0
    with RawWriter(tmp, profile=scan.status.profile, library="corral recover") as writer:
        for item in ([first] if first is not None else []):
            n_meta += isinstance(item, RawMetadata)
            writer.write(item)
        for item in items:
            n_meta += isinstance(item, RawMetadata)
            writer.write(item)
    try:
        os.replace(tmp, dst)
    except OSError as exc:
        raise SessionError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return RecoverReport(src, dst, scan.status, n_meta, writer.n_messages)

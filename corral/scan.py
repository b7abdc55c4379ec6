"""Reading MCAP files: the one scanner behind every reader of sessions.

:class:`RawScan` reads an MCAP file linearly, record by record, and gives its metadata
records and messages in file order. It serves :func:`corral.session.read_session` (so
the summary, the report and verify), :mod:`corral.replay`, :func:`corral.recover.recover`
and :func:`corral.foxglove.add_scene`.

A recorder killed with SIGKILL leaves a file without its summary section and footer,
often ending in the middle of a chunk (the mcap package's indexed reader refuses it):
the scan keeps every record of every chunk whose CRC checks, skips a damaged chunk (all
of it, its schemas and channels too) and goes on, and stops at the first record that
cannot be parsed -- a cut-off file ends in one. :class:`ScanStatus` says how much of the
file that was.

The records are parsed here from the MCAP specification (https://mcap.dev/spec), not
through the ``mcap`` package's readers: one read per top-level record, messages sliced
straight out of each decompressed chunk, message indexes and the summary section skipped
unparsed. That is what made reading several times faster than the package's
``StreamReader``, which reads every field through a stream object and parses every
index. ``tests/unit/test_scan.py`` checks what the scan gives against the package's own
readers, for Corral's files and for files of other writers (lz4, uncompressed, messages
outside chunks). Files are written by foxglove-sdk's writer
(:class:`corral.session.SessionWriter`) and the ``mcap`` package's
(:class:`corral.session.RawWriter`).
"""

from __future__ import annotations

import io
import os
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Final, NamedTuple

import lz4.frame
import zstandard

from agent.errors import SessionError

__all__ = [
    "RawChannel",
    "RawItem",
    "RawMessage",
    "RawMetadata",
    "RawScan",
    "RawSchema",
    "ScanStatus",
]

MAGIC: Final = b"\x89MCAP0\r\n"

# opcodes of the records read (MCAP specification, "Records"); every other one, known
# or not, is skipped as the specification asks
_HEADER: Final = 0x01
_FOOTER: Final = 0x02
_SCHEMA: Final = 0x03
_CHANNEL: Final = 0x04
_MESSAGE: Final = 0x05
_CHUNK: Final = 0x06
_METADATA: Final = 0x0C
_DATA_END: Final = 0x0F

_RECORD_HEAD: Final = struct.Struct("<BQ")  # opcode, length
_MESSAGE_HEAD: Final = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_MESSAGE_AT: Final = struct.Struct("<BQHIQQ")  # a message record's both heads together
_CHUNK_HEAD: Final = struct.Struct("<QQQI")  # start, end, uncompressed size and CRC
_U16: Final = struct.Struct("<H")
_U32: Final = struct.Struct("<I")
_U64: Final = struct.Struct("<Q")


class _Damaged(Exception):
    """A record that cannot be parsed (cut off, or bytes that are not MCAP)."""


# what parsing damaged bytes can raise: our own check, a read past the end (struct), a
# name that is not UTF-8 (ValueError), a decompressor's complaint (zstd; lz4 raises
# RuntimeError)
_DAMAGE: Final = (_Damaged, struct.error, ValueError, zstandard.ZstdError, RuntimeError)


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


class RawMessage(NamedTuple):
    """One message as stored: times in integer nanoseconds, ``data`` the payload bytes.
    (A named tuple: one is made per message, in less than half the time of a frozen
    dataclass.)"""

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
    (``size_bytes - bytes_used``) was lost. ``problems`` say what stopped the scan and
    which chunks were skipped; ``messages_orphaned`` counts messages on a channel whose
    record was lost with a damaged chunk (not given).
    """

    size_bytes: int = 0
    bytes_used: int = 0
    complete: bool = False
    chunks: int = 0
    chunks_damaged: int = 0
    messages: int = 0
    messages_orphaned: int = 0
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


# ------------------------------------------------------------------ record fields


def _string(buf: bytes, at: int) -> tuple[str, int]:
    """The length-prefixed UTF-8 string at ``buf[at]``, and the offset after it."""
    (n,) = _U32.unpack_from(buf, at)
    at += 4
    if at + n > len(buf):
        raise _Damaged("a string runs past its record")
    return buf[at:at + n].decode(), at + n


def _map(buf: bytes, at: int) -> tuple[tuple[tuple[str, str], ...], int]:
    """The string-to-string map at ``buf[at]`` (its byte length first), as pairs."""
    (n,) = _U32.unpack_from(buf, at)
    at += 4
    end = at + n
    if end > len(buf):
        raise _Damaged("a map runs past its record")
    pairs = []
    while at < end:
        key, at = _string(buf, at)
        value, at = _string(buf, at)
        pairs.append((key, value))
    if at != end:
        raise _Damaged("a map's entries run past its length")
    return tuple(pairs), at


def _schema(body: bytes) -> tuple[int, RawSchema]:
    (schema_id,) = _U16.unpack_from(body, 0)
    name, at = _string(body, 2)
    encoding, at = _string(body, at)
    (n,) = _U32.unpack_from(body, at)
    if at + 4 + n > len(body):
        raise _Damaged("schema data runs past its record")
    return schema_id, RawSchema(name, encoding, body[at + 4:at + 4 + n])


def _channel(body: bytes, schemas: dict[int, RawSchema]) -> tuple[int, RawChannel]:
    channel_id, schema_id = struct.unpack_from("<HH", body, 0)
    topic, at = _string(body, 4)
    encoding, at = _string(body, at)
    metadata, _ = _map(body, at)
    return channel_id, RawChannel(topic, encoding, schemas.get(schema_id), metadata)


def _metadata(body: bytes) -> RawMetadata:
    name, at = _string(body, 0)
    entries, _ = _map(body, at)
    return RawMetadata(name, entries)


def _chunk_data(body: bytes, zstd: zstandard.ZstdDecompressor) -> bytes:
    """The records of a chunk record's body: decompressed, length and CRC checked."""
    _start, _end, size, crc = _CHUNK_HEAD.unpack_from(body)
    compression, at = _string(body, _CHUNK_HEAD.size)
    (n,) = _U64.unpack_from(body, at)
    packed = body[at + 8:at + 8 + n]
    if len(packed) < n:
        raise _Damaged("chunk records run past the chunk")
    if compression == "zstd":
        declared = zstandard.frame_content_size(packed)  # -1: not in the frame header
        if declared not in (-1, size):  # damaged: do not let it size the output
            raise _Damaged(f"zstd frame of {declared} bytes, its chunk record says {size}")
        data = zstd.decompress(packed, max_output_size=size)
    elif compression == "lz4":
        data = lz4.frame.decompress(packed)
    elif compression == "":
        data = packed
    else:
        raise _Damaged(f"chunk compression {compression!r} is not supported")
    if len(data) != size:
        raise _Damaged(f"chunk of {len(data)} bytes, its record says {size}")
    if crc and zlib.crc32(data) != crc:
        raise _Damaged(f"chunk CRC {zlib.crc32(data):#x}, expected {crc:#x}")
    return data


# ------------------------------------------------------------------ the scan


class RawScan:
    """Iterate the metadata records and messages of an MCAP file in file order,
    tolerating a cut-off or damaged tail; :attr:`status` is filled in as the iteration
    goes (see the module docstring).

    Raises :class:`SessionError` (when iterating) if the file cannot be opened or does
    not start with the MCAP magic. Iterate once; not thread-safe.
    """

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = Path(path)
        self.status = ScanStatus()
        self._schemas: dict[int, RawSchema] = {}
        self._channels: dict[int, RawChannel] = {}
        self._zstd = zstandard.ZstdDecompressor()

    def __iter__(self) -> Iterator[RawItem]:
        for batch in self.batches():
            yield from batch

    def batches(self) -> Iterator[list[RawItem]]:
        """The same items, a list at a time (a chunk's messages, or one metadata record or
        message outside a chunk): what a reader that wants every item loops over, without
        a generator's step per item."""
        try:
            stream = open(self.path, "rb")  # noqa: SIM115 (closed in the finally below)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot read: {exc.strerror or exc}") from None
        try:
            yield from self._scan(stream)
        finally:
            stream.close()

    def _scan(self, stream: IO[bytes]) -> Iterator[list[RawItem]]:
        st = self.status
        st.size_bytes = stream.seek(0, io.SEEK_END)
        stream.seek(0)
        magic = stream.read(len(MAGIC))
        if magic != MAGIC:
            raise SessionError(f"{self.path}: not an MCAP file (expected the MCAP magic at "
                               f"its start)")
        st.bytes_used = len(MAGIC)
        crc = zlib.crc32(magic)  # of the data section, checked at DataEnd
        in_data = True  # after DataEnd come the summary's repeated schemas and channels
        while True:
            try:
                head = stream.read(_RECORD_HEAD.size)
                if not head:
                    raise _Damaged("the file ends before its footer")
                if len(head) < _RECORD_HEAD.size:
                    raise _Damaged("the file ends inside a record header")
                opcode, length = _RECORD_HEAD.unpack(head)
                if length > st.size_bytes:
                    raise _Damaged(f"record of {length} bytes in a file of {st.size_bytes}")
                body = stream.read(length)
                if len(body) < length:
                    raise _Damaged(f"the file ends inside a record of {length} bytes")
                if opcode == _DATA_END:
                    (expected,) = _U32.unpack_from(body)
                    if expected and expected != crc:
                        raise _Damaged(f"data section CRC {crc:#x}, expected {expected:#x}")
                    in_data = False
                elif in_data:
                    crc = zlib.crc32(body, zlib.crc32(head, crc))
                if opcode == _FOOTER:
                    if stream.read(len(MAGIC)) != MAGIC:
                        raise _Damaged("no MCAP magic after the footer")
                    st.complete = True
                    st.bytes_used = st.size_bytes
                    return
                item: list[RawItem] | RawItem | None = None
                if opcode == _HEADER:
                    st.profile, _ = _string(body, 0)
                elif not in_data:
                    pass  # the summary section: repeated schemas and channels, indexes
                elif opcode == _CHUNK:
                    item = self._chunk(body)
                elif opcode in (_MESSAGE, _SCHEMA, _CHANNEL):  # outside a chunk
                    item = self._records(head + body)
                elif opcode == _METADATA:
                    item = _metadata(body)
            except _DAMAGE as exc:
                st.problems.append(f"unreadable record near byte {st.bytes_used}: "
                                   f"{str(exc) or type(exc).__name__}")
                return
            st.bytes_used = stream.tell()
            if isinstance(item, list):
                if item:
                    yield item
            elif item is not None:
                yield [item]

    def _chunk(self, body: bytes) -> list[RawItem]:
        """The messages of a chunk record, or none if it is damaged (counted as such)."""
        st = self.status
        try:
            out = self._records(_chunk_data(body, self._zstd))
        except _DAMAGE as exc:
            st.chunks_damaged += 1
            st.problems.append(f"damaged chunk skipped: {str(exc) or type(exc).__name__}")
            return []
        st.chunks += 1
        return out

    def _records(self, data: bytes) -> list[RawItem]:
        """The messages among the records in ``data`` (a chunk's), with its schemas and
        channels registered -- all of it or, if any record is damaged, none (raises)."""
        schemas, channels = self._schemas, self._channels
        copied = False  # the maps are copied on a chunk's first schema or channel
        out: list[RawItem] = []
        append = out.append
        head, message_at = _RECORD_HEAD.unpack_from, _MESSAGE_AT.unpack_from
        new, message = tuple.__new__, RawMessage  # a named tuple without its __new__'s frame
        orphaned = 0
        i, size = 0, len(data)
        last_whole = size - _MESSAGE_AT.size  # a message's head fits from here on
        while i < size:
            if i <= last_whole:  # the common case, a message: its two heads in one read
                opcode, length, channel_id, sequence, log_time, publish_time = message_at(data, i)
            else:
                opcode, length = head(data, i)
            body = i + _RECORD_HEAD.size
            end = body + length
            if end > size:
                raise _Damaged(f"record of {length} bytes runs past the end of its chunk")
            if opcode == _MESSAGE:
                if length < _MESSAGE_HEAD.size or i > last_whole:
                    raise _Damaged(f"message record of {length} bytes")
                channel = channels.get(channel_id)
                if channel is None:
                    orphaned += 1
                else:
                    append(new(message, (channel, log_time, publish_time, sequence,
                                         data[body + _MESSAGE_HEAD.size:end])))
            elif opcode in (_SCHEMA, _CHANNEL):
                if not copied:
                    schemas, channels, copied = dict(schemas), dict(channels), True
                if opcode == _SCHEMA:
                    schema_id, schema = _schema(data[body:end])
                    schemas[schema_id] = schema
                else:
                    channel_id, channel = _channel(data[body:end], schemas)
                    channels[channel_id] = channel
            i = end
        if copied:
            self._schemas, self._channels = schemas, channels
        self.status.messages += len(out)
        self.status.messages_orphaned += orphaned
        return out

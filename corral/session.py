"""The MCAP session format: what ``corral sim`` and ``corral record`` write.

A session is one MCAP file. Every message is a wire record as its JSON bytes
(message encoding ``json``), on a channel whose topic is the record's key expression
(``corral/<swarm>/telemetry/F1``) and whose schema is ``corral.<Kind>`` in encoding
``jsonschema`` (:func:`agent.wire.json_schema`), so Foxglove opens the file as it is.
``log_time`` and ``publish_time`` are the record's ``stamp_ns``. One metadata record
named ``corral`` describes the run (:class:`SessionMeta`).

Crash safety: the metadata is written and flushed before any message, chunks are
small, and :meth:`SessionWriter.write` closes the chunk in progress and flushes the
file once ``flush_interval_s`` has passed, so a recorder killed with SIGKILL loses
about that much. :func:`read_session` reads such a file: it falls back from the
indexed reader to a linear scan that keeps every complete chunk.
"""

from __future__ import annotations

import enum
import io
import json
import math
import os
import struct
import time
import typing
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Final, NamedTuple

import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

from agent import wire
from agent.errors import SessionError, WireError

__all__ = [
    "CLOCKS",
    "METADATA_NAME",
    "Session",
    "SessionMessage",
    "SessionMeta",
    "SessionWriter",
    "read_session",
]

METADATA_NAME: Final = "corral"
FORMAT_VERSION: Final = "1"
CLOCKS: Final = ("sim", "lockstep", "realtime")
_MAGIC: Final = b"\x89MCAP0\r\n"
_KIND_OF_SCHEMA: Final[dict[str, str]] = {
    f"corral.{cls.__name__}": cls.kind for cls in typing.get_args(wire.Record)
}
# What a damaged file can make the mcap readers, zstd or lz4 (RuntimeError) raise.
_DAMAGE: Final = (
    McapError, zstandard.ZstdError, struct.error, ValueError, KeyError, IndexError, EOFError,
    RuntimeError,
)


@dataclass(frozen=True, slots=True)
class SessionMeta:
    """What a session is a recording of.

    ``scenario`` is the resolved scenario as a JSON-able dict, ``position`` the indices
    of the state vector (of ``x``, ``eta`` and ``v``) that are the position, ``dt_s``
    the control period in seconds.
    """

    swarm: str
    clock: str
    scenario: dict[str, Any]
    followers: tuple[str, ...]
    leaders: tuple[str, ...]
    position: tuple[int, ...]
    dt_s: float

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise SessionError(f"session clock: expected one of {CLOCKS}, found {self.clock!r}")
        if not (math.isfinite(self.dt_s) and self.dt_s > 0):
            raise SessionError(f"session dt_s: expected a positive period, found {self.dt_s!r}")
        if any(isinstance(i, bool) or not isinstance(i, int) or i < 0 for i in self.position):
            raise SessionError(f"session position: expected state indices, found {self.position!r}")

    def to_metadata(self) -> dict[str, str]:
        """The string map stored in the ``corral`` metadata record."""
        try:
            scenario = json.dumps(self.scenario, sort_keys=True, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise SessionError(f"session scenario is not JSON-able: {exc}") from None
        return {
            "format": FORMAT_VERSION,
            "swarm": self.swarm,
            "clock": self.clock,
            "scenario": scenario,
            "followers": json.dumps(list(self.followers)),
            "leaders": json.dumps(list(self.leaders)),
            "position": json.dumps(list(self.position)),
            "dt_s": repr(float(self.dt_s)),
        }

    @classmethod
    def from_metadata(cls, data: dict[str, str], where: str) -> SessionMeta:
        """Parse the ``corral`` metadata record; raises :class:`SessionError` naming the key."""

        def get(name: str) -> str:
            if name not in data:
                raise SessionError(f"{where}: corral metadata has no {name!r} entry")
            return data[name]

        def load(name: str) -> Any:
            try:
                return json.loads(get(name))
            except ValueError:
                raise SessionError(f"{where}: corral metadata {name!r} is not JSON") from None

        def strings(name: str) -> tuple[str, ...]:
            value = load(name)
            if not isinstance(value, list) or not all(isinstance(s, str) for s in value):
                raise SessionError(f"{where}: corral metadata {name!r}: expected a list of ids")
            return tuple(value)

        if get("format") != FORMAT_VERSION:
            raise SessionError(
                f"{where}: session format {data['format']!r}, expected {FORMAT_VERSION!r}"
            )
        scenario = load("scenario")
        if not isinstance(scenario, dict):
            raise SessionError(f"{where}: corral metadata 'scenario': expected an object")
        position = load("position")
        if not isinstance(position, list) or not all(isinstance(i, int) for i in position):
            raise SessionError(f"{where}: corral metadata 'position': expected a list of indices")
        try:
            dt_s = float(get("dt_s"))
        except ValueError:
            raise SessionError(f"{where}: corral metadata 'dt_s': expected a number") from None
        return cls(
            swarm=get("swarm"),
            clock=get("clock"),
            scenario=scenario,
            followers=strings("followers"),
            leaders=strings("leaders"),
            position=tuple(position),
            dt_s=dt_s,
        )


class _State(enum.Enum):
    OPEN = "open"
    CLOSED = "closed"


class SessionWriter:
    """Writes one session file; a context manager, and leaving it finishes the file
    (summary section and indexes), even on an exception.

    Not thread-safe: one thread owns the writer. ``write`` never blocks on anything
    but the file.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        metadata: SessionMeta,
        chunk_size: int = 64 * 1024,
        flush_interval_s: float = 0.5,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = Path(path)
        self.meta = metadata
        self._flush_interval_s = flush_interval_s
        self._monotonic = monotonic
        entries = metadata.to_metadata()
        try:
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 (owned until close)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot create session file: {exc}") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        try:
            self._writer.start(profile="", library="corral")
            self._writer.add_metadata(METADATA_NAME, entries)
            self._file.flush()
        except OSError as exc:
            self._file.close()
            raise SessionError(f"{self.path}: cannot write session header: {exc}") from None
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self._last_flush = monotonic()
        self._state = _State.OPEN
        self.n_written = 0

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _channel(self, topic: str, kind: str) -> int:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != kind:
                raise SessionError(
                    f"{self.path}: topic {topic!r} carries {known[1]!r} records, not {kind!r}"
                )
            return known[0]
        if kind not in self._schemas:
            try:
                schema = wire.json_schema(kind)
            except KeyError:
                raise SessionError(f"{self.path}: unknown record kind {kind!r}") from None
            self._schemas[kind] = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding="json", schema_id=self._schemas[kind]
        )
        self._channels[topic] = (channel_id, kind)
        return channel_id

    def write(self, topic: str, kind: str, stamp_ns: int, payload: bytes) -> None:
        """Append already-encoded record bytes of ``kind`` on ``topic`` at ``stamp_ns``."""
        if self._state is not _State.OPEN:
            raise SessionError(f"{self.path}: session writer is closed")
        channel_id = self._channel(topic, kind)
        try:
            self._writer.add_message(
                channel_id=channel_id, log_time=stamp_ns, publish_time=stamp_ns, data=payload
            )
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot write message: {exc}") from None
        self.n_written += 1
        if self._monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def write_record(self, swarm: str, rec: wire.Record, agent_id: str | None = None) -> None:
        """Encode ``rec`` and append it on its key expression; ``agent_id`` defaults to
        the record's own (topology and clock records have none)."""
        if agent_id is None:
            agent_id = getattr(rec, "agent_id", None)
        topic = wire.key(swarm, rec.kind, agent_id)
        self.write(topic, rec.kind, rec.stamp_ns, wire.encode(rec))

    def flush(self) -> None:
        """Close the chunk in progress and flush the file (no fsync)."""
        if self._state is not _State.OPEN:
            raise SessionError(f"{self.path}: session writer is closed")
        try:
            self._writer.flush()  # type: ignore[no-untyped-call]
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot flush session file: {exc}") from None
        self._last_flush = self._monotonic()

    def close(self) -> None:
        """Finish and close the file. Closing twice is a no-op."""
        if self._state is _State.CLOSED:
            return
        self._state = _State.CLOSED
        try:
            self._writer.finish()  # type: ignore[no-untyped-call]
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot finish session file: {exc}") from None
        finally:
            self._file.close()


class SessionMessage(NamedTuple):
    """One decoded message of a session."""

    topic: str
    kind: str
    log_time_ns: int
    record: wire.Record


@dataclass(frozen=True, slots=True)
class Session:
    """A read session. ``messages`` are in file order (the order they were written).

    ``truncated`` says the file was cut short or damaged and only its complete chunks
    were read (``problem`` says what was wrong); ``n_read`` counts decoded messages and
    ``n_undecodable`` the ones skipped (unknown schema or :class:`WireError`);
    ``n_foxglove`` the messages of Foxglove's well-known schemas (the derived scene
    channels of :mod:`corral.foxglove`), which are not Corral records and not read.
    """

    path: Path
    meta: SessionMeta
    messages: list[SessionMessage]
    truncated: bool
    n_read: int
    n_undecodable: int
    problem: str | None = None
    undecodable_examples: list[str] = field(default_factory=list)
    n_foxglove: int = 0


class _Collector:
    def __init__(self) -> None:
        self.metadata: dict[str, str] | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.messages: list[SessionMessage] = []
        self.n_undecodable = 0
        self.n_foxglove = 0
        self.examples: list[str] = []

    def meta(self, rec: Metadata) -> None:
        if rec.name == METADATA_NAME and self.metadata is None:
            self.metadata = dict(rec.metadata)

    def message(self, schema: Schema | None, channel: Channel, msg: Message) -> None:
        kind = _KIND_OF_SCHEMA.get(schema.name) if schema is not None else None
        if kind is None and schema is not None and schema.name.startswith("foxglove."):
            self.n_foxglove += 1  # derived scene channels (corral.foxglove)
            return
        if kind is None:
            self._skip(f"{channel.topic}: no corral schema")
            return
        try:
            rec = wire.decode(kind, msg.data)
        except WireError as exc:
            self._skip(f"{channel.topic} @ {msg.log_time}: {exc}")
            return
        self.messages.append(SessionMessage(channel.topic, kind, msg.log_time, rec))

    def _skip(self, why: str) -> None:
        self.n_undecodable += 1
        if len(self.examples) < 5:
            self.examples.append(why)

    def chunk_records(self, records: list[Any]) -> None:
        for rec in records:
            if isinstance(rec, Schema):
                self.schemas[rec.id] = rec
            elif isinstance(rec, Channel):
                self.channels[rec.id] = rec
            elif isinstance(rec, Message):
                channel = self.channels.get(rec.channel_id)
                if channel is None:
                    self._skip(f"message on unknown channel {rec.channel_id}")
                    continue
                self.message(self.schemas.get(channel.schema_id), channel, rec)
            elif isinstance(rec, Metadata):
                self.meta(rec)


def _read_indexed(stream: IO[bytes]) -> _Collector:
    reader = make_reader(stream, validate_crcs=True)
    out = _Collector()
    for rec in reader.iter_metadata():
        out.meta(rec)
    for schema, channel, msg in reader.iter_messages(log_time_order=False):
        out.message(schema, channel, msg)
    return out


def _read_linear(stream: IO[bytes], size: int) -> tuple[_Collector, str | None]:
    """Scan record by record, keeping every chunk whose CRC checks; stop at the first
    record that cannot be parsed (a cut-off file ends in one)."""
    out = _Collector()
    problem: str | None = None
    records: Iterator[Any] = StreamReader(
        stream, emit_chunks=True, record_size_limit=max(size, 1)
    ).records
    while True:
        try:
            rec = next(records)
        except StopIteration:
            break
        except _DAMAGE as exc:
            problem = f"unreadable record near byte {stream.tell()}: {str(exc) or type(exc).__name__}"
            break
        if isinstance(rec, Chunk):
            try:
                inner = breakup_chunk(rec, validate_crc=True)
            except _DAMAGE as exc:
                problem = f"damaged chunk skipped: {str(exc) or type(exc).__name__}"
                continue
            out.chunk_records(inner)
        else:
            out.chunk_records([rec])
    return out, problem


def _read_stream(stream: IO[bytes], p: Path) -> tuple[_Collector, bool, str | None]:
    size = stream.seek(0, io.SEEK_END)
    stream.seek(0)
    if stream.read(len(_MAGIC)) != _MAGIC:
        raise SessionError(f"{p}: not an MCAP file (expected the MCAP magic at its start)")
    stream.seek(max(size - len(_MAGIC), 0))
    complete = size >= 2 * len(_MAGIC) and stream.read(len(_MAGIC)) == _MAGIC
    problem: str | None = "file ends without the MCAP footer (cut off)"
    if complete:
        stream.seek(0)
        try:
            return _read_indexed(stream), False, None
        except _DAMAGE as exc:
            problem = f"index unreadable: {str(exc) or type(exc).__name__}"
    stream.seek(0)
    collected, linear_problem = _read_linear(stream, size)
    return collected, True, "; ".join(s for s in (problem, linear_problem) if s)


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session file, tolerating a cut-off or damaged tail.

    Raises :class:`SessionError` if the file cannot be opened, is not MCAP, or has no
    ``corral`` metadata record.
    """
    p = Path(path)
    try:
        with open(p, "rb") as stream:
            collected, truncated, problem = _read_stream(stream, p)
    except OSError as exc:
        if isinstance(exc, SessionError):
            raise
        raise SessionError(f"{p}: cannot read session file: {exc}") from None
    if collected.metadata is None:
        raise SessionError(
            f"{p}: no {METADATA_NAME!r} metadata record; not a Corral session"
            + (f" ({problem})" if problem else "")
        )
    meta = SessionMeta.from_metadata(collected.metadata, str(p))
    return Session(
        path=p,
        meta=meta,
        messages=collected.messages,
        truncated=truncated,
        n_read=len(collected.messages),
        n_undecodable=collected.n_undecodable,
        problem=problem or None,
        undecodable_examples=collected.examples,
        n_foxglove=collected.n_foxglove,
    )

"""The MCAP session format: what ``corral sim`` and ``corral record`` write, and reading it.

A session is one MCAP file. Every message is a wire record as its JSON bytes
(message encoding ``json``), on a channel whose topic is the record's key expression
(``corral/<swarm>/telemetry/F1``) and whose schema is ``corral.<Kind>`` in encoding
``jsonschema`` (:func:`agent.wire.json_schema`), so Foxglove opens the file as it is.
``log_time`` and ``publish_time`` are the record's ``stamp_ns``. One metadata record
named ``corral`` describes the run (:class:`SessionMeta`).

Writing: :class:`SessionWriter` for records, through foxglove-sdk's compiled MCAP writer
(what ``corral sim`` and the recorder write); :class:`RawWriter` for raw records (a
recovered file, a copy with a Foxglove scene) through the ``mcap`` package's, which keeps
each message's ``publish_time`` and ``sequence`` as read (the SDK sets its own).
Reading goes through :class:`corral.scan.RawScan`, as every reader of sessions does.

Crash safety: the metadata is written and flushed before any message, chunks are
small, and :meth:`SessionWriter.write` closes the chunk in progress and flushes the
file once ``flush_interval_s`` has passed, so a recorder killed with SIGKILL loses
about that much. :func:`read_session` reads such a file: every complete chunk.

Over ~400 lines as one concept: the session file format, written and read in one place
so that both ends agree on it.
"""

from __future__ import annotations

import contextlib
import enum
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, TYPE_CHECKING, Any, Final, NamedTuple

import foxglove
from foxglove.mcap import MCAPCompression, MCAPWriteOptions
from mcap.writer import CompressionType, Writer

from agent import wire
from agent.errors import SessionError, WireError
from corral.scan import RawChannel, RawItem, RawMessage, RawMetadata, RawScan, RawSchema

if TYPE_CHECKING:
    from foxglove._foxglove_py import BaseChannel

__all__ = [
    "CLOCKS",
    "METADATA_NAME",
    "RawWriter",
    "Session",
    "SessionMessage",
    "SessionMeta",
    "SessionWriter",
    "corral_kind",
    "read_session",
]

METADATA_NAME: Final = "corral"
FORMAT_VERSION: Final = "1"
CLOCKS: Final = ("sim", "lockstep", "realtime")
_KIND_OF_SCHEMA: Final[dict[str, str]] = wire.KIND_OF_SCHEMA
#: what foxglove-sdk's writer raises when the file cannot be written (FoxgloveError is a
#: RuntimeError)
_WRITE_ERRORS: Final = (OSError, RuntimeError)


def corral_kind(msg: RawMessage) -> str | None:
    """The record kind of a message on a Corral channel (``beacon``...), else None."""
    schema = msg.channel.schema
    return _KIND_OF_SCHEMA.get(schema.name) if schema is not None else None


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
    """Writes one session file through foxglove-sdk's MCAP writer (Rust: about 1 µs of
    CPU a message, against 5 for the ``mcap`` package's); a context manager, and leaving
    it finishes the file (summary section and indexes), even on an exception.

    Chunks are lz4-compressed and buffered whole in memory (``disable_seeking``), so
    the file on disk is always a run of whole records: a process killed at any moment
    leaves every chunk it flushed readable by :class:`corral.scan.RawScan`. Each message
    is stored with ``log_time`` = ``publish_time`` = ``stamp_ns`` and a per-channel
    ``sequence`` from 1 (the SDK numbers them); the header's library is the SDK's.

    A file that cannot be written (a full disk) fails the next :meth:`flush` -- at most
    ``flush_interval_s`` of writes later -- or :meth:`close` with :class:`SessionError`:
    the SDK's ``log`` reports a failed write only in its log.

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
        # a context of its own: the channels of this file only, none of the process's
        self._context = foxglove.Context()
        # lz4: 0.45 us a message of the writing thread, against 0.9 for zstd (files 1.6x
        # larger; section 8 of BENCHMARKS.md)
        options = MCAPWriteOptions(compression=MCAPCompression.Lz4, chunk_size=chunk_size,
                                   disable_seeking=True)
        try:
            self._writer = foxglove.open_mcap(self.path, allow_overwrite=True,
                                              context=self._context, writer_options=options)
        except OSError as exc:
            raise SessionError(f"{self.path}: cannot create session file: "
                               f"{exc.strerror or exc}") from None
        try:
            self._writer.write_metadata(METADATA_NAME, entries)
            self._writer.flush()
        except _WRITE_ERRORS as exc:
            with contextlib.suppress(*_WRITE_ERRORS):
                self._writer.close()
            raise SessionError(f"{self.path}: cannot write session header: {exc}") from None
        self._schemas: dict[str, foxglove.Schema] = {}
        self._channels: dict[str, tuple[BaseChannel, str]] = {}
        self._flush_at = monotonic() + flush_interval_s
        self._state = _State.OPEN
        self.n_written = 0

    def __enter__(self) -> SessionWriter:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _channel(self, topic: str, kind: str) -> BaseChannel:
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != kind:
                raise SessionError(
                    f"{self.path}: topic {topic!r} carries {known[1]!r} records, not {kind!r}"
                )
            return known[0]
        schema = self._schemas.get(kind)
        if schema is None:
            try:
                body = wire.json_schema(kind)
            except KeyError:
                raise SessionError(f"{self.path}: unknown record kind {kind!r}") from None
            schema = self._schemas[kind] = foxglove.Schema(
                name=body["title"], encoding="jsonschema", data=json.dumps(body).encode())
        # not foxglove.Channel: it keeps every channel in a module-level dict for good
        channel = self._context._create_channel(topic, message_encoding="json", schema=schema)
        self._channels[topic] = (channel, kind)
        return channel

    def write(self, topic: str, kind: str, stamp_ns: int, payload: bytes) -> None:
        """Append already-encoded record bytes of ``kind`` on ``topic`` at ``stamp_ns``."""
        known = self._channels.get(topic)  # none once closed
        if known is None or known[1] != kind:
            if self._state is not _State.OPEN:
                raise SessionError(f"{self.path}: session writer is closed")
            known = (self._channel(topic, kind), kind)
        known[0].log(payload, stamp_ns)
        self.n_written += 1
        if self._monotonic() >= self._flush_at:
            self.flush()

    def write_record(self, swarm: str, rec: wire.Record, agent_id: str | None = None) -> None:
        """Encode ``rec`` and append it on its key expression; ``agent_id`` defaults to
        the record's own (topology and clock records have none)."""
        if agent_id is None:
            agent_id = getattr(rec, "agent_id", None)
        topic = wire.key(swarm, rec.kind, agent_id)
        self.write(topic, rec.kind, rec.stamp_ns, wire.encode(rec))

    def flush(self) -> None:
        """Close the chunk in progress and write it out (no fsync)."""
        if self._state is not _State.OPEN:
            raise SessionError(f"{self.path}: session writer is closed")
        try:
            self._writer.flush()
        except _WRITE_ERRORS as exc:
            raise SessionError(f"{self.path}: cannot flush session file: {exc}") from None
        self._flush_at = self._monotonic() + self._flush_interval_s

    def close(self) -> None:
        """Finish and close the file. Closing twice is a no-op."""
        if self._state is _State.CLOSED:
            return
        self._state = _State.CLOSED
        self._channels.clear()
        try:
            self._writer.close()
        except _WRITE_ERRORS as exc:
            raise SessionError(f"{self.path}: cannot finish session file: {exc}") from None


class RawWriter:
    """Writes an MCAP file from raw records: a context manager; leaving it finishes the
    file (summary and indexes), even on an exception. Schemas and channels are
    registered on first use. Small zstd chunks, like :class:`SessionWriter`.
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


def read_session(path: str | os.PathLike[str]) -> Session:
    """Read a session file, tolerating a cut-off or damaged tail (:class:`RawScan`).

    Raises :class:`SessionError` if the file cannot be opened, is not MCAP, or has no
    ``corral`` metadata record.
    """
    p = Path(path)
    scan = RawScan(p)
    metadata: dict[str, str] | None = None
    messages: list[SessionMessage] = []
    skipped: list[str] = []
    n_undecodable = n_foxglove = 0
    kinds = _KIND_OF_SCHEMA
    for item in scan:
        if not isinstance(item, RawMessage):
            if item.name == METADATA_NAME and metadata is None:
                metadata = dict(item.entries)
            continue
        schema = item.channel.schema
        kind = kinds.get(schema.name) if schema is not None else None
        if kind is None:
            if schema is not None and schema.name.startswith("foxglove."):
                n_foxglove += 1  # derived scene channels (corral.foxglove)
                continue
            why = f"{item.channel.topic}: no corral schema"
        else:
            try:
                rec = wire.decode(kind, item.data)
            except WireError as exc:
                why = f"{item.channel.topic} @ {item.log_time}: {exc}"
            else:
                messages.append(SessionMessage(item.channel.topic, kind, item.log_time, rec))
                continue
        n_undecodable += 1
        if len(skipped) < 5:
            skipped.append(why)
    st = scan.status
    if st.messages_orphaned:
        n_undecodable += st.messages_orphaned
        if len(skipped) < 5:
            skipped.append(f"{st.messages_orphaned} messages on channels lost with a damaged "
                           f"chunk")
    if metadata is None:
        raise SessionError(
            f"{p}: no {METADATA_NAME!r} metadata record; not a Corral session"
            + (f" ({st.problem})" if st.problem else "")
        )
    return Session(
        path=p,
        meta=SessionMeta.from_metadata(metadata, str(p)),
        messages=messages,
        truncated=st.truncated or bool(st.problems),
        n_read=len(messages),
        n_undecodable=n_undecodable,
        problem=st.problem,
        undecodable_examples=skipped,
        n_foxglove=n_foxglove,
    )

"""Foxglove: the swarm in Foxglove's 3-D panel, from a session file or live.

Corral's own channels (``corral.Telemetry`` …, JSON with ``jsonschema`` schemas) already
open in Foxglove's plot and raw-message panels. For the 3-D panel this module derives,
from the records, channels of Foxglove's well-known JSON schemas:

* ``corral/<swarm>/viz/scene``, ``foxglove.SceneUpdate``: a sphere and a label per
  follower, a smaller translucent sphere at its observer estimate ``eta``, its recent
  trail, a cube per leader, and the leaders' convex hull as a line loop (a line list
  of the hull's edges for a 3-D position);
* ``corral/<swarm>/viz/tf``, ``foxglove.FrameTransforms``: a frame ``<id>`` per agent
  in ``world``;
* ``corral/<swarm>/viz/poses``, ``foxglove.PosesInFrame``: the followers' positions.

Positions are the scenario's ``position`` components of ``x`` (followers), ``eta`` and
``v`` (leaders), in the scenario's own units, as x, y (and z; 0 for a planar state) of
frame ``world``. Scene messages go out at most ``rate_hz`` times per second of session
time, stamped with the period they show.

Who writes them: the scene is *derived*, so the recorder and ``corral sim`` keep writing
only what was said on the bus, and :func:`add_scene` (``corral foxglove SESSION``) adds
the scene channels to a file afterwards -- in place or into a copy; ``corral
import-tlog`` writes them directly. Live, :func:`serve_live` (``corral swarm
--foxglove``, ``corral replay --foxglove``) serves every Corral channel of a swarm and
the scene over Foxglove's WebSocket protocol (the ``foxglove-sdk`` server), on loopback
unless told otherwise. The ``viz`` topics are never published on the bus: they are not
Corral keys.

The scene is built in :mod:`corral._foxglove_scene` (:class:`SceneBuilder`: records in,
messages out); this module writes it into files and serves it live. The schemas are
generated from a table of the Foxglove types used (:mod:`corral._foxglove_schemas`);
``tests/integration/test_foxglove.py`` checks them field by field against the definitions
the ``foxglove-sdk`` package ships.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from agent import wire
from agent.bus import Bus
from agent.errors import CorralError, SessionError, WireError
from corral._foxglove_scene import LINE_LOOP, VIZ_TYPES, SceneBuilder, VizMessage, viz_topic
from corral._foxglove_schemas import FOXGLOVE_ENUMS, FOXGLOVE_TYPES, raw_schema, schema
from corral.scan import RawChannel, RawMessage, RawMetadata, RawScan
from corral.session import RawWriter, corral_kind

if TYPE_CHECKING:
    from foxglove.websocket import ChannelView, Client, ServerListener

__all__ = [
    "FOXGLOVE_ENUMS",
    "FOXGLOVE_TYPES",
    "LINE_LOOP",
    "LiveView",
    "SceneBuilder",
    "SceneReport",
    "VizMessage",
    "add_scene",
    "schema",
    "serve_live",
    "viz_topic",
]

_log = logging.getLogger("corral.foxglove")

def _decode(msg: RawMessage) -> wire.Record | None:
    kind = corral_kind(msg)
    if kind is None:
        return None
    try:
        return wire.decode(kind, msg.data)
    except WireError:
        return None


# ------------------------------------------------------------- adding to a file


@dataclass(frozen=True, slots=True)
class SceneReport:
    """What :func:`add_scene` read and wrote."""

    output: Path
    copied: int
    scenes: int
    describe_source: str

    def describe(self) -> str:
        return (f"wrote {self.output}: {self.copied} messages copied, {self.scenes} scenes "
                f"added ({self.describe_source})")


def _is_viz(msg: RawMessage) -> bool:
    schema_ = msg.channel.schema
    return (schema_ is not None and schema_.name.startswith("foxglove.")
            and "/viz/" in msg.channel.topic)


def add_scene(source: str | os.PathLike[str], output: str | os.PathLike[str] | None = None,
              rate_hz: float = 20.0) -> SceneReport:
    """Copy the session ``source`` to ``output`` (default: replace ``source``) with the
    Foxglove scene channels added (earlier ones are replaced). Tolerates a cut-off file:
    the output holds what could be read, complete. Raises :class:`SessionError`."""
    src = Path(source)
    dst = Path(output) if output is not None else src
    tmp = dst.with_name(dst.name + ".part")
    scan = RawScan(src)
    items = iter(scan)
    first = next(items, None)
    meta = dict(first.entries) if isinstance(first, RawMetadata) and first.name == "corral" else None
    if meta is None:
        raise SessionError(f"{src}: no 'corral' metadata record first; not a Corral session")
    try:
        position = tuple(int(i) for i in json.loads(meta.get("position", "[]")))
    except (ValueError, TypeError):
        raise SessionError(f"{src}: corral metadata 'position' is not a list of indices") from None
    builder = SceneBuilder(meta.get("swarm", "swarm"), position, rate_hz)
    channels: dict[str, RawChannel] = {}
    copied = 0

    def write_viz(writer: RawWriter, out: list[VizMessage]) -> None:
        for v in out:
            ch = channels.get(v.topic)
            if ch is None:
                ch = channels[v.topic] = RawChannel(v.topic, "json", raw_schema(v.type_name))
            writer.write(RawMessage(ch, v.stamp_ns, v.stamp_ns, 0, v.data))

    assert isinstance(first, RawMetadata)
    with RawWriter(tmp, library="corral foxglove") as writer:
        writer.write(first)
        for item in items:
            if isinstance(item, RawMessage):
                if _is_viz(item):
                    continue
                writer.write(item)
                copied += 1
                rec = _decode(item)
                if rec is not None:
                    write_viz(writer, builder.feed(rec))
            else:
                writer.write(item)
        write_viz(writer, builder.finish())
    try:
        os.replace(tmp, dst)
    except OSError as exc:
        raise SessionError(f"{dst}: cannot write: {exc.strerror or exc}") from None
    return SceneReport(dst, copied, builder.emitted, scan.status.describe())


# ------------------------------------------------------------------------- live


class _Subscriptions:
    """Which topics Foxglove clients are subscribed to (for waiting on them)."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.topics: set[str] = set()

    def changed(self, topic: str, subscribed: bool) -> None:
        with self.cond:
            if subscribed:
                self.topics.add(topic)
            else:
                self.topics.discard(topic)
            self.cond.notify_all()


def _listener(subs: _Subscriptions) -> ServerListener:
    """A foxglove-sdk server listener reporting to ``subs`` (built here: the SDK is
    imported only when a server starts)."""
    from foxglove.websocket import ServerListener as Base

    class Listener(Base):
        def on_subscribe(self, client: Client, channel: ChannelView) -> None:
            subs.changed(channel.topic, True)

        def on_unsubscribe(self, client: Client, channel: ChannelView) -> None:
            subs.changed(channel.topic, False)

    return Listener()


@dataclass
class LiveStats:
    """Payloads received from the bus, rejected (not Corral records), logged to the
    server, that failed to log; scenes sent."""

    received: int = 0
    rejected: int = 0
    logged: int = 0
    failed: int = 0
    scenes: int = 0


class LiveView:
    """A running Foxglove WebSocket server fed from the bus (see :func:`serve_live`).

    ``port`` is the port it listens on (useful with port 0). Bus callbacks only queue
    ``(key, payload)``; one worker thread decodes, logs to the server's channels and
    builds the scene.
    """

    def __init__(self, bus: Bus, swarm: str, host: str, port: int, position: tuple[int, ...],
                 rate_hz: float) -> None:
        try:
            import foxglove
        except ModuleNotFoundError:
            raise CorralError("the Foxglove live view needs the foxglove-sdk package "
                              "(pip install foxglove-sdk)") from None
        self._fox = foxglove
        self.swarm = swarm
        self.stats = LiveStats()
        self._queue: queue.SimpleQueue[tuple[str, bytes] | None] = queue.SimpleQueue()
        self._builder = SceneBuilder(swarm, position, rate_hz) if position else None
        self._channels: dict[str, Any] = {}
        self._subs = _Subscriptions()
        self._context = foxglove.Context()
        try:
            self._server = foxglove.start_server(name=f"corral {swarm}", host=host, port=port,
                                                 context=self._context,
                                                 server_listener=_listener(self._subs))
        except Exception as exc:  # the SDK raises its own errors; translate them here
            raise CorralError(f"foxglove server on {host}:{port}: {exc}") from None
        self.port: int = self._server.port
        self.host = host
        self._last_stamp = 0
        if self._builder is not None:  # advertised at once: a client may subscribe first
            for what, type_name in VIZ_TYPES.items():
                self._channel(viz_topic(swarm, what), f"foxglove.{type_name}",
                              raw_schema(type_name).data)
        # from here on the worker alone touches the channels and the builder
        self._worker = threading.Thread(target=self._run, name=f"foxglove-{swarm}", daemon=True)
        self._worker.start()
        self._sub = bus.subscribe(f"corral/{swarm}/**", lambda k, p: self._queue.put((k, p)))

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def wait_subscribed(self, topic: str, timeout_s: float) -> bool:
        """Block until a client subscribed to ``topic`` (True) or ``timeout_s`` passed."""
        with self._subs.cond:
            return self._subs.cond.wait_for(lambda: topic in self._subs.topics, timeout=timeout_s)

    def wait_any(self, timeout_s: float) -> bool:
        """Block until some client subscribed to some channel, or ``timeout_s`` passed."""
        with self._subs.cond:
            return self._subs.cond.wait_for(lambda: bool(self._subs.topics), timeout=timeout_s)

    def _channel(self, topic: str, name: str, data: bytes) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            ch = self._fox.Channel(topic, schema=self._fox.Schema(
                name=name, encoding="jsonschema", data=data), message_encoding="json",
                context=self._context)
            self._channels[topic] = ch
        return ch

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                break
            try:
                self._handle(*item)
            except Exception:  # the SDK's errors, or a bug: count, log, keep serving
                self.stats.failed += 1
                if self.stats.failed <= 5:
                    _log.exception("foxglove live view: handling %s failed", item[0])
        if self._builder is not None:
            self._log_viz(self._builder.finish())

    def _handle(self, k: str, payload: bytes) -> None:
        self.stats.received += 1
        try:
            kind, _sender, rec = wire.decode_keyed(k, payload)
        except WireError as exc:
            self.stats.rejected += 1
            _log.debug("foxglove live view: rejected a payload on %s: %s", k, exc)
            return
        stamp = rec.stamp_ns or self._last_stamp
        self._last_stamp = max(self._last_stamp, stamp)
        sch = wire.json_schema(kind)
        self._channel(k, sch["title"], json.dumps(sch).encode()).log(payload, log_time=stamp)
        self.stats.logged += 1
        if self._builder is not None:
            self._log_viz(self._builder.feed(rec))

    def _log_viz(self, out: list[VizMessage]) -> None:
        for v in out:
            self._channel(v.topic, f"foxglove.{v.type_name}",
                          raw_schema(v.type_name).data).log(v.data, log_time=v.stamp_ns)
            self.stats.scenes += v.type_name == "SceneUpdate"

    def close(self) -> None:
        """Stop taking messages, log what is queued, stop the server; idempotent."""
        if self._sub.closed:
            return
        self._sub.close()
        self._queue.put(None)
        self._worker.join(timeout=10.0)
        for ch in self._channels.values():
            ch.close()
        self._server.stop()
        if self.stats.rejected or self.stats.failed:
            _log.warning("foxglove live view: %d payloads rejected, %d failed to log",
                         self.stats.rejected, self.stats.failed)


@contextmanager
def serve_live(bus: Bus, swarm: str, port: int = 8765, *, host: str = "127.0.0.1",
               position: tuple[int, ...] = (0, 1), rate_hz: float = 20.0) -> Iterator[LiveView]:
    """Serve everything said under ``corral/<swarm>/**`` on ``bus``, and the scene built
    from it, over Foxglove's WebSocket protocol on ``host:port`` (port 0: any free port;
    see :attr:`LiveView.port`) while the ``with`` block runs. ``position``: the state
    indices that are the position (empty: no scene). Raises :class:`CorralError` if the
    server cannot start (e.g. the port is taken)."""
    view = LiveView(bus, swarm, host, port, position, rate_hz)
    try:
        yield view
    finally:
        view.close()

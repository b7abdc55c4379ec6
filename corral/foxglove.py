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

The schemas are generated from a table of the Foxglove types used
(:mod:`corral._foxglove_schemas`); ``tests/integration/test_foxglove.py`` checks them
field by field against the definitions the ``foxglove-sdk`` package ships.
"""

from __future__ import annotations

import json
import logging
import math
import os
import queue
import threading
from collections import deque
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

import numpy as np
from numpy.typing import NDArray

from agent import wire
from agent.bus import Bus
from agent.errors import CorralError, SessionError, WireError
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

LINE_LOOP: Final = FOXGLOVE_ENUMS["LineType"]["LINE_LOOP"]
LINE_STRIP: Final = FOXGLOVE_ENUMS["LineType"]["LINE_STRIP"]
LINE_LIST: Final = FOXGLOVE_ENUMS["LineType"]["LINE_LIST"]
_VIZ: Final = {"scene": "SceneUpdate", "tf": "FrameTransforms", "poses": "PosesInFrame"}


def viz_topic(swarm: str, what: str) -> str:
    """``corral/<swarm>/viz/<what>`` for ``what`` in scene, tf, poses."""
    if what not in _VIZ:
        raise ValueError(f"viz topic: expected one of {sorted(_VIZ)}, found {what!r}")
    return f"corral/{swarm}/viz/{what}"


# ----------------------------------------------------------- building the scene

_PALETTE: Final = ((0.12, 0.47, 0.71), (1.0, 0.5, 0.05), (0.17, 0.63, 0.17), (0.84, 0.15, 0.16),
                   (0.58, 0.4, 0.74), (0.55, 0.34, 0.29), (0.89, 0.47, 0.76), (0.5, 0.5, 0.5),
                   (0.74, 0.74, 0.13), (0.09, 0.75, 0.81))
_IDENTITY: Final = {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}


def _time(ns: int) -> dict[str, int]:
    ns = max(ns, 0)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _vec3(p: tuple[float, ...]) -> dict[str, float]:
    q = [*p[:3], 0.0, 0.0, 0.0]
    return {"x": float(q[0]), "y": float(q[1]), "z": float(q[2])}


def _pose(p: tuple[float, ...]) -> dict[str, Any]:
    return {"position": _vec3(p), "orientation": dict(_IDENTITY)}


def _color(rgb: tuple[float, float, float], a: float = 1.0) -> dict[str, float]:
    return {"r": rgb[0], "g": rgb[1], "b": rgb[2], "a": a}


def _entity(stamp_ns: int, eid: str, **prims: list[dict[str, Any]]) -> dict[str, Any]:
    ent: dict[str, Any] = {
        "timestamp": _time(stamp_ns), "frame_id": "world", "id": eid,
        "lifetime": {"sec": 0, "nsec": 0}, "frame_locked": False, "metadata": [],
    }
    for name, _kind in FOXGLOVE_TYPES["SceneEntity"][6:]:  # the primitive arrays
        ent[name] = prims.get(name, [])
    return ent


def _line(points: list[tuple[float, ...]], kind: int, rgb: tuple[float, float, float],
          thickness: float, alpha: float = 1.0) -> dict[str, Any]:
    return {"type": kind, "pose": _pose(()), "thickness": thickness, "scale_invariant": False,
            "points": [_vec3(p) for p in points], "color": _color(rgb, alpha), "colors": [],
            "indices": []}


def _text(p: tuple[float, ...], text: str, size: float) -> dict[str, Any]:
    pos = [*p[:3], 0.0, 0.0, 0.0][:3]
    pos[2] += size
    return {"pose": _pose(tuple(pos)), "billboard": True, "font_size": 12.0,
            "scale_invariant": True, "color": _color((1.0, 1.0, 1.0)), "text": text}


def _hull_lines(pts: list[tuple[float, ...]]) -> tuple[list[tuple[float, ...]], int]:
    """The leaders' hull as (points, line type): a loop in the plane, the edges of a
    3-D hull as a line list, a segment in 1-D."""
    if len(pts) < 2:
        return [], LINE_LOOP
    arr = np.array([[*p[:3], 0.0, 0.0][:3] for p in pts], dtype=np.float64)
    dim = min(len(pts[0]), 3)
    if dim == 1 or len(pts) == 2:
        order = np.argsort(arr[:, 0]) if dim == 1 else np.arange(len(arr))
        return [tuple(arr[order[0]]), tuple(arr[order[-1]])], LINE_STRIP
    if dim == 3 and len(pts) >= 4:
        try:
            from scipy.spatial import ConvexHull, QhullError

            hull = ConvexHull(arr)
            edges = sorted({tuple(sorted((int(a), int(b)))) for s in hull.simplices
                            for a, b in ((s[0], s[1]), (s[1], s[2]), (s[0], s[2]))})
            return [tuple(arr[i]) for e in edges for i in e], LINE_LIST
        except (QhullError, ValueError):
            pass  # flat: the hull of the projection on the plane below
    return [tuple(arr[i]) for i in _hull_2d(arr[:, :2])], LINE_LOOP


def _hull_2d(pts: NDArray[np.float64]) -> list[int]:
    """Indices of the convex hull of (n, 2) points, counter-clockwise (monotone chain)."""
    order = sorted(range(len(pts)), key=lambda i: (pts[i, 0], pts[i, 1]))

    def cross(o: int, a: int, b: int) -> float:
        return float((pts[a, 0] - pts[o, 0]) * (pts[b, 1] - pts[o, 1])
                     - (pts[a, 1] - pts[o, 1]) * (pts[b, 0] - pts[o, 0]))

    def half(idx: list[int]) -> list[int]:
        out: list[int] = []
        for i in idx:
            while len(out) >= 2 and cross(out[-2], out[-1], i) <= 0:
                out.pop()
            out.append(i)
        return out

    lower, upper = half(order), half(order[::-1])
    return lower[:-1] + upper[:-1] if len(order) > 2 else order


@dataclass(frozen=True, slots=True)
class VizMessage:
    """One derived message: topic, Foxglove type name, stamp (ns) and JSON bytes."""

    topic: str
    type_name: str
    stamp_ns: int
    data: bytes


@dataclass
class _Agent:
    pos: tuple[float, ...]
    eta: tuple[float, ...] | None = None
    trail: deque[tuple[float, ...]] = field(default_factory=lambda: deque(maxlen=40))


class SceneBuilder:
    """Turns Corral records, fed in (roughly) time order, into scene, tf and pose messages.

    ``position`` are the state indices that are the position. A scene goes out when the
    records move past a period, at most ``rate_hz`` times per session second; call
    :meth:`finish` after the last record for the final one. Not thread-safe.
    """

    def __init__(self, swarm: str, position: tuple[int, ...], rate_hz: float = 20.0) -> None:
        if not (rate_hz > 0 and math.isfinite(rate_hz)):
            raise CorralError(f"scene rate: expected a positive number of Hz, found {rate_hz!r}")
        self.swarm, self.position = swarm, position
        self.period_ns = round(1e9 / rate_hz)
        self.followers: dict[str, _Agent] = {}
        self.leaders: dict[str, tuple[float, ...]] = {}
        self._stamp: int | None = None
        self._last_emit: int | None = None
        self._dirty = False
        self._size: float | None = None
        self.emitted = 0

    def feed(self, rec: wire.Record) -> list[VizMessage]:
        """Take one record; returns the messages (possibly none) it completes."""
        stamp = getattr(rec, "stamp_ns", 0)
        if not isinstance(rec, wire.Telemetry | wire.LeaderState):
            return []
        out: list[VizMessage] = []
        if self._stamp is not None and stamp > self._stamp and self._dirty:
            out = self._maybe_emit()
        self._stamp = stamp if self._stamp is None else max(self._stamp, stamp)
        if isinstance(rec, wire.Telemetry):
            pos = tuple(rec.x[i] for i in self.position if i < len(rec.x))
            eta = tuple(rec.eta[i] for i in self.position if i < len(rec.eta))
            ag = self.followers.setdefault(rec.agent_id, _Agent(pos))
            ag.pos, ag.eta = pos, (eta or None)
            ag.trail.append(pos)
        else:
            self.leaders[rec.agent_id] = rec.position
        self._dirty = True
        return out

    def finish(self) -> list[VizMessage]:
        """The scene of the last period fed, if not yet sent."""
        return self._emit() if self._dirty and self._stamp is not None else []

    def _maybe_emit(self) -> list[VizMessage]:
        assert self._stamp is not None
        if self._last_emit is not None and self._stamp - self._last_emit < self.period_ns:
            return []
        return self._emit()

    def _scale(self) -> float:
        if self._size is None:
            pts = [a.pos for a in self.followers.values()] + list(self.leaders.values())
            arr = np.array([[*p[:3], 0.0, 0.0][:3] for p in pts]) if pts else np.zeros((1, 3))
            extent = float(np.max(np.ptp(arr, axis=0))) if len(arr) > 1 else 1.0
            self._size = min(5.0, max(0.05, 0.04 * extent))
        return self._size

    def _emit(self) -> list[VizMessage]:
        assert self._stamp is not None
        t = self._stamp
        size = self._scale()
        ents: list[dict[str, Any]] = []
        for i, (fid, ag) in enumerate(sorted(self.followers.items())):
            rgb = _PALETTE[i % len(_PALETTE)]
            box = {"x": size, "y": size, "z": size}
            ents.append(_entity(t, fid, spheres=[{"pose": _pose(ag.pos), "size": box,
                                                  "color": _color(rgb)}],
                                texts=[_text(ag.pos, fid, size)]))
            if ag.eta is not None:
                small = {k: 0.6 * v for k, v in box.items()}
                ents.append(_entity(t, f"{fid}/eta", spheres=[{
                    "pose": _pose(ag.eta), "size": small, "color": _color(rgb, 0.35)}]))
            if len(ag.trail) > 1:
                ents.append(_entity(t, f"{fid}/trail", lines=[
                    _line(list(ag.trail), LINE_STRIP, rgb, 0.25 * size, 0.6)]))
        for lid, pos in sorted(self.leaders.items()):
            box = {"x": 1.2 * size, "y": 1.2 * size, "z": 1.2 * size}
            ents.append(_entity(t, lid, cubes=[{"pose": _pose(pos), "size": box,
                                                "color": _color((0.85, 0.85, 0.85))}],
                                texts=[_text(pos, lid, size)]))
        pts, kind = _hull_lines([self.leaders[k] for k in sorted(self.leaders)])
        ents.append(_entity(t, "leader-hull", lines=[_line(pts, kind, (1.0, 0.85, 0.2),
                                                           0.3 * size)] if pts else []))
        tfs = [{"timestamp": _time(t), "parent_frame_id": "world", "child_frame_id": aid,
                "translation": _vec3(pos), "rotation": dict(_IDENTITY)}
               for aid, pos in [*((f, a.pos) for f, a in sorted(self.followers.items())),
                                *sorted(self.leaders.items())]]
        poses = {"timestamp": _time(t), "frame_id": "world",
                 "poses": [_pose(a.pos) for _, a in sorted(self.followers.items())]}
        self._last_emit, self._dirty = t, False
        self.emitted += 1

        def msg(what: str, obj: dict[str, Any]) -> VizMessage:
            return VizMessage(viz_topic(self.swarm, what), _VIZ[what], t,
                              json.dumps(obj, separators=(",", ":"), allow_nan=False).encode())

        return [msg("scene", {"deletions": [], "entities": ents}),
                msg("tf", {"transforms": tfs}), msg("poses", poses)]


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
            for what, type_name in _VIZ.items():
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

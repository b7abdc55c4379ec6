"""The scene Foxglove's 3-D panel shows, built from Corral records (:class:`SceneBuilder`).

Records in (telemetry, leader states, in roughly time order), messages of Foxglove's
well-known JSON schemas out: a ``SceneUpdate`` (spheres, labels, observer estimates,
trails, leader cubes and their hull), ``FrameTransforms`` and ``PosesInFrame``, on the
``corral/<swarm>/viz/…`` topics (:func:`viz_topic`). :mod:`corral.foxglove` writes them
into session files and serves them live; its docstring says what each shows.
"""

from __future__ import annotations

import json
import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from agent import wire
from agent.errors import CorralError
from corral._foxglove_schemas import FOXGLOVE_ENUMS, FOXGLOVE_TYPES

LINE_LOOP: Final = FOXGLOVE_ENUMS["LineType"]["LINE_LOOP"]
LINE_STRIP: Final = FOXGLOVE_ENUMS["LineType"]["LINE_STRIP"]
LINE_LIST: Final = FOXGLOVE_ENUMS["LineType"]["LINE_LIST"]
VIZ_TYPES: Final = {"scene": "SceneUpdate", "tf": "FrameTransforms", "poses": "PosesInFrame"}


def viz_topic(swarm: str, what: str) -> str:
    """``corral/<swarm>/viz/<what>`` for ``what`` in scene, tf, poses."""
    if what not in VIZ_TYPES:
        raise ValueError(f"viz topic: expected one of {sorted(VIZ_TYPES)}, found {what!r}")
    return f"corral/{swarm}/viz/{what}"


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
            return VizMessage(viz_topic(self.swarm, what), VIZ_TYPES[what], t,
                              json.dumps(obj, separators=(",", ":"), allow_nan=False).encode())

        return [msg("scene", {"deletions": [], "entities": ents}),
                msg("tf", {"transforms": tfs}), msg("poses", poses)]

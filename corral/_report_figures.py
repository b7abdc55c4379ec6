"""The report's figures (:mod:`corral.report`), each drawn from a session's series.

State trajectories per component with the leaders (the paper's Figs 3-4), observer
errors ``eta - x`` (Figs 5-6), the event instants per follower (Fig 7), the coupling
weights over time, the hull distance on a log scale, the graph schedule, every pair's
distance with the safety filter's d_safe, the plane trajectories with the leaders'
hull, and the plane's animated GIF. Each returns a
:class:`~matplotlib.figure.Figure` drawn on matplotlib's Agg canvas directly (no pyplot
global state); :func:`save` writes one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from agent.wire import Telemetry
from corral.session import Session
from corral.summary import Series, nearest_pair, pairwise_distances

FloatArray = NDArray[np.float64]
_DPI = 100
_LEADER_STYLE: dict[str, Any] = {"color": "0.25", "linestyle": "--", "linewidth": 1.0}


def _figure(rows: int, cols: int = 1, height: float = 2.4) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(9.0, max(2.5, height * rows)), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False, sharex=True)
    return fig, [ax for row in axes for ax in row]


def _component_plot(
    series: Series, values: FloatArray, leaders: FloatArray | None, ylabel: str, title: str
) -> Figure:
    """One subplot per component: ``values`` (T, p, n), ``leaders`` (T, q, n) or None."""
    n = values.shape[2]
    fig, axes = _figure(n)
    for c, ax in enumerate(axes):
        for i, f in enumerate(series.followers):
            ax.plot(series.t, values[:, i, c], linewidth=1.2, label=f, color=f"C{i % 10}")
        if leaders is not None and c < leaders.shape[2]:
            for k, name in enumerate(series.leaders):
                ax.plot(series.t, leaders[:, k, c], label=name if c == 0 else None,
                        **{**_LEADER_STYLE, "color": str(0.15 + 0.5 * k / max(1, len(series.leaders)))})
        ax.set_ylabel(f"{ylabel}{c + 1}")
        ax.grid(True, alpha=0.3)
    axes[0].set_title(title)
    axes[0].legend(loc="upper right", ncol=min(8, len(series.followers) + len(series.leaders)),
                   fontsize="small")
    axes[-1].set_xlabel("t (s)")
    return fig


def states(series: Series) -> Figure:
    leaders = series.v if series.v.shape[2] == series.x.shape[2] else None
    if leaders is None:
        return _component_plot(
            series, series.positions("x"), series.positions("v"), "p",
            "Follower positions (solid) and leaders (dashed)",
        )
    return _component_plot(series, series.x, leaders, "x", "Follower states (solid) and leaders (dashed)")


def observer_errors(series: Series) -> Figure:
    if series.eta.shape[2] == series.x.shape[2]:
        err, label = series.eta - series.x, "eta-x "
    else:
        err, label = series.positions("eta") - series.positions("x"), "eta-x pos "
    return _component_plot(series, err, None, label, "Observer errors eta_i - x_i")


def events(series: Series) -> Figure:
    fig, (ax,) = _figure(1, height=0.45 * len(series.followers) + 1.0)
    names = list(series.followers)
    ax.eventplot([series.events[f] for f in names], lineoffsets=[float(i) for i in range(len(names))],
                 linelengths=0.8, colors=[f"C{i % 10}" for i in range(len(names))])
    ax.set_yticks(np.arange(len(names)), [f"{f} ({len(series.events[f])})" for f in names])
    if len(series.t):
        span = float(series.t[-1] - series.t[0]) + series.meta.dt_s
        ax.set_xlim(series.t[0] - 0.01 * span, series.t[0] + 1.01 * span)
    ax.set_xlabel("t (s)")
    ax.set_title("Broadcast events per follower (count)")
    ax.grid(True, axis="x", alpha=0.3)
    return fig


def hull(series: Series) -> Figure:
    fig, axes = _figure(2)
    for ax, which in zip(axes, ("x", "eta"), strict=True):
        d = series.hull_distances(which)
        for i, f in enumerate(series.followers):
            # zero (inside the hull) has no logarithm: the line breaks there
            ax.plot(series.t, np.where(d[:, i] > 0, d[:, i], np.nan), label=f,
                    color=f"C{i % 10}", linewidth=1.2)
        ax.set_yscale("log")
        ax.set_ylabel(f"dist({which}, hull)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_title("Distance to the leaders' convex hull (gaps: inside)")
    axes[0].legend(loc="upper right", ncol=min(8, len(series.followers)), fontsize="small")
    axes[-1].set_xlabel("t (s)")
    return fig


def separation(series: Series, d_safe_m: float | None) -> Figure:
    """Every two followers' distance over time, up to 8 followers (28 lines); beyond, the
    closest two's at each period (every pair would be p²/2 lines)."""
    fig, (ax,) = _figure(1, height=3.2)
    if len(series.followers) <= 8:
        dist, names = pairwise_distances(series)
        for c, (a, b) in enumerate(names):
            ax.plot(series.t, dist[:, c], label=f"{a}–{b}", color=f"C{c % 10}", linewidth=1.0)
        what, lines = "every two followers", len(names)
    else:
        ax.plot(series.t, nearest_pair(series), label="the closest two", color="C0",
                linewidth=1.0)
        what, lines = "the closest two followers", 1
    if d_safe_m is not None:
        ax.axhline(d_safe_m, color="red", linestyle="--", linewidth=1.2,
                   label=f"d_safe {d_safe_m:g}")
    ax.set_yscale("log")
    ax.set_ylabel("distance")
    ax.set_xlabel("t (s)")
    ax.set_title(f"Distance between {what} (in the plane of position)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", ncol=min(6, lines + 1), fontsize="small")
    return fig


def graphs(series: Series) -> Figure:
    names = sorted(set(series.graphs))
    fig, (ax,) = _figure(1, height=0.4 * len(names) + 1.2)
    index = {g: i for i, g in enumerate(names)}
    ax.step(series.t, [index[g] for g in series.graphs], where="post", color="C0")
    for t_s, _g in series.topology:
        ax.axvline(t_s, color="0.6", linewidth=0.6, linestyle=":")
    ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("t (s)")
    ax.set_title(f"Graph schedule ({len(series.topology)} topology events)")
    return fig


def _convex_hull_2d(pts: FloatArray) -> FloatArray:
    """Monotone chain; (h, 2) hull vertices in order (closed by the caller)."""
    uniq = np.unique(pts, axis=0)
    if len(uniq) < 3:
        return np.asarray(uniq, dtype=np.float64)
    order = sorted(map(tuple, uniq))

    def half(points: list[tuple[float, ...]]) -> list[tuple[float, ...]]:
        out: list[tuple[float, ...]] = []
        for pt in points:
            while len(out) >= 2 and (
                (out[-1][0] - out[-2][0]) * (pt[1] - out[-2][1])
                - (out[-1][1] - out[-2][1]) * (pt[0] - out[-2][0])
            ) <= 0:
                out.pop()
            out.append(pt)
        return out

    lower, upper = half(order), half(order[::-1])
    return np.array(lower[:-1] + upper[:-1], dtype=np.float64)


def plane(series: Series) -> Figure:
    fig = Figure(figsize=(7.0, 6.5), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    px, pv = series.positions("x")[:, :, :2], series.positions("v")[:, :, :2]
    for k, name in enumerate(series.leaders):
        ax.plot(pv[:, k, 0], pv[:, k, 1], **_LEADER_STYLE, label=name if k == 0 else None)
    for i, f in enumerate(series.followers):
        ax.plot(px[:, i, 0], px[:, i, 1], color=f"C{i % 10}", linewidth=1.2, label=f)
        ax.plot(px[0, i, 0], px[0, i, 1], "o", color=f"C{i % 10}", markersize=4)
        ax.plot(px[-1, i, 0], px[-1, i, 1], "s", color=f"C{i % 10}", markersize=5)
    for row, style, label in ((0, ":", "hull at start"), (-1, "-", "hull at end")):
        hull = _convex_hull_2d(pv[row])
        closed = np.vstack([hull, hull[:1]])
        ax.plot(closed[:, 0], closed[:, 1], style, color="k", linewidth=1.5, label=label)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel(f"x[{series.position[0]}]")
    ax.set_ylabel(f"x[{series.position[1]}]")
    ax.set_title("Plane trajectories (o start, square end)")
    ax.legend(fontsize="small", loc="best")
    ax.grid(True, alpha=0.3)
    return fig


def weights(session: Session, series: Series) -> Figure:
    """One subplot per follower: the coupling weight of each of its in-edges over time
    (a_ij from followers, b_ki from leaders), as its telemetry recorded them."""
    t0, fids = series.t0_ns, list(series.followers)
    per: dict[str, dict[str, list[tuple[int, float, float]]]] = {f: {} for f in fids}
    step: dict[str, set[int]] = {f: set() for f in fids}  # the ticks each follower recorded
    for msg in session.messages:
        rec = msg.record
        if isinstance(rec, Telemetry) and rec.agent_id in per:
            step[rec.agent_id].add(rec.tick)
            for sender, w in rec.weights.items():
                per[rec.agent_id].setdefault(sender, []).append(
                    (rec.tick, (rec.stamp_ns - t0) / 1e9, w))
    fig, axes = _figure(len(fids), height=1.7)
    senders = sorted({s for f in fids for s in per[f]},
                     key=lambda s: (s not in series.leaders, s))
    colour = {s: (f"C{i % 10}" if s in fids else str(0.1 + 0.45 * i / max(1, len(senders))))
              for i, s in enumerate(senders)}
    for ax, f in zip(axes, fids, strict=True):
        ticks = sorted(step[f])
        rank = {k: i for i, k in enumerate(ticks)}  # consecutive records of f: no gap
        for sender, points in sorted(per[f].items()):
            points.sort()
            ts: list[float] = []
            ws: list[float] = []
            for j, (k, t_s, w) in enumerate(points):
                if j and rank[k] != rank[points[j - 1][0]] + 1:  # the edge was off between
                    ts.append(np.nan)
                    ws.append(np.nan)
                ts.append(t_s)
                ws.append(w)
            style = "--" if sender in series.leaders else "-"
            ax.plot(ts, ws, style, linewidth=1.1, color=colour[sender], label=f"{sender}→{f}")
        ax.set_ylabel(f"into {f}")
        ax.grid(True, alpha=0.3)
        if per[f]:
            ax.legend(loc="upper right", ncol=4, fontsize="x-small")
    axes[0].set_title("Coupling weights over time (dashed: from leaders; a gap: edge off)")
    axes[-1].set_xlabel("t (s)")
    return fig


def animation(series: Series, path: Path, frames: int = 60, fps: int = 10) -> None:
    """An animated GIF of the plane: followers (with trails), leaders and their hull.
    Each frame is drawn once on the Agg canvas and handed to Pillow (matplotlib's own
    writer draws each frame twice)."""
    from PIL import Image

    px, pv = series.positions("x")[:, :, :2], series.positions("v")[:, :, :2]
    t_count = len(series.t)
    idx = np.unique(np.linspace(0, t_count - 1, min(frames, t_count)).round().astype(int))
    trail_idx = np.unique(np.linspace(0, t_count - 1, min(400, t_count)).round().astype(int))
    fig = Figure(figsize=(5.0, 5.0), dpi=80)  # no layout engine: it would run every frame
    canvas = FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    both = np.concatenate([px.reshape(-1, 2), pv.reshape(-1, 2)])
    both = both[np.isfinite(both).all(axis=1)]
    lo, hi = both.min(axis=0), both.max(axis=0)
    pad = 0.05 * float(max(hi - lo)) + 1e-9
    ax.set_xlim(lo[0] - pad, hi[0] + pad)
    ax.set_ylim(lo[1] - pad, hi[1] + pad)
    ax.set_aspect("equal", adjustable="box")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel(f"x[{series.position[0]}]")
    ax.set_ylabel(f"x[{series.position[1]}]")
    hull_line, = ax.plot([], [], "-", color="k", linewidth=1.5, label="leaders' hull")
    leaders, = ax.plot([], [], "^", color="0.2", markersize=7, label="leaders")
    trails = [ax.plot([], [], "-", color=f"C{i % 10}", linewidth=1.0, alpha=0.6)[0]
              for i in range(px.shape[1])]
    dots = [ax.plot([], [], "o", color=f"C{i % 10}", markersize=6, label=f)[0]
            for i, f in enumerate(series.followers)]
    title = ax.set_title("")
    ax.legend(loc="upper right", fontsize="x-small")
    images = []
    for k in idx:
        hull = _convex_hull_2d(pv[k])
        closed = np.vstack([hull, hull[:1]])
        hull_line.set_data(closed[:, 0], closed[:, 1])
        leaders.set_data(pv[k, :, 0], pv[k, :, 1])
        upto = np.append(trail_idx[trail_idx < k], k)
        for i in range(px.shape[1]):
            trails[i].set_data(px[upto, i, 0], px[upto, i, 1])
            dots[i].set_data(px[k : k + 1, i, 0], px[k : k + 1, i, 1])
        title.set_text(f"t = {series.t[k]:.1f} s")
        canvas.draw()  # type: ignore[no-untyped-call]
        rgba = np.asarray(canvas.buffer_rgba())  # type: ignore[no-untyped-call]
        images.append(Image.fromarray(rgba[:, :, :3]).quantize(colors=64))
    images[0].save(path, save_all=True, append_images=images[1:], duration=1000 // fps,
                   loop=0, optimize=True)


def save(fig: Figure, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name, dpi=_DPI)
    return name

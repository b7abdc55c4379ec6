"""An HTML report of one session: PNG figures beside a ``report.html`` with the summary.

Figures follow the paper: state trajectories per component with the leaders (Figs
3-4), observer errors ``eta - x`` (Figs 5-6), the event raster (Fig 7), plus the hull
distance on a log scale, the graph schedule and the plane trajectory with the leaders'
hull at the start and the end. Drawing uses matplotlib's Agg canvas through
:class:`~matplotlib.figure.Figure` directly, so no pyplot global state is touched.
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from agent.errors import SessionError
from corral.session import read_session
from corral.summary import Series, load_series, summarize_session, summary_json

__all__ = ["write_report"]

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


def _states(series: Series) -> Figure:
    leaders = series.v if series.v.shape[2] == series.x.shape[2] else None
    if leaders is None:
        return _component_plot(
            series, series.positions("x"), series.positions("v"), "p",
            "Follower positions (solid) and leaders (dashed)",
        )
    return _component_plot(series, series.x, leaders, "x", "Follower states (solid) and leaders (dashed)")


def _observer_errors(series: Series) -> Figure:
    if series.eta.shape[2] == series.x.shape[2]:
        err, label = series.eta - series.x, "eta-x "
    else:
        err, label = series.positions("eta") - series.positions("x"), "eta-x pos "
    return _component_plot(series, err, None, label, "Observer errors eta_i - x_i")


def _events(series: Series) -> Figure:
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


def _hull(series: Series) -> Figure:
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


def _graphs(series: Series) -> Figure:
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


def _plane(series: Series) -> Figure:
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


def _save(fig: Figure, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name, dpi=_DPI)
    return name


def _rows(obj: Any, prefix: str = "") -> list[tuple[str, str]]:
    if isinstance(obj, dict):
        out: list[tuple[str, str]] = []
        for k, v in obj.items():
            out.extend(_rows(v, f"{prefix}.{k}" if prefix else str(k)))
        return out
    if isinstance(obj, float):
        return [(prefix, f"{obj:.6g}")]
    if obj is None:
        return [(prefix, "–")]
    if isinstance(obj, list):
        return [(prefix, ", ".join(str(v) for v in obj))]
    return [(prefix, str(obj))]


_CSS = """
body { font-family: system-ui, sans-serif; margin: 2em auto; max-width: 1000px; color: #222; }
table { border-collapse: collapse; font-size: 0.9em; }
td { border-bottom: 1px solid #ddd; padding: 2px 12px 2px 0; vertical-align: top; }
td:first-child { font-family: monospace; }
img { max-width: 100%; display: block; margin: 1em 0 2em; }
pre { background: #f6f6f6; padding: 1em; overflow-x: auto; font-size: 0.85em; }
"""


def write_report(session_path: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> Path:
    """Write PNGs and ``report.html`` for one session into ``out_dir`` (created if
    missing); returns the path of ``report.html``."""
    session = read_session(session_path)
    series = load_series(session)
    summary = json.loads(summary_json(summarize_session(session, series)))
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SessionError(f"{out}: cannot create report directory: {exc}") from None
    figures: list[tuple[str, str, Callable[[Series], Figure]]] = [
        ("states.png", "State trajectories", _states),
        ("observer_errors.png", "Observer errors", _observer_errors),
        ("events.png", "Event raster", _events),
        ("hull_distance.png", "Hull distance", _hull),
        ("graphs.png", "Graph schedule", _graphs),
    ]
    if len(series.position) >= 2:
        figures.append(("plane.png", "Plane trajectories", _plane))
    sections: list[str] = []
    if len(series.t):
        for name, title, draw in figures:
            _save(draw(series), out, name)
            sections.append(f'<h2>{html.escape(title)}</h2>\n<img src="{name}" alt="{html.escape(title)}">')
    else:
        sections.append("<p><strong>No complete tick was recorded: nothing to plot.</strong></p>")
    params = summary.pop("parameters", {})
    table = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in _rows(summary)
    )
    title = f"Corral run: {summary.get('scenario') or session.meta.swarm}"
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title>
<style>{_CSS}</style></head><body>
<h1>{html.escape(title)}</h1>
<p>Session <code>{html.escape(str(session.path))}</code>, clock {html.escape(session.meta.clock)},
{len(series.t)} ticks of {session.meta.dt_s:g} s{", <strong>truncated</strong>" if session.truncated else ""}.</p>
<h2>Summary</h2>
<table>
{table}
</table>
{chr(10).join(sections)}
<h2>Parameters</h2>
<pre>{html.escape(json.dumps(params, indent=2))}</pre>
</body></html>
"""
    path = out / "report.html"
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise SessionError(f"{path}: cannot write report: {exc}") from None
    return path

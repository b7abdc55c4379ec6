"""An HTML report of one session: the verdict first, then the figures, then the parameters.

The first screen says whether the run worked (:mod:`corral.verdict`): a green or red
banner whose heading is the verdict, the reasons when red, and the figures that decide
it -- each follower's final hull distance and the worst over the last third, settle
times, broadcasts per follower per second against periodic broadcasting, the minimum
pairwise distance, the agents that left and when. Then the figures, the paper's among
them: state trajectories per component with the leaders (Figs 3-4), observer errors
``eta - x`` (Figs 5-6), the event instants per follower (Fig 7), the coupling weights
over time; plus the hull distance on a log scale, the graph schedule, the plane
trajectories with the leaders' hull at the start and the end, and an animated GIF of the
plane (followers, leaders and their hull over time). Last, the scenario's parameters
as tables. Drawing uses matplotlib's Agg canvas through
:class:`~matplotlib.figure.Figure` directly, so no pyplot global state is touched.
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from numpy.typing import NDArray

from agent.errors import SessionError
from agent.wire import Telemetry
from corral.session import Session, read_session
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


def _weights(session: Session, series: Series) -> Figure:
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


def _animation(series: Series, path: Path, frames: int = 60, fps: int = 10) -> None:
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


def _save(fig: Figure, out_dir: Path, name: str) -> str:
    fig.savefig(out_dir / name, dpi=_DPI)
    return name


def _num(value: Any, digits: int = 3) -> str:
    if value is None:
        return "–"
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return html.escape(str(value))


def _verdict_html(summary: dict[str, Any]) -> str:
    """The first screen: the verdict as the first heading, the reasons, the key figures."""
    v = summary.get("verdict") or {}
    ok = bool(v.get("ok"))
    # the first reason is the heading's; the others below it
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in (v.get("reasons") or [])[1:])
    left = {d["agent"]: d for d in summary.get("left") or []}
    rows = []
    settle = summary.get("settle_time_s") or {}
    for f in summary.get("followers") or []:
        hx, he = summary["hull_distance_x"][f], summary["hull_distance_eta"][f]
        gone = left.get(f)
        note = ""
        if gone is not None:
            when = f" at {gone['t_s']:.1f} s" if isinstance(gone.get("t_s"), int | float) else ""
            note = f"left{when}: {html.escape(gone['reason'])}"
        bad = (hx["max_last_third"] or 0.0) > (v.get("tolerance") or 0.0) or gone is not None
        rows.append(
            f'<tr class="{"bad" if bad else "good"}"><td>{html.escape(f)}</td>'
            f"<td>{_num(hx['final'])}</td><td>{_num(hx['max_last_third'])}</td>"
            f"<td>{_num(he['final'])}</td><td>{summary['broadcasts'].get(f, 0)}</td>"
            f"<td>{note}</td></tr>")
    bps = summary.get("broadcasts_per_follower_per_s")
    dt = summary.get("dt_s") or 0.0
    periodic = 1.0 / dt if dt else None
    frac = summary.get("broadcast_fraction")
    others = [a for a in left if a not in (summary.get("followers") or [])]
    facts = [
        ("settle time of the states (hull distance under 2% of its start)",
         f"{_num(settle.get('x'))} s" if settle.get("x") is not None else "never (within the run)"),
        ("settle time of the observers",
         f"{_num(settle.get('eta'))} s" if settle.get("eta") is not None else "never (within the run)"),
        ("broadcasts per follower per second",
         f"{_num(bps)} against {_num(periodic)} periodic"
         + (f" ({100 * frac:.0f}%)" if isinstance(frac, float) else "")),
        ("minimum distance between two followers", _num(summary.get("min_pairwise_distance"))),
        ("final containment error ‖x − (W⊗I)v‖", _num(summary.get("containment_error_final"))),
        ("graphs used", html.escape(", ".join(summary.get("graphs_used") or [])) +
         f" ({summary.get('topology_switches', 0)} topology "
         f"event{'' if summary.get('topology_switches') == 1 else 's'})"),
        ("agents that left the run",
         ", ".join(f"{html.escape(a)}" + (f" at {d['t_s']:.1f} s" if isinstance(d.get("t_s"), int | float) else "")
                   for a, d in left.items()) or "none"),
    ]
    if others:
        facts.append(("(not followers)", html.escape(", ".join(others))))
    fact_rows = "\n".join(f"<tr><td>{html.escape(k)}</td><td>{val}</td></tr>" for k, val in facts)
    return f"""<section class="verdict {"ok" if ok else "fail"}" id="verdict">
<h1>{"✔" if ok else "✘"} {html.escape(v.get("line") or "No verdict")}</h1>
{f"<ul>{reasons}</ul>" if reasons else ""}
<table class="followers">
<tr><th>follower</th><th>hull distance at the end</th><th>worst over the last third</th>
<th>observer's hull distance at the end</th><th>broadcasts</th><th></th></tr>
{chr(10).join(rows)}
</table>
<table class="facts">
{fact_rows}
</table>
</section>"""


def _cell(value: Any) -> str:
    """A parameter value for people: matrices as rows, lists inline, numbers short."""
    if isinstance(value, list) and value and all(isinstance(r, list) for r in value):
        body = "".join("<tr>" + "".join(f"<td>{_num(c, 6)}</td>" for c in row) + "</tr>"
                       for row in value)
        return f'<table class="matrix">{body}</table>'
    if isinstance(value, list):
        if all(isinstance(v, str) for v in value):
            return html.escape(", ".join(value))
        return "[" + ", ".join(_num(v, 6) for v in value) + "]"
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return _num(value, 6)
    return "–" if value is None else html.escape(str(value))


def _params_html(params: dict[str, Any]) -> str:
    """The scenario as tables: top-level values first, then one table per section
    (a follower, a leader, a graph: one row each)."""
    top = [(k, v) for k, v in params.items() if not isinstance(v, dict)]
    parts = ["<table class=\"params\">" + "".join(
        f"<tr><td>{html.escape(k)}</td><td>{_cell(v)}</td></tr>" for k, v in top) + "</table>"]
    for section, body in params.items():
        if not isinstance(body, dict):
            continue
        nested = {k: v for k, v in body.items() if isinstance(v, dict)}
        flat = [(k, v) for k, v in body.items() if not isinstance(v, dict)]
        rows = "".join(f"<tr><td>{html.escape(k)}</td><td>{_cell(v)}</td></tr>" for k, v in flat)
        if len(nested) > 1 and all(not isinstance(x, dict) for sub in nested.values()
                                   for x in sub.values()):  # followers, leaders: a row each
            keys = list(dict.fromkeys(k for sub in nested.values() for k in sub))
            head = "<tr><th></th>" + "".join(f"<th>{html.escape(k)}</th>" for k in keys) + "</tr>"
            rows += "<tr><td colspan=\"2\"><table class=\"params\">" + head + "".join(
                f"<tr><td>{html.escape(name)}</td>"
                + "".join(f"<td>{_cell(sub.get(k))}</td>" for k in keys) + "</tr>"
                for name, sub in nested.items()) + "</table></td></tr>"
        else:
            for name, sub in nested.items():  # e.g. topology.graphs: a row per graph
                inner = "".join(f"<tr><td>{html.escape(k)}</td><td>{_cell(v)}</td></tr>"
                                for k, v in sub.items())
                rows += (f"<tr><td>{html.escape(name)}</td><td><table class=\"params\">"
                         f"{inner}</table></td></tr>")
        parts.append(f"<h3>{html.escape(section)}</h3><table class=\"params\">{rows}</table>")
    return "\n".join(parts)


_CSS = """
body { font-family: system-ui, sans-serif; margin: 1.5em auto; max-width: 1000px; color: #222; }
table { border-collapse: collapse; font-size: 0.9em; margin: 0.5em 0; }
td, th { border-bottom: 1px solid #ddd; padding: 2px 12px 2px 0; vertical-align: top; text-align: left; }
th { font-weight: 600; }
.verdict { border-left: 10px solid; padding: 0.5em 1em; margin-bottom: 2em; }
.verdict.ok { border-color: #1e8e3e; background: #e6f4ea; }
.verdict.fail { border-color: #c5221f; background: #fce8e6; }
.verdict h1 { font-size: 1.4em; margin: 0.3em 0; }
tr.bad td:first-child { color: #c5221f; font-weight: 600; }
tr.good td:first-child { color: #1e8e3e; font-weight: 600; }
table.matrix td { border: none; padding: 0 8px 0 0; font-family: monospace; }
table.params td:first-child { font-family: monospace; }
img { max-width: 100%; display: block; margin: 0.5em 0 2em; }
figcaption { color: #555; font-size: 0.9em; }
"""


def write_report(session_path: str | os.PathLike[str], out_dir: str | os.PathLike[str],
                 extra_left: Sequence[dict[str, Any]] = ()) -> Path:
    """Write PNGs, the plane's animation and ``report.html`` for one session into
    ``out_dir`` (created if missing); returns the path of ``report.html``. ``extra_left``:
    see :func:`corral.summary.summarize_session`."""
    session = read_session(session_path)
    series = load_series(session)
    summary = json.loads(summary_json(summarize_session(session, series, extra_left)))
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise SessionError(f"{out}: cannot create report directory: {exc}") from None
    figures: list[tuple[str, str, str, Callable[[], Figure]]] = [
        ("states.png", "State trajectories", "the paper's Figures 3–4",
         lambda: _states(series)),
        ("observer_errors.png", "Observer errors", "the paper's Figures 5–6",
         lambda: _observer_errors(series)),
        ("events.png", "Event instants per follower", "the paper's Figure 7",
         lambda: _events(series)),
        ("weights.png", "Coupling weights over time", "the variable coupling law, eq. 10",
         lambda: _weights(session, series)),
        ("hull_distance.png", "Hull distance", "what the verdict is decided on",
         lambda: _hull(series)),
        ("graphs.png", "Graph schedule", "", lambda: _graphs(series)),
    ]
    if len(series.position) >= 2:
        figures.append(("plane.png", "Plane trajectories", "", lambda: _plane(series)))
    sections: list[str] = []
    if len(series.t):
        for name, title, caption, draw in figures:
            _save(draw(), out, name)
            cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
            sections.append(f'<h2>{html.escape(title)}</h2>\n<figure><img src="{name}" '
                            f'alt="{html.escape(title)}">{cap}</figure>')
        if len(series.position) >= 2:
            _animation(series, out / "plane.gif")
            sections.append('<h2>The plane over time</h2>\n<figure><img src="plane.gif" '
                            'alt="Animation of the plane: followers, leaders and their hull">'
                            "<figcaption>followers (dots, with their trails), leaders "
                            "(triangles) and the leaders' convex hull</figcaption></figure>")
    else:
        sections.append("<p><strong>No complete tick was recorded: nothing to plot.</strong></p>")
    first = _verdict_html(summary)
    params = summary.pop("parameters", {})
    summary.pop("verdict", None)
    table = "\n".join(
        f"<tr><td>{html.escape(k)}</td><td>{html.escape(v)}</td></tr>" for k, v in _rows(summary)
    )
    name = summary.get("scenario") or session.meta.swarm
    page = f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(f"Corral run: {name}")}</title>
<style>{_CSS}</style></head><body>
{first}
<p>Scenario <strong>{html.escape(str(name))}</strong>; session <code>{html.escape(str(session.path))}</code>,
clock {html.escape(session.meta.clock)}, {len(series.t)} periods of {session.meta.dt_s:g} s{", <strong>truncated</strong>" if session.truncated else ""}.</p>
{chr(10).join(sections)}
<h2 id="parameters">Parameters</h2>
{_params_html(params)}
<h2>Every summary field</h2>
<details><summary>summary.json, flattened</summary>
<table>
{table}
</table>
</details>
</body></html>
"""
    path = out / "report.html"
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise SessionError(f"{path}: cannot write report: {exc}") from None
    return path

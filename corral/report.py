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
as tables. This module writes the page; :mod:`corral._report_figures` draws the figures.
"""

from __future__ import annotations

import html
import json
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from matplotlib.figure import Figure

from agent.errors import SessionError
from corral import _report_figures as plots
from corral.session import read_session
from corral.summary import load_series, summarize_session, summary_json

__all__ = ["write_report"]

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
        ("minimum distance between two followers", _num(summary.get("min_pairwise_distance"))
         + (f" (3-D, vehicles: {_num(summary['min_pairwise_distance_3d'])})"
            if summary.get("min_pairwise_distance_3d") is not None else "")),
        ("safety filter", "off" if summary.get("d_safe_m") is None else
         f"d_safe {_num(summary.get('d_safe_m'))}; changed u in "
         + ", ".join(f"{html.escape(f)} {100 * v:.0f}%"
                     for f, v in (summary.get("safety_active_fraction") or {}).items()
                     if isinstance(v, float))
         + f" of the periods; braked {summary.get('safety_infeasible') or 0} times"),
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
         lambda: plots.states(series)),
        ("observer_errors.png", "Observer errors", "the paper's Figures 5–6",
         lambda: plots.observer_errors(series)),
        ("events.png", "Event instants per follower", "the paper's Figure 7",
         lambda: plots.events(series)),
        ("weights.png", "Coupling weights over time", "the variable coupling law, eq. 10",
         lambda: plots.weights(session, series)),
        ("hull_distance.png", "Hull distance", "what the verdict is decided on",
         lambda: plots.hull(series)),
        ("graphs.png", "Graph schedule", "", lambda: plots.graphs(series)),
    ]
    if len(series.followers) >= 2:
        d_safe = summary.get("d_safe_m")
        figures.append(("separation.png", "Separation", "the safety filter keeps d_safe "
                        "(dashed; docs/safety.md)" if d_safe else "no safety filter ran",
                        lambda: plots.separation(series, d_safe)))
    if len(series.position) >= 2:
        figures.append(("plane.png", "Plane trajectories", "", lambda: plots.plane(series)))
    sections: list[str] = []
    if len(series.t):
        for name, title, caption, draw in figures:
            plots.save(draw(), out, name)
            cap = f"<figcaption>{html.escape(caption)}</figcaption>" if caption else ""
            sections.append(f'<h2>{html.escape(title)}</h2>\n<figure><img src="{name}" '
                            f'alt="{html.escape(title)}">{cap}</figure>')
        if len(series.position) >= 2:
            plots.animation(series, out / "plane.gif")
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

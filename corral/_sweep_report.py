"""``DIR/report.html`` of a sweep, with its PNGs beside it, from the rows of results.csv.

* heat maps, for each pair of swept keys that take a few values each (2 to 30), of the
  final containment error, of broadcasts per follower per s and of the settle time of x
  (the settle time's mean is over the points that settled): the mean over every
  point of that cell, one panel per combination of the other few-valued keys (when
  there are at most eight such combinations; else the mean is over them too);
* broadcasts per follower per s against containment error for every point, with the
  Pareto front (no other point has both less error and fewer broadcasts) marked and
  listed;
* against each swept key with scalar values, the settle time of x ("never": did not
  settle in the run) and its largest hull distance over the last third (below 0.05:
  the point "stays inside the hull"); the settle times' distribution.

Points with status ``error`` are listed, never plotted. Drawing uses matplotlib's Agg
canvas through :class:`~matplotlib.figure.Figure`, as :mod:`corral.report` does.
"""

from __future__ import annotations

import html
import itertools
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import LogNorm, Normalize
from matplotlib.figure import Figure

from agent.errors import SessionError
from corral._sweep_axes import cell

__all__ = ["pareto_front", "write_sweep_report"]

_DPI = 100
_FEW = 30  # at most this many distinct values: a heat-map axis
_ERR, _BC, _SETTLE = "containment_error_final", "broadcasts_per_follower_per_s", "settle_time_x_s"
_HULL = "hull_distance_x_last_third_max"
_LABEL = {_ERR: "final containment error", _BC: "broadcasts / follower / s",
          _SETTLE: "settle time of x (s)", _HULL: "max hull distance of x, last third"}
#: a point "stays inside the hull": its largest hull distance over the last third is below
INSIDE = 0.05


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else math.nan


def _scalar(v: Any) -> bool:
    return isinstance(v, int | float | str | bool)


def _numeric(vals: Sequence[Any]) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in vals)


def _distinct(rows: Sequence[dict[str, Any]], key: str) -> list[Any]:
    out: list[Any] = []
    for r in rows:
        if r.get(key) not in out:
            out.append(r.get(key))
    return sorted(out) if _numeric(out) else out


def pareto_front(points: Sequence[tuple[float, float]]) -> list[int]:
    """Indices of the points no other point beats in both coordinates (both minimised),
    ordered by the first coordinate."""
    order = sorted(range(len(points)), key=lambda i: (points[i][0], points[i][1]))
    front: list[int] = []
    best = math.inf
    for i in order:
        if points[i][1] < best:
            front.append(i)
            best = points[i][1]
    return front


def _figure(rows: int = 1, cols: int = 1, w: float = 4.6, h: float = 3.6) -> tuple[Figure, list[Axes]]:
    fig = Figure(figsize=(w * cols, h * rows), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(rows, cols, squeeze=False)
    return fig, [ax for row in axes for ax in row]


def _norm(values: np.ndarray) -> Normalize:
    finite = values[np.isfinite(values)]
    pos = finite[finite > 0]
    if len(pos) == len(finite) and len(pos) and pos.max() / pos.min() > 30:
        return LogNorm(pos.min(), pos.max())
    return Normalize(finite.min() if len(finite) else 0, finite.max() if len(finite) else 1)


def _heatmap(rows: list[dict[str, Any]], a: str, b: str, facets: list[str], metric: str) -> Figure:
    xs, ys = _distinct(rows, a), _distinct(rows, b)
    combos = list(itertools.product(*(_distinct(rows, f) for f in facets))) or [()]
    grids, filled = [], []
    for combo in combos:
        sel = [r for r in rows if all(r.get(f) == v for f, v in zip(facets, combo, strict=True))]
        g = np.full((len(ys), len(xs)), np.nan)
        has = np.zeros((len(ys), len(xs)), dtype=bool)
        for i, y in enumerate(ys):
            for j, x in enumerate(xs):
                vals = [_num(r.get(metric)) for r in sel if r.get(a) == x and r.get(b) == y]
                has[i, j] = bool(vals)
                vals = [v for v in vals if math.isfinite(v)]
                g[i, j] = float(np.mean(vals)) if vals else np.nan
        grids.append(g)
        filled.append(has)
    norm = _norm(np.concatenate([g.ravel() for g in grids]))
    cols = min(4, len(combos))
    fig, axes = _figure(math.ceil(len(combos) / cols), cols, w=max(3.6, 0.55 * len(xs) + 2))
    image = None
    missing = "never" if metric == _SETTLE else "n/a"
    for ax, combo, g, has in zip(axes, combos, grids, filled, strict=False):
        ax.set_facecolor("0.85")  # a cell without a value: points there, none settled
        image = ax.imshow(g, origin="lower", aspect="auto", cmap="viridis", norm=norm)
        ax.set_xticks(range(len(xs)), [cell(x) for x in xs], rotation=45 if len(xs) > 6 else 0)
        ax.set_yticks(range(len(ys)), [cell(y) for y in ys])
        ax.set_xlabel(a)
        ax.set_ylabel(b)
        if facets:
            ax.set_title(", ".join(f"{f}={cell(v)}" for f, v in zip(facets, combo, strict=True)),
                         fontsize="small")
        if len(xs) * len(ys) <= 100:
            for i, j in itertools.product(range(len(ys)), range(len(xs))):
                if math.isfinite(g[i, j]):
                    ax.text(j, i, f"{g[i, j]:.3g}", ha="center", va="center", fontsize=7,
                            color="white" if norm(g[i, j]) < 0.5 else "black")
                elif has[i, j]:
                    ax.text(j, i, missing, ha="center", va="center", fontsize=7, color="0.3")
    for ax in axes[len(combos):]:
        ax.set_visible(False)
    if image is not None:
        fig.colorbar(image, ax=axes[: len(combos)], label=_LABEL[metric], shrink=0.9)
    return fig


def _pareto(rows: list[dict[str, Any]], color_key: str | None) -> tuple[Figure, list[int]]:
    """Errors beyond 100 times the smallest (a diverged run) are drawn at the right edge,
    so they do not squash the rest; both axes go logarithmic over wide ranges."""
    pts = [(_num(r.get(_ERR)), _num(r.get(_BC))) for r in rows]
    ok = [i for i, (e, bc) in enumerate(pts) if math.isfinite(e) and math.isfinite(bc)]
    front = [ok[i] for i in pareto_front([pts[i] for i in ok])]
    fig, (ax,) = _figure(w=7.5, h=4.8)
    errs = np.array([pts[i][0] for i in ok])
    positive = errs[errs > 0]
    cut = 100 * float(positive.min()) if len(positive) else math.inf
    shown = {i: min(pts[i][0], 1.2 * cut) for i in ok}
    groups = _distinct([rows[i] for i in ok], color_key) if color_key else [None]
    for n, g in enumerate(groups):
        idx = [i for i in ok if color_key is None or rows[i].get(color_key) == g]
        inside = [i for i in idx if pts[i][0] <= cut]
        beyond = [i for i in idx if pts[i][0] > cut]
        ax.scatter([shown[i] for i in inside], [pts[i][1] for i in inside], s=14, alpha=0.7,
                   color=f"C{n % 10}", label=f"{color_key}={cell(g)}" if color_key else None)
        ax.scatter([shown[i] for i in beyond], [pts[i][1] for i in beyond], s=30, marker=">",
                   color=f"C{n % 10}")
    n_beyond = sum(1 for i in ok if pts[i][0] > cut)
    if n_beyond:
        ax.axvline(cut, color="0.5", linewidth=0.6, linestyle=":")
        ax.text(cut, ax.get_ylim()[1], f" {n_beyond} beyond {cut:.3g} ▶", fontsize="small",
                va="top", ha="left", color="0.3")
    ax.step([shown[i] for i in front], [pts[i][1] for i in front], where="post", color="red",
            linewidth=1.2, label="Pareto front")
    ax.scatter([shown[i] for i in front], [pts[i][1] for i in front], s=50,
               facecolors="none", edgecolors="red")
    xs = np.array([shown[i] for i in ok])
    if len(xs) and xs.min() > 0 and xs.max() / xs.min() > 30:
        ax.set_xscale("log")
    ys = np.array([pts[i][1] for i in ok])
    if len(ys) and ys.min() > 0 and ys.max() / ys.min() > 30:
        ax.set_yscale("log")
    ax.set_xlabel(_LABEL[_ERR])
    ax.set_ylabel(_LABEL[_BC])
    ax.grid(True, alpha=0.3, which="both")
    if color_key or front:
        ax.legend(fontsize="small")
    return fig, front


def _versus(rows: list[dict[str, Any]], key: str) -> Figure:
    """Settle time of x (above) and its largest hull distance over the last third
    (below, log scale, with the line of ``INSIDE``) against ``key``."""
    vals = _distinct(rows, key)
    numeric = _numeric(vals)
    pos = {cell(v): i for i, v in enumerate(vals)}
    x = np.array([_num(r.get(key)) if numeric else pos[cell(r.get(key))] for r in rows],
                 dtype=float)
    xs = np.array([_num(v) if numeric else pos[cell(v)] for v in vals], dtype=float)
    fig, (ax, bx) = _figure(2, 1, w=6.5, h=3.0)
    t = np.array([_num(r.get(_SETTLE)) for r in rows])
    settled = np.isfinite(t)
    top = float(np.nanmax(t)) * 1.1 if settled.any() else 1.0
    ax.scatter(x[settled], t[settled], s=14, alpha=0.6, label="settled")
    if (~settled).any():
        ax.scatter(x[~settled], np.full((~settled).sum(), top), marker="x", color="C3", s=24,
                   label="never settled (drawn at the top)")
        ax.axhline(top, color="C3", linewidth=0.6, linestyle=":")
    h = np.array([_num(r.get(_HULL)) for r in rows])
    floor = 1e-6
    bx.scatter(x, np.maximum(h, floor), s=14, alpha=0.6, color="C2")
    bx.axhline(INSIDE, color="C3", linewidth=0.8, linestyle="--", label=f"{INSIDE}")
    bx.set_yscale("log")
    if len(vals) <= _FEW:
        for axis, ys, ok in ((ax, t, settled), (bx, np.maximum(h, floor), np.isfinite(h))):
            means = [float(np.mean(ys[(x == xv) & ok])) if ((x == xv) & ok).any() else np.nan
                     for xv in xs]
            axis.plot(xs, means, color="0.3", linewidth=1, label="mean")
    for axis in (ax, bx):
        if not numeric:
            axis.set_xticks(range(len(vals)), [cell(v) for v in vals])
        axis.grid(True, alpha=0.3)
        axis.legend(fontsize="small")
    ax.set_ylabel(_LABEL[_SETTLE])
    bx.set_ylabel(_LABEL[_HULL])
    bx.set_xlabel(key)
    return fig


def _histogram(rows: list[dict[str, Any]]) -> Figure:
    t = np.array([_num(r.get(_SETTLE)) for r in rows])
    fig, (ax,) = _figure(w=6.5, h=3.6)
    ax.hist(t[np.isfinite(t)], bins=40, color="C0")
    ax.set_xlabel(_LABEL[_SETTLE])
    ax.set_ylabel("points")
    ax.set_title(f"{int(np.isfinite(t).sum())} of {len(t)} settled", fontsize="small")
    ax.grid(True, alpha=0.3)
    return fig


def _save(fig: Figure, out: Path, name: str, figures: list[tuple[str, str]], title: str) -> None:
    fig.savefig(out / name)
    figures.append((name, title))


def _facts(rows: list[dict[str, Any]], errors: int) -> list[tuple[str, str]]:
    t = np.array([_num(r.get(_SETTLE)) for r in rows])
    inside = [_num(r.get(_HULL)) for r in rows]
    facts = [("points", str(len(rows) + errors)), ("status ok", str(len(rows))),
             ("status error", str(errors))]
    if rows:
        facts.append(("x settled", f"{np.isfinite(t).sum()} ({np.isfinite(t).mean():.1%})"))
        n_in = sum(1 for v in inside if math.isfinite(v) and v < INSIDE)
        facts.append((f"x within {INSIDE} of the hull over the last third",
                      f"{n_in} ({n_in / len(rows):.1%})"))
    if np.isfinite(t).any():
        q = np.percentile(t[np.isfinite(t)], [0, 50, 90, 100])
        facts.append(("settle time of x: min, median, 90 %, max (s)",
                      ", ".join(f"{v:.3g}" for v in q)))
    return facts


def write_sweep_report(out: Path, rows: Sequence[dict[str, Any]], columns: Sequence[str]) -> Path:
    """Write the PNGs and ``report.html`` of a sweep into ``out``; returns the page's path."""
    ok = [r for r in rows if r.get("status") == "ok"]
    bad = [r for r in rows if r.get("status") != "ok"]
    scalar = [c for c in columns if ok and all(_scalar(r.get(c)) for r in ok)]
    few = [c for c in scalar if 2 <= len(_distinct(ok, c)) <= _FEW]
    figures: list[tuple[str, str]] = []
    front: list[int] = []
    if ok:
        for a, b in itertools.combinations(few, 2):
            others = [c for c in few if c not in (a, b)]
            combos = math.prod(len(_distinct(ok, c)) for c in others)
            facets = others if combos <= 8 else []
            for metric, tag in ((_ERR, "error"), (_BC, "broadcasts"), (_SETTLE, "settle")):
                name = f"heatmap-{tag}-{_slug(a)}-{_slug(b)}.png"
                _save(_heatmap(ok, a, b, facets, metric), out, name, figures,
                      f"{_LABEL[metric]}: {a} × {b}")
        color = next((c for c in few if len(_distinct(ok, c)) <= 10), None)
        fig, front = _pareto(ok, color)
        _save(fig, out, "pareto.png", figures, "Broadcasts against containment error")
        for c in scalar:
            if len(_distinct(ok, c)) >= 2:
                _save(_versus(ok, c), out, f"versus-{_slug(c)}.png", figures,
                      f"Settle time and hull distance against {c}")
        _save(_histogram(ok), out, "settle-histogram.png", figures, "Settle times")
    page = _page(out, ok, bad, columns, figures, front)
    path = out / "report.html"
    try:
        path.write_text(page, encoding="utf-8")
    except OSError as exc:
        raise SessionError(f"{path}: cannot write report: {exc}") from None
    return path


def _slug(key: str) -> str:
    return "".join(ch if ch.isalnum() else "_" for ch in key)


def _table(head: Sequence[str], body: Sequence[Sequence[Any]]) -> str:
    th = "".join(f"<th>{html.escape(h)}</th>" for h in head)
    trs = "\n".join("<tr>" + "".join(f"<td>{html.escape(cell(v))}</td>" for v in r) + "</tr>"
                    for r in body)
    return f"<table><tr>{th}</tr>\n{trs}</table>"


def _page(out: Path, ok: list[dict[str, Any]], bad: list[dict[str, Any]], columns: Sequence[str],
          figures: list[tuple[str, str]], front: list[int]) -> str:
    parts = [f"<h1>Corral sweep: {html.escape(str(out))}</h1>",
             _table(("", ""), _facts(ok, len(bad)))]
    if front:
        parts.append("<h2>Pareto front</h2>")
        parts.append(_table(["id", *columns, _ERR, _BC],
                            [[ok[i]["id"], *(ok[i].get(c) for c in columns), ok[i].get(_ERR),
                              ok[i].get(_BC)] for i in front]))
    for name, title in figures:
        parts.append(f'<h2>{html.escape(title)}</h2>\n<img src="{name}" alt="{html.escape(title)}">')
    if bad:
        parts.append("<h2>Failed points</h2>")
        parts.append(_table(["id", *columns, "message"],
                            [[r["id"], *(r.get(c) for c in columns), r.get("message")] for r in bad]))
    css = ("body { font-family: sans-serif; max-width: 1100px; margin: 2em auto; } "
           "table { border-collapse: collapse; margin: 1em 0; } td, th { border: 1px solid #ccc; "
           "padding: 0.2em 0.6em; font-size: 0.9em; } img { max-width: 100%; }")
    body = "\n".join(parts)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8"><title>Corral sweep'
            f"</title>\n<style>{css}</style></head><body>\n{body}\n"
            f'<p>The table of every point: <a href="results.csv">results.csv</a>.</p>\n'
            f"</body></html>\n")

"""The verdict of a run: were the followers contained, and if not, why -- from the data.

Contained means every follower still in the run ends inside the leaders' convex hull
and stays there over the last third of the run, to a tolerance of 1% of the hull's
diameter at the end (the hull distance is exact; the tolerance only absorbs rounding
and the discrete period). The run is *green* when it is contained and no agent left it.

When it is not, the reason is derived from what was recorded, in this order: agents
that left (and why, as ``corral swarm`` recorded it); then for the follower that ends
farthest out, whether its observer is inside the hull (then the plant is what lags:
compared with how often the graphs switch and how long the follower's closed loop
``A_i + B_i K_i1`` takes to settle, from the session's own scenario) or not (the
observers have not converged).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from agent.errors import CorralError

__all__ = ["TOLERANCE_OF_DIAMETER", "Verdict", "verdict"]

#: containment tolerance, as a fraction of the leaders' hull diameter at the end
TOLERANCE_OF_DIAMETER = 0.01
_PAPER_SWITCHING = "docs/paper.md §9"


@dataclass(frozen=True)
class Verdict:
    """``ok``: contained and nobody left; ``line``: the verdict in one sentence (what the
    CLI prints and the report's first heading says); ``reasons``: why not, most
    important first."""

    ok: bool
    contained: bool
    tolerance: float
    line: str
    reasons: tuple[str, ...]

    def to_obj(self) -> dict[str, Any]:
        obj = asdict(self)
        obj["reasons"] = list(self.reasons)
        return obj


def _diameter(points: Any) -> float:
    pts = np.asarray(points, dtype=np.float64)
    pts = pts[np.isfinite(pts).all(axis=1)]
    if len(pts) < 2:
        return 0.0
    diff = pts[:, None, :] - pts[None, :, :]
    return float(np.sqrt((diff * diff).sum(axis=2)).max())


def _settle_s(scenario: dict[str, Any]) -> dict[str, float]:
    """Per follower: about how long its closed loop takes to settle to 2% (4 / margin
    of A + B K1), from the session's scenario; {} if it cannot be rebuilt."""
    from agent.scenario import scenario_from_dict
    from agent.synthesis import synthesise

    def given(obj: Any) -> Any:  # the resolved scenario says null for what was not set
        if isinstance(obj, dict):
            return {k: given(v) for k, v in obj.items() if v is not None}
        return obj

    try:
        gains = synthesise(scenario_from_dict(given(scenario), "<session>"))
    except (CorralError, ValueError, KeyError, TypeError, np.linalg.LinAlgError):
        return {}
    return {f: 4.0 / g.stability_margin for f, g in gains.items() if g.stability_margin > 0}


def _dwell_s(topology: tuple[tuple[float, str], ...]) -> float | None:
    """The typical time between graph switches (median), None without switching."""
    times = [t for t, _g in topology]
    if len(times) < 2:
        return None
    return float(np.median(np.diff(times)))


def verdict(summary: dict[str, Any], series: Any) -> Verdict:
    """The verdict of a run from its summary and :class:`corral.summary.Series`."""
    followers: list[str] = list(summary.get("followers") or [])
    left = {d["agent"]: d for d in summary.get("left") or []}
    departures: list[str] = []
    for d in left.values():
        when = f" at {d['t_s']:.1f} s" if isinstance(d.get("t_s"), int | float) else ""
        departures.append(f"{d['agent']} left the run{when}: {d['reason']}")
    reasons: list[str] = []  # why not contained
    if not summary.get("ticks"):
        reasons = ["no complete period was recorded", *departures]
        return Verdict(False, False, 0.0, "Not contained: " + "; ".join(reasons) + ".",
                       tuple(reasons))
    verts = series.positions("v")[-1]
    tol = max(TOLERANCE_OF_DIAMETER * _diameter(verts), 1e-9)
    hx = summary["hull_distance_x"]
    he = summary["hull_distance_eta"]
    flying = [f for f in followers if f not in left and hx[f]["final"] is not None]

    def out(f: str, which: dict[str, Any] = hx) -> float:
        final, third = which[f]["final"], which[f]["max_last_third"]
        return max(final if final is not None else np.inf, third if third is not None else 0.0)

    bad = sorted((f for f in flying if out(f) > tol), key=lambda f: -(hx[f]["final"] or 0.0))
    contained = bool(flying) and not bad
    if bad:
        settle = _settle_s(summary.get("parameters") or {})
        dwell = _dwell_s(series.topology)
        for f in bad:
            final, third = hx[f]["final"], hx[f]["max_last_third"]
            what = (f"{f} ends {final:.2g} outside the hull" if final > tol else
                    f"{f} ends inside the hull but was up to {third:.2g} outside it over "
                    f"the last third")
            eta = out(f, he)
            if eta > tol:
                why = (f"its observer is {eta:.2g} outside too: the observers have not "
                       f"converged to the leaders' hull")
            elif dwell is not None and f in settle and dwell < settle[f]:
                why = (f"the graphs switch every {dwell:.2g} s, faster than the plants "
                       f"settle (about {settle[f]:.2g} s for {f}) — see {_PAPER_SWITCHING}")
            elif f in settle:
                why = (f"its observer is inside the hull but its state has not caught up "
                       f"(its closed loop settles in about {settle[f]:.2g} s)")
            else:
                why = "its observer is inside the hull but its state has not caught up"
            reasons.append(f"{what}: {why}")
    if not flying:
        reasons.append("no follower was left flying at the end")
    worst = max((out(f) for f in flying), default=0.0)
    n = len(flying)
    inside = (f"{'all ' if n > 1 and not left else ''}{n} {'other ' if left else ''}"
              f"follower{'s' if n != 1 else ''} {'end' if n != 1 else 'ends'} inside the "
              f"leaders' hull (worst over the last third {worst:.2g}, tolerance {tol:.2g})")
    if contained and not left:
        line = f"Contained: {inside}."
    elif contained:
        line = f"Contained, but {'; '.join(departures)}; the {inside}."
    else:
        line = f"Not contained: {'; '.join([reasons[0], *departures])}."
    return Verdict(contained and not left, contained, tol, line,
                   tuple([*reasons[:1], *departures, *reasons[1:]]))

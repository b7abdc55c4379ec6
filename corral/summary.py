"""Run summary, computed from the session file alone.

The same code summarises every kind of run (in-process sim, lockstep, realtime): it
reads the MCAP file, aligns telemetry and leader states by ``tick``, and computes the
containment metrics of :mod:`agent.metrics` and the separation the safety filter kept
(every pair's distance in the plane of ``position``; vehicles' in 3-D from their
``VehicleState``; the periods each follower's filter changed ``u``). A tick counts when every follower's
telemetry and every leader's state for it were recorded; others are counted as
incomplete and left out -- except that a follower which left the run for good (its
liveliness went, or ``corral swarm`` recorded its exit, and others went on) is not
waited for after its last telemetry: its rows are NaN from there, and the metrics are
those of the followers still flying. Times are seconds from the first complete tick.

JSON output never holds NaN: what cannot be computed is ``null``.

One concept, the run's figures from its file, though over 400 lines: aligning the records
into a :class:`Series` (who flew which tick, who left) is the first half of computing them,
and the report and the verdict read the same series.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from agent import metrics
from agent.errors import SessionError
from agent.wire import (
    Beacon,
    ClockTick,
    LeaderState,
    Presence,
    SafetyAction,
    Telemetry,
    TopologyEvent,
    VehicleEvent,
    VehicleState,
)
from corral.session import Session, SessionMeta, read_session

__all__ = [
    "Departure",
    "Series",
    "load_series",
    "pairwise_distances",
    "summarize",
    "summarize_session",
    "summary_json",
    "write_summary",
]

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class Departure:
    """An agent that left the run before its end: ``t_s`` when (s, the run's time: the
    first period it did not run), ``last_tick`` its last recorded period (-1: it never ran,
    it could not start), ``reason`` why (``corral swarm``'s exit record, or that its
    liveliness went)."""

    agent: str
    t_s: float
    last_tick: int
    reason: str


@dataclass(frozen=True, eq=False)
class Series:
    """The time series of a session, one row per complete tick.

    ``t`` (T,) s; ``ticks`` (T,); ``x`` (T, p, nx), ``eta`` (T, p, nv), ``u`` (T, p, nu)
    per follower; ``v`` (T, q, nv) per leader; ``graphs`` (T,) the graph the first
    follower used; ``w`` (T, p, q) the containment target from that tick's recorded
    weights (NaN where the weights leave a follower unreached); ``events`` the beacon
    times (s) per follower; ``topology`` the (time s, graph) switches; ``left`` the
    agents that left before the end.
    """

    meta: SessionMeta
    t0_ns: int
    t: FloatArray
    ticks: NDArray[np.int64]
    x: FloatArray
    eta: FloatArray
    u: FloatArray
    v: FloatArray
    graphs: tuple[str, ...]
    w: FloatArray
    events: dict[str, FloatArray]
    topology: tuple[tuple[float, str], ...]
    deadline_misses: dict[str, int]
    n_incomplete_ticks: int
    left: tuple[Departure, ...] = ()
    #: (T, p) what the safety filter did each period: 1 changed u, 2 braked, 0 let it
    #: through, -1 no telemetry (None: no filter ran)
    safety: NDArray[np.int8] | None = None
    #: per follower, its vehicle's (stamp_ns, north, east, down) while engaged (flying
    #: the controller's commands), as its bridge heard it
    vehicle_ned: dict[str, FloatArray] | None = None

    @property
    def followers(self) -> tuple[str, ...]:
        return self.meta.followers

    @property
    def leaders(self) -> tuple[str, ...]:
        return self.meta.leaders

    @property
    def position(self) -> list[int]:
        return list(self.meta.position)

    def positions(self, which: str) -> FloatArray:
        """Position components (T, agents, d) of ``"x"``, ``"eta"`` or ``"v"``."""
        arr: FloatArray = getattr(self, which)
        if len(arr) == 0:
            return np.zeros((0, arr.shape[1], len(self.position)))
        return arr[:, :, self.position]

    def containment_errors(self, which: str = "x") -> FloatArray:
        """(T,) ``||s - (W ⊗ I) v||`` for ``s`` = ``x`` or ``eta``; on the position
        components where the state and the exosystem differ in size."""
        s: FloatArray = getattr(self, which)
        v = self.v
        if len(s) == 0:
            return np.zeros(0)
        if s.shape[2] != v.shape[2]:
            s, v = s[:, :, self.position], v[:, :, self.position]
        target = np.einsum("tpq,tqn->tpn", self.w, v)
        # followers that left (NaN rows) do not count; a target that is undefined does
        present = np.isfinite(s).all(axis=2, keepdims=True)
        diff = np.where(present, s - target, 0.0)
        return np.asarray(np.sqrt(np.sum(diff * diff, axis=(1, 2))))

    def hull_distances(self, which: str) -> FloatArray:
        """(T, p) distance of each follower's ``x`` or ``eta`` position to the leaders' hull
        (NaN once a follower has left)."""
        pts = self.positions(which)
        verts = self.positions("v")
        t, p, d = pts.shape
        out = np.full((t, p), np.nan)
        if t == 0 or verts.shape[1] == 0 or d == 0:
            return out
        flat, vs = pts.reshape(t * p, d), np.repeat(verts, p, axis=0)
        ok = np.isfinite(flat).all(axis=1)
        rows = np.full(t * p, np.nan)
        if ok.any():
            rows[ok] = metrics.hull_distances(flat[ok], vs[ok])
        return rows.reshape(t, p)


def load_series(session: Session) -> Series:
    """Align a session's records by tick into arrays."""
    meta = session.meta
    fidx = {f: i for i, f in enumerate(meta.followers)}
    lidx = {k: i for i, k in enumerate(meta.leaders)}
    tel: dict[int, dict[int, Telemetry]] = {}
    lead: dict[int, dict[int, LeaderState]] = {}
    beacons: dict[str, list[int]] = {f: [] for f in meta.followers}
    switches: list[tuple[int, str]] = []
    misses: dict[str, int] = dict.fromkeys(meta.followers, 0)
    presence: dict[str, list[Presence]] = {}
    exits: dict[str, VehicleEvent] = {}
    stopped = False  # the clock's stop seen (messages are in the order recorded)
    ned: dict[str, list[tuple[float, ...]]] = {}
    acted: dict[tuple[int, int], bool] = {}  # (tick, follower) -> braked
    for msg in session.messages:
        rec = msg.record
        if isinstance(rec, SafetyAction) and rec.agent_id in fidx:
            acted[rec.tick, fidx[rec.agent_id]] = rec.braked
        if isinstance(rec, VehicleState) and rec.agent_id in fidx and rec.lifecycle == "engaged":
            ned.setdefault(rec.agent_id, []).append((float(rec.stamp_ns), *rec.position_ned_m))
        if isinstance(rec, ClockTick) and rec.phase == "stop":
            stopped = True
        elif isinstance(rec, Presence) and not stopped:  # after the stop, all leave
            presence.setdefault(rec.agent_id, []).append(rec)
        elif isinstance(rec, VehicleEvent) and rec.event == "exit":
            exits.setdefault(rec.agent_id, rec)
        if isinstance(rec, Telemetry) and rec.agent_id in fidx:
            tel.setdefault(rec.tick, {}).setdefault(fidx[rec.agent_id], rec)
            misses[rec.agent_id] = max(misses[rec.agent_id], rec.deadline_misses)
        elif isinstance(rec, LeaderState) and rec.agent_id in lidx:
            lead.setdefault(rec.tick, {}).setdefault(lidx[rec.agent_id], rec)
        elif isinstance(rec, Beacon) and rec.agent_id in beacons:
            beacons[rec.agent_id].append(rec.stamp_ns)
        elif isinstance(rec, TopologyEvent):
            switches.append((rec.stamp_ns, rec.graph))
    p, q = len(meta.followers), len(meta.leaders)
    all_ticks = sorted(set(tel) | set(lead))
    left = _departures(meta, tel, lead, presence, exits)
    gone_after = {fidx[d.agent]: d.last_tick for d in left if d.agent in fidx}

    def complete_at(k: int) -> bool:
        here = tel.get(k, {})
        return len(lead.get(k, {})) == q and all(
            i in here or gone_after.get(i, k) < k for i in range(p)) and bool(here)

    complete = [k for k in all_ticks if complete_at(k)]
    complete = _consistent(complete, tel, lead)
    t_count = len(complete)
    nx, nu, nv = _dims(complete, tel, lead)
    if t_count and meta.position and max(meta.position) >= min(nx, nv):
        raise SessionError(
            f"{session.path}: position indices {list(meta.position)} do not fit states of "
            f"size {nx} (x) and {nv} (eta, v)"
        )
    x = np.full((t_count, p, nx), np.nan)
    eta = np.full((t_count, p, nv), np.nan)
    u = np.full((t_count, p, nu), np.nan)
    v = np.full((t_count, q, nv), np.nan)
    w = np.full((t_count, p, q), np.nan)
    stamps = np.zeros(t_count, dtype=np.int64)
    safety = np.full((t_count, p), -1, dtype=np.int8)
    graphs: list[str] = []
    w_cache: dict[tuple[tuple[str, tuple[tuple[str, float], ...]], ...], FloatArray] = {}
    for row, k in enumerate(complete):
        recs = [tel[k][i] for i in range(p) if i in tel[k]]
        for r in recs:
            i = fidx[r.agent_id]
            x[row, i], eta[row, i], u[row, i] = r.x, r.eta, r.u
            braked = acted.get((k, i))
            safety[row, i] = 0 if braked is None else 2 if braked else 1
        for j in range(q):
            v[row, j] = lead[k][j].v
        stamps[row] = min(r.stamp_ns for r in recs)
        graphs.append(recs[0].graph if recs else "")
        wkey = tuple((r.agent_id, tuple(r.weights.items())) for r in recs)
        if wkey not in w_cache:
            w_cache[wkey] = _target(meta, recs)
        w[row] = w_cache[wkey]
    t0 = int(stamps[0]) if t_count else (min(lead[k][0].stamp_ns for k in lead) if lead else 0)
    return Series(
        meta=meta,
        t0_ns=t0,
        t=(stamps - t0) / 1e9,
        ticks=np.asarray(complete, dtype=np.int64),
        x=x,
        eta=eta,
        u=u,
        v=v,
        graphs=tuple(graphs),
        w=w,
        events={f: (np.asarray(sorted(s), dtype=np.float64) - t0) / 1e9 for f, s in beacons.items()},
        topology=tuple(((s - t0) / 1e9, g) for s, g in sorted(switches)),
        deadline_misses=misses,
        n_incomplete_ticks=len(all_ticks) - t_count,
        left=tuple(Departure(d.agent, (round(d.t_s) - t0) / 1e9, d.last_tick, d.reason)
                   for d in left),
        safety=safety if _filtered(meta.scenario) else None,
        vehicle_ned={a: np.array(rows) for a, rows in ned.items()},
    )


def _departures(meta: SessionMeta, tel: dict[int, dict[int, Telemetry]],
                lead: dict[int, dict[int, LeaderState]], presence: dict[str, list[Presence]],
                exits: dict[str, VehicleEvent]) -> list[Departure]:
    """Agents whose records stop before the others' and whose liveliness went (and did
    not come back) or whose exit was recorded; ``t_s`` here is a stamp in ns (the caller
    makes it seconds of the run)."""
    last: dict[str, int] = {}
    stamp: dict[str, int] = {}  # of its last record
    for k, per in tel.items():
        for i, r in per.items():
            f = meta.followers[i]
            if k > last.get(f, -1):
                last[f], stamp[f] = k, r.stamp_ns
    for k, per_l in lead.items():
        for j, ls in per_l.items():
            ld = meta.leaders[j]
            if k > last.get(ld, -1):
                last[ld], stamp[ld] = k, ls.stamp_ns
    if not last:
        return []
    end = max(last.values())
    first = min(r.stamp_ns for r in tel[min(tel)].values()) if tel else min(stamp.values())
    out = []
    for agent in (*meta.followers, *meta.leaders):
        seen = presence.get(agent, [])
        went = bool(seen) and not seen[-1].alive
        if agent not in last and agent in exits:  # never ran: it could not start
            out.append(Departure(agent, float(first), -1,
                                 f"before the run: {exits[agent].detail}"))
            continue
        if agent not in last or last[agent] >= end or not (went or agent in exits):
            continue
        ex = exits.get(agent)
        # when: the first period it did not run (its process may take longer to go)
        when = stamp[agent] + round(meta.dt_s * 1e9)
        reason = ex.detail if ex is not None else "its liveliness went"
        out.append(Departure(agent, float(when), last[agent], reason))
    return sorted(out, key=lambda d: d.t_s)


def _dims(
    ticks: list[int], tel: dict[int, dict[int, Telemetry]], lead: dict[int, dict[int, LeaderState]]
) -> tuple[int, int, int]:
    if not ticks:
        return 0, 0, 0
    r = tel[ticks[0]][0] if tel[ticks[0]] else None
    nv = len(lead[ticks[0]][0].v) if lead.get(ticks[0]) else (len(r.eta) if r else 0)
    return (len(r.x), len(r.u), nv) if r else (0, 0, nv)


def _consistent(
    ticks: list[int], tel: dict[int, dict[int, Telemetry]], lead: dict[int, dict[int, LeaderState]]
) -> list[int]:
    """Drop ticks whose vectors differ in length from the first complete tick's."""
    if not ticks:
        return ticks
    nx, nu, nv = _dims(ticks, tel, lead)
    return [
        k
        for k in ticks
        if all(len(r.x) == nx and len(r.u) == nu and len(r.eta) == nv for r in tel[k].values())
        and all(len(r.v) == nv for r in lead.get(k, {}).values())
    ]


def _target(meta: SessionMeta, recs: list[Telemetry]) -> FloatArray:
    """W (p, q) from one tick's recorded weights, over the followers recorded (rows of
    followers that left: NaN)."""
    weights = {r.agent_id: dict(r.weights) for r in recs}
    here = [f for f in meta.followers if f in weights]
    out = np.full((len(meta.followers), len(meta.leaders)), np.nan)
    try:
        a, b = metrics.weight_matrices(weights, here, meta.leaders)
        out[[meta.followers.index(f) for f in here]] = metrics.containment_target(a, b)
    except ValueError:  # GraphError included: no containment target this tick
        pass
    return out


def _num(value: float | np.floating[Any] | None) -> float | None:
    if value is None:
        return None
    f = float(value)
    return f if math.isfinite(f) else None


def _hull_block(series: Series, which: str) -> tuple[dict[str, dict[str, float | None]], FloatArray]:
    d = series.hull_distances(which)
    t = len(series.t)
    third = d[(2 * t) // 3 :]

    def last(col: FloatArray) -> float | None:
        finite = col[np.isfinite(col)]
        return _num(finite[-1]) if len(finite) else None

    def peak(col: FloatArray) -> float | None:
        finite = col[np.isfinite(col)]
        return _num(np.max(finite)) if len(finite) else None

    per = {
        f: {"final": last(d[:, i]), "max_last_third": peak(third[:, i])}
        for i, f in enumerate(series.followers)
    }
    # the worst of the followers still there (a tick's all-NaN row stays NaN)
    worst = np.full(t, np.nan)
    if d.shape[1]:
        rows = np.isfinite(d).any(axis=1)
        worst[rows] = np.nanmax(d[rows], axis=1)
    else:
        worst = np.zeros(t)
    return per, worst


def pairwise_distances(series: Series) -> tuple[FloatArray, list[tuple[str, str]]]:
    """(T, pairs) the distance between every two followers in the plane of ``position``
    at each recorded period, with the pairs (NaN once one has left)."""
    pos = series.positions("x")
    ii, jj = np.triu_indices(pos.shape[1], k=1)
    names = [(series.followers[i], series.followers[j]) for i, j in zip(ii, jj, strict=True)]
    if len(pos) == 0:
        return np.zeros((0, len(names))), names
    return _every_pair(pos), names


def _every_pair(pos: FloatArray) -> FloatArray:
    """(T, pairs) the distance between every two of ``pos``'s (T, p, d) points a period."""
    ii, jj = np.triu_indices(pos.shape[1], k=1)
    out: FloatArray = np.linalg.norm(pos[:, ii] - pos[:, jj], axis=2)
    return out


def nearest_pair(series: Series) -> FloatArray:
    """(T,) the distance between the two closest followers at each recorded period, in
    the plane of ``position`` (those still there; NaN with fewer than two): from every
    pair up to 32 followers, beyond from each period's k-d tree (scipy) -- every pair of
    every period is p²/2 distances a period."""
    pos = series.positions("x")
    out = np.full(len(pos), np.nan)
    if pos.ndim < 3 or pos.shape[1] < 2:
        return out
    if pos.shape[1] <= 32:
        dist = _every_pair(pos)
        some = np.isfinite(dist).any(axis=1)
        out[some] = np.nanmin(dist[some], axis=1)
        return out
    for t, row in enumerate(pos):
        at = row[np.isfinite(row).all(axis=1)]
        if len(at) >= 2:
            d, _ = cKDTree(at).query(at, k=2)
            out[t] = float(d[:, 1].min())
    return out


def _min_pairwise(series: Series) -> float | None:
    """The least distance between two followers at any tick (those still there)."""
    near = nearest_pair(series)
    finite = near[np.isfinite(near)]
    return _num(finite.min()) if len(finite) else None


#: two vehicles' states further apart in time than this are not compared
_NED_SKEW_NS = 0.25e9


def _min_pairwise_3d(series: Series) -> float | None:
    """Vehicles: the least 3-D distance between two vehicles, each at its newest state
    when the other's is recorded (within a quarter second)."""
    ned = series.vehicle_ned or {}
    if len(ned) < 2:
        return None
    rows = sorted((float(r[0]), a, r[1:]) for a, arr in ned.items() for r in arr)
    last: dict[str, tuple[float, FloatArray]] = {}
    best = math.inf
    for t, a, p in rows:
        last[a] = (t, p)
        for b, (tb, pb) in last.items():
            if b != a and t - tb <= _NED_SKEW_NS:
                best = min(best, float(np.linalg.norm(p - pb)))
    return best if math.isfinite(best) else None


def _filtered(scenario: dict[str, Any]) -> bool:
    sf = scenario.get("safety") if isinstance(scenario, dict) else None
    return isinstance(sf, dict) and bool(sf.get("enabled"))


def _safety_block(series: Series) -> tuple[dict[str, float | None] | None, int | None]:
    """Per follower, the fraction of its recorded periods in which the safety filter
    changed ``u`` (braking included); and how many periods braked. None: no filter."""
    sf = series.safety
    if sf is None:
        return None, None
    seen = sf >= 0
    frac = {f: (_num((sf[:, i] > 0).sum() / seen[:, i].sum()) if seen[:, i].any() else None)
            for i, f in enumerate(series.followers)}
    return frac, int((sf == 2).sum())


def _d_safe(scenario: dict[str, Any]) -> float | None:
    """The separation the session's safety filter kept (None: none ran)."""
    d = scenario["safety"].get("d_safe_m") if _filtered(scenario) else None
    return float(d) if isinstance(d, int | float) else None


def _scenario_name(scenario: dict[str, Any]) -> str | None:
    for obj in (scenario, scenario.get("scenario")):
        if isinstance(obj, dict) and isinstance(obj.get("name"), str):
            return str(obj["name"])
    return None


def summarize_session(session: Session, series: Series | None = None,
                      extra_left: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """The summary of a read session (``series`` if already loaded). ``extra_left``: more
    departures, as the summary's ``left`` entries, that the launcher knows and the file
    cannot (an agent failing after the recorder stopped); one per agent."""
    s = series if series is not None else load_series(session)
    meta = session.meta
    t_count = len(s.t)
    dt = meta.dt_s
    duration = float(s.t[-1] - s.t[0]) + dt if t_count else 0.0
    err_x = s.containment_errors("x")
    err_eta = s.containment_errors("eta")
    hull_x, worst_x = _hull_block(s, "x")
    hull_eta, worst_eta = _hull_block(s, "eta")
    counts = {f: len(ev) for f, ev in s.events.items()}
    safety_frac, safety_infeasible = _safety_block(s)
    p = len(meta.followers)
    total = sum(counts.values())
    graphs_used: list[str] = []
    for g in (*s.graphs, *(g for _, g in s.topology)):
        if g not in graphs_used:
            graphs_used.append(g)
    summary: dict[str, Any] = {
        "scenario": _scenario_name(meta.scenario),
        "swarm": meta.swarm,
        "clock": meta.clock,
        "dt_s": dt,
        "duration_s": duration,
        "ticks": t_count,
        "ticks_incomplete": s.n_incomplete_ticks,
        "followers": list(meta.followers),
        "leaders": list(meta.leaders),
        "containment_error_final": _num(err_x[-1]) if t_count else None,
        "containment_error_eta_final": _num(err_eta[-1]) if t_count else None,
        "hull_distance_x": hull_x,
        "hull_distance_eta": hull_eta,
        "settle_time_s": {
            "x": metrics.settle_time(s.t, worst_x) if t_count else None,
            "eta": metrics.settle_time(s.t, worst_eta) if t_count else None,
        },
        "iae": _num(metrics.iae(s.t, err_x, dt)) if t_count else None,
        "broadcasts": counts,
        "broadcasts_per_follower_per_s": total / (p * duration) if p and duration > 0 else None,
        "periodic_broadcasts_equivalent": t_count,
        "broadcast_fraction": total / (p * t_count) if p and t_count else None,
        "min_inter_event_s": {f: metrics.min_inter_event(ev) for f, ev in s.events.items()},
        "min_pairwise_distance": _min_pairwise(s),
        "min_pairwise_distance_3d": _min_pairwise_3d(s),
        "d_safe_m": _d_safe(meta.scenario),
        "safety_active_fraction": safety_frac,
        "safety_infeasible": safety_infeasible,
        "graphs_used": graphs_used,
        "topology_switches": len(s.topology),
        "deadline_misses": dict(s.deadline_misses),
        "left": _left(s.left, extra_left),
        "messages_read": session.n_read,
        "messages_undecodable": session.n_undecodable,
        "truncated": session.truncated,
        "problem": session.problem,
        "parameters": meta.scenario,
    }
    from corral.verdict import verdict

    return {"verdict": verdict(summary, s).to_obj(), **summary}


def _left(recorded: tuple[Departure, ...], extra: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    out = [{"agent": d.agent, "t_s": d.t_s, "last_tick": d.last_tick, "reason": d.reason}
           for d in recorded]
    known = {d.agent for d in recorded}
    return out + [dict(e) for e in extra if e.get("agent") not in known]


def summarize(session_path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read the session file and summarise it (see the module docstring)."""
    return summarize_session(read_session(session_path))


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, bool | np.bool_):
        return bool(obj)
    if isinstance(obj, int | np.integer):
        return int(obj)
    if isinstance(obj, float | np.floating):
        return _num(obj)
    return obj


def summary_json(summary: dict[str, Any]) -> str:
    """Pretty JSON with every non-finite number as ``null``."""
    return json.dumps(_jsonable(summary), indent=2, allow_nan=False) + "\n"


def write_summary(session_path: str | os.PathLike[str], out_path: str | os.PathLike[str],
                  extra_left: Sequence[dict[str, Any]] = ()) -> dict[str, Any]:
    """Summarise ``session_path`` into pretty JSON at ``out_path``; returns the summary
    (``extra_left``: see :func:`summarize_session`)."""
    out = Path(out_path)
    summary = summarize_session(read_session(session_path), extra_left=extra_left)
    try:
        out.write_text(summary_json(summary))
    except OSError as exc:
        raise SessionError(f"{out}: cannot write summary: {exc}") from None
    return summary

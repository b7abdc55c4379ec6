"""The cores of a host's followers, vectorised: what one ``corral agent`` host runs.

:class:`FollowerBatch` holds the observers, trigger states and control laws of the ``p``
followers one process hosts, and runs their periods together on arrays of shape
``(p, ...)``, with the same functions, in the same period order and summing the same
terms in the same order as :class:`agent.engine.Engine` and :class:`agent.core.FollowerCore`
(a batch of one is a core; a batch of every follower fed every record is the engine). Each
follower keeps its own row: its observer ``eta``, its own broadcast as its neighbours
hold it, the coupling term it held, its trigger clock and beacon numbers, its range
edges. What the host has heard of each *sender* -- a follower's last beacon, a leader's
state -- is one row of a sender table shared by the hosted followers that hear it,
since they hear the same records (one subscription per key and process); the beacons
of a hosted follower are heard in-process, as it broadcasts them. The safety filter runs
on every follower's newest pose, one table in the scenario's order (the hosted ones'
made here, the others' heard: :meth:`FollowerBatch.hear_pose`).

:class:`HostPlants` steps the hosted followers' plants: linear ones together (the same
exact discretisation as :class:`~agent.plant.LinearBackend`), any other backend one by one.

Not thread-safe: one loop owns a batch (bus callbacks only hand records to that loop).

One module, though over 400 lines: the batch and the plants it steps share their row
order and one period's arrays, and must stay bit for bit what the engine computes.
"""

from __future__ import annotations

from collections.abc import Collection, Mapping, Sequence

import numpy as np
from numpy.typing import NDArray

from agent import trigger as trig
from agent.coupling import edge_weights
from agent.errors import PlantError
from agent.guard import HostGuard, guard_setup
from agent.observer import control_input, coupling_term, discretise_observer, observer_step, predict
from agent.plant import LinearBackend, Plant, check_input
from agent.scenario import Scenario
from agent.synthesis import Gains
from agent.topology import active_graph_name, distances, range_update, stamp_ns
from agent.wire import Beacon, LeaderState, Pose, SafetyAction, Telemetry

__all__ = ["FollowerBatch", "HostPlants"]

Arr = NDArray[np.float64]
Idx = NDArray[np.int64]


class _Edges:
    """The in-edges of the hosted followers in one graph, in declared order: ``src`` rows
    of the sender table, ``dst`` rows of the batch."""

    def __init__(self, src: list[int], dst: list[int]) -> None:
        self.src: Idx = np.array(src, dtype=np.int64)
        self.dst: Idx = np.array(dst, dtype=np.int64)


class FollowerBatch:
    """The followers ``fids`` of a scenario, as one host runs them. ``x`` comes from
    their plants, one row per follower in the order of ``ids``.

    ``start_tick`` > 0: the followers (re)join a run in progress there; their first
    trigger check is then an initial broadcast, like t = 0's. ``epoch_ns`` is added to
    every stamp (realtime: the run's wall-clock epoch); ``wall_speed``: on the wall clock,
    its speed-up (the filter ages the poses heard from elsewhere by the wall clock:
    :class:`~agent.guard.HostGuard`).
    """

    def __init__(self, sc: Scenario, gains: Mapping[str, Gains], fids: Sequence[str],
                 epoch_ns: int = 0, start_tick: int = 0,
                 wall_speed: float | None = None) -> None:
        self.sc, self.epoch_ns, self.start_tick = sc, epoch_ns, start_tick
        self.ids = list(fids)
        self.row = {f: i for i, f in enumerate(self.ids)}
        specs = {f.id: f for f in sc.followers}
        p, n = len(self.ids), sc.n
        self.obs = discretise_observer(sc.S, sc.dt_s)
        self.m = [specs[f].B.shape[1] for f in self.ids]
        m_max = max(self.m, default=1)
        self.K1, self.K2 = np.zeros((p, m_max, n)), np.zeros((p, m_max, n))
        for i, f in enumerate(self.ids):
            self.K1[i, :self.m[i]], self.K2[i, :self.m[i]] = gains[f].K1, gains[f].K2
        self.eta: Arr = np.array([specs[f].eta0 for f in self.ids], dtype=np.float64).reshape(p, n)
        self.hat: Arr = self.eta.copy()  # own last broadcast as neighbours hold it
        self.z_held: Arr = np.zeros_like(self.eta)
        self.tb: Idx = np.full(p, start_tick, dtype=np.int64)
        self.seq: Idx = np.zeros(p, dtype=np.int64)
        self.active = np.ones(p, dtype=bool)  # False: taken out (it raised)
        self.pos = np.array(sc.position, dtype=np.int64)
        self.silence = trig.silence_ticks(sc.trigger, sc.dt_s)
        self.leader_ids = set(sc.leader_ids)
        hosted = set(self.ids)
        #: in-edge senders of each hosted follower per graph, in declared order
        self.in_edges = {g: {f: [e.sender for e in es if e.receiver == f] for f in self.ids}
                         for g, es in sc.topology.graphs.items()}
        # the sender table: every agent some hosted follower may hear, hosted ones first
        order = [a for a in (*sc.follower_ids, *sc.leader_ids)
                 if any(a in per[f] for per in self.in_edges.values() for f in self.ids)]
        order.sort(key=lambda a: a not in hosted)
        self.sender_ids = order
        self.srow = {a: i for i, a in enumerate(order)}
        s, d = len(order), len(self.pos)
        self.SH: Arr = np.zeros((s, n))  # hats (followers: propagated every period)
        self.SP: Arr = np.zeros((s, d))  # positions as last heard
        self.known = np.zeros(s, dtype=bool)
        self.sseq: Idx = np.zeros(s, dtype=np.int64)  # beacon number in use (0: none)
        self.ltick: Idx = np.zeros(s, dtype=np.int64)  # a leader row's period
        self.is_leader = np.array([a in self.leader_ids for a in order], dtype=bool)
        self._fol_rows: Idx = np.flatnonzero(~self.is_leader)
        #: hosted followers that are senders too: (batch row, sender row)
        own = [(self.row[a], self.srow[a]) for a in order if a in hosted]
        self._own_b: Idx = np.array([b for b, _ in own], dtype=np.int64)
        self._own_s: Idx = np.array([r for _, r in own], dtype=np.int64)
        self.edges = {g: self._edge_set(g) for g in sc.topology.graphs}
        self.range_on = np.zeros(len(self.edges[sc.topology.graph].src), dtype=bool)
        self._version = 0  # of which senders are heard and which followers active
        self._inactive = False  # some follower taken out
        self._lticks: dict[int, int] = {}  # known leader rows -> their state's period
        lo = int(self.pos[0]) if len(self.pos) else 0
        contiguous = self.pos.tolist() == list(range(lo, lo + len(self.pos)))
        #: the position columns of x, as a slice where they are consecutive (a view)
        self._pos: slice | Idx = slice(lo, lo + len(self.pos)) if contiguous else self.pos
        self._cache: dict[str, _Used] = {}
        self._last: tuple[int, Arr, Arr, Arr, str, _Used, Arr] | None = None
        self.guard = guard_setup(sc)  # the safety filter's parameters (None: off)
        self._hg = None if self.guard is None else HostGuard(sc, self.guard, self.ids,
                                                             epoch_ns, start_tick, wall_speed)
        self._records: list[Pose | SafetyAction] = []

    def _edge_set(self, g: str) -> _Edges:
        src, dst = [], []
        for e in self.sc.topology.graphs[g]:
            if e.receiver in self.row:
                src.append(self.srow[e.sender])
                dst.append(self.row[e.receiver])
        return _Edges(src, dst)

    # -- what a host asks -----------------------------------------------------------

    def senders_of(self, fid: str) -> set[str]:
        """Every agent follower ``fid`` may hear, in any graph."""
        return {s for per in self.in_edges.values() for s in per[fid]}

    @property
    def senders(self) -> set[str]:
        """Every agent some hosted follower may hear (hosted ones included)."""
        return set(self.sender_ids)

    def heard_seq(self, agent_id: str) -> int:
        """Number of the beacon in use from follower ``agent_id`` (0: none)."""
        r = self.srow.get(agent_id)
        return 0 if r is None or not self.known[r] else int(self.sseq[r])

    def seq_of(self, fid: str) -> int:
        """Number of hosted follower ``fid``'s newest beacon."""
        return int(self.seq[self.row[fid]])

    # -- records heard --------------------------------------------------------------

    def hear(self, b: Beacon, k: int | None = None) -> None:
        """A beacon to use from period ``k`` on (default: the beacon's own period). An
        older one (realtime: it arrived late) is propagated to ``t_k`` by the hold model,
        as if held since it was sent."""
        r = self.srow.get(b.agent_id)
        if r is None:
            return
        hat = np.array(b.eta, dtype=np.float64)[None]
        for _ in range(0 if k is None else k - b.tick):
            hat = predict(hat, self.obs, self.sc.trigger.hold)
        self.SH[r], self.SP[r] = hat[0], b.position
        if not self.known[r]:
            self.known[r] = True
            self._version += 1
        self.sseq[r] = b.seq

    def hear_leader(self, s: LeaderState) -> None:
        """A leader's state (lockstep: of the current period)."""
        r = self.srow.get(s.agent_id)
        if r is None:
            return
        self.SH[r], self.SP[r] = s.v, s.position
        self.ltick[r] = self._lticks[r] = s.tick
        if not self.known[r]:
            self.known[r] = True
            self._version += 1

    def leader_tick(self, agent_id: str) -> int | None:
        """The period of the state in use from leader ``agent_id`` (None: none)."""
        r = self.srow.get(agent_id)
        return None if r is None or not self.known[r] else int(self.ltick[r])

    def forget(self, agent_id: str) -> None:
        """Drop what was heard from an agent that left (its edges are then skipped)."""
        r = self.srow.get(agent_id)
        if r is not None:
            if self.known[r]:
                self.known[r] = False
                self._version += 1
            self.sseq[r] = 0
            self._lticks.pop(r, None)
        if self._hg is not None:
            self._hg.forget(agent_id)

    def drop(self, fid: str) -> None:
        """Take hosted follower ``fid`` out (it raised): no more periods, and the others
        forget it, as they would an agent that left."""
        self.active[self.row[fid]] = False
        self._inactive = True
        self._version += 1
        self.forget(fid)

    # -- a period ---------------------------------------------------------------------

    def trigger(self, k: int, x: Arr, skip: Collection[str] = ()) -> list[Beacon]:
        """Period k, step 2: the beacons of the followers whose trigger fires at ``t_k``
        (x: (p, n), every row's state at ``t_k``; ``skip``: followers not checked, whose
        state could not be read); hosted followers hear them at once."""
        err = _norms(self.hat - self.eta)
        reasons = trig.decide(k - self.start_tick, err, _norms(self.z_held), k - self.tb,
                              self.sc.trigger, self.silence)
        fire = reasons != trig.NONE
        if self._inactive:
            fire &= self.active
        for f in skip:
            fire[self.row[f]] = False
        if not fire.any():
            return []
        self.hat[fire] = self.eta[fire]
        self.tb[fire] = k
        self.seq[fire] += 1
        own = fire[self._own_b]
        if own.any():
            b_rows, s_rows = self._own_b[own], self._own_s[own]
            self.SH[s_rows] = self.eta[b_rows]
            self.SP[s_rows] = x[b_rows][:, self.pos]
            self.sseq[s_rows] = self.seq[b_rows]
            if not self.known[s_rows].all():
                self.known[s_rows] = True
                self._version += 1
        ts = self.epoch_ns + stamp_ns(k, self.sc.dt_s)
        out = []
        for i in np.flatnonzero(fire).tolist():
            out.append(Beacon(self.ids[i], int(self.seq[i]), k, ts, tuple(self.eta[i].tolist()),
                              tuple(x[i, self.pos].tolist()), trig.REASONS[int(reasons[i])]))
        return out

    def _leader_hats(self, k: int) -> Arr:
        """The sender table's hats at ``t_k``: a leader's state older than period k
        (realtime: late) is propagated like a beacon."""
        lag = [r for r, t in self._lticks.items() if t < k]
        if not lag:
            return self.SH
        SH = self.SH.copy()
        for r in lag:
            v = SH[r][None]
            for _ in range(k - int(self.ltick[r])):
                v = predict(v, self.obs, self.sc.trigger.hold)
            SH[r] = v[0]
        return SH

    def update(self, k: int, x: Arr) -> Arr:
        """Period k, steps 3-5: weights, coupling, ``u`` (held over the period) and the
        observers advanced to ``t_{k+1}``; returns ``u`` (p, m_max) (row i's first
        ``m[i]`` entries). :meth:`telemetry` then gives the period's records."""
        sc = self.sc
        x = np.array(x, dtype=np.float64)  # a copy: the record is built later
        own_pos = x[:, self._pos]
        SH = self._leader_hats(k)
        if sc.topology.switching == "range":
            gname = f"{sc.topology.graph}@range"
            es = self.edges[sc.topology.graph]
            known = self.known[es.src]
            spos = np.where(known[:, None], self.SP[es.src], np.inf)
            if len(es.src):
                d_all = distances(own_pos[es.dst], spos)
                self.range_on = range_update(self.range_on, d_all, sc.topology.radius,
                                             sc.topology.hysteresis) & known
            used = self._used(es, np.flatnonzero(self.range_on & self.active[es.dst]))
        else:
            gname = active_graph_name(sc, k)
            cached = self._cache.get(gname)
            if cached is None or cached.version != self._version:
                es = self.edges[gname]
                cached = self._cache[gname] = self._used(
                    es, np.flatnonzero(self.known[es.src] & self.active[es.dst]))
            used = cached
        src, dst = used.src, used.dst
        d = distances(own_pos[dst], self.SP[src])
        w = edge_weights(d, sc.coupling)
        z = coupling_term(SH[src], self.hat[dst], w, dst, len(self.ids))
        u = control_input(self.K1, self.K2, x, self.eta)
        if self._hg is not None:
            u, self._records = self._hg.filter(k, x, u, self.active)
        self._last = (k, x, u, self.eta, gname, used, w)
        hold = sc.trigger.hold  # row by row: bit for bit what each core alone computes
        self.eta = observer_step(self.eta, z, sc.gamma, self.obs, hold, by_row=True)
        self.z_held = predict(z, self.obs, hold, by_row=True)
        self.hat = predict(self.hat, self.obs, hold, by_row=True)
        if hold != "zoh" and len(self._fol_rows):
            self.SH[self._fol_rows] = predict(self.SH[self._fol_rows], self.obs, hold,
                                              by_row=True)
        return u

    def poses(self, k: int, x: Arr, skip: Collection[str] = ()) -> list[Pose]:
        """Period k's poses of the hosted followers (``x`` (p, n): their states at ``t_k``),
        if k is a pose period or the first, to publish (``skip``: followers whose state
        could not be read). Lockstep calls it as period k - 1 ends; otherwise
        :meth:`update` makes them, and :meth:`safety_records` has them."""
        if self._hg is None:
            return []
        live = self.active.copy()
        for f in skip:
            live[self.row[f]] = False
        return self._hg.poses(k, x, live, self.active)

    def hear_pose(self, p: Pose) -> None:
        """A pose of a follower hosted elsewhere (lockstep: of the pose period the next
        periods use; realtime: the newest heard); one older than that held is ignored."""
        i = self.row.get(p.agent_id)
        if self._hg is not None and (i is None or not self.active[i]):
            self._hg.hear(p)

    def safety_records(self) -> list[Pose | SafetyAction]:
        """The safety records of the last :meth:`update`'s period (and its poses, unless
        :meth:`poses` gave them before)."""
        return [r for r in self._records if self.active[self.row[r.agent_id]]]

    def _used(self, es: _Edges, sel: Idx) -> _Used:
        return _Used(self._version, es.src[sel], es.dst[sel], self.sender_ids, len(self.ids))

    def telemetry(self, misses: Sequence[int] | None = None) -> list[Telemetry]:
        """The records of the last :meth:`update`'s period, one per active follower, each
        with the follower's newest beacon number as of now (lockstep calls this after the
        next period's trigger check) and its deadline misses so far."""
        assert self._last is not None, "telemetry() before update()"
        k, x, u, eta, gname, used, w = self._last
        ts = self.epoch_ns + stamp_ns(k, self.sc.dt_s)
        xs, us, es, seqs = x.tolist(), u.tolist(), eta.tolist(), self.seq.tolist()
        ws = w[used.perm].tolist()
        names, lo, hi, m, ids = used.names, used.lo, used.hi, self.m, self.ids
        out = []
        for i in (range(len(ids)) if self.active.all() else np.flatnonzero(self.active).tolist()):
            a, b = lo[i], hi[i]
            out.append(Telemetry(ids[i], k, ts, tuple(xs[i]), tuple(us[i][:m[i]]), tuple(es[i]),
                                 gname, dict(zip(names[a:b], ws[a:b], strict=True)),
                                 misses[i] if misses is not None else 0, seqs[i]))
        return out


def _norms(a: Arr) -> Arr:
    """Row norms, as ``np.linalg.norm(a, axis=1)`` computes them (the same bits) without
    its per-call overhead."""
    out: Arr = np.sqrt(np.add.reduce(a * a, axis=1))
    return out


class _Used:
    """The edges a period uses (their senders heard, their receivers active), in declared
    order, and grouped by receiver for the records: receiver i's are ``perm[lo[i]:hi[i]]``
    (still in declared order), its senders ``names[lo[i]:hi[i]]``. ``version``: of the
    batch's heard table when made (a cache is stale once it changed)."""

    def __init__(self, version: int, src: Idx, dst: Idx, sender_ids: Sequence[str],
                 p: int) -> None:
        self.version, self.src, self.dst = version, src, dst
        self.perm: Idx = np.argsort(dst, kind="stable")
        counts = np.bincount(dst, minlength=p)
        self.hi = np.cumsum(counts).tolist()
        self.lo = [h - c for h, c in zip(self.hi, counts.tolist(), strict=True)]
        self.names = [sender_ids[s] for s in src[self.perm].tolist()]


class HostPlants:
    """The plants of a batch's followers: every :class:`~agent.plant.LinearBackend` is
    stepped with the others at once (``x`` rows in batch order), any other backend one by
    one. A plant that fails (a non-finite state or input, or its backend raises) fails
    only its follower: :meth:`state` and :meth:`apply` return those errors by id."""

    def __init__(self, ids: Sequence[str], plants: Mapping[str, Plant], n: int) -> None:
        self.ids = list(ids)
        self.plants = dict(plants)
        p = len(self.ids)
        self.linear = [i for i, f in enumerate(self.ids) if isinstance(plants[f], LinearBackend)]
        self.other = [i for i in range(p) if i not in set(self.linear)]
        lin = [plants[self.ids[i]] for i in self.linear]
        models = [lp.model for lp in lin if isinstance(lp, LinearBackend)]
        m_max = max((pl.Bd.shape[1] for pl in models), default=1)
        self.Ad = np.zeros((len(models), n, n))
        self.Bd = np.zeros((len(models), n, m_max))
        self.xl: Arr = np.zeros((len(models), n))
        for j, pl in enumerate(models):
            self.Ad[j], self.Bd[j, :, :pl.Bd.shape[1]], self.xl[j] = pl.Ad, pl.Bd, pl.x
        self._lin: Idx = np.array(self.linear, dtype=np.int64)
        self.x: Arr = np.zeros((p, n))
        self.active = np.ones(p, dtype=bool)
        self._simple = not self.other  # every plant linear, every follower active

    def drop(self, fid: str) -> None:
        self.active[self.ids.index(fid)] = False
        self._simple = False

    def state(self) -> tuple[Arr, dict[str, Exception]]:
        """Every follower's state at the current period start (p, n), and the errors."""
        failed: dict[str, Exception] = {}
        if self._simple and np.isfinite(self.xl).all():
            return self.xl, failed
        if len(self._lin):
            self.x[self._lin] = self.xl
            bad = ~np.all(np.isfinite(self.xl), axis=1)
            for j in np.flatnonzero(bad).tolist():
                i = self.linear[j]
                if self.active[i]:
                    failed[self.ids[i]] = PlantError(
                        f"{self.ids[i]}: plant state is not finite: {self.xl[j].tolist()}")
        for i in self.other:
            if self.active[i]:
                try:
                    self.x[i] = self.plants[self.ids[i]].state()
                except Exception as exc:  # only this follower fails (the host goes on)
                    failed[self.ids[i]] = exc
        return self.x, failed

    def apply(self, u: Arr, m: Sequence[int]) -> dict[str, Exception]:
        """Hold each active follower's input (its first ``m[i]`` entries of row i) over
        the period; the errors (a non-finite input is not applied)."""
        failed: dict[str, Exception] = {}
        if self._simple and np.isfinite(u).all():
            self.xl = np.einsum("pij,pj->pi", self.Ad, self.xl) + np.einsum(
                "pij,pj->pi", self.Bd, u[:, :self.Bd.shape[2]])
            return failed
        ok = self.active.copy()
        for i in np.flatnonzero(~np.all(np.isfinite(u), axis=1) & self.active).tolist():
            try:
                check_input(self.ids[i], u[i, :m[i]])
            except Exception as exc:
                failed[self.ids[i]] = exc
                ok[i] = False
        if len(self._lin):
            ul = u[self._lin][:, :self.Bd.shape[2]]
            step = ok[self._lin]
            if step.all():
                self.xl = np.einsum("pij,pj->pi", self.Ad, self.xl) + np.einsum(
                    "pij,pj->pi", self.Bd, ul)
            else:
                nxt = np.einsum("pij,pj->pi", self.Ad, self.xl) + np.einsum(
                    "pij,pj->pi", self.Bd, np.where(step[:, None], ul, 0.0))
                self.xl = np.where(step[:, None], nxt, self.xl)
        for i in self.other:
            if ok[i]:
                try:
                    self.plants[self.ids[i]].apply(u[i, :m[i]])
                except Exception as exc:
                    failed[self.ids[i]] = exc
        return failed


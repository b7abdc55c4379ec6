"""The in-process engine behind ``corral sim``: the whole swarm, vectorised with numpy.

Discrete-time semantics (docs/design.md; the distributed runtime reproduces them):
for each control period k, starting at ``t_k = k dt``,

1. every leader publishes ``v_k(t_k)``;
2. every follower checks its trigger on its own state (:mod:`agent.trigger`) and, if it
   fires, broadcasts a beacon ``(eta_i(t_k), position of x_i(t_k))``;
3. every follower takes the graph in force (:mod:`agent.topology`), computes its
   coupling weights from its own position and its in-neighbours' positions as last
   heard (:mod:`agent.coupling`), builds ``z_i`` from the hats held at ``t_k``
   (including beacons of step 2), applies ``u_i = K1 x_i + K2 eta_i`` held over the
   period, and advances plant and observer exactly to ``t_{k+1}``.

There is no message loss in-process, so what every receiver holds of sender j is what
j broadcast; the arrays ``H`` (hats), ``P`` (positions) are shared by all receivers.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent import trigger as trig
from agent.coupling import edge_weights
from agent.errors import GraphError
from agent.graph import unreached
from agent.guard import filter_swarm, guard_setup, swarm_poses
from agent.observer import (
    control_input,
    coupling_term,
    discretise_observer,
    observer_step,
    predict,
)
from agent.safety import gram_of
from agent.scenario import Edge, Scenario
from agent.synthesis import Gains
from agent.topology import (
    active_graph_name,
    distances,
    range_graph_name,
    range_update,
    stamp_ns,
)
from agent.wire import (
    Beacon,
    LeaderState,
    Pose,
    SafetyAction,
    Telemetry,
    TopologyEvent,
    encode,
    key,
)
from sim_plant.linear import step_batch, zoh_discretise

__all__ = ["Engine", "EngineResult", "Sink"]

Arr = NDArray[np.float64]
#: where records go: (topic, kind, stamp_ns, payload) -- the same call a recorder makes
Sink = Callable[[str, str, int, bytes], None]


@dataclass
class EngineResult:
    """Final state of a run (the recorded session holds the whole history)."""

    ticks: int
    x: Arr  # (p, n) at t = ticks * dt
    eta: Arr  # (p, n)
    v: Arr  # (q, n)
    broadcasts: NDArray[np.int64]  # (p,)
    graphs_used: list[str] = field(default_factory=list)


class _EdgeSet:
    """Edges of one graph as index arrays; senders are followers 0..p-1, leaders p..p+q-1.
    Edges keep their declared order, so sums over in-edges run in that order."""

    def __init__(self, name: str, edges: tuple[Edge, ...], index: dict[str, int]) -> None:
        self.name = name
        self.edges = edges
        self.src = np.array([index[e.sender] for e in edges], dtype=np.int64)
        self.dst = np.array([index[e.receiver] for e in edges], dtype=np.int64)


class Engine:
    """One run of a validated, synthesised scenario. Single-threaded; not re-entrant."""

    def __init__(self, sc: Scenario, gains: dict[str, Gains]) -> None:
        self.sc = sc
        self.p, self.q, self.n = len(sc.followers), len(sc.leaders), sc.n
        ids = list(sc.follower_ids) + list(sc.leader_ids)
        self.ids = ids
        index = {a: i for i, a in enumerate(ids)}
        self.obs = discretise_observer(sc.S, sc.dt_s)
        m_max = max(f.B.shape[1] for f in sc.followers)
        self.m = np.array([f.B.shape[1] for f in sc.followers])
        p, n = self.p, self.n
        self.Ad = np.zeros((p, n, n))
        self.Bd = np.zeros((p, n, m_max))
        self.K1 = np.zeros((p, m_max, n))
        self.K2 = np.zeros((p, m_max, n))
        cache: dict[bytes, tuple[Arr, Arr]] = {}  # many followers share a plant model
        for i, f in enumerate(sc.followers):
            plant_key = f.A.tobytes() + f.B.tobytes() + bytes(f.B.shape)
            if plant_key not in cache:
                cache[plant_key] = zoh_discretise(f.A, f.B, sc.dt_s)
            Ad, Bd = cache[plant_key]
            m = f.B.shape[1]
            self.Ad[i], self.Bd[i, :, :m] = Ad, Bd
            self.K1[i, :m], self.K2[i, :m] = gains[f.id].K1, gains[f.id].K2
        self.edge_sets = {g: _EdgeSet(g, es, index) for g, es in sc.topology.graphs.items()}
        self.pos = np.array(sc.position, dtype=np.int64)
        self.guard = guard_setup(sc)
        self.CA = np.array([f.A[list(sc.position)] for f in sc.followers])  # (p, d, n)
        self.CB = np.zeros((p, len(sc.position), m_max))
        for i, f in enumerate(sc.followers):
            self.CB[i, :, : f.B.shape[1]] = f.B[list(sc.position)]
        #: per follower, periods its safety filter changed u, and braked
        self.safety_active = np.zeros(p, dtype=np.int64)
        self.safety_infeasible = np.zeros(p, dtype=np.int64)

    def run(self, sink: Sink | None = None, progress: Callable[[int], None] | None = None,
            ticks: int | None = None) -> EngineResult:
        sc, p, q = self.sc, self.p, self.q
        K = sc.ticks if ticks is None else ticks
        tr, hold, obs = sc.trigger, sc.trigger.hold, self.obs
        silence = trig.silence_ticks(tr, sc.dt_s)
        x = np.array([f.x0 for f in sc.followers], dtype=np.float64)
        eta = np.array([f.eta0 for f in sc.followers], dtype=np.float64)
        v = np.array([ld.v0 for ld in sc.leaders], dtype=np.float64)
        H = eta.copy()  # hats: last broadcast, propagated by the hold model
        P = x[:, self.pos].copy()  # positions as last broadcast
        Zh = np.zeros_like(eta)  # coupling term of the last period, held
        tb = np.zeros(p, dtype=np.int64)  # tick of the last broadcast
        seq = np.zeros(p, dtype=np.int64)
        broadcasts = np.zeros(p, dtype=np.int64)
        range_mode = sc.topology.switching == "range"
        cand = self.edge_sets[sc.topology.graph]
        on = np.zeros(len(cand.edges), dtype=bool)
        graphs_used: list[str] = []
        last_graph = None
        swarm = sc.swarm
        fids, lids = sc.follower_ids, sc.leader_ids
        pos = self.pos

        def decide(k: int, x: Arr, eta: Arr) -> tuple[NDArray[np.bool_], NDArray[np.int8]]:
            """Step 2 of period k: whose trigger fires; their hats, positions and numbers
            are updated in place (the arrays are the run's)."""
            err = np.linalg.norm(H - eta, axis=1)
            reasons = trig.decide(k, err, np.linalg.norm(Zh, axis=1), k - tb, tr, silence)
            fire = reasons != trig.NONE
            if fire.any():
                H[fire] = eta[fire]
                P[fire] = x[fire][:, pos]
                tb[fire] = k
                seq[fire] += 1
                broadcasts[fire] += 1
            return fire, reasons

        fire, reasons = decide(0, x, eta) if K > 0 else (np.zeros(p, dtype=bool), None)
        guard = self.guard
        npos = len(sc.position)
        pose_tick = np.zeros(p, dtype=np.int64)
        pose_pos, pose_vel = np.zeros((p, npos)), np.zeros((p, npos))
        pose_drift = np.zeros((p, npos))
        gram = gram_of(self.Bd[:, self.pos, :])
        u_held = np.zeros((p, self.K1.shape[1]))
        for k in range(K):
            ts = stamp_ns(k, sc.dt_s)
            # 1. leaders
            if sink is not None:
                for j in range(q):
                    rec = LeaderState(lids[j], k + 1, k, ts, tuple(v[j].tolist()),
                                      tuple(v[j, pos].tolist()))
                    sink(key(swarm, "leader", lids[j]), "leader", ts, encode(rec))
            # 2. beacons (the trigger of period k was checked at the end of period k - 1,
            # on the state at t_k, as a distributed follower does before its telemetry)
            if sink is not None and reasons is not None:
                for i in np.flatnonzero(fire):
                    rec_b = Beacon(fids[i], int(seq[i]), k, ts, tuple(H[i].tolist()),
                                   tuple(P[i].tolist()), trig.REASONS[int(reasons[i])])
                    sink(key(swarm, "beacon", fids[i]), "beacon", ts, encode(rec_b))
            # 3. graph, weights, coupling term
            own_pos = x[:, pos]
            send_pos = np.concatenate([P, v[:, pos]])
            if range_mode:
                es = cand
                d = distances(own_pos[es.dst], send_pos[es.src])
                on = range_update(on, d, sc.topology.radius, sc.topology.hysteresis)
                if k == 0:
                    self._check_range_start(es, on)
                gname = range_graph_name(sc)
                sel = np.flatnonzero(on)
                src, dst, d = es.src[sel], es.dst[sel], d[sel]
            else:
                gname = active_graph_name(sc, k)
                es = self.edge_sets[gname]
                src, dst = es.src, es.dst
                d = distances(own_pos[dst], send_pos[src])
            if gname != last_graph:
                graphs_used.append(gname)
                last_graph = gname
                if sink is not None:
                    sink(key(swarm, "topology"), "topology", ts,
                         encode(TopologyEvent(k, ts, gname)))
            w = edge_weights(d, sc.coupling)
            hats = np.concatenate([H, v])
            Z = coupling_term(hats[src], H[dst], w, dst, p)
            # 4. control, the safety filter on the poses of the newest pose period, and
            # the exact advance
            u = control_input(self.K1, self.K2, x, eta)
            record = sink is not None and k % sc.record_every == 0
            x_k, eta_k = x, eta
            if guard is not None:
                if k % guard.every == 0:
                    pose_tick[:] = k
                    pose_pos = x[:, self.pos].copy()
                    pose_vel = (np.einsum("pdn,pn->pd", self.CA, x)
                                + np.einsum("pdm,pm->pd", self.CB, u_held))
                    pose_drift = np.einsum("pij,pj->pi", self.Ad, x)[:, self.pos] - pose_pos
                    if sink is not None:
                        self._poses(sink, k, ts, pose_pos, pose_vel, gram, pose_drift)
                poses = swarm_poses(guard, k, pose_tick, pose_pos, pose_vel, gram, pose_drift,
                                    sc.dt_s)
                u_nom = u
                u, active, infeasible = filter_swarm(guard, x, u, self.Ad, self.Bd, self.pos,
                                                     poses)
                self.safety_active += active
                self.safety_infeasible += infeasible
                u_held = u
                if sink is not None:
                    for f in np.flatnonzero(active).tolist():
                        rec_s = SafetyAction(fids[f], k, ts, tuple(u_nom[f, : self.m[f]].tolist()),
                                             bool(infeasible[f]))
                        sink(key(swarm, "safety", fids[f]), "safety", ts, encode(rec_s))
            x = step_batch(self.Ad, self.Bd, x, u)
            eta = observer_step(eta, Z, sc.gamma, obs, hold)
            Zh = predict(Z, obs, hold)
            H = predict(H, obs, hold)
            v = v @ obs.Phi.T
            if k + 1 < K:  # the next period's trigger, before this period's telemetry
                fire, reasons = decide(k + 1, x, eta)
            if record:
                assert sink is not None
                self._telemetry(sink, k, ts, x_k, u, eta_k, gname, src, dst, w, seq)
            if progress is not None:
                progress(k)
        return EngineResult(K, x, eta, v, broadcasts, graphs_used)

    def _poses(self, sink: Sink, k: int, ts: int, pos: Arr, vel: Arr, gram: Arr,
               drift: Arr) -> None:
        swarm, fids = self.sc.swarm, self.sc.follower_ids
        for i in range(self.p):
            rec = Pose(fids[i], k, ts, tuple(pos[i].tolist()), tuple(vel[i].tolist()),
                       tuple(gram[i].ravel().tolist()), tuple(drift[i].tolist()))
            sink(key(swarm, "pose", fids[i]), "pose", ts, encode(rec))

    def _telemetry(self, sink: Sink, k: int, ts: int, x: Arr, u: Arr, eta: Arr, gname: str,
                   src: NDArray[np.int64], dst: NDArray[np.int64], w: Arr,
                   seq: NDArray[np.int64]) -> None:
        per: list[dict[str, float]] = [{} for _ in range(self.p)]
        for s, r, wi in zip(src.tolist(), dst.tolist(), w.tolist(), strict=True):
            per[r][self.ids[s]] = wi
        swarm, fids = self.sc.swarm, self.sc.follower_ids
        for i in range(self.p):
            rec = Telemetry(fids[i], k, ts, tuple(x[i].tolist()),
                            tuple(u[i, : self.m[i]].tolist()), tuple(eta[i].tolist()),
                            gname, per[i], 0, int(seq[i]))
            sink(key(swarm, "telemetry", fids[i]), "telemetry", ts, encode(rec))

    def _check_range_start(self, es: _EdgeSet, on: NDArray[np.bool_]) -> None:
        edges = [e for e, flag in zip(es.edges, on.tolist(), strict=True) if flag]
        missing = unreached(edges, self.sc.follower_ids, self.sc.leader_ids)
        if missing:
            raise GraphError(f"graph {es.name} (range {self.sc.topology.radius:g}): follower "
                             f"{missing[0]} has no directed path from any leader at the start")

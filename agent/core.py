"""One agent's controller, without any I/O: what a ``corral agent`` process runs.

:class:`FollowerCore` holds one follower's observer, trigger state and what it has heard;
:class:`LeaderCore` one leader's exosystem. They follow the same period order as the
in-process engine (docs/design.md) and call the same functions on arrays of batch size
one, so a swarm of cores fed every message reproduces :class:`agent.engine.Engine`.

Not thread-safe: one loop owns a core (bus callbacks only hand records to that loop).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from agent import trigger as trig
from agent.coupling import edge_weights
from agent.guard import Guard, guard_setup
from agent.observer import control_input, coupling_term, discretise_observer, observer_step, predict
from agent.scenario import Scenario
from agent.synthesis import Gains
from agent.topology import (
    active_graph_name,
    distances,
    range_graph_name,
    range_update,
    stamp_ns,
)
from agent.wire import Beacon, LeaderState, Pose, SafetyAction, Telemetry

__all__ = ["FollowerCore", "LeaderCore"]

Arr = NDArray[np.float64]


@dataclass
class _Heard:
    hat: Arr  # (1, n), propagated by the hold model every period
    pos: Arr  # (d,)
    seq: int


class LeaderCore:
    """A leader: ``v' = S v``, published at every period start."""

    def __init__(self, sc: Scenario, lid: str, epoch_ns: int = 0, start_tick: int = 0) -> None:
        """``start_tick`` > 0: a leader restarted mid-run, at v(t_start) = Phi^start v0."""
        self.sc, self.id, self.epoch_ns = sc, lid, epoch_ns
        spec = next(ld for ld in sc.leaders if ld.id == lid)
        self.obs = discretise_observer(sc.S, sc.dt_s)
        self.v: Arr = np.array(spec.v0, dtype=np.float64)[None]
        for _ in range(start_tick):
            self.advance()
        self.pos = np.array(sc.position, dtype=np.int64)

    def state(self, k: int) -> LeaderState:
        """The record for period k (call once per period, then :meth:`advance`)."""
        return LeaderState(self.id, k + 1, k, self.epoch_ns + stamp_ns(k, self.sc.dt_s),
                           tuple(self.v[0].tolist()), tuple(self.v[0, self.pos].tolist()))

    def advance(self) -> None:
        self.v = self.v @ self.obs.Phi.T


class FollowerCore:
    """A follower's observer, trigger and control law. ``x`` comes from its plant."""

    def __init__(self, sc: Scenario, gains: Gains, fid: str, epoch_ns: int = 0,
                 start_tick: int = 0) -> None:
        """``start_tick`` > 0: the follower (re)joins a run already in progress; its
        first trigger check is then an initial broadcast, like t = 0's."""
        self.sc, self.id, self.epoch_ns, self.start_tick = sc, fid, epoch_ns, start_tick
        spec = next(f for f in sc.followers if f.id == fid)
        self.obs = discretise_observer(sc.S, sc.dt_s)
        self.K1, self.K2 = np.array(gains.K1)[None], np.array(gains.K2)[None]
        self.eta: Arr = np.array(spec.eta0, dtype=np.float64)[None]
        self.hat: Arr = self.eta.copy()  # own last broadcast as neighbours hold it
        self.z_held: Arr = np.zeros_like(self.eta)
        self.tb = start_tick
        self.seq = 0
        self.pos = np.array(sc.position, dtype=np.int64)
        self.silence = trig.silence_ticks(sc.trigger, sc.dt_s)
        #: in-edge senders per graph, in declared order
        self.in_edges = {g: [e.sender for e in es if e.receiver == fid]
                         for g, es in sc.topology.graphs.items()}
        self.range_on = np.zeros(len(self.in_edges[sc.topology.graph]), dtype=bool)
        self.heard: dict[str, _Heard] = {}
        self.leaders: dict[str, LeaderState] = {}
        self.leader_ids = set(sc.leader_ids)
        setup = guard_setup(sc)
        #: the safety filter on u (None: ``safety.enabled`` false)
        self.guard = None if setup is None else Guard(sc, setup, fid, epoch_ns)
        #: what the filter did in the last :meth:`update`, to publish (None: nothing)
        self.safety: SafetyAction | None = None

    @property
    def senders(self) -> set[str]:
        """Every agent this follower may hear, in any graph."""
        return {s for senders in self.in_edges.values() for s in senders}

    def trigger(self, k: int, x: Arr) -> Beacon | None:
        """Period k, step 2: the beacon to broadcast at ``t_k``, if the trigger fires."""
        err = np.linalg.norm(self.hat - self.eta, axis=1)
        reason = trig.decide(k - self.start_tick, err, np.linalg.norm(self.z_held, axis=1),
                             np.array([k - self.tb]), self.sc.trigger, self.silence)[0]
        if reason == trig.NONE:
            return None
        self.hat = self.eta.copy()
        self.tb = k
        self.seq += 1
        b = Beacon(self.id, self.seq, k, self.epoch_ns + stamp_ns(k, self.sc.dt_s),
                   tuple(self.eta[0].tolist()),
                   tuple(np.asarray(x, dtype=np.float64)[self.pos].tolist()),
                   trig.REASONS[int(reason)])
        return b

    def pose(self, k: int, x: Arr) -> Pose | None:
        """Period k: the pose to publish at ``t_k`` (at ``safety.rate_hz``), before
        :meth:`update` of the same period."""
        return None if self.guard is None else self.guard.pose(k, x)

    def hear_pose(self, p: Pose) -> None:
        """Another follower's pose, for the safety filter (the newest is kept)."""
        if self.guard is not None:
            self.guard.hear(p)

    def hear(self, b: Beacon, k: int | None = None) -> None:
        """A beacon to use from period ``k`` on (default: the beacon's own period). An
        older beacon (realtime: it arrived late) is propagated to ``t_k`` by the hold
        model, as if it had been held since it was sent."""
        hat = np.array(b.eta)[None]
        for _ in range(0 if k is None else k - b.tick):
            hat = predict(hat, self.obs, self.sc.trigger.hold)
        self.heard[b.agent_id] = _Heard(hat, np.array(b.position), b.seq)

    def heard_seq(self, agent_id: str) -> int:
        """Sequence number of the beacon in use from ``agent_id`` (0: none)."""
        h = self.heard.get(agent_id)
        return 0 if h is None else h.seq

    def hear_leader(self, s: LeaderState) -> None:
        """A leader's state for the current period."""
        self.leaders[s.agent_id] = s

    def forget(self, agent_id: str) -> None:
        """Drop what was heard from an agent that left (its edges are then skipped)."""
        self.heard.pop(agent_id, None)
        self.leaders.pop(agent_id, None)
        if self.guard is not None:
            self.guard.forget(agent_id)

    def _sender_state(self, s: str, k: int) -> tuple[Arr, Arr] | None:
        if s in self.leader_ids:
            ls = self.leaders.get(s)
            if ls is None:
                return None
            v = np.array(ls.v)[None]
            for _ in range(k - ls.tick):  # realtime: a late state, held like a beacon
                v = predict(v, self.obs, self.sc.trigger.hold)
            return v[0], np.array(ls.position)
        h = self.heard.get(s)
        return None if h is None else (h.hat[0], h.pos)

    def update(self, k: int, x: Arr, deadline_misses: int = 0) -> tuple[Arr, Telemetry]:
        """Period k, steps 3-5: weights, coupling, ``u`` (held over the period) through the
        safety filter (on the poses heard), and the observer advanced to ``t_{k+1}``.
        Returns ``u`` (m,) and the telemetry record (its ``seq``: the newest beacon now,
        after period k's trigger check); :attr:`safety` what the filter did."""
        sc = self.sc
        x = np.asarray(x, dtype=np.float64)
        own_pos = x[None][:, self.pos]
        if sc.topology.switching == "range":
            gname = range_graph_name(sc)
            cands = self.in_edges[sc.topology.graph]
            states = [self._sender_state(s, k) for s in cands]
            known = np.array([st is not None for st in states])
            spos = np.array([st[1] if st is not None else own_pos[0] + np.inf for st in states])
            if len(cands):
                d_all = distances(own_pos[np.zeros(len(cands), dtype=np.int64)], spos)
                self.range_on = range_update(self.range_on, d_all, sc.topology.radius,
                                             sc.topology.hysteresis) & known
            use = [i for i in range(len(cands)) if self.range_on[i]]
        else:
            gname = active_graph_name(sc, k)
            cands = self.in_edges[gname]
            states = [self._sender_state(s, k) for s in cands]
            use = [i for i, st in enumerate(states) if st is not None]
        senders = [cands[i] for i in use]
        hats = np.array([states[i][0] for i in use]).reshape(len(use), sc.n)  # type: ignore[index]
        spos = np.array([states[i][1] for i in use]).reshape(len(use), len(self.pos))  # type: ignore[index]
        zeros = np.zeros(len(use), dtype=np.int64)
        d = distances(own_pos[zeros], spos)
        w = edge_weights(d, sc.coupling)
        z = coupling_term(hats, self.hat[zeros], w, zeros, 1)
        u = control_input(self.K1, self.K2, x[None], self.eta)
        self.safety = None
        if self.guard is not None:  # the poses of this period's pose period
            safe, self.safety = self.guard.filter(k, x, u[0])
            u = safe[None]
        tele = Telemetry(self.id, k, self.epoch_ns + stamp_ns(k, sc.dt_s), tuple(x.tolist()),
                         tuple(u[0].tolist()), tuple(self.eta[0].tolist()), gname,
                         dict(zip(senders, w.tolist(), strict=True)), deadline_misses,
                         self.seq)
        self.eta = observer_step(self.eta, z, sc.gamma, self.obs, sc.trigger.hold)
        self.z_held = predict(z, self.obs, sc.trigger.hold)
        self.hat = predict(self.hat, self.obs, sc.trigger.hold)
        for h in self.heard.values():
            h.hat = predict(h.hat, self.obs, sc.trigger.hold)
        return u[0], tele

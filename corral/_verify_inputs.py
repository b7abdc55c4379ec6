"""What a follower had in each period of a recorded session, for ``corral replay --verify``.

:class:`Inputs` gives, for one follower and period, the input hypotheses to re-run its
controller on (the beacons to hear, the leader states, the senders to forget): one for a
``sim`` or ``lockstep`` session (what the engine says it used, or in lockstep the beacon
each sender's telemetry of the period before named -- before agent hosts, the clock's
``update``),
and for a ``realtime`` session the arrival patterns that the recorded weights allow,
ranked by how close their coupling term comes to the one the next recorded ``eta``
implies (:mod:`corral.verify`'s docstring says why). :class:`RecordIndex` holds the
session's records by agent and tick.
"""

from __future__ import annotations

import bisect
import itertools
import math
from collections.abc import Iterator
from typing import Final, TypeVar

import numpy as np
from numpy.typing import NDArray

from agent.core import FollowerCore
from agent.coupling import edge_weights
from agent.observer import predict
from agent.scenario import Scenario
from agent.topology import active_graph_name, distances
from agent.wire import Beacon, ClockTick, LeaderState, Pose, Telemetry
from corral.session import Session

Arr = NDArray[np.float64]
_T = TypeVar("_T")
#: largest difference still counted as equal (the records hold exact doubles)
TOLERANCE: Final = 1e-9
_MAX_HYPOTHESES: Final = 256  # combinations run in full per period, when not solved for
_MAX_OPTIONS: Final = 512  # candidate beacons or leader states per sender and period


class Missing(Exception):
    """An input the recording should hold is not there (a cut-off file)."""


class RecordIndex:
    """The session's records by agent and tick."""

    def __init__(self, session: Session) -> None:
        self.tele: dict[str, dict[int, Telemetry]] = {}
        self.beacon_at: dict[str, dict[int, Beacon]] = {}
        self.beacon_seq: dict[str, dict[int, Beacon]] = {}
        self.leader_at: dict[str, dict[int, LeaderState]] = {}
        self.updates: dict[int, dict[str, int]] = {}
        self.poses: dict[str, dict[int, Pose]] = {}  # agent -> tick -> its pose
        for msg in session.messages:
            r = msg.record
            if isinstance(r, Pose):
                self.poses.setdefault(r.agent_id, {}).setdefault(r.tick, r)
            elif isinstance(r, Telemetry):
                self.tele.setdefault(r.agent_id, {}).setdefault(r.tick, r)
            elif isinstance(r, Beacon):
                self.beacon_at.setdefault(r.agent_id, {}).setdefault(r.tick, r)
                self.beacon_seq.setdefault(r.agent_id, {}).setdefault(r.seq, r)
            elif isinstance(r, LeaderState):
                self.leader_at.setdefault(r.agent_id, {}).setdefault(r.tick, r)
            elif isinstance(r, ClockTick) and r.phase == "update":
                self.updates.setdefault(r.tick, dict(r.seqs))
        #: each sender's beacons by seq, and their ticks (non-decreasing with seq)
        self.beacons_sorted = {a: [per[s] for s in sorted(per)] for a, per in self.beacon_seq.items()}
        self.beacon_ticks = {a: [b.tick for b in bs] for a, bs in self.beacons_sorted.items()}

    def beacons_upto(self, sender: str, k: int, after_seq: int) -> list[Beacon]:
        """``sender``'s beacons stamped at or before period k with a seq above
        ``after_seq``, newest first."""
        bs = self.beacons_sorted.get(sender, [])
        i = bisect.bisect_right(self.beacon_ticks.get(sender, []), k)
        out: list[Beacon] = []
        while i > 0 and bs[i - 1].seq > after_seq and len(out) < _MAX_OPTIONS:
            out.append(bs[i - 1])
            i -= 1
        return out


# One input hypothesis for a period: what to hear (beacons, leader states), whom to forget.
Hypothesis = tuple[tuple[Beacon, ...], tuple[LeaderState, ...], tuple[str, ...]]


def by_rank(options: list[list[_T]]) -> Iterator[tuple[_T, ...]]:
    """The combinations of one option per list, by increasing sum of the options'
    positions in their lists (the first options together first)."""
    if not options:
        yield ()
        return
    top = sum(len(o) - 1 for o in options)

    def within(i: int, left: int) -> Iterator[tuple[_T, ...]]:
        if i == len(options) - 1:
            if left < len(options[i]):
                yield (options[i][left],)
            return
        for j in range(min(left, len(options[i]) - 1) + 1):
            for rest in within(i + 1, left - j):
                yield (options[i][j], *rest)

    for total in range(top + 1):
        yield from within(0, total)


class Inputs:
    """The input hypotheses of follower ``fid`` in each period, best first."""

    def __init__(self, fid: str, sc: Scenario, idx: RecordIndex, clock: str) -> None:
        self.fid, self.sc, self.idx, self.clock = fid, sc, idx, clock
        self.leader_ids = set(sc.leader_ids)

    def _active(self, core: FollowerCore, k: int) -> list[str]:
        sc = self.sc
        graph = sc.topology.graph if sc.topology.switching == "range" else active_graph_name(sc, k)
        return core.in_edges[graph]

    def hypotheses(self, core: FollowerCore, k: int, x: Arr,
                   rec: Telemetry | None) -> list[Hypothesis]:
        idx, senders = self.idx, core.senders
        if self.clock == "lockstep" and k in idx.updates:
            seqs = idx.updates[k]
            gone = tuple(s for s in sorted(senders) if s not in seqs)
            beacons = []
            for s, q in seqs.items():
                if s in senders and s not in self.leader_ids and q > 0 and core.heard_seq(s) != q:
                    b = idx.beacon_seq.get(s, {}).get(q)
                    if b is None:
                        raise Missing(f"beacon #{q} of {s} (named for period {k}) is not "
                                       f"in the recording")
                    beacons.append(b)
            leaders = []
            for s in sorted(seqs):
                if s in self.leader_ids and s in senders:
                    ls = idx.leader_at.get(s, {}).get(k)
                    if ls is None:
                        raise Missing(f"the state of leader {s} for period {k} is not in "
                                       f"the recording")
                    leaders.append(ls)
            return [(tuple(beacons), tuple(leaders), gone)]
        if self.clock == "lockstep" and not idx.updates:
            return [self._named(core, k)]
        if self.clock != "realtime":  # sim, or a lockstep period whose update was lost
            beacons = []
            for s in sorted(senders - self.leader_ids):
                newest = idx.beacons_upto(s, k, core.heard_seq(s))[:1]
                beacons += newest
            leaders = []
            for s in sorted(senders & self.leader_ids):
                ls = idx.leader_at.get(s, {}).get(k)
                if ls is None:
                    raise Missing(f"the state of leader {s} for period {k} is not in "
                                   f"the recording")
                leaders.append(ls)
            return [(tuple(beacons), tuple(leaders), ())]
        options: list[list[Beacon | LeaderState | None]] = []
        for s in self._active(core, k):
            opts: list[Beacon | LeaderState | None]
            if s in self.leader_ids:
                cur = core.leaders.get(s)
                c = cur.tick if cur is not None else -1
                per = idx.leader_at.get(s, {})
                # a late loop may keep a state for several periods (the runtime takes the
                # newest that arrived, and skips it if that one is stamped after k)
                opts = [per[t] for t in range(k, max(c, k - _MAX_OPTIONS), -1) if t in per]
            else:
                opts = list(idx.beacons_upto(s, k, core.heard_seq(s)))
            # the freshest first, then keeping what is in use (a lagging loop), then older
            opts.insert(min(1, len(opts)), None)
            options.append(self._consistent(core, s, opts, x, rec))
        combos = self._solve(core, k, x, options, self.idx.tele.get(self.fid, {}).get(k + 1))
        if combos is None:
            combos = list(itertools.islice(by_rank(options), _MAX_HYPOTHESES))
        return [(tuple(c for c in combo if isinstance(c, Beacon)),
                 tuple(c for c in combo if isinstance(c, LeaderState)), ())
                for combo in combos]

    def _named(self, core: FollowerCore, k: int) -> Hypothesis:
        """Lockstep (agent hosts, no clock updates): the beacons the senders' telemetry of
        period k - 1 named, and the leaders' states of period k; a sender with no
        telemetry of k - 1 had left."""
        idx, senders = self.idx, core.senders
        beacons, gone = [], []
        for s in sorted(senders - self.leader_ids):
            if k == 0:
                q = 1
            else:
                prev = idx.tele.get(s, {}).get(k - 1)
                if prev is None:
                    gone.append(s)
                    continue
                q = prev.seq
            if q > 0 and core.heard_seq(s) != q:
                b = idx.beacon_seq.get(s, {}).get(q)
                if b is None:
                    raise Missing(f"beacon #{q} of {s} (named for period {k}) is not in the "
                                  f"recording")
                beacons.append(b)
        leaders = []
        for s in sorted(senders & self.leader_ids):
            ls = idx.leader_at.get(s, {}).get(k)
            if ls is None:
                raise Missing(f"the state of leader {s} for period {k} is not in the recording")
            leaders.append(ls)
        return (tuple(beacons), tuple(leaders), tuple(gone))

    def _solve(self, core: FollowerCore, k: int, x: Arr,
               options: list[list[Beacon | LeaderState | None]],
               nxt: Telemetry | None) -> list[tuple[Beacon | LeaderState | None, ...]] | None:
        """The combinations whose coupling term comes closest to the one the recorded
        next ``eta`` implies, best first (None: cannot tell; enumerate instead).

        The observer step is linear in ``z = sum_s w_s (hat_s - hat_i)`` and each term
        depends on one sender's option only, so every combination's ``z`` is a sum of
        per-option vectors: a long lag (many candidate states) costs a broadcast sum,
        not a controller run per combination. The exact check then runs on the best."""
        sc = self.sc
        sizes = [len(o) for o in options]
        total = math.prod(sizes)
        if nxt is None or sc.topology.switching == "range" or total <= 16 or total > 2_000_000:
            return None
        obs, hold, n = core.obs, sc.trigger.hold, sc.n
        eta, eta_next = core.eta[0], np.asarray(nxt.eta, dtype=np.float64)
        if len(eta_next) != n:
            return None
        try:
            if hold == "zoh":
                z_rec = np.linalg.solve(obs.Gamma0, eta_next - obs.Phi @ eta) / sc.gamma
            else:
                z_rec = (np.linalg.solve(obs.Phi, eta_next) - eta) / (sc.gamma * sc.dt_s)
        except np.linalg.LinAlgError:
            return None
        own, hat_i = x[core.pos], core.hat[0]
        acc = np.zeros((1, n))
        for s, opts in zip(self._active(core, k), options, strict=True):
            terms = np.zeros((len(opts), n))
            for j, o in enumerate(opts):
                state = self._option_state(core, s, o, k)
                if state is not None:
                    hat, pos = state
                    w = float(edge_weights(distances(own[None], pos[None]), sc.coupling)[0])
                    terms[j] = w * (hat - hat_i)
            acc = (acc[:, None, :] + terms[None, :, :]).reshape(-1, n)
        residual = np.linalg.norm(acc - z_rec, axis=1)
        best = np.argsort(residual, kind="stable")[:8]
        return [tuple(opts[i] for opts, i in zip(options, np.unravel_index(int(b), sizes),
                                                 strict=True)) for b in best]

    def _option_state(self, core: FollowerCore, s: str, o: Beacon | LeaderState | None,
                      k: int) -> tuple[Arr, Arr] | None:
        """(hat at t_k, position) of sender ``s`` under option ``o`` (None: as held)."""
        if o is None:
            if s in self.leader_ids:
                cur = core.leaders.get(s)
                o = cur
            else:
                h = core.heard.get(s)
                return None if h is None else (h.hat[0], h.pos)
            if o is None:
                return None
        value = np.array(o.eta if isinstance(o, Beacon) else o.v, dtype=np.float64)[None]
        for _ in range(k - o.tick):
            value = predict(value, core.obs, self.sc.trigger.hold)
        return value[0], np.array(o.position, dtype=np.float64)

    def _consistent(self, core: FollowerCore, s: str, opts: list[Beacon | LeaderState | None],
                    x: Arr, rec: Telemetry | None) -> list[Beacon | LeaderState | None]:
        """The options for sender ``s`` that agree with the recorded weight of its edge
        (each edge's weight depends on that sender's position alone); all of them if
        none does (the period is then unexplained) or nothing is recorded."""
        if rec is None:
            return opts
        recorded = dict(rec.weights)
        in_range = self.sc.topology.switching == "range"
        if in_range and s not in recorded:
            return opts  # out of range, whatever was heard
        own = x[core.pos]
        keep: list[Beacon | LeaderState | None] = []
        for o in opts:
            if o is None:
                h = core.heard.get(s)
                cur = core.leaders.get(s)
                pos = (h.pos if h is not None else
                       np.array(cur.position) if cur is not None else None)
            else:
                pos = np.array(o.position)
            if s not in recorded:
                if pos is None:
                    keep.append(o)  # never heard: the edge was skipped
                continue
            if pos is None:
                continue
            w = float(edge_weights(distances(own[None], pos[None]), self.sc.coupling)[0])
            if abs(w - recorded[s]) <= TOLERANCE:
                keep.append(o)
        return keep or opts

"""``corral replay --verify``: re-run every follower's controller against its recorded inputs.

For each follower a fresh :class:`~agent.core.FollowerCore` is fed, period by period,
what the follower had in that period, and its outputs are compared with the recorded
ones: the beacon it broadcast (seq, tick, eta, position, reason), the telemetry
(``u``, ``eta``, graph, weights). The plant state ``x`` at each period start is the
recorded one (telemetry); where telemetry is missing (``record_every`` > 1) a linear
plant is stepped from the last state with the recomputed input.

What the follower had, by kind of session:

* ``sim``: every beacon broadcast up to and including period k (the newest of each
  sender) and the leaders' states of period k -- the engine's semantics, exactly;
* ``lockstep``: exactly the beacon each sender's telemetry of period k - 1 named (its
  ``seq``; period 0: beacon 1), and the leaders' states of period k -- what the runtime
  used, exactly. A sender without telemetry of period k - 1 had left: it is forgotten,
  as the runtime does (sessions recorded before hosts: the beacons the clock's
  ``update(k, seqs)`` named; a follower gone from ``seqs`` is forgotten);
* ``realtime``: the runtime used the newest beacon and leader state that had
  *arrived*, and arrival is not recorded. For each period and in-neighbour the
  candidates are the recorded ones stamped at or before the period, or keeping the one
  in use (a lagging loop skips what is stamped after its period); those that give the
  edge its recorded weight are kept (an edge's weight depends on that sender's position
  alone); since the observer step is linear in the coupling term, the combinations
  are ranked by how close their term comes to the one the next period's recorded
  ``eta`` implies, and the first that reproduces that ``eta`` exactly is taken. A period
  that no combination reproduces counts as unexplained (and as a divergence).

With overrides (``--set``, a what-if) the same inputs are fed to the changed
controllers -- open loop: the plant states and the neighbours' beacons are the
recorded ones -- and the report says how events and inputs would have changed.

This module re-runs and compares (and holds the report); :mod:`corral._verify_inputs`
says what each period's inputs were, or may have been.

Over ~400 lines as one concept: re-running the controllers against a session and
reporting where they differ (what each period's inputs were: :mod:`corral._verify_inputs`).
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from agent.core import FollowerCore
from agent.errors import ScenarioError
from agent.overrides import apply_overrides, parse_override
from agent.scenario import Scenario, scenario_from_dict
from agent.synthesis import synthesise_follower
from agent.topology import stamp_ns
from agent.wire import Beacon, Telemetry
from corral._verify_inputs import TOLERANCE, Hypothesis, Inputs, Missing, RecordIndex
from corral.session import Session, SessionMeta, read_session
from sim_plant.linear import zoh_discretise

__all__ = [
    "Divergence",
    "FollowerCheck",
    "VerifyReport",
    "session_scenario",
    "verify",
    "verify_session",
]

Arr = NDArray[np.float64]


@dataclass(frozen=True, slots=True)
class Divergence:
    """Where a recomputed output first differs from the recorded one."""

    agent: str
    tick: int
    t_s: float
    field: str
    recorded: str
    recomputed: str

    def describe(self) -> str:
        return (f"{self.agent} at tick {self.tick} (t = {self.t_s:.3f} s): {self.field}: "
                f"recorded {self.recorded}, recomputed {self.recomputed}")


@dataclass
class FollowerCheck:
    """One follower's comparison. ``max_d*`` are the largest absolute differences over
    the periods checked; ``events_changed`` counts periods whose broadcast decision
    differs; ``propagated`` periods took ``x`` from the plant model (no telemetry);
    ``unexplained`` (realtime) periods no arrival pattern reproduces."""

    agent: str
    periods: int = 0
    events_recorded: int = 0
    events_recomputed: int = 0
    events_changed: int = 0
    max_du: float = 0.0
    max_deta: float = 0.0
    max_dw: float = 0.0
    max_dbeacon: float = 0.0
    propagated: int = 0
    unexplained: int = 0
    first: Divergence | None = None
    stopped: str | None = None

    def describe(self) -> str:
        text = (f"{self.agent}: {self.periods} periods, {self.events_recomputed} events "
                f"(recorded {self.events_recorded}"
                + (f", decision changed in {self.events_changed} periods" if self.events_changed
                   else "")
                + f"), max |du| {self.max_du:.3g}, max |deta| {self.max_deta:.3g}, "
                f"max |dw| {self.max_dw:.3g}")
        if self.propagated:
            text += f"; x from the plant model in {self.propagated} periods"
        if self.unexplained:
            text += f"; {self.unexplained} periods unexplained"
        if self.stopped:
            text += f"; stopped: {self.stopped}"
        return text


@dataclass
class VerifyReport:
    """The outcome of :func:`verify`. ``identical``: no divergence beyond
    :data:`TOLERANCE` and every follower checked to its last recorded period."""

    path: Path
    clock: str
    overrides: tuple[str, ...]
    inputs: str
    followers: dict[str, FollowerCheck] = field(default_factory=dict)
    messages_read: int = 0
    truncated: bool = False
    problem: str | None = None

    @property
    def identical(self) -> bool:
        return all(c.first is None and c.stopped is None for c in self.followers.values())

    @property
    def first_divergence(self) -> Divergence | None:
        found = [c.first for c in self.followers.values() if c.first is not None]
        return min(found, key=lambda d: (d.tick, d.agent)) if found else None

    def describe(self) -> str:
        periods = max((c.periods for c in self.followers.values()), default=0)
        what = "what-if " + " ".join(self.overrides) if self.overrides else "verify"
        lines = [f"{what}: {self.path} ({self.clock}, {len(self.followers)} followers, "
                 f"{periods} periods, {self.messages_read} messages read"
                 + (f"; file truncated: {self.problem}" if self.truncated else "") + ")",
                 f"inputs: {self.inputs}"]
        lines += [f"  {c.describe()}" for c in self.followers.values()]
        first = self.first_divergence
        if self.overrides:
            lines.append("first change: " + (first.describe() if first else "none"))
        elif first is not None:
            lines.append(f"first divergence: {first.describe()}")
        elif self.identical:
            lines.append(f"identical to the recording (tolerance {TOLERANCE:g})")
        else:
            lines.append("no divergence in what could be checked; some followers stopped early")
        return "\n".join(lines)


def _drop_nones(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _drop_nones(v) for k, v in obj.items() if v is not None}
    return obj


def session_scenario(meta: SessionMeta, overrides: Sequence[str] = (),
                     where: str = "session") -> Scenario:
    """The scenario a session recorded (``corral`` metadata), with ``--set`` overrides.

    Raises :class:`ScenarioError` if the recorded scenario does not validate or an
    override changes what the recording is indexed by (agents, dt_s, the swarm)."""
    raw = _drop_nones(copy.deepcopy(meta.scenario))
    raw.setdefault("safety", {"enabled": False})  # recorded before the filter: none ran
    parsed = [parse_override(o) for o in overrides]
    for k, _v in parsed:
        parts = k.split(".")
        if parts[0] in ("dt_s", "swarm", "position", "leaders"):
            raise ScenarioError(f"--set {k}: a what-if cannot change what the recording is "
                                f"indexed by (dt_s, swarm, position, the leaders)")
        if parts[0] == "followers" and (len(parts) < 3 or parts[1] not in meta.followers):
            raise ScenarioError(f"--set {k}: expected followers.<id>.<field> with a follower "
                                f"of the session ({', '.join(meta.followers)})")
    sc = scenario_from_dict(apply_overrides(raw, parsed), f"{where} (recorded scenario)")
    if sc.follower_ids != meta.followers or sc.leader_ids != meta.leaders:
        raise ScenarioError(f"{where}: the recorded scenario's agents differ from the "
                            f"session's ({', '.join(meta.followers)})")
    return sc


def _fork(core: FollowerCore) -> FollowerCore:
    """A copy whose updates do not touch ``core`` (arrays are replaced, never written in
    place; dicts of heard state are copied one level deep)."""
    c = copy.copy(core)
    for name, value in vars(core).items():
        if isinstance(value, dict):
            setattr(c, name, {k: copy.copy(v) for k, v in value.items()})
    if core.guard is not None:  # its poses and the command it last held
        c.guard = copy.copy(core.guard)
        c.guard.poses = dict(core.guard.poses)
    return c


def _pose_period(core: FollowerCore, k: int) -> int:
    """The pose period whose poses period ``k`` uses."""
    every = core.guard.setup.every if core.guard is not None else 1
    return k - k % every


def _maxdiff(a: Sequence[float], b: Sequence[float]) -> float:
    if len(a) != len(b):
        return math.inf
    return max((abs(x - y) for x, y in zip(a, b, strict=True)), default=0.0)


def _fmt(v: Sequence[float]) -> str:
    return "[" + ", ".join(repr(float(x)) for x in v) + "]"


def _beacon_text(b: Beacon | None) -> str:
    return "no broadcast" if b is None else f"broadcast #{b.seq} ({b.reason})"


class _Checker:
    def __init__(self, fid: str, sc: Scenario, idx: RecordIndex, clock: str,
                 plan: dict[int, Hypothesis] | None) -> None:
        self.fid, self.sc, self.idx, self.clock = fid, sc, idx, clock
        self.plan = plan  # realtime what-if: the arrival pattern inferred without overrides
        self.chosen: dict[int, Hypothesis] = {}
        self.res = FollowerCheck(fid)
        self.inputs = Inputs(fid, sc, idx, clock)
        spec = next(f for f in sc.followers if f.id == fid)
        self.gains = synthesise_follower(spec, sc.S)
        self.model = (zoh_discretise(spec.A, spec.B, sc.dt_s)
                      if spec.plant.startswith("linear") else None)

    def diverge(self, k: int, name: str, recorded: str, recomputed: str) -> None:
        if self.res.first is None:
            self.res.first = Divergence(self.fid, k, k * self.sc.dt_s, name, recorded, recomputed)

    @staticmethod
    def _apply(core: FollowerCore, hyp: Hypothesis, k: int) -> None:
        beacons, leaders, gone = hyp
        for s in gone:
            core.forget(s)
        for b in beacons:
            core.hear(b, k)
        for ls in leaders:
            core.hear_leader(ls)

    def _matches(self, tele: Telemetry, fork: FollowerCore, rec: Telemetry | None,
                 nxt: Telemetry | None) -> bool:
        if rec is not None:
            if tele.graph != rec.graph or list(tele.weights) != list(rec.weights):
                return False
            if _maxdiff(list(tele.weights.values()), list(rec.weights.values())) > TOLERANCE:
                return False
        return nxt is None or _maxdiff(fork.eta[0].tolist(), nxt.eta) <= TOLERANCE

    # -- the run ---------------------------------------------------------------------

    def run(self) -> FollowerCheck:
        idx, sc, fid, res = self.idx, self.sc, self.fid, self.res
        recorded = idx.tele.get(fid, {})
        if not recorded:
            res.stopped = "no telemetry recorded"
            return res
        ticks = sorted(recorded)
        k0, last = ticks[0], ticks[-1]
        if k0 > 0:
            res.stopped = (f"first telemetry at tick {k0}: the controller's state before it "
                           f"is not recorded")
            return res
        first = recorded[k0]
        epoch = first.stamp_ns - stamp_ns(k0, sc.dt_s)
        core = FollowerCore(sc, self.gains, fid, epoch_ns=epoch)
        x_prev: Arr | None = None
        u_prev: Arr | None = None
        for k in range(k0, last + 1):
            rec = recorded.get(k)
            if rec is not None:
                x: Arr = np.array(rec.x, dtype=np.float64)
            elif self.model is not None and x_prev is not None and u_prev is not None:
                Ad, Bd = self.model
                x = Ad @ x_prev + Bd @ u_prev
                res.propagated += 1
            else:
                res.stopped = f"no telemetry for tick {k} and no plant model to fill it in"
                return res
            self._check_beacon(k, core.trigger(k, x))
            # the others' poses of this period's pose period (lockstep: exactly those; on
            # the wall clock the newest recorded by then, an approximation)
            for s_id, per in idx.poses.items():
                if s_id != fid and (p := per.get(_pose_period(core, k))):
                    core.hear_pose(p)
            try:
                if self.plan is not None:
                    hyps = [self.plan.get(k, ((), (), ()))]
                else:
                    hyps = self.inputs.hypotheses(core, k, x, rec)
            except Missing as exc:
                res.stopped = str(exc)
                return res
            chosen: tuple[FollowerCore, Arr, Telemetry] | None = None
            fallback: tuple[FollowerCore, Arr, Telemetry, Hypothesis] | None = None
            for hyp in hyps:
                fork = _fork(core) if len(hyps) > 1 else core
                self._apply(fork, hyp, k)
                u, tele = fork.update(k, x)
                if len(hyps) == 1 or self._matches(tele, fork, rec, recorded.get(k + 1)):
                    chosen = (fork, u, tele)
                    self.chosen[k] = hyp
                    break
                if fallback is None:
                    fallback = (fork, u, tele, hyp)
            if chosen is None:
                assert fallback is not None  # hyps is never empty
                res.unexplained += 1
                self.diverge(k, "inputs", "weights and next eta of some arrival pattern",
                             "none of the recorded beacons and leader states reproduce them")
                core_f, u_f, tele_f, hyp_f = fallback
                chosen = (core_f, u_f, tele_f)
                self.chosen[k] = hyp_f
            core, u, tele = chosen
            res.periods += 1
            if rec is not None:
                self._check_telemetry(k, rec, tele)
            x_prev, u_prev = x, u
        return res

    def _check_beacon(self, k: int, mine: Beacon | None) -> None:
        res = self.res
        rec = self.idx.beacon_at.get(self.fid, {}).get(k)
        res.events_recorded += rec is not None
        res.events_recomputed += mine is not None
        if (rec is None) != (mine is None):
            res.events_changed += 1
            self.diverge(k, "beacon", _beacon_text(rec), _beacon_text(mine))
            return
        if rec is None or mine is None:
            return
        for name in ("seq", "reason"):
            if getattr(rec, name) != getattr(mine, name):
                self.diverge(k, f"beacon.{name}", repr(getattr(rec, name)),
                             repr(getattr(mine, name)))
        for name in ("eta", "position"):
            d = _maxdiff(getattr(rec, name), getattr(mine, name))
            res.max_dbeacon = max(res.max_dbeacon, d)
            if d > TOLERANCE:
                self.diverge(k, f"beacon.{name}", _fmt(getattr(rec, name)),
                             _fmt(getattr(mine, name)))

    def _check_telemetry(self, k: int, rec: Telemetry, mine: Telemetry) -> None:
        res = self.res
        du = _maxdiff(rec.u, mine.u)
        deta = _maxdiff(rec.eta, mine.eta)
        res.max_du, res.max_deta = max(res.max_du, du), max(res.max_deta, deta)
        if deta > TOLERANCE:
            self.diverge(k, "telemetry.eta", _fmt(rec.eta), _fmt(mine.eta))
        if du > TOLERANCE:
            self.diverge(k, "telemetry.u", _fmt(rec.u), _fmt(mine.u))
        if rec.graph != mine.graph:
            self.diverge(k, "telemetry.graph", repr(rec.graph), repr(mine.graph))
        rs, ms = list(rec.weights), list(mine.weights)
        if rs != ms:
            res.max_dw = math.inf
            self.diverge(k, "telemetry.weights", f"senders {rs}", f"senders {ms}")
            return
        dw = _maxdiff(list(rec.weights.values()), list(mine.weights.values()))
        res.max_dw = max(res.max_dw, dw)
        if dw > TOLERANCE:
            self.diverge(k, "telemetry.weights", repr(rec.weights), repr(mine.weights))


_INPUTS: Final = {
    "sim": "every beacon broadcast up to each period and the leaders' states of the period "
           "(the engine's semantics): exact",
    "lockstep": "the beacons each sender's telemetry named for the period (before hosts: "
                "each period's clock update) and the leaders' states of the period: exact",
    "realtime": "not recorded as received; inferred per period from the recorded beacons "
                "and leader states stamped at or before it (or kept from before) that "
                "reproduce the period's recorded weights and the next period's eta, so "
                "outputs are checked to {tol:g} given the arrival pattern so inferred",
}


def verify_session(session: Session, overrides: Sequence[str] = ()) -> VerifyReport:
    """Re-run every follower of a read session (see the module docstring)."""
    meta = session.meta
    try:
        base = session_scenario(meta, (), str(session.path))
    except ScenarioError as exc:
        raise ScenarioError(f"{session.path}: the recorded scenario cannot be re-run, so there "
                            f"is no controller to verify ({exc})") from None
    sc = session_scenario(meta, overrides, str(session.path)) if overrides else base
    idx = RecordIndex(session)
    report = VerifyReport(session.path, meta.clock, tuple(overrides),
                          _INPUTS[meta.clock].format(tol=TOLERANCE),
                          messages_read=session.n_read, truncated=session.truncated,
                          problem=session.problem)
    for fid in meta.followers:
        plan = None
        if overrides and meta.clock == "realtime":
            probe = _Checker(fid, base, idx, meta.clock, None)
            probe.run()
            plan = probe.chosen
        report.followers[fid] = _Checker(fid, sc, idx, meta.clock, plan).run()
    return report


def verify(path: str | os.PathLike[str], overrides: Sequence[str] = ()) -> VerifyReport:
    """Read the session at ``path`` (tolerating a cut-off file) and verify it."""
    return verify_session(read_session(path), overrides)

"""The safety filter: the command closest to the controller's that keeps every follower
``d_safe`` away from every other and inside the geofence (docs/safety.md).

A control-barrier-function quadratic program per follower and period,

    u' = argmin ‖u' − u‖²  s.t.  one barrier row per neighbour in range and fence face,
                                 lo ≤ u' ≤ hi (the input limits),

solved exactly (:mod:`agent._safety_qp`). Positions and commands live in the position
subspace the scenario's ``position`` indices span (1, 2 or 3 axes).

**First order** (``order=1``: ``u`` drives the velocity, or any plant whose position one
period on is affine in ``u``): the barrier ``h = ‖p_i − p_j‖² − d²`` is convex in the
positions, so over a period of held command ``h_{k+1} ≥ h_k + 2eᵀ(Δp_i − Δp_j)`` exactly,
and the row ``2eᵀΔp_i ≥ −σ α dt h`` (each follower of a pair taking its share ``σ``, ½)
gives ``h_{k+1} ≥ (1 − α dt) h_k``: the discrete-time barrier condition, not an
approximation of the continuous one (``α dt ≤ 1``). A stale neighbour is a disc around
where it can be (its last pose, or that pose propagated by its velocity), and the rows
hold for every position in the disc. **Second order** (``order=2``: ``u`` drives the
acceleration): the braking-distance barrier ``h = s − max(0, c)² / (2 ā)`` along the
constraint's normal (gap ``s``, closing speed ``c``, deceleration ``ā`` the limits
allow), which respects the acceleration limits; ``h' ≥ (1 − α dt) h`` one period on is
one linear row in ``u`` with a closed-form bound. docs/safety.md writes down each
condition and why it is sufficient.

Pure numpy (and DAQP); no state between calls. Nothing here reads the clock: pose ages
come in.

Over ~400 lines as one concept: the filter's QP, whose rows (first order, stale discs,
second order, fence, input limits) share one layout and one solve.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent._safety_qp import least_violation, project, project_one
from agent._safety_rows import Own, _brake_of, gram_of, own_of, rows
from agent.errors import SafetyError

__all__ = [
    "BatchFiltered",
    "Fence",
    "Filtered",
    "Neighbours",
    "SafetyParams",
    "filter_batch",
    "filter_command",
    "gram_of",
    "neighbour_pairs",
]

Arr = NDArray[np.float64]
Mask = NDArray[np.bool_]
Index = NDArray[np.int64]



@dataclass(frozen=True)
class Fence:
    """The geofence in the position subspace: per-axis bounds ``lo_m``/``hi_m`` (±inf:
    open; an altitude band is the bound of that axis) and an optional cylinder over the
    first two axes (``center_m``, ``radius_m``). Every face is kept ``margin_m`` inside."""

    lo_m: tuple[float, ...]
    hi_m: tuple[float, ...]
    center_m: tuple[float, float] | None = None
    radius_m: float = math.inf
    margin_m: float = 0.0

    @property
    def cylinder(self) -> bool:
        return self.center_m is not None and math.isfinite(self.radius_m)


@dataclass(frozen=True)
class SafetyParams:
    """What the filter needs to know, checked once.

    ``d_safe_m``: the separation kept; ``radius_m``: neighbours whose disc comes closer
    than this are constrained; ``alpha_per_s``: the class-K gain (``alpha_per_s · dt_s ≤
    1``); ``pose_timeout_s``: past this age a neighbour is the worst case;
    ``order``: 1 (``u`` is a velocity) or 2 (an acceleration); ``u_lo``/``u_hi``: the input
    limits per input axis (none: unbounded); ``v_max_m_s``: second order, per-axis speed
    limits kept through the same QP; ``share``: the part of a pair's avoidance a follower
    takes when the neighbour filters too (½; the neighbour takes the rest).
    """

    d_safe_m: float
    radius_m: float
    alpha_per_s: float
    pose_timeout_s: float
    dt_s: float
    order: int = 1
    u_lo: tuple[float, ...] | None = None
    u_hi: tuple[float, ...] | None = None
    v_max_m_s: tuple[float, ...] | None = None
    share: float = 0.5
    fence: Fence | None = None
    #: per command width m: the limits as arrays and the norm of the largest command
    _limits: dict[int, tuple[Arr, Arr, float]] = field(default_factory=dict, init=False,
                                                       repr=False, compare=False)
    _single: dict[int, tuple[Arr, Arr, Arr, Arr | None]] = field(
        default_factory=dict, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        def bad(what: str, found: object) -> SafetyError:
            return SafetyError(f"safety: expected {what}, found {found!r}")

        if not self.d_safe_m > 0:
            raise bad("d_safe_m > 0", self.d_safe_m)
        if not self.radius_m > self.d_safe_m:
            raise bad(f"radius_m > d_safe_m ({self.d_safe_m:g})", self.radius_m)
        if not self.dt_s > 0:
            raise bad("dt_s > 0", self.dt_s)
        if not 0 < self.alpha_per_s * self.dt_s <= 1:
            raise bad(f"0 < alpha_per_s <= 1/dt_s ({1 / self.dt_s:g})", self.alpha_per_s)
        if not self.pose_timeout_s > 0:
            raise bad("pose_timeout_s > 0", self.pose_timeout_s)
        if self.order not in (1, 2):
            raise bad("order 1 (velocity) or 2 (acceleration)", self.order)
        if not 0 < self.share <= 1:
            raise bad("0 < share <= 1", self.share)
        lo, hi = self.u_lo, self.u_hi
        if (lo is None) != (hi is None) or (lo is not None and hi is not None
                                            and (len(lo) != len(hi)
                                                 or any(a > 0 or b < 0 for a, b in zip(lo, hi, strict=True)))):
            raise bad("u_lo <= 0 <= u_hi, both or neither, of one length", (lo, hi))
        if self.order == 2 and (lo is None or hi is None
                                or any(a >= 0 or b <= 0 for a, b in zip(lo, hi, strict=True))):
            raise bad("input limits u_lo < 0 < u_hi for order 2 (the braking barrier brakes "
                      "with them)", (lo, hi))
        if self.fence is not None and self.fence.cylinder and lo is None:
            raise bad("input limits with a cylinder fence (its discrete-time term needs the "
                      "largest step)", None)

    def _one(self, m: int) -> tuple[Arr, Arr, Arr, Arr | None]:
        """One follower of velocity (or, order 2, acceleration) commands of ``m`` axes:
        its limits (1, m), its largest step (1,) and, order 2, its braking (1,); cached,
        not to be written."""
        got = self._single.get(m)
        if got is None:
            lo1, hi1, unorm = self._bounds(m)
            lo, hi = lo1[None], hi1[None]
            got = (lo, hi, np.full(1, self.dt_s * unorm),
                   _brake_of(lo, hi) if self.order == 2 else None)
            for a in got:
                if a is not None:
                    a.flags.writeable = False
            self._single[m] = got
        return got

    def bounds(self, m: int) -> tuple[Arr, Arr]:
        """(m,) lower and upper input limits (±inf where unbounded); not to be written."""
        return self._bounds(m)[:2]

    def _bounds(self, m: int) -> tuple[Arr, Arr, float]:
        got = self._limits.get(m)
        if got is None:
            if self.u_lo is None or self.u_hi is None:
                lo, hi = np.full(m, -np.inf), np.full(m, np.inf)
            elif len(self.u_lo) != m:
                raise SafetyError(f"safety: expected input limits for {m} axes, "
                                  f"found {len(self.u_lo)}")
            else:
                lo, hi = np.array(self.u_lo, dtype=np.float64), np.array(self.u_hi,
                                                                          dtype=np.float64)
            got = self._limits[m] = (lo, hi, math.sqrt(float(np.sum(np.maximum(-lo, hi) ** 2))))
        return got

    @property
    def brake_accel_m_s2(self) -> float:
        """Second order: the deceleration available in every direction (the inscribed
        radius of the input box)."""
        lo, hi = self.bounds(len(self.u_lo or ()))
        return float(min(np.min(-lo), np.min(hi))) if lo.size else math.inf


@dataclass(frozen=True)
class Neighbours:
    """What a follower knows of the others, from their last poses: ``position_m`` (k, d)
    and ``velocity_m_s`` (k, d) at each pose's stamp, ``age_s`` (k,) how old that pose is
    now, ``speed_max_m_s`` and ``accel_max_m_s2`` (k,) their limits (inf: unknown),
    ``cooperative`` (k,) whether each runs this filter too (and takes its share);
    ``gram`` (k, d, d) or None: each one's reach ``Γ Γᵀ`` (:func:`gram_of`), which splits a
    pair's condition by who can move along it (None: ``share`` each); ``drift_m`` (k, d)
    or None: each one's displacement without command over the period of its pose, which,
    with every pose fresh, shares the pair's relative drift as well."""

    position_m: Arr
    velocity_m_s: Arr
    age_s: Arr
    speed_max_m_s: Arr
    accel_max_m_s2: Arr
    cooperative: Mask
    gram: Arr | None = None
    drift_m: Arr | None = None

    def __post_init__(self) -> None:
        k = self.age_s.shape[0]
        shapes = [a.shape for a in (self.speed_max_m_s, self.accel_max_m_s2, self.cooperative)]
        if (self.position_m.ndim != 2 or self.position_m.shape[0] != k
                or self.velocity_m_s.shape != self.position_m.shape
                or any(s != (k,) for s in shapes)):
            raise SafetyError(f"safety: expected neighbour arrays (k, d) and (k,), found "
                              f"{self.position_m.shape}, {self.velocity_m_s.shape}, "
                              f"{self.age_s.shape}, {shapes}")
        d = self.position_m.shape[1]
        if self.gram is not None and self.gram.shape != (k, d, d):
            raise SafetyError(f"safety: expected neighbour reach {(k, d, d)}, found "
                              f"{self.gram.shape}")
        if self.drift_m is not None and self.drift_m.shape != (k, d):
            raise SafetyError(f"safety: expected neighbour drifts {(k, d)}, found "
                              f"{self.drift_m.shape}")
        if not (self.age_s >= 0).all():
            raise SafetyError(f"safety: expected pose ages >= 0, found {self.age_s.tolist()}")

    @classmethod
    def none(cls, d: int) -> Neighbours:
        z = np.zeros(0)
        return cls(np.zeros((0, d)), np.zeros((0, d)), z, z, z, np.zeros(0, dtype=bool))

    def take(self, idx: Index) -> Neighbours:
        """The rows ``idx`` (in that order)."""
        return Neighbours(self.position_m[idx], self.velocity_m_s[idx], self.age_s[idx],
                          self.speed_max_m_s[idx], self.accel_max_m_s2[idx],
                          self.cooperative[idx], None if self.gram is None else self.gram[idx],
                          None if self.drift_m is None else self.drift_m[idx])


@dataclass(frozen=True)
class Filtered:
    """One follower's filtered command ``u`` (m,); ``active``: it differs from the
    controller's; ``infeasible``: no command met every constraint and ``u`` is the brake;
    ``neighbours``: how many neighbours were in range (each one row of the QP)."""

    u: Arr
    active: bool
    infeasible: bool
    neighbours: int


@dataclass(frozen=True)
class BatchFiltered:
    """:func:`filter_batch`'s result: ``u`` (P, m), ``active`` and ``infeasible`` (P,),
    ``pairs`` the (i, j) follower pairs within ``radius_m`` this period (E, 2)."""

    u: Arr
    active: Mask
    infeasible: Mask
    pairs: Index = field(default_factory=lambda: np.zeros((0, 2), dtype=np.int64))


# ---------------------------------------------------------------------------- solve


def _brake(params: SafetyParams, own: Own, w: Index, u: Arr,
           rows: list[tuple[Arr, Arr]]) -> Arr:
    """The command when no command is safe, for followers ``w`` (``u`` their commands,
    ``rows`` their rows): a velocity command, zero (the nearest to it within the limits,
    less a known drift); a plant given by its one-period map, whose drift no input may
    stop, the command that breaks the rows least (:func:`least_violation`); second order,
    the largest deceleration along −v the limits allow, not past a stop within the
    period."""
    lo, hi = own.lo[w], own.hi[w]
    if params.order == 1:
        if own.gain is not None:
            return np.array([least_violation(u[i], a, b, lo[i], hi[i])
                             for i, (a, b) in enumerate(rows)])
        if own.drift is None:
            return np.clip(np.zeros_like(lo), lo, hi)
        return np.clip(-own.drift[w] / params.dt_s, lo, hi)
    assert own.vel is not None
    want = -own.vel[w] / params.dt_s
    with np.errstate(divide="ignore", invalid="ignore"):
        room = np.where(want > 0, hi / want, np.where(want < 0, lo / want, np.inf))
    lam = np.clip(np.min(room, axis=1), 0.0, 1.0)
    out: Arr = want * lam[:, None]
    return out


def filter_command(params: SafetyParams, position: Arr, u: Arr, neighbours: Neighbours, *,
                   velocity: Arr | None = None, drift: Arr | None = None,
                   gain: Arr | None = None) -> Filtered:
    """Filter one follower's command.

    ``position`` (d,) (and, second order, ``velocity`` (d,)) of the follower now; ``u``
    (m,) the controller's command; ``neighbours`` the others' last poses. First order:
    over one period the follower's position moves by ``drift + gain u`` -- by default
    ``0`` and ``dt_s · I``, a velocity command tracked perfectly; an LTI plant passes its
    exact one-period map (``drift = C A_d x − p``, ``gain = C B_d``). Returns the command
    to send; never NaN for finite inputs. Pure; tens of µs (BENCHMARKS.md, ``safety``).
    """
    pos = np.asarray(position, dtype=np.float64).reshape(1, -1)
    uu = np.asarray(u, dtype=np.float64).reshape(1, -1)
    vel = None if velocity is None else np.asarray(velocity, dtype=np.float64).reshape(1, -1)
    dr = None if drift is None else np.asarray(drift, dtype=np.float64).reshape(1, -1)
    gn = None if gain is None else np.asarray(gain, dtype=np.float64)[None]
    k = neighbours.age_s.size
    if k and neighbours.position_m.shape[1] != pos.shape[1]:
        raise SafetyError(f"safety: expected neighbour positions of {pos.shape[1]} axes, "
                          f"found {neighbours.position_m.shape[1]}")
    own = own_of(params, pos, uu, vel, dr, gn)
    a, b, _, keep = rows(params, own, np.zeros(k, dtype=np.int64),
                          pos - neighbours.position_m, neighbours)
    x, changed, feasible = project_one(uu[0], a, b, own.lo[0], own.hi[0])
    if not feasible:
        x = _brake(params, own, np.zeros(1, dtype=np.int64), uu, [(a, b)])[0]
    return Filtered(x, changed, not feasible, int(keep.size))


def neighbour_pairs(position: Arr, radius_m: float, other: Arr | None = None
                    ) -> tuple[Index, Index]:
    """Every ordered pair (i, j), i ≠ j, with row i of ``position`` (P, d) within
    ``radius_m`` of row j of ``other`` (default: ``position``), sorted by i then j: brute
    force up to 512 followers (or an infinite radius), a k-d tree (scipy) beyond."""
    P = position.shape[0]
    if other is not None and other is not position and math.isfinite(radius_m) and P > 512:
        from scipy.spatial import cKDTree

        hits = cKDTree(other).query_ball_point(position, radius_m)
        ii = np.repeat(np.arange(P), [len(h) for h in hits])
        jj = np.concatenate([np.sort(np.asarray(h, dtype=np.int64)) for h in hits]) \
            if P else np.zeros(0)
        mask = ii != jj
        return ii[mask].astype(np.int64), jj[mask].astype(np.int64)
    if P <= 512 or not math.isfinite(radius_m):
        if not math.isfinite(radius_m):
            i, j = np.nonzero(~np.eye(P, dtype=bool))
            return i.astype(np.int64), j.astype(np.int64)
        ref = position if other is None else other
        diff = position[:, None, :] - ref[None, :, :]
        close = (diff * diff).sum(axis=2) <= radius_m * radius_m
        np.fill_diagonal(close, False)
        i, j = np.nonzero(close)
        return i.astype(np.int64), j.astype(np.int64)
    from scipy.spatial import cKDTree

    half = cKDTree(position).query_pairs(radius_m, output_type="ndarray")
    i = np.concatenate([half[:, 0], half[:, 1]]).astype(np.int64)
    j = np.concatenate([half[:, 1], half[:, 0]]).astype(np.int64)
    order = np.lexsort((j, i))
    return i[order], j[order]


def filter_batch(params: SafetyParams, position: Arr, u: Arr, *, velocity: Arr | None = None,
                 drift: Arr | None = None, gain: Arr | None = None,
                 accel_max_m_s2: float | None = None,
                 poses: Neighbours | None = None) -> BatchFiltered:
    """Filter every follower of a swarm at once, all of them filtering (reciprocal) on
    each other's last poses, as the in-process engine has them.

    ``position`` (P, d), ``u`` (P, m), ``velocity`` (P, d) (second order), ``drift`` (P, d)
    and ``gain`` (P, d, m) as in :func:`filter_command`; ``accel_max_m_s2``: second order,
    the others' braking capacity (default: the same as each follower's). ``poses``: every
    follower's last pose as the others hold it (P rows; default: this instant's positions
    and velocities, age 0, cooperative, unknown speed limits); the reach of each (its
    ``gram``) and its drift are taken from ``gain`` and ``drift`` unless the poses carry
    them. Per follower, the same rows
    and the same solution as :func:`filter_command` given the others' rows of ``poses``
    (in index order) as neighbours.
    """
    pos = np.asarray(position, dtype=np.float64)
    uu = np.asarray(u, dtype=np.float64)
    P, dim = pos.shape
    vel = None if velocity is None else np.asarray(velocity, dtype=np.float64)
    own = own_of(params, pos, uu, vel, drift, gain)
    if poses is None:
        amax = params.brake_accel_m_s2 if accel_max_m_s2 is None else accel_max_m_s2
        poses = Neighbours(pos, vel if vel is not None else np.zeros((P, dim)), np.zeros(P),
                           np.full(P, np.inf), np.full(P, amax), np.ones(P, dtype=bool))
    if poses.gram is None and own.gram is not None:
        poses = dataclasses.replace(poses, gram=own.gram)
    if poses.drift_m is None and own.drift is not None:
        poses = dataclasses.replace(poses, drift_m=own.drift)
    if poses.age_s.shape != (P,):
        raise SafetyError(f"safety: expected the poses of {P} followers, found "
                          f"{poses.age_s.shape[0]}")
    if not poses.age_s.any():
        i, j = neighbour_pairs(pos, params.radius_m, poses.position_m)
    else:  # stale discs: the row builders decide who is in range
        i, j = neighbour_pairs(pos, math.inf, poses.position_m)
    a, b, ow, keep = rows(params, own, i, pos[i] - poses.position_m[j], poses.take(j))
    A, bb = _pad(a, b, ow, P)
    x, changed, feasible = project(uu, A, bb, own.lo, own.hi)
    infeasible = ~feasible
    if infeasible.any():
        w = np.flatnonzero(infeasible)
        live = [(A[i][bb[i] > -np.inf], bb[i][bb[i] > -np.inf]) for i in w.tolist()]
        x[w] = _brake(params, own, w, uu[w], live)
    return BatchFiltered(x, changed | infeasible, infeasible,
                         np.stack([i[keep], j[keep]], axis=1))


def _pad(a: Arr, b: Arr, owner: Index, P: int) -> tuple[Arr, Arr]:
    """Rows into the padded (P, N, m) problem (padding: ``0 ≥ −inf``), each follower's
    rows in the order given."""
    m = a.shape[1]
    counts = np.bincount(owner, minlength=P)
    N = int(counts.max()) if owner.size else 0
    A = np.zeros((P, N, m))
    bb = np.full((P, N), -np.inf)
    if owner.size:
        order = np.argsort(owner, kind="stable")
        own = owner[order]
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        slot = np.arange(own.size) - start[own]
        A[own, slot] = a[order]
        bb[own, slot] = b[order]
    return A, bb

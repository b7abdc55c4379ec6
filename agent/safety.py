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

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from agent._safety_qp import least_violation, project, project_one
from agent.errors import SafetyError

__all__ = [
    "BatchFiltered",
    "Fence",
    "Filtered",
    "Neighbours",
    "SafetyParams",
    "filter_batch",
    "filter_command",
    "neighbour_pairs",
]

Arr = NDArray[np.float64]
Mask = NDArray[np.bool_]
Index = NDArray[np.int64]

_TINY = 1e-12
#: an unknown (infinite) speed or acceleration limit, as a finite number: a disc that large
#: is everywhere, and no inf × 0 or inf − inf can reach the QP
_HUGE = 1e12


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
    ``cooperative`` (k,) whether each runs this filter too (and takes its share)."""

    position_m: Arr
    velocity_m_s: Arr
    age_s: Arr
    speed_max_m_s: Arr
    accel_max_m_s2: Arr
    cooperative: Mask

    def __post_init__(self) -> None:
        k = self.age_s.shape[0]
        shapes = [a.shape for a in (self.speed_max_m_s, self.accel_max_m_s2, self.cooperative)]
        if (self.position_m.ndim != 2 or self.position_m.shape[0] != k
                or self.velocity_m_s.shape != self.position_m.shape
                or any(s != (k,) for s in shapes)):
            raise SafetyError(f"safety: expected neighbour arrays (k, d) and (k,), found "
                              f"{self.position_m.shape}, {self.velocity_m_s.shape}, "
                              f"{self.age_s.shape}, {shapes}")
        if not (self.age_s >= 0).all():
            raise SafetyError(f"safety: expected pose ages >= 0, found {self.age_s.tolist()}")

    @classmethod
    def none(cls, d: int) -> Neighbours:
        z = np.zeros(0)
        return cls(np.zeros((0, d)), np.zeros((0, d)), z, z, z, np.zeros(0, dtype=bool))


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


# ---------------------------------------------------------------------------- rows
#
# Each builder takes the edges of a call -- ``owner`` (E,) the follower a row is for,
# ``e_pose`` (E, d) its position minus the neighbour's last pose -- and returns the rows
# ``a u ≥ b`` of the edges in range, ``a`` (E', m), ``b`` (E',), with which edges those are.


@dataclass(frozen=True)
class _Own:
    """The followers of a call, batch-shaped: ``pos`` (P, d), ``vel`` (P, d) or None,
    ``drift`` (P, d) or None (zero), ``gain`` (P, d, m) or None (``dt·I``), the input
    limits ``lo``/``hi`` (P, m) and ``step_max`` (P,): the largest ‖displacement‖ in a
    period those limits allow."""

    pos: Arr
    vel: Arr | None
    drift: Arr | None
    gain: Arr | None
    lo: Arr
    hi: Arr
    step_max: Arr


def _own(params: SafetyParams, pos: Arr, u: Arr, vel: Arr | None, drift: Arr | None,
         gain: Arr | None) -> _Own:
    P, dim = pos.shape
    m = u.shape[1]
    if params.order == 2:
        if vel is None or vel.shape != pos.shape:
            raise SafetyError(f"safety: order 2 needs the velocity, shaped {pos.shape}, found "
                              f"{None if vel is None else vel.shape}")
        if m != dim:
            raise SafetyError(f"safety: expected an acceleration of {dim} axes, found {m}")
    if gain is None and m != dim:
        raise SafetyError(f"safety: expected a command of {dim} axes (or a gain matrix), "
                          f"found {m}")
    if gain is not None and gain.shape != (P, dim, m):
        raise SafetyError(f"safety: expected a gain {(P, dim, m)}, found {gain.shape}")
    lo1, hi1, unorm = params._bounds(m)
    lo, hi = (lo1[None], hi1[None]) if P == 1 else (np.tile(lo1, (P, 1)), np.tile(hi1, (P, 1)))
    if params.order == 2 and params.v_max_m_s is not None:
        assert vel is not None
        vmax = np.array(params.v_max_m_s[:m], dtype=np.float64)
        lo2 = np.maximum(lo, (-vmax - vel) / params.dt_s)
        hi2 = np.minimum(hi, (vmax - vel) / params.dt_s)
        ok = lo2 <= hi2  # a speed already past its limit: the acceleration limits alone
        lo, hi = np.where(ok, lo2, lo), np.where(ok, hi2, hi)
    if gain is None:
        step = np.full(P, params.dt_s * unorm)
    else:
        step = np.linalg.norm(gain, ord=2, axis=(1, 2)) * unorm
    if drift is not None:
        step = step + np.sqrt((drift * drift).sum(axis=1))
    return _Own(pos, vel, drift, gain, lo, hi, step)


def _row_a(own: _Own, owner: Index, e0: Arr, dt: float) -> Arr:
    """2 e0ᵀ Γ: the coefficient of ``u`` in ``2 e0ᵀ Δp``."""
    if own.gain is None:
        return (2.0 * dt) * e0
    out: Arr = 2.0 * np.einsum("ed,edm->em", e0, own.gain[owner])
    return out


def _rows_first(params: SafetyParams, own: _Own, owner: Index, e_pose: Arr, nb: Neighbours
                ) -> tuple[Arr, Arr, Index]:
    """First order (docs/safety.md, "First order"): per edge, reciprocal
    ``2 e0ᵀΔp ≥ 2 r max‖Δp‖ − σ κ ((‖e0‖ − r)₊² − d²)`` where the neighbour filters too and
    its pose is within ``pose_timeout_s``; otherwise (worst case, whole responsibility)
    ``2 e0ᵀ(Δp − Δc) ≥ (d + r')² − (d + r)² − κ (‖e0‖² − (d + r)²)``; ``κ = α dt``,
    ``Δp = drift + gain u``; ``e0`` from the disc's centre, ``r`` its radius now, ``r'``
    and ``Δc`` its radius and its centre's move one period on.

    Where the neighbour can be, two discs (both sound; the one that leaves the follower
    the larger gap one period on is used): A, its last pose grown at its speed limit; B,
    that pose propagated by its velocity and grown by ½ a τ² (a its acceleration limit;
    not once timed out, when the velocity is no longer trusted)."""
    d, dt = params.d_safe_m, params.dt_s
    kappa, R = params.alpha_per_s * dt, params.radius_m
    age = nb.age_s
    dist = np.sqrt((e_pose * e_pose).sum(axis=1))
    if not age.any() and nb.cooperative.all():  # every pose fresh, every one filters
        keep = np.flatnonzero(dist <= R)
        e0, ow = e_pose[keep], owner[keep]
        b = -(params.share * kappa) * (dist[keep] ** 2 - d * d)
    else:
        # unknown limits (inf) as a huge finite bound: no inf × 0, and such a disc is
        # simply everywhere
        smax = np.minimum(nb.speed_max_m_s, _HUGE)
        timed_out = age > params.pose_timeout_s
        r = smax * age
        r1 = r + smax * dt
        e0, move = e_pose, None
        useB = (nb.accel_max_m_s2 < _HUGE) & ~timed_out
        if useB.any():
            amax = np.where(useB, nb.accel_max_m_s2, 0.0)
            tau1 = age + dt
            cB1 = nb.velocity_m_s * tau1[:, None]
            dB = e_pose - cB1
            rB1 = 0.5 * amax * tau1 * tau1
            useB &= np.sqrt((dB * dB).sum(axis=1)) - rB1 > dist - r1
            if useB.any():
                cB = nb.velocity_m_s * age[:, None]
                e0 = np.where(useB[:, None], e_pose - cB, e_pose)
                move = np.where(useB[:, None], nb.velocity_m_s * dt, 0.0)
                r = np.where(useB, 0.5 * amax * age * age, r)
                r1 = np.where(useB, rB1, r1)
                dist = np.sqrt((e0 * e0).sum(axis=1))
        inr = dist - r <= R
        keep = np.flatnonzero(inr)
        coop = nb.cooperative & ~timed_out
        if keep.size < inr.size:
            e0, dist, r, r1, coop, ow = e0[keep], dist[keep], r[keep], r1[keep], coop[keep], \
                owner[keep]
            move = None if move is None else move[keep]
        else:
            ow = owner
        # reciprocal: h_true ≥ (‖e0‖ − r)₊² − d² wherever the neighbour is in its disc;
        # the robust term needs the follower's largest step (unbounded: the worst case)
        step = own.step_max[ow]
        recip = coop & ((r == 0.0) | (step < _HUGE))
        D = d + r
        b_recip = (2.0 * r * np.minimum(step, _HUGE)
                   - (params.share * kappa) * (np.maximum(dist - r, 0.0) ** 2 - d * d))
        if recip.all():
            b = b_recip
        else:
            D1 = d + r1
            b_worst = D1 * D1 - D * D - kappa * (dist * dist - D * D)
            if move is not None:
                b_worst = b_worst + 2.0 * (e0 * move).sum(axis=1)
            b = np.where(recip, b_recip, b_worst)
    a = _row_a(own, ow, e0, dt)
    if own.drift is not None:
        b = b - 2.0 * (e0 * own.drift[ow]).sum(axis=1)
    return a, b, keep


def _min_accel(s: Arr, c: Arr, abar: Arr, kappa: float, dt: float) -> Arr:
    """Second order, along one direction ``n``: the least acceleration along ``n`` over
    the coming period that keeps the braking barrier ``h = s − max(0, c)² / (2 ā)``
    (``s`` the gap, ``c`` the closing speed, ``ā`` the deceleration available) at
    ``h' ≥ (1 − κ) h`` one period on, exactly for held acceleration: ``h'`` increases with
    the acceleration, so the condition is ``nᵀa ≥`` this bound (docs/safety.md)."""
    h = s - np.maximum(c, 0.0) ** 2 / (2.0 * abar)
    target = (1.0 - kappa) * h
    # still closing at the period's end (closing speed w ≥ 0 then): the largest w with
    # s − ½ (c + w) dt − w² / (2ā) ≥ target, and the acceleration that leaves it
    q = s - 0.5 * c * dt - target
    w = abar * (np.sqrt(0.25 * dt * dt + 2.0 * np.maximum(q, 0.0) / abar) - 0.5 * dt)
    closing = (c - w) / dt
    # not enough even stopped within the period: the gap alone must reach the target
    stopped = 2.0 * (target - s + c * dt) / (dt * dt)
    out: Arr = np.where(q >= 0.0, closing, stopped)
    return out


def _rows_second(params: SafetyParams, own: _Own, owner: Index, e_pose: Arr, nb: Neighbours
                 ) -> tuple[Arr, Arr, Index]:
    """Second order (docs/safety.md, "Second order"): per edge, along the line of centres
    ``ê``, ``êᵀu ≥ σ a_min(s, c, ā)`` (:func:`_min_accel`) with ``s = ‖e‖ − D`` and ``c``
    the closing speed; reciprocal with ``ā`` both followers' braking and ``σ`` this
    one's part of it, or the worst case: the neighbour's disc at its last pose growing at
    its speed limit, ``ā`` this follower's alone."""
    assert own.vel is not None
    d, dt = params.d_safe_m, params.dt_s
    kappa = params.alpha_per_s * dt
    age = nb.age_s
    if not age.any() and nb.cooperative.all() and (nb.accel_max_m_s2 < _HUGE).all():
        # every pose fresh, every neighbour filters: the engine's and lockstep's case
        dist_all = np.sqrt((e_pose * e_pose).sum(axis=1))
        keep = np.flatnonzero(dist_all <= params.radius_m)
        r: Arr | float = 0.0
        aj, e, dist, ow = nb.accel_max_m_s2[keep], e_pose[keep], dist_all[keep], owner[keep]
        a_own = np.minimum(np.min(-own.lo[ow], axis=1), np.min(own.hi[ow], axis=1))
        abar = a_own + aj
        share = a_own / abar
        coincident = dist <= _TINY
        ehat = e / np.where(coincident, 1.0, dist)[:, None]
        c = -(ehat * (own.vel[ow] - nb.velocity_m_s[keep])).sum(axis=1)
    else:
        smax = np.minimum(nb.speed_max_m_s, _HUGE)
        timed_out = age > params.pose_timeout_s
        recip = nb.cooperative & ~timed_out & (nb.accel_max_m_s2 < _HUGE)
        aj = np.where(recip, nb.accel_max_m_s2, 0.0)
        # reciprocal: the pose propagated by its velocity, inflated by ½ a τ², its velocity
        # known to within a τ; worst case: the last pose, its disc growing at its speed
        # limit, which is also how fast it may close in
        centre = np.where(recip[:, None], nb.velocity_m_s * age[:, None], 0.0)
        r_all = np.where(recip, 0.5 * aj * age * age, smax * age)
        e_all = e_pose - centre
        dist_all = np.sqrt((e_all * e_all).sum(axis=1))
        keep = np.flatnonzero(dist_all - r_all <= params.radius_m)
        recip, aj, r, e, dist, ow = (recip[keep], aj[keep], r_all[keep], e_all[keep],
                                     dist_all[keep], owner[keep])
        a_own = np.minimum(np.min(-own.lo[ow], axis=1), np.min(own.hi[ow], axis=1))
        abar = a_own + aj
        share = np.where(recip, a_own / abar, 1.0)
        coincident = dist <= _TINY
        ehat = e / np.where(coincident, 1.0, dist)[:, None]
        ev = own.vel[ow] - np.where(recip[:, None], nb.velocity_m_s[keep], 0.0)
        c = -(ehat * ev).sum(axis=1) + aj * age[keep] + np.where(recip, 0.0, smax[keep])
    # held acceleration can dip the gap by ā dt²/2 inside a period: kept as margin
    s = dist - (d + r + 0.5 * abar * dt * dt)
    b = share * _min_accel(s, c, abar, kappa, dt)
    if coincident.any():  # no direction to go in: never satisfiable, so a brake
        b = np.where(coincident, np.inf, b)
    return ehat, b, keep


def _fence_rows(params: SafetyParams, own: _Own) -> tuple[Arr, Arr, Index]:
    """Rows of every finite fence face, for every follower of the call."""
    fence = params.fence
    pos, vel = own.pos, own.vel
    P, dim = pos.shape
    m = own.lo.shape[1]
    empty = (np.zeros((0, m)), np.zeros(0), np.zeros(0, dtype=np.int64))
    if fence is None:
        return empty
    dt = params.dt_s
    kappa, margin = params.alpha_per_s * dt, fence.margin_m
    gain = own.gain if own.gain is not None else np.broadcast_to(dt * np.eye(dim), (P, dim, m))
    drift = own.drift if own.drift is not None else np.zeros((P, dim))
    a_rows: list[Arr] = []
    b_rows: list[Arr] = []
    for axis in range(min(dim, len(fence.lo_m))):
        for sign, bound in ((1.0, fence.lo_m[axis] + margin), (-1.0, fence.hi_m[axis] - margin)):
            if not math.isfinite(bound):
                continue
            h = sign * (pos[:, axis] - bound)  # ≥ 0 inside
            if params.order == 1:  # sign Δp_axis ≥ −κ h
                a_rows.append(sign * gain[:, axis, :])
                b_rows.append(-kappa * h - sign * drift[:, axis])
                continue
            assert vel is not None
            # the braking barrier on this face; braking uses the bound against the motion
            brake = np.maximum((own.hi if sign > 0 else -own.lo)[:, axis], _TINY)
            a = np.zeros((P, m))
            a[:, axis] = sign
            a_rows.append(a)
            b_rows.append(_min_accel(h - 0.5 * brake * dt * dt, -sign * vel[:, axis], brake,
                                     kappa, dt))
    if fence.cylinder:
        assert fence.center_m is not None
        R = fence.radius_m - margin
        q = pos[:, :2] - np.array(fence.center_m)
        rho2 = (q * q).sum(axis=1)
        if params.order == 1:
            # h = R² − ‖q‖² is concave: the step's own −‖Δq‖² is bounded by step_max²
            a_rows.append(-2.0 * np.einsum("pd,pdm->pm", q, gain[:, :2, :]))
            b_rows.append(-kappa * (R * R - rho2) + own.step_max**2
                          + 2.0 * (q * drift[:, :2]).sum(axis=1))
        else:
            assert vel is not None
            rho = np.sqrt(rho2)
            safe = np.where(rho > _TINY, rho, 1.0)
            qhat = q / safe[:, None]
            vq = vel[:, :2]
            abar = np.full(P, params.brake_accel_m_s2)
            c = (qhat * vq).sum(axis=1)  # outward speed
            # moving along the wall curves outward: |v_t|²/ρ more inward acceleration
            tang = ((vq * vq).sum(axis=1) - c * c) / safe
            a = np.zeros((P, m))
            a[:, :2] = -qhat
            a_rows.append(a)
            b_rows.append(_min_accel(R - rho - 0.5 * abar * dt * dt, c, abar, kappa, dt)
                          + tang)
    if not a_rows:
        return empty
    every = np.arange(P, dtype=np.int64)
    return (np.concatenate(a_rows), np.concatenate(b_rows),
            np.tile(every, len(a_rows)))


# ---------------------------------------------------------------------------- solve


def _clean(a: Arr, b: Arr) -> tuple[Arr, Arr]:
    """A row that can never hold (b = +inf, NaN, a non-finite ``a``) becomes ``0 ≥ 1`` --
    the follower brakes -- so NaN never reaches the solver."""
    if np.isfinite(b).all() and np.isfinite(a).all():
        return a, b
    never = ~np.isfinite(b) | ~np.isfinite(a).all(axis=1)
    return np.where(never[:, None], 0.0, a), np.where(never, 1.0, b)


def _brake(params: SafetyParams, own: _Own, w: Index, u: Arr,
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


def _rows(params: SafetyParams, own: _Own, owner: Index, e_pose: Arr, nb: Neighbours
          ) -> tuple[Arr, Arr, Index, Index]:
    """Every row of a call: neighbours in range, then fence faces; with each row's
    owner, and the edges in range."""
    build = _rows_first if params.order == 1 else _rows_second
    a, b, keep = build(params, own, owner, e_pose, nb)
    ow = owner[keep]
    if params.fence is not None:
        fa, fb, fo = _fence_rows(params, own)
        a, b, ow = np.concatenate([a, fa]), np.concatenate([b, fb]), np.concatenate([ow, fo])
    a, b = _clean(a, b)
    return a, b, ow, keep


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
    own = _own(params, pos, uu, vel, dr, gn)
    a, b, _, keep = _rows(params, own, np.zeros(k, dtype=np.int64),
                          pos - neighbours.position_m, neighbours)
    x, changed, feasible = project_one(uu[0], a, b, own.lo[0], own.hi[0])
    if not feasible:
        x = _brake(params, own, np.zeros(1, dtype=np.int64), uu, [(a, b)])[0]
    return Filtered(x, changed, not feasible, int(keep.size))


def neighbour_pairs(position: Arr, radius_m: float) -> tuple[Index, Index]:
    """Every ordered pair (i, j), i ≠ j, of rows of ``position`` (P, d) within
    ``radius_m`` of each other, sorted by i then j: brute force up to 512 followers, a
    k-d tree (scipy) beyond."""
    P = position.shape[0]
    if P <= 512:
        diff = position[:, None, :] - position[None, :, :]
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
                 accel_max_m_s2: float | None = None) -> BatchFiltered:
    """Filter every follower of a swarm at once, all of them filtering (reciprocal) on
    each other's positions of this instant (age 0), as the in-process engine has them.

    ``position`` (P, d), ``u`` (P, m), ``velocity`` (P, d) (second order), ``drift`` (P, d)
    and ``gain`` (P, d, m) as in :func:`filter_command`; ``accel_max_m_s2``: second order,
    the others' braking capacity (default: the same as each follower's). Per follower, the
    same rows and the same solution as :func:`filter_command` given the others (in index
    order) as fresh cooperative neighbours.
    """
    pos = np.asarray(position, dtype=np.float64)
    uu = np.asarray(u, dtype=np.float64)
    P, dim = pos.shape
    vel = None if velocity is None else np.asarray(velocity, dtype=np.float64)
    own = _own(params, pos, uu, vel, drift, gain)
    i, j = neighbour_pairs(pos, params.radius_m)
    E = i.size
    amax = params.brake_accel_m_s2 if accel_max_m_s2 is None else accel_max_m_s2
    nb = Neighbours(pos[j], vel[j] if vel is not None else np.zeros((E, dim)), np.zeros(E),
                    np.full(E, np.inf), np.full(E, amax), np.ones(E, dtype=bool))
    a, b, ow, keep = _rows(params, own, i, pos[i] - pos[j], nb)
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

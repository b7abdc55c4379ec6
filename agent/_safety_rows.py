"""The safety filter's rows: the barrier conditions of :mod:`agent.safety` as linear rows
``a u ≥ b`` of its QP, one per neighbour in range and fence face (docs/safety.md: "First
order", "Stale positions", "Second order"). Split from :mod:`agent.safety` by concept:
that module is the interface (parameters, what a follower knows, the calls, braking);
this one the conditions. Pure numpy; no state between calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from agent.errors import SafetyError

if TYPE_CHECKING:
    from agent.safety import Neighbours, SafetyParams

__all__ = ["HUGE", "Own", "gram_of", "own_of", "rows"]

Arr = NDArray[np.float64]
Index = NDArray[np.int64]

_TINY = 1e-12
#: an unknown (infinite) speed or acceleration limit, as a finite number: a disc that large
#: is everywhere, and no inf × 0 or inf − inf can reach the QP
HUGE = 1e12
_HUGE = HUGE

# ---------------------------------------------------------------------------- rows
#
# Each builder takes the edges of a call -- ``owner`` (E,) the follower a row is for,
# ``e_pose`` (E, d) its position minus the neighbour's last pose -- and returns the rows
# ``a u ≥ b`` of the edges in range, ``a`` (E', m), ``b`` (E',), with which edges those are.


@dataclass(slots=True)
class Own:
    """The followers of a call, batch-shaped: ``pos`` (P, d), ``vel`` (P, d) or None,
    ``drift`` (P, d) or None (zero), ``gain`` (P, d, m) or None (``dt·I``), the input
    limits ``lo``/``hi`` (P, m), ``step_max`` (P,): the largest ‖displacement‖ in a
    period those limits allow, and ``brake`` (P,): the deceleration those limits allow in
    every direction (the inscribed radius of the box; second order)."""

    pos: Arr
    vel: Arr | None
    drift: Arr | None
    gain: Arr | None
    lo: Arr
    hi: Arr
    step_max: Arr
    gram: Arr | None  # (P, d, d) Γ Γᵀ; None: ``dt² I`` (velocity commands)
    brake: Arr | None = None
    bounded: bool = True  # every step_max finite (below HUGE): the input limits bound it


def _at(arr: Arr, owner: Index) -> Arr:
    """Row ``owner`` of a per-follower array, one row per edge; a call for one follower
    (every owner 0) broadcasts its one row instead of copying it. Only for arrays that
    meet an edge-shaped one in the next operation: the values, and so the bits, are the
    same either way."""
    if arr.shape[0] == 1:
        return arr
    out: Arr = arr[owner]
    return out


def gram_of(gain: Arr) -> Arr:
    """``Γ Γᵀ`` (P, d, d) of one period's command maps ``gain`` Γ (P, d, m): how far a
    unit command moves a follower along a direction ``e`` is ``√(eᵀ Γ Γᵀ e)``. Elementwise
    (no BLAS), so a batch and one follower get the same bits."""
    out: Arr = (gain[:, :, None, :] * gain[:, None, :, :]).sum(axis=3)
    return out


def _shares(params: SafetyParams, own: Own, owner: Index, e: Arr, nb: Neighbours, ee: Arr
            ) -> Arr | float:
    """Each edge's share σ of the pair's condition: ``params.share`` when the neighbours'
    reach is not known; otherwise by reach along the line of centres,
    ``σ_i = c_i / (c_i + c_j)``, ``c = √(eᵀ Γ Γᵀ e)`` -- the follower that can move along
    ``e`` takes the part the other cannot (a one-input plant moves along one direction
    only), and the two shares add up to 1 (docs/safety.md, "Sharing the avoidance").
    ``ee`` (E,): ``‖e‖²``."""
    if nb.gram is None:
        return params.share
    if own.gram is None:  # velocity commands: dt ‖e‖
        ci = params.dt_s * np.sqrt(ee)
    else:
        ci = np.sqrt(np.maximum(np.add.reduce(e[:, :, None] * _at(own.gram, owner)
                                              * e[:, None, :], axis=(1, 2)), 0.0))
    cj = np.sqrt(np.maximum(np.add.reduce(e[:, :, None] * nb.gram * e[:, None, :],
                                          axis=(1, 2)), 0.0))
    tot = ci + cj
    split = tot > _TINY * (1.0 + ee)
    if np.count_nonzero(split) == split.shape[0]:  # every pair has a direction to share
        whole: Arr = ci / tot
        return whole
    out: Arr = np.where(split, ci / np.where(tot > 0, tot, 1.0), params.share)
    return out


#: a plant's command map is the same every period: its 2-norms and ``Γ Γᵀ`` once per map
_OF_GAIN: dict[tuple[tuple[int, ...], bytes], tuple[Arr, Arr]] = {}


def _of_gain(gain: Arr) -> tuple[Arr, Arr]:
    """``(‖Γ‖₂ (P,), Γ Γᵀ (P, d, d))`` of ``gain``, computed once per distinct value (the
    same bits as computing them again; read-only)."""
    k = (gain.shape, gain.tobytes())
    hit = _OF_GAIN.get(k)
    if hit is None:
        if len(_OF_GAIN) >= 64:
            _OF_GAIN.clear()
        norm, gram = np.linalg.norm(gain, ord=2, axis=(1, 2)), gram_of(gain)
        norm.setflags(write=False)
        gram.setflags(write=False)
        hit = _OF_GAIN[k] = (norm, gram)
    return hit


def own_of(params: SafetyParams, pos: Arr, u: Arr, vel: Arr | None, drift: Arr | None,
         gain: Arr | None) -> Own:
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
    vmax = params.v_max_m_s if params.order == 2 else None
    bounded: bool | None = None
    if P == 1 and gain is None:  # one follower of velocity commands: the cached rows
        lo, hi, step, brake = params._one(m)
        bounded = bool(step[0] < _HUGE)
    else:
        lo, hi = (lo1[None], hi1[None]) if P == 1 else (np.tile(lo1, (P, 1)),
                                                          np.tile(hi1, (P, 1)))
        step = (np.full(P, params.dt_s * unorm) if gain is None
                else _of_gain(gain)[0] * unorm)
        brake = _brake_of(lo, hi) if params.order == 2 and vmax is None else None
    if vmax is not None:
        assert vel is not None
        vm = np.array(vmax[:m], dtype=np.float64)
        lo2 = np.maximum(lo, (-vm - vel) / params.dt_s)
        hi2 = np.minimum(hi, (vm - vel) / params.dt_s)
        ok = lo2 <= hi2  # a speed already past its limit: the acceleration limits alone
        lo, hi = np.where(ok, lo2, lo), np.where(ok, hi2, hi)
        brake = _brake_of(lo, hi)
    if drift is not None:
        step = step + np.sqrt(np.add.reduce(drift * drift, axis=1))
        bounded = None
    if bounded is None:
        bounded = bool(np.count_nonzero(step < _HUGE) == P)
    return Own(pos, vel, drift, gain, lo, hi, step, None if gain is None else _of_gain(gain)[1],
               brake, bounded)


def _brake_of(lo: Arr, hi: Arr) -> Arr:
    """(P,) the deceleration input limits ``lo``/``hi`` (P, m) allow in every direction."""
    out: Arr = np.minimum(np.minimum.reduce(-lo, axis=1), np.minimum.reduce(hi, axis=1))
    return out


def _row_a(own: Own, owner: Index, e0: Arr, dt: float) -> Arr:
    """2 e0ᵀ Γ: the coefficient of ``u`` in ``2 e0ᵀ Δp``."""
    if own.gain is None:
        return (2.0 * dt) * e0
    out: Arr = 2.0 * np.einsum("ed,edm->em", e0, own.gain[owner])
    return out


def _rows_first(params: SafetyParams, own: Own, owner: Index, e_pose: Arr, nb: Neighbours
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
    k = age.shape[0]
    ee = np.add.reduce(e_pose * e_pose, axis=1)
    dist = np.sqrt(ee)
    share = _shares(params, own, owner, e_pose, nb, ee)
    if not np.count_nonzero(age) and np.count_nonzero(nb.cooperative) == k:
        # every pose fresh, every one filters
        inr = dist <= R
        if np.count_nonzero(inr) == k:
            keep, e0, ow, sh, dk = np.arange(k), e_pose, owner, share, dist
        else:
            keep = np.flatnonzero(inr)
            e0, ow, dk = e_pose[keep], owner[keep], dist[keep]
            sh = share if isinstance(share, float) else share[keep]
        b = -(sh * kappa) * (dk ** 2 - d * d)
        if nb.drift_m is not None and own.drift is not None:
            # both drifts known: the pair's relative drift is shared too, so neither is
            # left to stop alone a drift it can barely push against
            rel = _at(own.drift, ow) - (nb.drift_m if keep.size == k else nb.drift_m[keep])
            b = b - sh * 2.0 * np.add.reduce(e0 * rel, axis=1)
            return _row_a(own, ow, e0, dt), b, keep
    else:
        # unknown limits (inf) as a huge finite bound: no inf × 0, and such a disc is
        # simply everywhere
        smax = np.minimum(nb.speed_max_m_s, _HUGE)
        fresh = age <= params.pose_timeout_s  # not timed out
        r = smax * age
        r1 = r + smax * dt
        e0 = e_pose
        useB = (nb.accel_max_m_s2 < _HUGE) & fresh
        nB = np.count_nonzero(useB)
        if nB:
            amax = nb.accel_max_m_s2 if nB == k else np.where(useB, nb.accel_max_m_s2, 0.0)
            # disc B one period on (column 0) and now (column 1), in one go
            tau = age[:, None] + _next_now(dt)  # (k, 2): age + dt, age
            eB = e_pose[:, None, :] - nb.velocity_m_s[:, None, :] * tau[:, :, None]
            distB = np.sqrt(np.add.reduce(eB * eB, axis=2))
            rB = (0.5 * amax)[:, None] * tau * tau
            useB &= distB[:, 0] - rB[:, 0] > dist - r1
            nB = np.count_nonzero(useB)
            if nB == k:  # disc B for every one
                e0, dist, r, r1 = eB[:, 1], distB[:, 1], rB[:, 1], rB[:, 0]
            elif nB:
                e0 = np.where(useB[:, None], eB[:, 1], e_pose)
                dist = np.where(useB, distB[:, 1], dist)
                r = np.where(useB, rB[:, 1], r)
                r1 = np.where(useB, rB[:, 0], r1)
        inr = dist - r <= R
        coop = nb.cooperative & fresh
        vel = nb.velocity_m_s
        if np.count_nonzero(inr) < k:
            keep = np.flatnonzero(inr)
            e0, dist, r, r1, coop, ow = e0[keep], dist[keep], r[keep], r1[keep], coop[keep], \
                owner[keep]
            useB, vel = useB[keep], vel[keep]
            share = share if isinstance(share, float) else share[keep]
        else:
            keep, ow = np.arange(k), owner
        # reciprocal: h_true ≥ (‖e0‖ − r)₊² − d² wherever the neighbour is in its disc;
        # the robust term needs the follower's largest step (unbounded: the worst case)
        step = _at(own.step_max, ow)
        if own.bounded:
            recip = coop  # every follower's step is bounded: min(step, HUGE) is step
            b_recip = (2.0 * r * step
                       - (share * kappa) * (np.maximum(dist - r, 0.0) ** 2 - d * d))
        else:
            recip = coop & ((r == 0.0) | (step < _HUGE))
            b_recip = (2.0 * r * np.minimum(step, _HUGE)
                       - (share * kappa) * (np.maximum(dist - r, 0.0) ** 2 - d * d))
        if np.count_nonzero(recip) == recip.shape[0]:
            b = b_recip
        else:
            D = d + r
            D1 = d + r1
            b_worst = D1 * D1 - D * D - kappa * (dist * dist - D * D)
            if nB:  # disc B's centre moves on by v dt
                move = np.where(useB[:, None], vel * dt, 0.0)
                b_worst = b_worst + 2.0 * np.add.reduce(e0 * move, axis=1)
            b = np.where(recip, b_recip, b_worst)
    a = _row_a(own, ow, e0, dt)
    if own.drift is not None:
        b = b - 2.0 * np.add.reduce(e0 * _at(own.drift, ow), axis=1)
    return a, b, keep


def _next_now(dt: float) -> Arr:
    """``[dt, 0]``: one period on, and now (cached per ``dt``; not to be written)."""
    got = _NEXT_NOW_CACHE.get(dt)
    if got is None:
        got = _NEXT_NOW_CACHE[dt] = np.array([dt, 0.0])
        got.flags.writeable = False
    return got


_NEXT_NOW_CACHE: dict[float, Arr] = {}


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
    cdt = c * dt
    q = s - 0.5 * cdt - target  # ½ c dt, exactly: a power of two
    ok = q >= 0.0
    n_ok = np.count_nonzero(ok)
    if n_ok:
        w = abar * (np.sqrt(0.25 * dt * dt + 2.0 * np.maximum(q, 0.0) / abar) - 0.5 * dt)
        closing: Arr = (c - w) / dt
        if n_ok == ok.shape[0]:
            return closing
    # not enough even stopped within the period: the gap alone must reach the target
    stopped: Arr = 2.0 * (target - s + cdt) / (dt * dt)
    if not n_ok:
        return stopped
    out: Arr = np.where(ok, closing, stopped)
    return out


def _rows_second(params: SafetyParams, own: Own, owner: Index, e_pose: Arr, nb: Neighbours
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
    k = age.shape[0]
    assert own.brake is not None
    if (not np.count_nonzero(age) and np.count_nonzero(nb.cooperative) == k
            and np.count_nonzero(nb.accel_max_m_s2 < _HUGE) == k):
        # every pose fresh, every neighbour filters: the engine's and lockstep's case
        dist_all = np.sqrt(np.add.reduce(e_pose * e_pose, axis=1))
        inr = dist_all <= params.radius_m
        r: Arr | float = 0.0
        if np.count_nonzero(inr) == k:
            keep, aj, e, dist, ow = np.arange(k), nb.accel_max_m_s2, e_pose, dist_all, owner
            vj = nb.velocity_m_s
        else:
            keep = np.flatnonzero(inr)
            aj, e, dist, ow = nb.accel_max_m_s2[keep], e_pose[keep], dist_all[keep], owner[keep]
            vj = nb.velocity_m_s[keep]
        a_own = _at(own.brake, ow)
        abar = a_own + aj
        share = a_own / abar
        coincident = dist <= _TINY
        n_co = np.count_nonzero(coincident)
        ehat = e / (np.where(coincident, 1.0, dist) if n_co else dist)[:, None]
        c = -np.add.reduce(ehat * (_at(own.vel, ow) - vj), axis=1)
    else:
        smax = np.minimum(nb.speed_max_m_s, _HUGE)
        recip = nb.cooperative & (age <= params.pose_timeout_s) & (nb.accel_max_m_s2 < _HUGE)
        aj = np.where(recip, nb.accel_max_m_s2, 0.0)
        # reciprocal: the pose propagated by its velocity, inflated by ½ a τ², its velocity
        # known to within a τ; worst case: the last pose, its disc growing at its speed
        # limit, which is also how fast it may close in
        centre = np.where(recip[:, None], nb.velocity_m_s * age[:, None], 0.0)
        r_all = np.where(recip, 0.5 * aj * age * age, smax * age)
        e_all = e_pose - centre
        dist_all = np.sqrt(np.add.reduce(e_all * e_all, axis=1))
        inr = dist_all - r_all <= params.radius_m
        if np.count_nonzero(inr) == k:
            keep, r, e, dist, ow, vk, agek, smk = (np.arange(k), r_all, e_all, dist_all, owner,
                                                   nb.velocity_m_s, age, smax)
        else:
            keep = np.flatnonzero(inr)
            recip, aj, r, e, dist, ow = (recip[keep], aj[keep], r_all[keep], e_all[keep],
                                         dist_all[keep], owner[keep])
            vk, agek, smk = nb.velocity_m_s[keep], age[keep], smax[keep]
        a_own = _at(own.brake, ow)
        abar = a_own + aj
        share = np.where(recip, a_own / abar, 1.0)
        coincident = dist <= _TINY
        n_co = np.count_nonzero(coincident)
        ehat = e / (np.where(coincident, 1.0, dist) if n_co else dist)[:, None]
        ev = _at(own.vel, ow) - np.where(recip[:, None], vk, 0.0)
        c = -np.add.reduce(ehat * ev, axis=1) + aj * agek + np.where(recip, 0.0, smk)
    # held acceleration can dip the gap by ā dt²/2 inside a period: kept as margin
    s = dist - (d + r + 0.5 * abar * dt * dt)
    b = share * _min_accel(s, c, abar, kappa, dt)
    if n_co:  # no direction to go in: never satisfiable, so a brake
        b = np.where(coincident, np.inf, b)
    return ehat, b, keep


def _fence_rows(params: SafetyParams, own: Own) -> tuple[Arr, Arr, Index]:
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
        rho2 = np.add.reduce(q * q, axis=1)
        if params.order == 1:
            # h = R² − ‖q‖² is concave: the step's own −‖Δq‖² is bounded by step_max²
            a_rows.append(-2.0 * np.einsum("pd,pdm->pm", q, gain[:, :2, :]))
            b_rows.append(-kappa * (R * R - rho2) + own.step_max**2
                          + 2.0 * np.add.reduce(q * drift[:, :2], axis=1))
        else:
            assert vel is not None
            rho = np.sqrt(rho2)
            safe = np.where(rho > _TINY, rho, 1.0)
            qhat = q / safe[:, None]
            vq = vel[:, :2]
            abar = np.full(P, params.brake_accel_m_s2)
            c = np.add.reduce(qhat * vq, axis=1)  # outward speed
            # moving along the wall curves outward: |v_t|²/ρ more inward acceleration
            tang = (np.add.reduce(vq * vq, axis=1) - c * c) / safe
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



def rows(params: SafetyParams, own: Own, owner: Index, e_pose: Arr, nb: Neighbours
          ) -> tuple[Arr, Arr, Index, Index]:
    """Every row of a call: neighbours in range, then fence faces; with each row's
    owner, and the edges in range."""
    build = _rows_first if params.order == 1 else _rows_second
    a, b, keep = build(params, own, owner, e_pose, nb)
    ow = owner if keep.shape[0] == owner.shape[0] else owner[keep]  # every edge kept
    if params.fence is not None:
        fa, fb, fo = _fence_rows(params, own)
        a, b, ow = np.concatenate([a, fa]), np.concatenate([b, fb]), np.concatenate([ow, fo])
    a, b = _clean(a, b)
    return a, b, ow, keep


def _clean(a: Arr, b: Arr) -> tuple[Arr, Arr]:
    """A row that can never hold (b = +inf, NaN, a non-finite ``a``) becomes ``0 ≥ 1`` --
    the follower brakes -- so NaN never reaches the solver."""
    # a sum of squares is finite only if every term is (or it overflows: then the full
    # check)
    af = a.ravel()
    if math.isfinite(float(b.dot(b)) + float(af.dot(af))):
        return a, b
    never = ~np.isfinite(b) | ~np.isfinite(a).all(axis=1)
    return np.where(never[:, None], 0.0, a), np.where(never, 1.0, b)

"""The safety filter's quadratic program: the Euclidean projection of a command onto a
polytope in at most three dimensions (docs/safety.md, "The QP").

    minimise ‖x − u‖²  subject to  A x ≥ b,  lo ≤ x ≤ hi

Solved in two stages, chosen by measurement (bench/bench_safety.py, BENCHMARKS.md):
``u`` itself when it is feasible -- no barrier in force, the common case, checked
elementwise (no BLAS: a batch and one follower get the same bits) -- and otherwise DAQP
(Arnström, Bemporad & Axehill 2022), a dual active-set solver in C, exact for this
strictly convex QP: it ends on an active set whose KKT conditions hold, every row kept to
``PRIMAL_TOL``. The tests hold it to the enumeration. (A closed form for one active row
-- the projection onto the most violated row, kept when it meets the rest -- was
measured in front of DAQP: no faster where it hits, 80-90 % of the mixed and stale
corpora's QPs, and 7 µs slower on the crowded corpus, where it mostly misses.)

:func:`project_enum_one` solves the same QP by enumeration of active sets, independent
of DAQP, for the tests and the bench: at the optimum the multipliers can be taken on a
linearly independent set ``S`` of at most ``m`` rows (Carathéodory); a candidate
``x_S = u + A_Sᵀλ_S`` (``A_S A_Sᵀ λ_S = b_S − A_S u``) that is feasible with ``λ_S ≥ 0``
satisfies the KKT conditions, so it *is* the optimum; and ``S`` holds a row that ``u``
violates (otherwise ``‖u − x*‖² = −Σ λ_k (a_kᵀu − b_k) ≤ 0``). No feasible candidate:
the polytope is empty.
"""

from __future__ import annotations

import itertools
import math

import daqp
import numpy as np
from numpy.typing import NDArray

__all__ = ["least_violation", "project", "project_enum_one", "project_one"]

Arr = NDArray[np.float64]
Mask = NDArray[np.bool_]

#: a solution's feasibility tolerance, relative to the row's scale
RTOL = 1e-9
#: DAQP's primal feasibility tolerance (its default is 1e-6)
PRIMAL_TOL = 1e-10
#: what DAQP is told for an absent bound
_BIG = 1e30
_EYE: dict[int, Arr] = {}
_SENSE: dict[int, NDArray[np.int32]] = {}


def _eye(m: int) -> Arr:
    if m not in _EYE:
        _EYE[m] = np.eye(m)
    return _EYE[m]


def _ok(Ax: Arr, b: Arr) -> Mask:
    """Feasible to the tolerance (elementwise)."""
    return Ax - b >= -RTOL * (1.0 + np.abs(b) + np.abs(Ax))


def _daqp(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr) -> Arr | None:
    """DAQP on one follower's QP (the bounds as its simple bounds); None: infeasible (the
    caller brakes)."""
    m, n = u.shape[0], u.shape[0] + b.shape[0]
    bu = np.empty(n)
    bl = np.empty(n)
    # DAQP takes ±1e30 for "no bound"; it keeps every row to PRIMAL_TOL
    np.minimum(hi, _BIG, out=bu[:m])
    bu[m:] = _BIG
    np.maximum(lo, -_BIG, out=bl[:m])
    np.maximum(b, -_BIG, out=bl[m:])
    sense = _SENSE.get(n)
    if sense is None:
        sense = _SENSE[n] = np.zeros(n, dtype=np.int32)
    x, _, flag, _ = daqp.solve(_eye(m), -u, np.ascontiguousarray(A), bu, bl, sense,
                               primal_tol=PRIMAL_TOL)
    if flag != 1 or not math.isfinite(float(x.sum())):
        return None
    out: Arr = np.minimum(np.maximum(x, lo), hi)  # the simple bounds then hold exactly
    return out


def _solve(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr) -> tuple[Arr, bool, bool]:
    """One follower's QP, both stages (:func:`project_one`)."""
    # elementwise, not a matrix product: a batch and one follower get the same bits
    Au = np.add.reduce(A * u, axis=1)
    if np.count_nonzero(Au >= b) == b.shape[0] and all(
            lo_j <= u_j <= hi_j
            for u_j, lo_j, hi_j in zip(u.tolist(), lo.tolist(), hi.tolist(), strict=True)):
        return u, False, True
    x = _daqp(u, A, b, lo, hi)
    return (u, True, False) if x is None else (x, True, True)


def project_one(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr) -> tuple[Arr, bool, bool]:
    """Project ``u`` (m,) onto ``{x : A x ≥ b, lo ≤ x ≤ hi}``, ``A`` (N, m), ``m`` ≤ 3.

    Returns ``(x, changed, feasible)``: ``changed`` is False exactly when ``u`` was
    feasible (``x`` is then ``u`` itself, bit for bit); ``feasible`` False: empty (``x``
    is then ``u``, for the caller to replace). No NaN for finite inputs.
    """
    return _solve(u, A, b, lo, hi)


def project(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr) -> tuple[Arr, Mask, Mask]:
    """:func:`project_one` for a batch, by the same stages: ``u`` (B, m), ``A`` (B, N, m),
    ``b`` (B, N) (a padding row has ``a = 0``, ``b = −inf``), ``lo``/``hi`` (B, m).
    Returns ``x`` (B, m), ``changed`` and ``feasible`` (B,). Each follower gets what
    :func:`project_one` gives it with its live rows, bit for bit."""
    x = u.copy()
    Au = np.add.reduce(A * u[:, None, :], axis=2)
    changed = ~((Au >= b).all(axis=1) & (u >= lo).all(axis=1) & (u <= hi).all(axis=1))
    feasible = np.ones(u.shape[0], dtype=bool)
    for i in np.flatnonzero(changed).tolist():
        live = b[i] > -np.inf
        xi, changed[i], ok = _solve(u[i], A[i][live], b[i][live], lo[i], hi[i])
        if not ok:
            feasible[i] = False
        else:
            x[i] = xi
    return x, changed, feasible


def least_violation(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr, weight: float = 1e-6) -> Arr:
    """When no command meets every row: the command within ``lo``/``hi`` that breaks the
    rows least, ``min Σ max(0, b_k − a_kᵀx)² + weight ‖x − u‖²`` (slack variables, one
    DAQP solve; always feasible). For a plant whose drift no input can stop."""
    m, n = u.shape[0], b.shape[0]
    if n == 0:
        out: Arr = np.clip(u, lo, hi)
        return out
    H = np.diag(np.concatenate([np.full(m, weight), np.ones(n)]))
    f = np.concatenate([-weight * u, np.zeros(n)])
    Ab = np.ascontiguousarray(np.concatenate([A, np.eye(n)], axis=1))
    bu = np.concatenate([np.minimum(hi, _BIG), np.full(n, _BIG), np.full(n, _BIG)])
    bl = np.concatenate([np.maximum(lo, -_BIG), np.zeros(n), np.maximum(b, -_BIG)])
    x, _, flag, _ = daqp.solve(H, f, Ab, bu, bl, np.zeros(m + 2 * n, dtype=np.int32))
    if flag != 1 or not np.isfinite(x[:m]).all():
        out = np.clip(u, lo, hi)
        return out
    out = np.clip(x[:m], lo, hi)
    return out


# ---------------------------------------------------------------------------- reference


def _with_box(A: Arr, b: Arr, lo: Arr, hi: Arr) -> tuple[Arr, Arr]:
    """(N, m) rows plus the finite input bounds as rows."""
    eye = _eye(lo.shape[0])
    keep_lo, keep_hi = np.isfinite(lo), np.isfinite(hi)
    return (np.concatenate([A, eye[keep_lo], -eye[keep_hi]]),
            np.concatenate([b, lo[keep_lo], -hi[keep_hi]]))


def _candidates(AS: Arr, r: Arr) -> tuple[Arr, Mask]:
    """λ (K, s) for the sets of rows ``AS`` (K, s, m) with residuals ``r`` (K, s), and
    which sets are linearly independent with ``λ ≥ 0``."""
    if AS.shape[1] == 1:
        lam = r / np.einsum("ksm,ksm->ks", AS, AS)
        return lam, lam[:, 0] >= -1e-12
    G = np.einsum("ksm,ktm->kst", AS, AS)
    keep = np.linalg.det(G) > 1e-12 * np.prod(np.einsum("kss->ks", G), axis=1)
    lam = np.zeros_like(r)
    if keep.any():
        lam[keep] = np.linalg.solve(G[keep], r[keep][..., None])[..., 0]
    return lam, keep & (lam >= -1e-12).all(axis=1)


def project_enum_one(u: Arr, A: Arr, b: Arr, lo: Arr, hi: Arr) -> tuple[Arr, bool, bool]:
    """:func:`project_one` by enumeration of active sets alone (module docstring): exact,
    independent of DAQP, cubic in the rows in three dimensions."""
    if (A @ u >= b).all() and (u >= lo).all() and (u <= hi).all():
        return u, False, True
    Af, bf = _with_box(A, b, lo, hi)
    N, m = Af.shape
    Au = Af @ u
    viol = Au < bf
    usable = np.add.reduce(Af * Af, axis=1) > 0.0
    for size in range(1, m + 1):
        combos = np.array(list(itertools.combinations(range(N), size)),
                          dtype=np.int64).reshape(-1, size)
        sets = combos[viol[combos].any(axis=1) & usable[combos].all(axis=1)]
        if sets.shape[0] == 0:
            continue
        AS = Af[sets]
        lam, keep = _candidates(AS, bf[sets] - Au[sets])
        if not keep.any():
            continue
        cand = u + np.einsum("ks,ksm->km", lam[keep], AS[keep])
        ok = _ok(cand @ Af.T, bf).all(axis=1)
        if ok.any():
            return cand[int(np.argmax(ok))], True, True
    return u, True, False

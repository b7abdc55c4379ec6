"""Containment metrics: pure numpy functions, no I/O.

The hull distance is the exact Euclidean distance from a point to the convex hull of
the leaders' positions (Wolfe's min-norm-point algorithm in general, closed forms in
1-D and 2-D). The containment target ``W = -L_FF^{-1} L_RF`` is the paper's: follower
``i`` converges to ``sum_k W[i, k] v_k``.

Shapes are in the docstrings; every array is ``float64``. Functions raise
:class:`ValueError` on shapes that do not fit and :class:`~agent.errors.GraphError`
when the follower block of the Laplacian is singular.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping, Sequence
from typing import Final

import numpy as np
from numpy.typing import ArrayLike, NDArray

from agent.errors import GraphError

__all__ = [
    "containment_error",
    "containment_target",
    "hull_distance",
    "hull_distances",
    "iae",
    "laplacian_blocks",
    "min_inter_event",
    "settle_time",
    "weight_matrices",
]

FloatArray = NDArray[np.float64]

# Stop when no vertex improves on x: ||x||^2 - <x, p_j> <= _WOLFE_REL ||x||^2 plus the
# rounding of <x, p_j>. Wolfe's own Z1 is relative to max ||p||^2, which stops early by
# up to sqrt(Z1) times the hull's size when the point is close to the hull.
_WOLFE_REL: Final = 1e-12
_EPS: Final = float(np.finfo(np.float64).eps)
# Barycentric weights at or below this are dropped from the corral (his Z2).
_WEIGHT_TOL: Final = 1e-14
# Distances below this many ulps of the problem's scale are rounding noise, reported as 0.
_ZERO_ULPS: Final = 64.0
# Rows of the 2-D batch are processed in blocks of about this many (row, face) pairs.
_BLOCK_ELEMS: Final = 1 << 20


def _as_points(vertices: ArrayLike, d: int, name: str = "vertices") -> FloatArray:
    v = np.asarray(vertices, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != d or v.shape[0] < 1:
        raise ValueError(f"{name}: expected shape (m>=1, {d}), found {v.shape}")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{name}: non-finite entries")
    return v


def _affine_min(q: FloatArray) -> FloatArray:
    """Coefficients ``mu`` (s,) with ``sum(mu) == 1`` minimising ``||mu @ q||`` over the
    affine hull of the rows of ``q`` (s, d). Affinely dependent rows give the
    least-norm coefficients."""
    s = q.shape[0]
    if s == 1:
        return np.ones(1)
    q0 = q[0]
    dirs = q[1:] - q0
    y, *_ = np.linalg.lstsq(dirs.T, -q0, rcond=None)
    mu = np.empty(s)
    mu[0] = 1.0 - y.sum()
    mu[1:] = y
    return mu


def _min_norm_point(p: FloatArray, zero: float) -> FloatArray:
    """Wolfe (1976): the point of least norm in the convex hull of the rows of ``p``
    (m, d). Finite: each major cycle strictly lowers the norm over a new corral. A
    point shorter than ``zero`` is returned as soon as it is found (the origin is in
    the hull up to rounding)."""
    sq = np.einsum("ij,ij->i", p, p)
    reach = float(np.sqrt(sq.max()))
    corral = [int(np.argmin(sq))]
    lam = np.ones(1)
    x = p[corral[0]].copy()
    for _ in range(50 * (p.shape[0] + p.shape[1])):
        xx = float(x @ x)
        norm = float(np.sqrt(xx))
        if norm <= zero:
            break
        dots = p @ x
        j = int(np.argmin(dots))
        if xx - float(dots[j]) <= _WOLFE_REL * xx + 16 * _EPS * norm * reach or j in corral:
            break
        corral.append(j)
        lam = np.append(lam, 0.0)
        while True:  # minor cycles: at most len(corral) of them, each drops a point
            mu = _affine_min(p[corral])
            if np.all(mu > _WEIGHT_TOL):
                lam = mu
                break
            step = lam - mu
            blocking = (mu <= _WEIGHT_TOL) & (step > 0.0)
            theta = float(np.min(lam[blocking] / step[blocking])) if blocking.any() else 0.0
            lam = theta * mu + (1.0 - theta) * lam
            keep = lam > _WEIGHT_TOL
            if not keep.any():
                keep[int(np.argmax(lam))] = True
            corral = [c for c, k in zip(corral, keep, strict=True) if k]
            lam = lam[keep] / lam[keep].sum()
        x = lam @ p[corral]
    return np.asarray(x, dtype=np.float64)


def hull_distance(point: ArrayLike, vertices: ArrayLike) -> float:
    """Euclidean distance from ``point`` (d,) to the convex hull of ``vertices`` (m, d).

    Exact up to rounding: 0 inside or on the hull. Degenerate hulls (duplicate or
    collinear vertices, m < d + 1, m == 1) are fine.
    """
    p = np.asarray(point, dtype=np.float64)
    if p.ndim != 1 or p.shape[0] < 1:
        raise ValueError(f"point: expected shape (d,), found {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError("point: non-finite entries")
    v = _as_points(vertices, p.shape[0])
    if p.shape[0] == 1:
        return float(max(v[:, 0].min() - p[0], p[0] - v[:, 0].max(), 0.0))
    shifted = v - p
    if v.shape[0] == 1:
        return float(np.linalg.norm(shifted[0]))
    zero = _ZERO_ULPS * _EPS * max(float(np.abs(v).max()), float(np.abs(p).max()), 1.0)
    dist = float(np.linalg.norm(_min_norm_point(shifted, zero)))
    return 0.0 if dist <= zero else dist


def _hull_distances_2d(p: FloatArray, v: FloatArray) -> FloatArray:
    """Exact 2-D batch: 0 if the point lies strictly inside a triangle of vertices
    (Carathéodory), else the least distance to a segment between two vertices; the
    nearest hull point of an outside point lies on such a segment."""
    t, m, _ = v.shape
    if m == 1:
        return np.asarray(np.linalg.norm(v[:, 0] - p, axis=1), dtype=np.float64)
    ii, jj = np.triu_indices(m, k=1)
    tri = np.array(list(itertools.combinations(range(m), 3)), dtype=np.intp).reshape(-1, 3)
    out = np.empty(t)
    block = max(1, _BLOCK_ELEMS // max(len(ii), len(tri)))
    for lo in range(0, t, block):
        pb, vb = p[lo : lo + block, None, :], v[lo : lo + block]
        a, b = vb[:, ii], vb[:, jj]
        ab, ap = b - a, pb - a
        den = np.einsum("tkd,tkd->tk", ab, ab)
        num = np.einsum("tkd,tkd->tk", ap, ab)
        s = np.clip(np.divide(num, den, out=np.zeros_like(num), where=den > 0.0), 0.0, 1.0)
        dist = np.linalg.norm(ap - s[..., None] * ab, axis=2).min(axis=1)
        if len(tri):
            ta, tb, tc = vb[:, tri[:, 0]], vb[:, tri[:, 1]], vb[:, tri[:, 2]]
            c1 = _cross(tb - ta, pb - ta)
            c2 = _cross(tc - tb, pb - tb)
            c3 = _cross(ta - tc, pb - tc)
            pos = (c1 > 0) & (c2 > 0) & (c3 > 0)
            neg = (c1 < 0) & (c2 < 0) & (c3 < 0)
            inside = (pos | neg).any(axis=1)
            dist[inside] = 0.0
        ref = np.maximum(np.abs(vb).max(axis=(1, 2)), np.abs(pb).max(axis=(1, 2)))
        dist[dist <= _ZERO_ULPS * _EPS * np.maximum(ref, 1.0)] = 0.0
        out[lo : lo + block] = dist
    return out


def _cross(a: FloatArray, b: FloatArray) -> FloatArray:
    return np.asarray(a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0], dtype=np.float64)


def hull_distances(points: ArrayLike, vertices: ArrayLike) -> FloatArray:
    """Row-wise :func:`hull_distance`: ``points`` (T, d), ``vertices`` (T, m, d) -> (T,).

    1-D and 2-D are vectorised closed forms (fast enough for ~10^5 rows per second with
    a handful of vertices); other dimensions run Wolfe's algorithm row by row.
    """
    p = np.asarray(points, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < 1:
        raise ValueError(f"points: expected shape (T, d), found {p.shape}")
    t, d = p.shape
    if v.ndim != 3 or v.shape[0] != t or v.shape[2] != d or v.shape[1] < 1:
        raise ValueError(f"vertices: expected shape ({t}, m>=1, {d}), found {v.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(v))):
        raise ValueError("points/vertices: non-finite entries")
    if t == 0:
        return np.zeros(0)
    if d == 1:
        lo, hi = v[:, :, 0].min(axis=1), v[:, :, 0].max(axis=1)
        return np.asarray(np.maximum(np.maximum(lo - p[:, 0], p[:, 0] - hi), 0.0))
    if d == 2:
        return _hull_distances_2d(p, v)
    return np.array([hull_distance(p[k], v[k]) for k in range(t)])


def weight_matrices(
    weights: Mapping[str, Mapping[str, float]],
    followers: Sequence[str],
    leaders: Sequence[str],
) -> tuple[FloatArray, FloatArray]:
    """Split per-follower in-weights (``weights[follower][sender]``) into ``A`` (p, p),
    ``A[i, j] = a_ij`` from follower j to follower i, and ``B`` (p, q),
    ``B[i, k] = b_ki`` from leader k to follower i. Unknown senders are a ValueError."""
    fidx = {f: i for i, f in enumerate(followers)}
    lidx = {k: i for i, k in enumerate(leaders)}
    a = np.zeros((len(followers), len(followers)))
    b = np.zeros((len(followers), len(leaders)))
    for follower, row in weights.items():
        if follower not in fidx:
            raise ValueError(f"weights: unknown follower {follower!r}")
        i = fidx[follower]
        for sender, w in row.items():
            if sender in fidx:
                a[i, fidx[sender]] = w
            elif sender in lidx:
                b[i, lidx[sender]] = w
            else:
                raise ValueError(f"weights of {follower!r}: unknown sender {sender!r}")
    return a, b


def laplacian_blocks(a_ff: ArrayLike, b_rf: ArrayLike) -> tuple[FloatArray, FloatArray]:
    """The paper's ``L_FF`` (p, p) and ``L_RF`` (p, q) from the weights of
    :func:`weight_matrices`: ``L_FF[i, i]`` is the sum of all in-weights of follower i
    (from followers and leaders), ``L_FF[i, j] = -a_ij``, ``L_RF[i, k] = -b_ki``."""
    a = np.array(a_ff, dtype=np.float64)
    b = np.asarray(b_rf, dtype=np.float64)
    p = a.shape[0] if a.ndim == 2 else -1
    if a.shape != (p, p):
        raise ValueError(f"a_ff: expected a square (p, p) matrix, found {a.shape}")
    if b.ndim != 2 or b.shape[0] != p:
        raise ValueError(f"b_rf: expected shape ({p}, q), found {b.shape}")
    if (a < 0).any() or (b < 0).any():
        raise ValueError("a_ff/b_rf: coupling weights must be nonnegative")
    np.fill_diagonal(a, 0.0)
    l_ff = np.diag(a.sum(axis=1) + b.sum(axis=1)) - a
    return l_ff, -b


def containment_target(a_ff: ArrayLike, b_rf: ArrayLike) -> FloatArray:
    """``W = -L_FF^{-1} L_RF`` (p, q): nonnegative, rows sum to 1.

    Raises :class:`GraphError` naming the followers (by index) that no leader reaches,
    which is exactly when ``L_FF`` is singular.
    """
    l_ff, l_rf = laplacian_blocks(a_ff, b_rf)
    p = l_ff.shape[0]
    reached = l_rf.sum(axis=1) < 0
    adj = -l_ff + np.diag(np.diag(l_ff))
    while True:
        grown = reached | (adj[:, reached] > 0).any(axis=1)
        if (grown == reached).all():
            break
        reached = grown
    if not reached.all():
        missing = [int(i) for i in np.flatnonzero(~reached)]
        raise GraphError(
            f"L_FF is singular: followers {missing} (of {p}) have no directed path from a leader"
        )
    w = np.linalg.solve(l_ff, -l_rf)
    return np.asarray(np.clip(w, 0.0, None), dtype=np.float64)


def containment_error(x: ArrayLike, v: ArrayLike, w: ArrayLike) -> float:
    """``||x - (W ⊗ I_n) v||`` over the stacked vectors: ``x`` (p, n), ``v`` (q, n),
    ``W`` (p, q)."""
    xa = np.asarray(x, dtype=np.float64)
    va = np.asarray(v, dtype=np.float64)
    wa = np.asarray(w, dtype=np.float64)
    if xa.ndim != 2 or va.ndim != 2 or xa.shape[1] != va.shape[1]:
        raise ValueError(f"x (p, n) and v (q, n): found {xa.shape} and {va.shape}")
    if wa.shape != (xa.shape[0], va.shape[0]):
        raise ValueError(f"W: expected shape {(xa.shape[0], va.shape[0])}, found {wa.shape}")
    return float(np.linalg.norm(xa - wa @ va))


def settle_time(
    t: ArrayLike, hull_dist_max: ArrayLike, frac: float = 0.02
) -> float | None:
    """The last time ``t`` (s) at which ``hull_dist_max`` exceeds ``frac`` times its
    initial value; 0.0 if the initial value is 0, None if it still exceeds at the last
    sample (never settles). NaN counts as exceeding."""
    ta = np.asarray(t, dtype=np.float64)
    h = np.asarray(hull_dist_max, dtype=np.float64)
    if ta.ndim != 1 or ta.shape != h.shape or ta.shape[0] == 0:
        raise ValueError(f"t and hull_dist_max: expected equal shapes (T>=1,), found {ta.shape}, {h.shape}")
    if h[0] == 0.0:
        return 0.0
    exceeds = ~(h <= frac * h[0])
    if exceeds[-1]:
        return None
    return float(ta[np.flatnonzero(exceeds)[-1]])


def iae(t: ArrayLike, err: ArrayLike, dt_s: float | None = None) -> float:
    """Integral of absolute error by the rectangle rule, ``sum(|err|) * dt``: each sample
    holds over one control period ``dt_s`` (default: the median spacing of ``t``)."""
    ta = np.asarray(t, dtype=np.float64)
    e = np.asarray(err, dtype=np.float64)
    if ta.ndim != 1 or ta.shape != e.shape:
        raise ValueError(f"t and err: expected equal shapes (T,), found {ta.shape}, {e.shape}")
    if dt_s is None:
        if ta.shape[0] < 2:
            return 0.0
        dt_s = float(np.median(np.diff(ta)))
    return float(np.abs(e).sum() * dt_s)


def min_inter_event(times: ArrayLike) -> float | None:
    """Least spacing (s) between consecutive event times; None with fewer than two."""
    ta = np.sort(np.asarray(times, dtype=np.float64).ravel())
    if ta.shape[0] < 2:
        return None
    return float(np.diff(ta).min())

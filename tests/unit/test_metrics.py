"""Containment metrics against independent references."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp
from scipy.optimize import minimize

from agent import metrics
from agent.errors import GraphError


def brute_force_distance(point: np.ndarray, vertices: np.ndarray) -> float:
    """Least distance to the relative interior of every simplex of vertices (at most
    d + 1 of them, Carathéodory): the nearest hull point lies in one of them."""
    m, d = vertices.shape
    best = math.inf
    for size in range(1, min(m, d + 1) + 1):
        for subset in itertools.combinations(range(m), size):
            s = vertices[list(subset)]
            base, dirs = s[0], s[1:] - s[0]
            if size == 1:
                coef, proj = np.ones(1), base
            else:
                y, *_ = np.linalg.lstsq(dirs.T, point - base, rcond=None)
                coef = np.concatenate([[1 - y.sum()], y])
                proj = base + dirs.T @ y
            if (coef >= -1e-12).all():
                best = min(best, float(np.linalg.norm(point - proj)))
    return best


def slsqp_distance(point: np.ndarray, vertices: np.ndarray) -> float:
    m = vertices.shape[0]
    res = minimize(
        lambda lam: float(np.sum((lam @ vertices - point) ** 2)),
        np.full(m, 1.0 / m),
        jac=lambda lam: 2.0 * vertices @ (lam @ vertices - point),
        bounds=[(0.0, 1.0)] * m,
        constraints=[{"type": "eq", "fun": lambda lam: lam.sum() - 1.0}],
        method="SLSQP",
        options={"ftol": 1e-16, "maxiter": 1000},
    )
    return float(np.linalg.norm(np.clip(res.x, 0, None) / np.clip(res.x, 0, None).sum()
                                @ vertices - point))


# Coarse integer grids make duplicates, collinear and coplanar vertices common.
coord = st.one_of(
    st.integers(-3, 3).map(float),
    st.floats(-10, 10, allow_nan=False, allow_infinity=False, width=32),
)


@st.composite
def problems(draw: st.DrawFn, dims: tuple[int, ...] = (1, 2, 3, 4)) -> tuple[np.ndarray, np.ndarray]:
    d = draw(st.sampled_from(dims))
    m = draw(st.integers(1, 6))
    vertices = draw(hnp.arrays(np.float64, (m, d), elements=coord))
    point = draw(hnp.arrays(np.float64, (d,), elements=coord))
    return point, vertices


def _scale(point: np.ndarray, vertices: np.ndarray) -> float:
    return 1.0 + float(np.abs(vertices).max()) + float(np.abs(point).max())


@settings(max_examples=400, deadline=None)
@given(problems())
def test_hull_distance_matches_brute_force(problem: tuple[np.ndarray, np.ndarray]) -> None:
    point, vertices = problem
    got = metrics.hull_distance(point, vertices)
    ref = brute_force_distance(point, vertices)
    assert got == pytest.approx(ref, abs=1e-10 * _scale(point, vertices), rel=1e-7)


@settings(max_examples=100, deadline=None)
@given(problems(dims=(2, 3)))
def test_hull_distance_matches_slsqp(problem: tuple[np.ndarray, np.ndarray]) -> None:
    point, vertices = problem
    got = metrics.hull_distance(point, vertices)
    ref = slsqp_distance(point, vertices)
    # the SLSQP point is feasible, so it can only be farther; it is rarely much farther
    assert got <= ref + 1e-9 * _scale(point, vertices)
    assert got == pytest.approx(ref, abs=1e-5 * _scale(point, vertices))


@settings(max_examples=150, deadline=None)
@given(st.integers(1, 6), st.integers(1, 7), st.sampled_from((1, 2, 3)), st.data())
def test_batched_matches_single(m: int, rows: int, d: int, data: st.DataObject) -> None:
    vertices = data.draw(hnp.arrays(np.float64, (rows, m, d), elements=coord))
    points = data.draw(hnp.arrays(np.float64, (rows, d), elements=coord))
    got = metrics.hull_distances(points, vertices)
    want = [metrics.hull_distance(points[k], vertices[k]) for k in range(rows)]
    assert got.shape == (rows,)
    assert got == pytest.approx(want, abs=1e-9 * _scale(points, vertices))


TRIANGLE = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])


@pytest.mark.parametrize(
    ("point", "expected"),
    [
        ((1.0, 1.0), 0.0),  # inside
        ((2.0, 0.0), 0.0),  # on an edge
        ((4.0, 0.0), 0.0),  # a vertex
        ((-3.0, -4.0), 5.0),  # nearest to a vertex
        ((2.0, -2.0), 2.0),  # nearest to an edge
        ((4.0, 3.0), 12.0 / 5.0),  # beyond the hypotenuse 3x + 4y = 12
    ],
)
def test_triangle_known_values(point: tuple[float, float], expected: float) -> None:
    assert metrics.hull_distance(point, TRIANGLE) == pytest.approx(expected, abs=1e-12)
    batch = metrics.hull_distances(np.array([point]), TRIANGLE[None])
    assert batch[0] == pytest.approx(expected, abs=1e-12)


def test_degenerate_hulls() -> None:
    line = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [1.0, 1.0]])
    assert metrics.hull_distance((0.0, 2.0), line) == pytest.approx(math.sqrt(2))
    assert metrics.hull_distance((3.0, 3.0), line) == pytest.approx(math.sqrt(2))
    assert metrics.hull_distance((1.5, 1.5), line) == 0.0
    assert metrics.hull_distance((1.0, 2.0, 2.0), [[1.0, 0.0, 0.0]]) == pytest.approx(math.sqrt(8))
    assert metrics.hull_distance((5.0,), [[1.0], [-2.0]]) == 4.0
    assert metrics.hull_distance((0.0,), [[1.0], [-2.0]]) == 0.0


@pytest.mark.parametrize("delta", [1e-3, 1e-7, 1e-11])
def test_small_distances_are_relatively_exact(delta: float) -> None:
    """Stopping rules relative to the hull's size would return the wrong face here."""
    triangle = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.3, 0.3, 0.0]])
    assert metrics.hull_distance((0.2, 0.3, delta), triangle) == pytest.approx(delta, rel=1e-6)
    sliver = np.array([[-2.8965934e-07, 0.0], [0.0, 0.0], [1.0, -1.0]])
    near = np.array([0.0, -2.8965934e-07])
    assert metrics.hull_distance(near, sliver) == pytest.approx(
        metrics.hull_distances(near[None], sliver[None])[0], rel=1e-6
    )
    assert metrics.hull_distance(near, sliver) < 1e-13


def test_far_point_in_3d_square() -> None:
    square = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], dtype=float)
    assert metrics.hull_distance((0.5, 0.5, 7.0), square) == pytest.approx(7.0)
    assert metrics.hull_distance((2.0, 2.0, 1.0), square) == pytest.approx(math.sqrt(3))


def test_shape_errors_say_what_was_expected() -> None:
    with pytest.raises(ValueError, match=r"expected shape \(m>=1, 2\)"):
        metrics.hull_distance((0.0, 0.0), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="expected shape"):
        metrics.hull_distances(np.zeros((4, 2)), np.zeros((3, 3, 2)))
    with pytest.raises(ValueError, match="non-finite"):
        metrics.hull_distance((math.nan, 0.0), TRIANGLE)


def test_containment_target_by_hand() -> None:
    # L1 -> F1 -> F2; L1 and L2 -> F3 equally; F4 listens to F2 (weight 1) and F3 (weight 3)
    weights = {
        "F1": {"L1": 2.0},
        "F2": {"F1": 1.0},
        "F3": {"L1": 1.0, "L2": 1.0},
        "F4": {"F2": 1.0, "F3": 3.0},
    }
    a, b = metrics.weight_matrices(weights, ("F1", "F2", "F3", "F4"), ("L1", "L2"))
    w = metrics.containment_target(a, b)
    assert w == pytest.approx(np.array([[1, 0], [1, 0], [0.5, 0.5], [0.625, 0.375]]))


def test_laplacian_blocks_follow_the_paper() -> None:
    a = np.array([[0.0, 2.0], [1.0, 0.0]])
    b = np.array([[0.5, 0.0], [0.0, 3.0]])
    l_ff, l_rf = metrics.laplacian_blocks(a, b)
    assert l_ff == pytest.approx(np.array([[2.5, -2.0], [-1.0, 4.0]]))
    assert l_rf == pytest.approx(-b)


@settings(max_examples=100, deadline=None)
@given(st.integers(1, 6), st.integers(1, 4), st.data())
def test_containment_target_is_row_stochastic(p: int, q: int, data: st.DataObject) -> None:
    weight = st.floats(0.0, 5.0)
    a = data.draw(hnp.arrays(np.float64, (p, p), elements=weight))
    b = data.draw(hnp.arrays(np.float64, (p, q), elements=weight))
    b[:, 0] += 0.1  # every follower hears leader 0: L_FF is nonsingular
    w = metrics.containment_target(a, b)
    assert (w >= 0).all()
    assert w.sum(axis=1) == pytest.approx(np.ones(p))
    l_ff, l_rf = metrics.laplacian_blocks(a, b)
    assert l_ff @ w == pytest.approx(-l_rf, abs=1e-9)


def test_unreached_follower_is_a_graph_error() -> None:
    a = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 1.0], [0.0, 1.0, 0.0]])
    b = np.array([[1.0], [0.0], [0.0]])
    metrics.containment_target(a, b)  # F2 and F3 are reached through F1
    a[1, 0] = 0.0
    with pytest.raises(GraphError, match=r"followers \[1, 2\]"):
        metrics.containment_target(a, b)


def test_unknown_sender_is_named() -> None:
    with pytest.raises(ValueError, match="'X9'"):
        metrics.weight_matrices({"F1": {"X9": 1.0}}, ("F1",), ("L1",))


def test_containment_error_is_the_stacked_norm() -> None:
    rng = np.random.default_rng(1)
    x, v = rng.normal(size=(3, 4)), rng.normal(size=(2, 4))
    w = np.array([[1.0, 0.0], [0.5, 0.5], [0.2, 0.8]])
    stacked = x.ravel() - np.kron(w, np.eye(4)) @ v.ravel()
    assert metrics.containment_error(x, v, w) == pytest.approx(np.linalg.norm(stacked))


@pytest.mark.parametrize(
    ("h", "expected"),
    [
        ([1.0, 0.5, 0.1, 0.01, 0.005], 0.2),
        ([1.0, 0.01, 0.5, 0.01, 0.0], 0.2),
        ([1.0, 0.5, 0.1, 0.05, 0.03], None),
        ([0.0, 1.0, 0.0, 0.0, 0.0], 0.0),
        ([1.0, math.nan, 0.0, 0.0, 0.0], 0.1),
    ],
)
def test_settle_time(h: list[float], expected: float | None) -> None:
    t = np.arange(5) * 0.1
    got = metrics.settle_time(t, np.array(h))
    assert got == (pytest.approx(expected) if expected is not None else None)


def test_iae_and_min_inter_event() -> None:
    t = np.arange(4) * 0.5
    assert metrics.iae(t, np.array([1.0, -2.0, 3.0, 0.0])) == pytest.approx(3.0)
    assert metrics.iae(t, np.ones(4), dt_s=0.1) == pytest.approx(0.4)
    assert metrics.min_inter_event([0.3, 0.0, 1.0, 0.35]) == pytest.approx(0.05)
    assert metrics.min_inter_event([1.0]) is None

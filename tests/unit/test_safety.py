"""The safety filter (agent/safety.py): its QP, its barrier conditions, closed loops of
single and double integrators, stale and silent neighbours, the fence, braking.

The barrier conditions are restated here from docs/safety.md, not taken from the module,
so a wrong row in the module fails them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from agent._safety_qp import project, project_enum_one, project_one
from agent.errors import SafetyError
from agent.safety import (
    Fence,
    Neighbours,
    SafetyParams,
    filter_batch,
    filter_command,
    gram_of,
)

Arr = NDArray[np.float64]

DT = 0.01
VEL = SafetyParams(d_safe_m=0.5, radius_m=3.0, alpha_per_s=5.0, pose_timeout_s=1.0, dt_s=DT,
                   u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0))
ACC = SafetyParams(d_safe_m=0.5, radius_m=5.0, alpha_per_s=3.0, pose_timeout_s=1.0, dt_s=DT,
                   order=2, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0))


def _nb(pos: Arr, vel: Arr | None = None, age: float | Arr = 0.0, speed: float = 2.0,
        accel: float = 2.0, coop: bool = True) -> Neighbours:
    pos = np.atleast_2d(np.asarray(pos, dtype=np.float64))
    k = pos.shape[0]
    return Neighbours(pos, np.zeros_like(pos) if vel is None else np.atleast_2d(vel),
                      np.broadcast_to(np.asarray(age, dtype=np.float64), (k,)).copy(),
                      np.full(k, speed), np.full(k, accel), np.full(k, coop))


# ---------------------------------------------------------------------------- the QP

_problem = st.integers(1, 3).flatmap(lambda m: st.tuples(
    st.just(m), st.integers(0, 10), st.integers(0, 2**32 - 1), st.booleans()))


@settings(max_examples=150, deadline=None)
@given(_problem)
def test_qp_matches_enumeration(problem: tuple[int, int, int, bool]) -> None:
    """DAQP (the filter's solver) and the enumeration of active sets (independent of it)
    give the same projection, and agree on which problems are empty."""
    m, N, seed, bounded = problem
    rng = np.random.default_rng(seed)
    A, b = rng.normal(size=(N, m)), rng.normal(size=N) - rng.uniform(0, 2)
    lo, hi = (-rng.uniform(0.5, 3, m), rng.uniform(0.5, 3, m)) if bounded else (
        np.full(m, -np.inf), np.full(m, np.inf))
    u = 3 * rng.normal(size=m)
    x, changed, ok = project_one(u, A, b, lo, hi)
    xe, changed_e, ok_e = project_enum_one(u, A, b, lo, hi)
    assert (changed, ok) == (changed_e, ok_e)
    if ok:
        np.testing.assert_allclose(x, xe, atol=1e-7)
        assert (A @ x >= b - 1e-7).all() and (x >= lo).all() and (x <= hi).all()
    if not changed:
        assert x is u


def test_qp_batch_equals_one_by_one() -> None:
    rng = np.random.default_rng(7)
    B, N, m = 40, 6, 2
    A, b = rng.normal(size=(B, N, m)), rng.normal(size=(B, N)) - 1.0
    b[:, -1] = -np.inf  # padding rows
    A[:, -1] = 0.0
    u, lo, hi = 3 * rng.normal(size=(B, m)), np.full((B, m), -2.0), np.full((B, m), 2.0)
    x, changed, ok = project(u, A, b, lo, hi)
    for i in range(B):
        xi, ci, oki = project_one(u[i], A[i, :-1], b[i, :-1], lo[i], hi[i])
        assert (changed[i], ok[i]) == (ci, oki)
        if oki:
            np.testing.assert_array_equal(x[i], xi)


# ---------------------------------------------------------------------------- property


@settings(max_examples=120, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(1, 12), st.sampled_from([1, 2, 3]),
       st.booleans())
def test_filtered_command_satisfies_every_barrier(seed: int, k: int, dim: int,
                                                  fenced: bool) -> None:
    """Random positions, neighbours and commands, first order: every neighbour in range
    and every fence face gets ``2 eᵀΔp ≥ −½ α dt h`` (``h = ‖e‖² − d²``) and the box
    ``sign (p + Δp − bound) ≥ (1 − α dt) sign (p − bound)``, within the input limits; the
    command is returned untouched when it already satisfies them all; and with every
    follower in a safe state the problem is never infeasible (``u = 0`` is safe)."""
    rng = np.random.default_rng(seed)
    d, R, alpha = 0.5, 3.0, 5.0
    fence = Fence(lo_m=(-4.0,) * dim, hi_m=(4.0,) * dim, margin_m=0.5) if fenced else None
    params = SafetyParams(d_safe_m=d, radius_m=R, alpha_per_s=alpha, pose_timeout_s=1.0,
                          dt_s=DT, u_lo=(-2.0,) * dim, u_hi=(2.0,) * dim, fence=fence)
    pos = rng.uniform(-3.4, 3.4, dim)
    others = pos + rng.normal(size=(k, dim)) * 1.5
    e = pos - others
    assume((np.linalg.norm(e, axis=1) > d).all())
    u = rng.uniform(-2.5, 2.5, dim) if rng.random() < 0.8 else rng.uniform(-0.01, 0.01, dim)
    out = filter_command(params, pos, u, _nb(others))
    assert np.isfinite(out.u).all() and not out.infeasible
    kappa = alpha * DT
    near = np.linalg.norm(e, axis=1) <= R
    h = (e * e).sum(axis=1) - d * d

    def holds(v: Arr, tol: float) -> bool:
        ok = bool((2 * (e[near] @ (DT * v)) >= -0.5 * kappa * h[near] - tol).all())
        ok &= bool((np.abs(v) <= 2.0 + max(tol, 0.0)).all())
        if fence is not None:
            lo, hi = -3.5, 3.5
            ok &= bool((pos + DT * v - lo >= (1 - kappa) * (pos - lo) - tol).all())
            ok &= bool((hi - pos - DT * v >= (1 - kappa) * (hi - pos) - tol).all())
        return ok

    assert holds(out.u, 1e-9)
    if holds(u, -1e-9):  # u meets them all (with room to spare for rounding): untouched
        assert not out.active
        np.testing.assert_array_equal(out.u, u)
    assert out.active == (not np.array_equal(out.u, u))


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 12))
def test_lti_swarm_keeps_the_discrete_barrier(seed: int, p: int) -> None:
    """An LTI plant through its exact one-period map (``drift``, ``gain``), every follower
    filtering (the batch): after the period every pair has ``h' ≥ (1 − α dt) h`` -- the
    discrete-time barrier condition, exactly, not to first order in dt."""
    rng = np.random.default_rng(seed)
    dt, d, alpha = 0.05, 0.3, 4.0
    params = SafetyParams(d_safe_m=d, radius_m=2.0, alpha_per_s=alpha, pose_timeout_s=1.0,
                          dt_s=dt)
    x = rng.uniform(-2, 2, (p, 2))
    diff = x[:, None] - x[None]
    dist = np.sqrt((diff**2).sum(axis=2)) + np.eye(p) * 1e9
    assume(dist.min() > d)
    # each follower a random 2-state plant with one input: x' = Ad x + Bd u
    Ad = np.eye(2) + dt * rng.normal(size=(p, 2, 2))
    Bd = dt * rng.normal(size=(p, 2, 1))
    u = rng.normal(size=(p, 1)) * 3
    drift = np.einsum("pij,pj->pi", Ad, x) - x
    out = filter_batch(params, x, u, drift=drift, gain=Bd)
    x1 = np.einsum("pij,pj->pi", Ad, x) + np.einsum("pij,pj->pi", Bd, out.u)
    diff1 = x1[:, None] - x1[None]
    h0 = (diff**2).sum(axis=2) - d * d
    h1 = (diff1**2).sum(axis=2) - d * d
    near = (dist <= 2.0) & ~np.eye(p, dtype=bool)
    both = near & ~out.infeasible[:, None] & ~out.infeasible[None, :]
    assert (h1[both] >= (1 - alpha * dt) * h0[both] - 1e-9).all()
    assert np.isfinite(out.u).all()


def test_batch_equals_each_follower_filtering_alone() -> None:
    """What the engine computes at once is what each agent computes on its own (the
    lockstep runtime's per-follower calls), bit for bit here."""
    rng = np.random.default_rng(11)
    P = 9
    x = rng.uniform(-2, 2, (P, 2))
    u = rng.uniform(-2, 2, (P, 2))
    batch = filter_batch(VEL, x, u)
    assert batch.active.any()
    for i in range(P):
        others = np.delete(x, i, axis=0)
        one = filter_command(VEL, x[i], u[i], _nb(others))
        np.testing.assert_allclose(one.u, batch.u[i], rtol=0, atol=1e-12)
        assert (one.active, one.infeasible) == (batch.active[i], batch.infeasible[i])


def test_batch_with_poses_and_reach_equals_each_follower() -> None:
    """One-input plants given by their one-period map, against poses some periods old:
    the engine's batch call and each agent's own call agree, shares split by reach."""
    rng = np.random.default_rng(5)
    P = 6
    x = rng.uniform(-1, 1, (P, 2))
    u = rng.uniform(-3, 3, (P, 1))
    gain = rng.normal(size=(P, 2, 1)) * DT
    drift = rng.normal(size=(P, 2)) * DT
    age = np.full(P, 2 * DT)
    vel = rng.uniform(-1, 1, (P, 2))
    poses = Neighbours(x - vel * 2 * DT, vel, age, np.full(P, 3.0), np.full(P, np.inf),
                       np.ones(P, dtype=bool), gram_of(gain))
    params = SafetyParams(d_safe_m=0.3, radius_m=2.0, alpha_per_s=20.0, pose_timeout_s=1.0,
                          dt_s=DT)
    batch = filter_batch(params, x, u, drift=drift, gain=gain, poses=poses)
    assert batch.active.any()
    for i in range(P):
        others = np.delete(np.arange(P), i)
        one = filter_command(params, x[i], u[i], poses.take(others), drift=drift[i],
                             gain=gain[i])
        np.testing.assert_allclose(one.u, batch.u[i], rtol=0, atol=1e-12)
        assert (one.active, one.infeasible) == (batch.active[i], batch.infeasible[i])


def test_reach_shares_add_up_and_favour_who_can_move() -> None:
    """A follower that cannot move along the line of centres takes no share; the other
    takes it all, and the pair's condition holds one period on."""
    params = SafetyParams(d_safe_m=0.5, radius_m=3.0, alpha_per_s=50.0, pose_timeout_s=1.0,
                          dt_s=DT)
    x = np.array([[0.0, 0.0], [0.55, 0.0]])
    gain = np.array([[[0.0], [DT]], [[DT], [0.0]]])  # 0 moves across e only; 1 along it
    u = np.array([[0.0], [-3.0]])  # 1 heads into 0
    out = filter_batch(params, x, u, gain=gain)
    x1 = x + np.einsum("pdm,pm->pd", gain, out.u)
    h0 = float(np.sum((x[0] - x[1]) ** 2)) - 0.25
    h1 = float(np.sum((x1[0] - x1[1]) ** 2)) - 0.25
    assert out.u[0, 0] == 0.0 and out.active[1]
    assert h1 >= (1 - params.alpha_per_s * DT) * h0 - 1e-12


@settings(max_examples=150, deadline=None)
@given(st.integers(0, 2**32 - 1), st.integers(2, 6))
def test_reach_and_drift_shares_keep_every_pair(seed: int, p: int) -> None:
    """One-input plants given by their one-period maps (random reach and drift), fresh
    poses, everyone filtering: wherever no follower braked, every pair in range gets its
    whole discrete-time condition ``2eᵀ(Δp_i − Δp_j) ≥ −α dt h`` from the two shares
    (reach-split, relative drift shared); a follower whose command met its rows is
    untouched."""
    rng = np.random.default_rng(seed)
    params = SafetyParams(d_safe_m=0.3, radius_m=2.0, alpha_per_s=20.0, pose_timeout_s=1.0,
                          dt_s=DT)
    x = rng.uniform(-1, 1, (p, 2))
    e_all = x[:, None] - x[None]
    dist = np.linalg.norm(e_all, axis=2) + np.eye(p) * 9
    assume((dist > 0.3).all())
    gain = rng.normal(size=(p, 2, 1)) * DT
    drift = rng.normal(size=(p, 2)) * DT
    u = rng.normal(size=(p, 1)) * 3
    out = filter_batch(params, x, u, drift=drift, gain=gain)
    assert np.isfinite(out.u).all()
    dp = drift + np.einsum("pdm,pm->pd", gain, out.u)
    kappa = params.alpha_per_s * DT
    for i in range(p):
        for j in range(i + 1, p):
            if dist[i, j] > params.radius_m or out.infeasible[i] or out.infeasible[j]:
                continue
            e = x[i] - x[j]
            h = float(e @ e) - 0.09
            assert 2 * e @ (dp[i] - dp[j]) >= -kappa * h - 1e-9 * (1 + abs(h))
    assert all(np.array_equal(out.u[i], u[i]) for i in np.flatnonzero(~out.active))


# ---------------------------------------------------------------------------- closed loops


def _swap_first_order(distributed: bool) -> tuple[float, Arr]:
    x = np.array([[-3.0, 0.0], [3.0, 0.01]])
    goal = x[::-1].copy()
    closest = math.inf
    for _ in range(1500):
        u = np.clip(1.0 * (goal - x), -2, 2)
        if distributed:
            safe = np.array([filter_command(VEL, x[i], u[i], _nb(x[1 - i])).u for i in (0, 1)])
        else:
            safe = filter_batch(VEL, x, u).u
        x = x + DT * safe
        closest = min(closest, float(np.linalg.norm(x[0] - x[1])))
    return closest, x - goal


@pytest.mark.parametrize("distributed", [False, True], ids=["batch", "per-follower"])
def test_head_on_swap_single_integrators(distributed: bool) -> None:
    closest, miss = _swap_first_order(distributed)
    assert closest >= VEL.d_safe_m
    assert np.abs(miss).max() < 1e-3  # and they get where they were going


def test_head_on_swap_double_integrators() -> None:
    x = np.array([[-3.0, 0.0], [3.0, 0.01]])
    v = np.zeros((2, 2))
    goal = x[::-1].copy()
    closest = math.inf
    for _ in range(3000):
        u = np.clip(2.0 * (goal - x) - 2.5 * v, -2, 2)
        a = filter_batch(ACC, x, u, velocity=v).u
        assert (np.abs(a) <= 2.0 + 1e-12).all()
        x, v = x + DT * v + 0.5 * DT * DT * a, v + DT * a
        closest = min(closest, float(np.linalg.norm(x[0] - x[1])))
    assert closest >= ACC.d_safe_m
    assert np.abs(x - goal).max() < 1e-3


def test_unfiltered_swap_collides() -> None:
    """The closed loops above are tests of the filter: without it the pair collides."""
    x = np.array([[-3.0, 0.0], [3.0, 0.01]])
    goal = x[::-1].copy()
    closest = math.inf
    for _ in range(1500):
        x = x + DT * np.clip(goal - x, -2, 2)
        closest = min(closest, float(np.linalg.norm(x[0] - x[1])))
    assert closest < 0.05


# ---------------------------------------------------------------------------- stale poses


@pytest.mark.parametrize("accel", [math.inf, 2.0], ids=["speed-limit", "accel-limit"])
def test_stale_disc_is_honoured_for_every_position_in_it(accel: float) -> None:
    """A cooperative neighbour's pose ``age`` old: the row holds for every point the
    neighbour can be at -- its pose grown by speed × age, or, with an acceleration limit
    a, its pose propagated by its velocity and grown by ½ a age² -- not just the pose."""
    age, speed = 0.3, 1.0
    pos, other, vel = np.array([0.0, 0.0]), np.array([1.5, 0.0]), np.array([-0.5, 0.2])
    nb = _nb(other, vel, age=age, speed=speed, accel=accel)
    out = filter_command(VEL, pos, np.array([2.0, 0.0]), nb)
    assert out.active and not out.infeasible
    dp = DT * out.u
    kappa = VEL.alpha_per_s * DT
    centre, radius = ((other, speed * age) if math.isinf(accel) else
                      (other + vel * age, 0.5 * accel * age**2))
    for ang in np.linspace(0, 2 * np.pi, 73):
        for rad in (0.0, 0.5 * radius, radius):
            q = centre + rad * np.array([math.cos(ang), math.sin(ang)])
            e = pos - q
            # half the pair's condition, at the neighbour's every possible position
            assert 2 * e @ dp >= -0.5 * kappa * (e @ e - VEL.d_safe_m**2) - 1e-12
    fresh = filter_command(VEL, pos, np.array([2.0, 0.0]), _nb(other, vel))
    assert out.u[0] < fresh.u[0]  # the disc costs something


def test_worst_case_neighbour_moving_at_its_limit_is_kept_away() -> None:
    """A neighbour that does not filter, heard once and never again, drives straight at
    the follower at its speed limit while the follower's controller drives at it too:
    the true distance stays ≥ d_safe for as long as the follower can outrun the disc."""
    speed = 0.5
    params = SafetyParams(d_safe_m=0.5, radius_m=50.0, alpha_per_s=5.0, pose_timeout_s=0.2,
                          dt_s=DT, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0))
    x, last = np.array([0.0, 0.0]), np.array([3.0, 0.2])
    true = last.copy()
    closest, infeasible = math.inf, 0
    for k in range(600):
        age = k * DT
        # its disc: the last pose grown at its speed limit; the follower stays out of it
        assert np.linalg.norm(x - last) >= params.d_safe_m + speed * age - 1e-9
        out = filter_command(params, x, np.array([2.0, 0.0]),
                             _nb(last, age=age, speed=speed, accel=math.inf, coop=False))
        infeasible += out.infeasible
        x = x + DT * out.u
        toward = x - true
        true = true + DT * speed * toward / np.linalg.norm(toward)
        closest = min(closest, float(np.linalg.norm(x - true)))
    assert closest >= params.d_safe_m
    assert infeasible == 0  # 2 m/s outruns a disc growing at 0.5 m/s
    assert x[0] > 3.5  # and it got past, around the disc


def test_timeout_policy() -> None:
    """Before pose_timeout_s the pose is propagated by its velocity (a neighbour moving
    away frees the way); after it, the neighbour is the worst case at its last position:
    a disc growing at its speed limit, kept clear, until the follower is inside it and
    holds -- braked, flagged."""
    speed = 1.0
    params = SafetyParams(d_safe_m=0.5, radius_m=50.0, alpha_per_s=5.0, pose_timeout_s=0.5,
                          dt_s=DT, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0))
    pos, last, away = np.zeros(2), np.array([1.0, 0.0]), np.array([1.0, 0.0])
    u = np.array([1.0, 0.0])

    def step(age: float) -> tuple[Arr, bool]:
        out = filter_command(params, pos, u,
                             _nb(last, away, age=age, speed=speed, accel=0.5, coop=False))
        return out.u, out.infeasible

    # fresh-ish and moving away at 1 m/s: following it at 1 m/s is allowed
    u_young, inf_young = step(0.4)
    assert not inf_young and u_young[0] > 0.9
    # timed out: the velocity is no longer trusted; the disc at its last position has
    # grown to speed × age = 0.6 m, within a margin of the follower: it must back off
    u_old, inf_old = step(0.6)
    assert not inf_old and u_old[0] < 0
    # the disc covers the follower: nothing is safe; it brakes (zero velocity), flagged
    u_lost, inf_lost = step(3.0)
    assert inf_lost and np.array_equal(u_lost, np.zeros(2))


# ---------------------------------------------------------------------------- infeasible


def test_boxed_in_brakes_and_says_so() -> None:
    """In the fence's corner, neighbours that do not filter close on the open sides:
    no command keeps clear of all of them; the follower brakes (velocity zero), the
    result says infeasible, nothing is NaN."""
    fence = Fence(lo_m=(0.0, 0.0), hi_m=(10.0, 10.0), margin_m=0.5)
    params = SafetyParams(d_safe_m=0.5, radius_m=3.0, alpha_per_s=5.0, pose_timeout_s=1.0,
                          dt_s=DT, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0), fence=fence)
    pos = np.array([0.6, 0.6])
    others = np.array([[1.3, 0.6], [0.6, 1.3], [1.1, 1.1]])
    out = filter_command(params, pos, np.array([1.0, 1.0]),
                         _nb(others, age=0.05, speed=2.0, accel=math.inf, coop=False))
    assert out.infeasible and out.active
    assert np.array_equal(out.u, np.zeros(2))


def test_boxed_in_second_order_brakes_at_the_limit() -> None:
    """Second order, rushing at a wall it can no longer stop short of: the brake is the
    largest deceleration along −v the limits allow."""
    fence = Fence(lo_m=(-10.0, -10.0), hi_m=(1.0, 10.0), margin_m=0.0)
    params = SafetyParams(d_safe_m=0.5, radius_m=3.0, alpha_per_s=3.0, pose_timeout_s=1.0,
                          dt_s=DT, order=2, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0), fence=fence)
    v = np.array([3.0, 1.0])
    out = filter_command(params, np.array([0.5, 0.0]), np.array([1.0, 0.0]),
                         Neighbours.none(2), velocity=v)
    assert out.infeasible and np.isfinite(out.u).all()
    np.testing.assert_allclose(out.u, -v / np.linalg.norm(v, ord=np.inf) * 2.0)


def test_nan_never_leaves() -> None:
    """Coincident positions, a neighbour without any known limit and a pose of age 1e9:
    still finite commands."""
    pos = np.zeros(2)
    nb = Neighbours(np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]), np.zeros((3, 2)),
                    np.array([0.0, 1e9, 0.2]), np.array([np.inf, np.inf, 1.0]),
                    np.array([np.inf, np.inf, np.inf]), np.array([True, False, False]))
    for params, vel in ((VEL, None), (ACC, np.array([0.3, 0.0]))):
        out = filter_command(params, pos, np.array([1.0, 1.0]), nb, velocity=vel)
        assert np.isfinite(out.u).all()
        assert out.infeasible


# ---------------------------------------------------------------------------- the fence


@pytest.mark.parametrize("order", [1, 2])
@pytest.mark.parametrize("shape", ["box", "cylinder"])
def test_fence_is_kept(order: int, shape: str) -> None:
    fence = (Fence(lo_m=(-5.0, -5.0), hi_m=(5.0, 5.0), margin_m=1.0) if shape == "box" else
             Fence(lo_m=(-math.inf,) * 2, hi_m=(math.inf,) * 2, center_m=(0.0, 0.0),
                   radius_m=5.0, margin_m=1.0))
    params = SafetyParams(d_safe_m=0.5, radius_m=3.0, alpha_per_s=3.0, pose_timeout_s=1.0,
                          dt_s=DT, order=order, u_lo=(-2.0, -2.0), u_hi=(2.0, 2.0),
                          fence=fence)
    x, v = np.array([0.0, 1.0]), np.zeros(2)
    far = 0.0
    for _ in range(1000):
        u = np.array([2.0, 0.3]) if order == 1 else np.clip(3.0 * (np.array([2, 0.3]) - v),
                                                            -2, 2)
        out = filter_command(params, x, u, Neighbours.none(2), velocity=v if order == 2 else None)
        assert not out.infeasible
        if order == 1:
            x = x + DT * out.u
        else:
            x, v = x + DT * v + 0.5 * DT * DT * out.u, v + DT * out.u
        far = max(far, float(np.abs(x).max() if shape == "box" else np.linalg.norm(x)))
    assert far <= 4.0 + 1e-9
    assert far > 3.9  # it went as far as it was allowed


# ---------------------------------------------------------------------------- parameters


@pytest.mark.parametrize("bad", [
    {"d_safe_m": 0.0}, {"radius_m": 0.4}, {"alpha_per_s": 200.0}, {"order": 3},
    {"u_lo": (-1.0,), "u_hi": (1.0, 1.0)}, {"u_lo": (0.5, 0.5), "u_hi": (1.0, 1.0)},
    {"order": 2, "u_lo": None, "u_hi": None}, {"share": 0.0},
])
def test_bad_parameters_are_refused(bad: dict[str, object]) -> None:
    base: dict[str, object] = {"d_safe_m": 0.5, "radius_m": 3.0, "alpha_per_s": 5.0,
                               "pose_timeout_s": 1.0, "dt_s": DT, "u_lo": (-2.0, -2.0),
                               "u_hi": (2.0, 2.0)}
    with pytest.raises(SafetyError, match="safety: expected"):
        SafetyParams(**(base | bad))  # type: ignore[arg-type]


def test_wrong_shapes_are_refused() -> None:
    with pytest.raises(SafetyError, match="expected a command of 2 axes"):
        filter_command(VEL, np.zeros(2), np.zeros(3), Neighbours.none(2))
    with pytest.raises(SafetyError, match="neighbour positions of 2 axes"):
        filter_command(VEL, np.zeros(2), np.zeros(2), _nb(np.zeros((1, 3))))
    with pytest.raises(SafetyError, match="order 2 needs the velocity"):
        filter_command(ACC, np.zeros(2), np.zeros(2), Neighbours.none(2))


def test_lti_plant_without_authority_breaks_the_rows_least() -> None:
    """A one-input plant that drifts toward its neighbour, its input across the line of
    centres: no input is safe; it is flagged, and the command is the one that breaks the
    row least (a scan over inputs finds none better) -- braking means nothing to a drift."""
    params = SafetyParams(d_safe_m=0.3, radius_m=2.0, alpha_per_s=5.0, pose_timeout_s=1.0,
                          dt_s=DT, u_lo=(-3.0,), u_hi=(3.0,))
    pos, other = np.array([0.0, 0.0]), np.array([0.35, 0.0])
    drift = np.array([0.02, 0.0])  # toward the neighbour, 2 m/s
    gain = np.array([[0.1 * DT], [DT]])  # mostly across
    out = filter_command(params, pos, np.array([0.0]), _nb(other), drift=drift, gain=gain)
    assert out.infeasible and np.isfinite(out.u).all()
    e = pos - other
    kappa = params.alpha_per_s * DT

    def violation(v: float) -> float:
        return max(0.0, -0.5 * kappa * (e @ e - 0.09) - 2 * e @ (drift + gain[:, 0] * v))

    scan = min(violation(v) for v in np.linspace(-3, 3, 6001))
    assert violation(float(out.u[0])) <= scan + 1e-9

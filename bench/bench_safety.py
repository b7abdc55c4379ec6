"""The safety filter's cost (target: ≤ 50 µs per follower-period at 16 neighbours in
range) and the measurement behind its QP solver.

Rows, all on corpora of random but seeded problems (a follower at the origin, ``k``
neighbours in range, ``d_safe`` 0.5 m, ``radius`` 3 m, α 5/s, dt 0.01 s, input limits
±2 m/s or m/s²):

* ``filter``: :func:`agent.safety.filter_command`, the whole call (rows, QP, result) per
  follower-period, for 4, 16 and 64 neighbours in range and five kinds of problem:
  *clear* (the command already safe: no barrier in force, the common case), *mixed*
  (random commands: some periods in force), *crowded* (neighbours at 1–2 d_safe: many
  rows in force), *stale* (poses 0–100 ms old: the discs), *second* (acceleration
  commands). ``active`` is the fraction of calls in which the filter changed ``u``.
  Beside it, in the same run, the baselines: ``unfiltered``, the follower's own period
  without the filter (:meth:`agent.core.FollowerCore.update` on the paper scenario), and
  ``numpy op``, one small numpy ufunc call (this machine's per-call floor; the filter is
  a few dozen of them).
* ``solver``: the QPs of the *mixed* and *crowded* corpora that need a solver (``u``
  unsafe), plus boxed-in infeasible ones, given to each solver installed: the chosen
  one (closed form, then DAQP), DAQP alone, the enumeration of active sets (the exact
  reference), quadprog, proxsuite, piqp, clarabel and OSQP (``pip install -e
  '.[solvers]'``), one pass each. ``us_call`` mean CPU µs per QP, ``us_max`` the slowest;
  ``err_max`` the largest distance from the reference's answer; ``viol_max`` the largest constraint violation; ``wrong`` the QPs
  where a solver failed, returned NaN or misjudged feasibility.
* ``batch``: :func:`agent.safety.filter_batch` for a whole swarm at once (the engine's
  call), 10 to 10,000 followers at a density of about 8 neighbours in range each; µs per
  follower-period.
* ``traffic``: the added traffic per follower per second -- poses and safety records --
  beside the beacons (broadcasts), from a ``corral sim`` run of the paper (without
  switching) and of the quad swarm, with their mean sizes in bytes.

    python -m bench.bench_safety [--quick]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from agent.safety import Neighbours, SafetyParams, filter_batch, filter_command

ROOT = Path(__file__).resolve().parent.parent
Arr = NDArray[np.float64]
QP = tuple[Arr, Arr, Arr, Arr, Arr]  # u, A, b, lo, hi

D, RADIUS, ALPHA, DT, LIMIT = 0.5, 3.0, 5.0, 0.01, 2.0
FIRST = SafetyParams(d_safe_m=D, radius_m=RADIUS, alpha_per_s=ALPHA, pose_timeout_s=1.0,
                     dt_s=DT, u_lo=(-LIMIT, -LIMIT), u_hi=(LIMIT, LIMIT))
SECOND = SafetyParams(d_safe_m=D, radius_m=RADIUS, alpha_per_s=ALPHA, pose_timeout_s=1.0,
                      dt_s=DT, order=2, u_lo=(-LIMIT, -LIMIT), u_hi=(LIMIT, LIMIT))


def _per_call(fn: Callable[[], Any], calls: int, repeats: int) -> tuple[float, float, float]:
    """Median, min and max over repeats of CPU µs per call (this thread's CPU time, so
    what other processes on the machine do does not count) of a loop of ``calls``."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.thread_time()
        fn()
        times.append((time.thread_time() - t0) / calls * 1e6)
    return statistics.median(times), min(times), max(times)


def _problem(rng: np.random.Generator, k: int, kind: str
             ) -> tuple[SafetyParams, Arr, Arr, Neighbours, Arr | None]:
    near = (D, 2 * D) if kind == "crowded" else (1.05 * D, RADIUS)
    # uniform in the annulus's area
    rad = np.sqrt(rng.uniform(near[0] ** 2, near[1] ** 2, k))
    ang = rng.uniform(0, 2 * np.pi, k)
    others = np.stack([rad * np.cos(ang), rad * np.sin(ang)], axis=1)
    vel = rng.uniform(-1, 1, (k, 2))
    age = rng.uniform(0, 0.1, k) if kind == "stale" else np.zeros(k)
    nb = Neighbours(others, vel, age, np.full(k, 3.0), np.full(k, 2.5), np.ones(k, dtype=bool))
    u = rng.uniform(-LIMIT, LIMIT, 2) * (0.002 if kind == "clear" else 1.0)
    if kind == "second":
        return SECOND, np.zeros(2), u, nb, rng.uniform(-0.5, 0.5, 2)
    return FIRST, np.zeros(2), u, nb, None


def _unfiltered(calls: int, repeats: int) -> tuple[float, float, float]:
    from agent.core import FollowerCore
    from agent.scenario import load_scenario
    from agent.synthesis import synthesise

    sc = load_scenario(ROOT / "scenarios" / "paper.toml", ["safety.enabled=false"])
    core = FollowerCore(sc, synthesise(sc)["F1"], "F1")
    x = np.array(sc.followers[0].x0, dtype=np.float64)

    def loop() -> None:
        for k in range(calls):
            core.update(k, x)

    return _per_call(loop, calls, repeats)


def bench_filter(quick: bool) -> list[dict[str, Any]]:
    rng = np.random.default_rng(2026)
    calls, repeats = (200, 3) if quick else (500, 7)
    rows: list[dict[str, Any]] = []
    for k in (4, 16, 64):
        for kind in ("clear", "mixed", "crowded", "stale", "second"):
            corpus = [_problem(rng, k, kind) for _ in range(calls)]

            def loop(corpus: list[Any] = corpus) -> None:
                for params, pos, u, nb, vel in corpus:
                    filter_command(params, pos, u, nb, velocity=vel)

            med, lo, hi = _per_call(loop, calls, repeats)
            active = sum(filter_command(p, x, u, nb, velocity=v).active
                         for p, x, u, nb, v in corpus) / calls
            rows.append({"what": "filter", "neighbours": k, "kind": kind, "us_call": med,
                         "us_min": lo, "us_max": hi, "active": active})
    med, lo, hi = _unfiltered(calls, repeats)
    rows.append({"what": "unfiltered", "neighbours": None, "kind": "FollowerCore.update",
                 "us_call": med, "us_min": lo, "us_max": hi})
    a = np.ones((16, 2))

    def ufunc_loop() -> None:
        for _ in range(calls):
            np.multiply(a, a)

    med, lo, hi = _per_call(ufunc_loop, calls, repeats)
    rows.append({"what": "numpy op", "neighbours": None, "kind": "multiply (16, 2)",
                 "us_call": med, "us_min": lo, "us_max": hi})
    return rows


# ---------------------------------------------------------------------------- solvers


def _qp_corpus(quick: bool) -> list[tuple[QP, bool]]:
    """QPs that need a solver, built from the filter's own rows, with whether each is
    feasible (by the enumeration)."""
    from agent._safety_qp import project_enum_one
    from agent._safety_rows import own_of, rows

    rng = np.random.default_rng(7)
    out: list[tuple[QP, bool]] = []
    per = 40 if quick else 120
    for k in (4, 16, 64):
        for kind in ("mixed", "crowded", "boxed"):
            n = 0
            while n < per:
                if kind == "boxed":  # worst-case discs closing in: often infeasible
                    params, pos, u, nb, _ = _problem(rng, k, "crowded")
                    nb = Neighbours(nb.position_m * 0.8, nb.velocity_m_s,
                                    np.full(k, 0.05), nb.speed_max_m_s, np.full(k, np.inf),
                                    np.zeros(k, dtype=bool))
                else:
                    params, pos, u, nb, _ = _problem(rng, k, kind)
                own = own_of(params, pos[None], u[None], None, None, None)
                a, b, _, _ = rows(params, own, np.zeros(k, dtype=np.int64), pos - nb.position_m,
                                   nb)
                lo, hi = own.lo[0], own.hi[0]
                if (a @ u >= b).all():
                    continue
                _, _, feasible = project_enum_one(u, a, b, lo, hi)
                out.append(((u, np.ascontiguousarray(a), b, lo, hi), feasible))
                n += 1
    return out


def _solvers() -> dict[str, Callable[[QP], Arr | None]]:
    """Each solver on ``min ‖x − u‖² s.t. A x ≥ b, lo ≤ x ≤ hi``: x, or None when it
    reports the problem infeasible (an exception counts as wrong)."""
    from agent._safety_qp import _daqp, project_enum_one, project_one

    def chosen(q: QP) -> Arr | None:
        x, _, ok = project_one(*q)
        return x if ok else None

    def enum(q: QP) -> Arr | None:
        x, _, ok = project_enum_one(*q)
        return x if ok else None

    out: dict[str, Callable[[QP], Arr | None]] = {
        "chosen (closed form, DAQP)": chosen, "daqp": lambda q: _daqp(*q),
        "enumeration": enum}
    try:
        import quadprog

        def qp_quadprog(q: QP) -> Arr | None:
            u, A, b, lo, hi = q
            m = u.size
            C = np.vstack([A, np.eye(m), -np.eye(m)]).T
            try:
                return np.asarray(quadprog.solve_qp(np.eye(m), u, np.ascontiguousarray(C),
                                                    np.concatenate([b, lo, -hi]), 0)[0])
            except ValueError:  # "constraints are inconsistent, no solution"
                return None

        out["quadprog"] = qp_quadprog
    except ImportError:
        pass
    try:
        import proxsuite

        def qp_proxsuite(q: QP) -> Arr | None:
            u, A, b, lo, hi = q
            r = proxsuite.proxqp.dense.solve(H=np.eye(u.size), g=-u, A=None, b=None, C=A,
                                             l=b, u=np.full(b.size, 1e20), l_box=lo,
                                             u_box=hi, eps_abs=1e-9, eps_rel=0.0, max_iter=200)
            if r.info.status != proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED:
                return None
            return np.asarray(r.x)

        out["proxsuite"] = qp_proxsuite
    except ImportError:
        pass
    try:
        import piqp

        def qp_piqp(q: QP) -> Arr | None:
            u, A, b, lo, hi = q
            s = piqp.DenseSolver()
            s.settings.verbose = False
            s.settings.eps_abs, s.settings.eps_rel = 1e-9, 0.0
            s.setup(np.eye(u.size), -u, None, None, np.asfortranarray(-A), None, -b, lo, hi)
            if s.solve() != piqp.PIQP_SOLVED:
                return None
            return np.asarray(s.result.x)

        out["piqp"] = qp_piqp
    except ImportError:
        pass
    try:
        import clarabel
        import scipy.sparse as sp

        def qp_clarabel(q: QP) -> Arr | None:
            u, A, b, lo, hi = q
            m = u.size
            G = sp.csc_matrix(np.vstack([-A, np.eye(m), -np.eye(m)]))
            h = np.concatenate([-b, hi, -lo])
            st = clarabel.DefaultSettings()
            st.verbose = False
            sol = clarabel.DefaultSolver(sp.csc_matrix(np.eye(m)), -u, G, h,
                                         [clarabel.NonnegativeConeT(h.size)], st).solve()
            if sol.status != clarabel.SolverStatus.Solved:
                return None
            return np.asarray(sol.x)

        out["clarabel"] = qp_clarabel
    except ImportError:
        pass
    try:
        import osqp
        import scipy.sparse as sp

        def qp_osqp(q: QP) -> Arr | None:
            u, A, b, lo, hi = q
            m = u.size
            s = osqp.OSQP()
            s.setup(sp.csc_matrix(np.eye(m)), -u, sp.csc_matrix(np.vstack([A, np.eye(m)])),
                    np.concatenate([b, lo]), np.concatenate([np.full(b.size, np.inf), hi]),
                    verbose=False, eps_abs=1e-9, eps_rel=0.0, polishing=True)
            r = s.solve()
            if r.info.status_val != 1:  # OSQP_SOLVED
                return None
            return np.asarray(r.x)

        out["osqp"] = qp_osqp
    except ImportError:
        pass
    return out


def bench_solvers(quick: bool) -> list[dict[str, Any]]:
    """One pass of each solver over the corpus, each QP timed (CPU), within a budget of
    CPU seconds per solver: a solver that is slow on some QPs (proxsuite on infeasible
    ones: seconds each) is reported on those it reached (``qps``)."""
    corpus = _qp_corpus(quick)
    solvers = _solvers()
    ref = [solvers["enumeration"](q) for q, _ in corpus]
    budget = 3.0 if quick else 10.0
    rows = []
    for name, solve in solvers.items():
        wrong, err, viol, times = 0, 0.0, 0.0, []
        for (q, feasible), r in zip(corpus, ref, strict=True):
            if sum(times) > budget:
                break
            t0 = time.thread_time()
            try:
                x = solve(q)
            except Exception:
                x = np.array([np.nan])
            times.append(time.thread_time() - t0)
            if (x is not None) != feasible or (x is not None and not np.isfinite(x).all()):
                wrong += 1
                continue
            if x is not None:
                assert r is not None
                _, A, b, lo, hi = q
                err = max(err, float(np.abs(x - r).max()))
                viol = max(viol, float(max((b - A @ x).max(initial=0.0), (lo - x).max(),
                                           (x - hi).max())))
        done = corpus[:len(times)]
        rows.append({"what": "solver", "kind": name, "qps": len(times),
                     "infeasible": sum(not f for _, f in done),
                     "us_call": 1e6 * statistics.fmean(times), "us_max": 1e6 * max(times),
                     "err_max": err, "viol_max": viol, "wrong": wrong})
    return rows


# ---------------------------------------------------------------------------- batch


def bench_batch(quick: bool) -> list[dict[str, Any]]:
    rng = np.random.default_rng(3)
    rows = []
    for P in (10, 100, 1000) if quick else (10, 100, 1000, 10000):
        # about 8 others within RADIUS: density 8 / (π R²)
        side = float(np.sqrt(P * np.pi * RADIUS**2 / 8.0))
        x = rng.uniform(0, side, (P, 2))
        u = rng.uniform(-LIMIT, LIMIT, (P, 2))
        med, _, _ = _per_call(lambda x=x, u=u: filter_batch(FIRST, x, u), 1,
                              1 if quick or P >= 10000 else 3)
        out = filter_batch(FIRST, x, u)
        rows.append({"what": "batch", "followers": P,
                     "neighbours_mean": out.pairs.shape[0] / P, "ms_period": med / 1e3,
                     "us_follower": med / P, "active": float(out.active.mean())})
    return rows


def bench_traffic(quick: bool) -> list[dict[str, Any]]:
    """The added traffic, per follower per second of scenario time, beside the beacons:
    poses (``safety.rate_hz``) and safety records (periods the filter changed u), from
    one ``corral sim`` run of each scenario (its recorded records counted, bytes too)."""
    from agent.engine import Engine
    from agent.scenario import load_scenario
    from agent.synthesis import synthesise

    rows: list[dict[str, Any]] = []
    for name, over in (("paper", ["topology.switching=fixed"]), ("quad-swarm", [])):
        sc = load_scenario(ROOT / "scenarios" / f"{name}.toml",
                           [*over, *(["duration_s=5"] if quick else [])])
        count: dict[str, list[int]] = {}

        def sink(topic: str, kind: str, ts: int, payload: bytes,
                 count: dict[str, list[int]] = count) -> None:
            c = count.setdefault(kind, [0, 0])
            c[0] += 1
            c[1] += len(payload)

        Engine(sc, synthesise(sc)).run(sink=sink)
        per = len(sc.followers) * sc.ticks * sc.dt_s
        row: dict[str, Any] = {"what": "traffic", "kind": name}
        for kind in ("beacon", "pose", "safety"):
            n, size = count.get(kind, [0, 0])
            row[f"{kind}s_per_follower_s"] = n / per
            row[f"{kind}_bytes_mean"] = size / n if n else None
        rows.append(row)
    return rows


def run(quick: bool) -> list[dict[str, Any]]:
    return bench_filter(quick) + bench_solvers(quick) + bench_batch(quick) + bench_traffic(quick)


def main() -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_safety")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args()
    rows = run(args.quick)
    for r in rows:
        print(json.dumps(r))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Communication graphs: Laplacians and the checks of Assumption 2.3 / Lemma 2.1.

Edges are directed ``sender -> receiver`` (the receiver hears the sender). With
followers ``F`` (p of them) and leaders ``R`` (q), the Laplacian restricted to the
followers' rows splits as ``[L_FF  L_RF]`` (the paper's eq. 3 calls the second block
``L_LF``):

* ``L_FF[i, i] = sum_j a_ij + sum_k b_ki``, ``L_FF[i, j] = -a_ij`` (follower j -> i);
* ``L_RF[i, k] = -b_ki`` (leader k -> follower i).

Lemma 2.1: if every follower has a directed path from some leader, ``L_FF`` is
nonsingular, its eigenvalues have positive real parts, and
``W = -L_FF^{-1} L_RF`` is nonnegative with unit row sums: follower i's containment
target is the convex combination ``sum_k W[i, k] v_k``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from agent.errors import GraphError
from agent.scenario import Edge, Matrix, Scenario

__all__ = ["GraphReport", "check_graph", "check_scenario_graphs", "laplacian", "unreached"]

#: above this many followers the eigenvalue margins are not computed (dense eig)
DENSE_LIMIT = 1500


@dataclass(frozen=True)
class GraphReport:
    """What the checks found for one graph (with its nominal weights)."""

    name: str
    W: Matrix  # (p, q)
    lff_eig_min_real: float | None  # min Re eig(L_FF); None when not computed
    observer_margin: float | None  # -max Re eig(I (x) S - gamma L_FF (x) I)
    sampled_radius: float | None  # spectral radius of the periodic-broadcast observer map


def laplacian(
    edges: Iterable[Edge],
    followers: Sequence[str],
    leaders: Sequence[str],
    weights: Mapping[Edge, float] | None = None,
) -> tuple[scipy.sparse.csr_matrix, scipy.sparse.csr_matrix]:
    """Sparse ``(L_FF, L_RF)``; ``weights`` per edge, 1.0 where absent."""
    fi = {f: i for i, f in enumerate(followers)}
    li = {ld: k for k, ld in enumerate(leaders)}
    p, q = len(followers), len(leaders)
    rows_ff, cols_ff, vals_ff = list(range(p)), list(range(p)), [0.0] * p
    rows_rf, cols_rf, vals_rf = [], [], []
    for e in edges:
        w = 1.0 if weights is None else float(weights.get(e, 1.0))
        i = fi[e.receiver]
        vals_ff[i] += w
        if e.sender in fi:
            rows_ff.append(i)
            cols_ff.append(fi[e.sender])
            vals_ff.append(-w)
        else:
            rows_rf.append(i)
            cols_rf.append(li[e.sender])
            vals_rf.append(-w)
    lff = scipy.sparse.csr_matrix((vals_ff, (rows_ff, cols_ff)), shape=(p, p))
    lrf = scipy.sparse.csr_matrix((vals_rf, (rows_rf, cols_rf)), shape=(p, q))
    return lff, lrf


def unreached(edges: Iterable[Edge], followers: Sequence[str], leaders: Sequence[str]) -> list[str]:
    """Followers with no directed path from any leader (breadth-first from the leaders)."""
    out: dict[str, list[str]] = {}
    for e in edges:
        out.setdefault(e.sender, []).append(e.receiver)
    seen = set(leaders)
    todo = deque(leaders)
    while todo:
        for nxt in out.get(todo.popleft(), ()):
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return [f for f in followers if f not in seen]


def check_graph(
    name: str,
    edges: Sequence[Edge],
    sc: Scenario,
    weights: Mapping[Edge, float] | None = None,
    Phi: Matrix | None = None,
    Gamma0: Matrix | None = None,
) -> GraphReport:
    """Check one graph; raises GraphError naming the graph and the follower.

    ``Phi = expm(S dt)`` and ``Gamma0 = int_0^dt expm(S r) dr`` give the sampled
    (periodic-broadcast) observer's spectral radius as well.
    """
    followers, leaders = sc.follower_ids, sc.leader_ids
    for e in edges:
        if e.receiver in leaders:
            raise GraphError(f"graph {name}: leader {e.receiver} has an in-edge from {e.sender} "
                             "(leaders must not listen; Assumption 2.3)")
    missing = unreached(edges, followers, leaders)
    if missing:
        raise GraphError(f"graph {name}: follower {missing[0]} has no directed path from any "
                         "leader (Assumption 2.3)")
    lff, lrf = laplacian(edges, followers, leaders, weights)
    try:
        lu = scipy.sparse.linalg.splu(lff.tocsc())
        W = -lu.solve(lrf.toarray())
    except RuntimeError:
        raise GraphError(f"graph {name}: L_FF is singular (Lemma 2.1)") from None
    W = np.where(np.abs(W) < 1e-13, 0.0, W)
    neg = np.argwhere(W < -1e-9)
    if neg.size:
        i, k = neg[0]
        raise GraphError(f"graph {name}: W = -L_FF^-1 L_RF has a negative entry for follower "
                         f"{followers[i]}, leader {leaders[k]}: {W[i, k]:.3g} (Lemma 2.1)")
    sums = W.sum(axis=1)
    bad = np.argwhere(np.abs(sums - 1.0) > 1e-9)
    if bad.size:
        i = bad[0][0]
        raise GraphError(f"graph {name}: row of W for follower {followers[i]} sums to "
                         f"{sums[i]:.6g}, expected 1 (Lemma 2.1)")
    W.setflags(write=False)
    if len(followers) > DENSE_LIMIT:
        return GraphReport(name, W, None, None, None)
    lam = np.linalg.eigvals(lff.toarray())
    lam_min = float(lam.real.min())
    if lam_min <= 0:
        raise GraphError(f"graph {name}: L_FF has an eigenvalue with real part {lam_min:.3g} "
                         "<= 0 (Lemma 2.1)")
    s_eig = np.linalg.eigvals(sc.S)
    margin = float(-np.max(s_eig.real[:, None] - sc.gamma * lam.real[None, :]))
    if margin <= 0:
        raise GraphError(f"graph {name}: observer unstable: S - gamma*lambda(L_FF) has an "
                         f"eigenvalue with real part {-margin:.3g} >= 0 (raise observer.gamma)")
    radius = None
    if Phi is not None and Gamma0 is not None:
        # I (x) Phi - gamma L_FF (x) Gamma0 is block-triangular in L_FF's Schur basis,
        # so its eigenvalues are those of Phi - gamma lambda Gamma0 for each eigenvalue
        # lambda of L_FF (those above: no need to compute the basis itself)
        stack = Phi[None, :, :] - sc.gamma * lam[:, None, None] * Gamma0[None, :, :]
        radius = float(np.max(np.abs(np.linalg.eigvals(stack))))
        if radius >= 1.0:
            raise GraphError(f"graph {name}: the sampled observer is unstable at dt_s = "
                             f"{sc.dt_s:g} (spectral radius {radius:.4f} >= 1; reduce dt_s)")
    return GraphReport(name, W, lam_min, margin, radius)


def check_scenario_graphs(
    sc: Scenario, Phi: Matrix | None = None, Gamma0: Matrix | None = None
) -> dict[str, GraphReport]:
    """Check every declared graph with nominal weights (the fixed law's ``weight``; 1,
    the middle of the variable law's range, otherwise). For ``range`` switching the
    declared graph is the set of candidate edges; the engine also checks the edges in
    range at the start."""
    w = sc.coupling.weight if sc.coupling.law == "fixed" else 1.0
    return {g: check_graph(g, edges, sc, {e: w for e in edges}, Phi, Gamma0)
            for g, edges in sc.topology.graphs.items()}

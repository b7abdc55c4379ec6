"""Graph checks: Assumption 2.3 / Lemma 2.1, with hypothesis on random graphs."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.errors import GraphError
from agent.graph import check_graph, check_scenario_graphs, laplacian, unreached
from agent.observer import discretise_observer
from agent.scenario import Edge, load_scenario
from tests.conftest import PAPER


def test_paper_graphs_satisfy_lemma() -> None:
    sc = load_scenario(PAPER)
    obs = discretise_observer(sc.S, sc.dt_s)
    reports = check_scenario_graphs(sc, obs.Phi, obs.Gamma0)
    assert set(reports) == {"G1", "G2", "G3"}
    for r in reports.values():
        assert (r.W >= 0).all()
        np.testing.assert_allclose(r.W.sum(axis=1), 1.0, atol=1e-12)
        assert r.observer_margin is not None and r.observer_margin > 0
        assert r.sampled_radius is not None and r.sampled_radius < 1


def test_leader_in_edge_is_refused() -> None:
    sc = load_scenario(PAPER)
    edges = (*sc.topology.graphs["G1"], Edge("F1", "L5"))
    with pytest.raises(GraphError, match="graph X: leader L5 has an in-edge from F1"):
        check_graph("X", edges, sc)


def test_follower_without_leader_path_is_named() -> None:
    sc = load_scenario(PAPER)
    edges = tuple(e for e in sc.topology.graphs["G1"] if e.receiver != "F3")
    # F3 now hears nobody; F4 still hears L5
    with pytest.raises(GraphError, match="graph Y: follower F3 has no directed path"):
        check_graph("Y", edges, sc)


@st.composite
def random_graph(draw: st.DrawFn) -> tuple[list[str], list[str], list[Edge], dict[Edge, float]]:
    p = draw(st.integers(1, 7))
    q = draw(st.integers(1, 4))
    fs = [f"F{i}" for i in range(p)]
    ls = [f"L{k}" for k in range(q)]
    edges = []
    for r in fs:
        for s in fs + ls:
            if s != r and draw(st.booleans()):
                edges.append(Edge(s, r))
    weights = {e: draw(st.floats(0.1, 5.0)) for e in edges}
    return fs, ls, edges, weights


@settings(max_examples=300, deadline=None)
@given(random_graph())
def test_lemma_holds_whenever_path_condition_holds(g) -> None:  # type: ignore[no-untyped-def]
    fs, ls, edges, weights = g
    if unreached(edges, fs, ls):
        return
    lff, lrf = laplacian(edges, fs, ls, weights)
    L = lff.toarray()
    assert np.linalg.eigvals(L).real.min() > 0
    W = -np.linalg.solve(L, lrf.toarray())
    assert (W >= -1e-9).all()
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-9)

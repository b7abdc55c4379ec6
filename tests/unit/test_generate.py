"""Generated scenarios are valid, and a resolved scenario written as TOML reads back equal."""

from __future__ import annotations

import tomllib

import pytest

from agent.generate import generated_scenario, to_toml
from agent.graph import check_scenario_graphs, unreached
from agent.scenario import load_scenario, scenario_from_dict
from tests.conftest import PAPER, PLANAR


@pytest.mark.parametrize("p", [1, 7, 64])
def test_generated_graph_reaches_every_follower(p: int) -> None:
    sc = generated_scenario(p)
    edges = sc.topology.graphs["G"]
    assert not unreached(edges, sc.follower_ids, sc.leader_ids)
    check_scenario_graphs(sc)


@pytest.mark.parametrize("make", [lambda: load_scenario(PAPER), lambda: load_scenario(PLANAR),
                                  lambda: generated_scenario(12)])
def test_toml_round_trip(make) -> None:  # type: ignore[no-untyped-def]
    sc = make()
    again = scenario_from_dict(tomllib.loads(to_toml(dict(sc.resolved))), "<toml>")
    assert again.resolved == sc.resolved

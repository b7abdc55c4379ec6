"""The variable coupling law (continuous reading of eq. 10): continuity and bounds."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.coupling import edge_weights, variable_weight
from agent.scenario import load_scenario
from tests.conftest import PAPER

C = load_scenario(PAPER).coupling


def test_pieces_as_documented() -> None:
    d = np.array([0.0, 0.1, 0.2, 0.3, 5.0, 8.0, 12.0, 15.9, 16.0, 50.0])
    w = variable_weight(d, C)
    expect12 = (2 * 8 * 16 - 64) / (16**2 - 12**2)
    np.testing.assert_allclose(w, [0, 0, 0.5, 1, 1, 1, expect12, 5, 5, 5], atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.floats(0, 40), st.floats(1e-9, 1e-6))
def test_continuous_and_monotone(d: float, h: float) -> None:
    a, b = variable_weight(np.array([d, d + h]), C)
    assert 0 <= a <= C.a_max and 0 <= b <= C.a_max
    assert b >= a - 1e-12
    # Lipschitz bound of the steepest piece (the pole term near a_max)
    assert b - a <= h * 50


def test_fixed_law_is_the_weight() -> None:
    sc = load_scenario(PAPER, ["coupling.law=fixed", "coupling.weight=2.5"])
    np.testing.assert_array_equal(edge_weights(np.array([0.0, 3.0, 99.0]), sc.coupling), 2.5)

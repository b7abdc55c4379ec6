"""Synthesis reproduces the paper's section-5 numbers and rejects bad plants."""

from __future__ import annotations

import numpy as np
import pytest

from agent.errors import SynthesisError
from agent.scenario import FollowerSpec, load_scenario
from agent.synthesis import synthesise, synthesise_follower
from tests.conftest import PAPER, PLANAR

# U_1..U_4, K_12, K_22 as printed; K_32, K_42 follow from eq. 14 (the paper omits them)
PAPER_U = {"F1": [[0, 1]], "F2": [[1, 3]], "F3": [[-1, -2]], "F4": [[-2, -1]]}
PAPER_K2 = {"F1": [[-1, 0]], "F2": [[1.5, -6]], "F3": [[-3, 3]], "F4": [[-4, -1]]}


def test_paper_numbers_reproduce_exactly() -> None:
    gains = synthesise(load_scenario(PAPER))
    for fid in PAPER_U:
        np.testing.assert_allclose(gains[fid].U, PAPER_U[fid], atol=1e-12, rtol=0)
        np.testing.assert_allclose(gains[fid].K2, PAPER_K2[fid], atol=1e-12, rtol=0)
        assert gains[fid].residual < 1e-12
        assert gains[fid].stability_margin > 0
        assert not gains[fid].K1_from_lqr


def _follower(A, B, K1=None) -> FollowerSpec:  # type: ignore[no-untyped-def]
    A, B = np.array(A, float), np.array(B, float)
    return FollowerSpec(id="F9", A=A, B=B, K1=None if K1 is None else np.array(K1, float),
                        x0=np.zeros(A.shape[0]), eta0=np.zeros(A.shape[0]))


def test_unsolvable_regulator_names_follower_and_residual() -> None:
    S = np.array([[0.0, 1.0], [-1.0, 0.0]])
    # B only actuates the second state, but S - A needs the first row changed too
    f = _follower([[1.0, 0.0], [0.0, 0.0]], [[0.0], [1.0]], [[-1.0, -1.0]])
    with pytest.raises(SynthesisError, match=r"follower F9: regulator equation .* residual"):
        synthesise_follower(f, S)


def test_non_stabilising_k1_is_refused() -> None:
    S = np.array([[0.0, 1.0], [-1.0, 0.0]])
    f = _follower([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], [[1.0, 1.0]])
    with pytest.raises(SynthesisError, match="F9: K1 does not stabilise"):
        synthesise_follower(f, S)


def test_lqr_fallback_stabilises() -> None:
    gains = synthesise(load_scenario(PLANAR))
    for g in gains.values():
        assert g.K1_from_lqr
        assert g.stability_margin > 0
        np.testing.assert_allclose(g.K1 + g.K2, g.U, atol=1e-12)

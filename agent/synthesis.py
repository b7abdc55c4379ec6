"""Controller synthesis for each follower (paper, eqs. 5 and 14).

For follower ``i`` with plant ``x' = A x + B u`` and exosystem ``v' = S v``:

1. solve the regulator equation ``S = A + B U`` for ``U`` (least squares, then an
   exactness check: the equation is solvable only if ``S - A`` lies in the column
   space of ``B``);
2. take ``K1`` from the scenario, or compute a stabilising one by LQR (Q = I, R = I);
   check that ``A + B K1`` is Hurwitz;
3. ``K2 = U - K1``, so that ``u = K1 x + K2 eta`` gives ``x' = S x`` once ``x = eta``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from agent.errors import SynthesisError
from agent.scenario import FollowerSpec, Matrix, Scenario

__all__ = ["Gains", "synthesise", "synthesise_follower"]

#: relative residual above which the regulator equation counts as unsolvable
REGULATOR_RTOL = 1e-9


@dataclass(frozen=True)
class Gains:
    """The synthesised controller of one follower. Shapes: U, K1, K2 are (m, n)."""

    id: str
    U: Matrix
    K1: Matrix
    K2: Matrix
    K1_from_lqr: bool
    closed_loop_eigs: NDArray[np.complex128]  # eigenvalues of A + B K1
    residual: float  # ||A + B U - S||_F

    @property
    def stability_margin(self) -> float:
        """-max Re(eig(A + B K1)) (> 0 for a Hurwitz closed loop)."""
        return float(-np.max(self.closed_loop_eigs.real))


def synthesise_follower(f: FollowerSpec, S: Matrix) -> Gains:
    """Synthesise U, K1, K2 for one follower; raises SynthesisError naming it."""
    target = S - f.A
    U, *_ = np.linalg.lstsq(f.B, target, rcond=None)
    residual = float(np.linalg.norm(f.A + f.B @ U - S))
    scale = max(1.0, float(np.linalg.norm(target)))
    if residual > REGULATOR_RTOL * scale:
        raise SynthesisError(
            f"follower {f.id}: regulator equation S = A + B U has no solution "
            f"(least-squares residual {residual:.3g}; S - A is not in the range of B)"
        )
    if f.K1 is not None:
        K1 = np.array(f.K1)
        from_lqr = False
    else:
        K1 = _lqr(f)
        from_lqr = True
    eigs = np.linalg.eigvals(f.A + f.B @ K1)
    if np.max(eigs.real) >= 0:
        raise SynthesisError(
            f"follower {f.id}: K1 does not stabilise the plant: A + B K1 has eigenvalue "
            f"{_fmt_eig(eigs[np.argmax(eigs.real)])} (real part must be < 0)"
        )
    K2 = U - K1
    U64, K1_64, K2_64 = (np.asarray(a, dtype=np.float64) for a in (U, K1, K2))
    for arr in (U64, K1_64, K2_64):
        arr.setflags(write=False)
    return Gains(f.id, U64, K1_64, K2_64, from_lqr, np.asarray(eigs, dtype=np.complex128),
                 residual)


def synthesise(sc: Scenario) -> dict[str, Gains]:
    """Gains of every follower, by id."""
    return {f.id: synthesise_follower(f, sc.S) for f in sc.followers}


def _lqr(f: FollowerSpec) -> Matrix:
    n, m = f.B.shape
    try:
        P = scipy.linalg.solve_continuous_are(f.A, f.B, np.eye(n), np.eye(m))
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise SynthesisError(
            f"follower {f.id}: no K1 given and LQR failed ((A, B) not stabilisable?): {exc}"
        ) from None
    K: Matrix = -(f.B.T @ P)
    return K


def _fmt_eig(z: complex) -> str:
    return f"{z.real:.4g}{z.imag:+.4g}j" if abs(z.imag) > 1e-12 else f"{z.real:.4g}"

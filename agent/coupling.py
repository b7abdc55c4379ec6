"""Coupling laws: the weight a_ij (or b_ki) of an edge, from the distance between the
receiver's position and the sender's position as the receiver last heard it.

``fixed``: the configured weight on every edge.

``variable``: a continuous reading of the paper's eq. (10), with ``d`` the Euclidean
distance (the paper writes ``x_i - x_j``, a vector, in the conditions)::

    a(d) = 0                                      d <= beta_hat - gamma1   (too close)
           (d - (beta_hat - gamma1)) / gamma1     beta_hat - gamma1 < d < beta_hat
           1                                      beta_hat <= d <= zeta - gamma2
           min(a_max, (2 gamma2 zeta - gamma2^2)
                      / (zeta^2 - d^2))           zeta - gamma2 < d < zeta
           a_max                                  d >= zeta

Every piece meets the next (0 at beta_hat - gamma1, 1 at beta_hat, 1 at
zeta - gamma2, a_max where the growing term reaches it), so ``a`` is continuous,
nondecreasing and bounded in [0, a_max]. docs/paper.md gives the reasons.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agent.scenario import CouplingSpec

__all__ = ["edge_weights", "variable_weight"]


def variable_weight(d: NDArray[np.float64], c: CouplingSpec) -> NDArray[np.float64]:
    """The variable law at distances ``d`` (any shape); same shape out."""
    d = np.asarray(d, dtype=np.float64)
    lo = c.beta_hat - c.gamma1
    # np.clip's value, without its per-call overhead (what a period of a few agents pays)
    w = np.minimum(np.maximum((d - lo) / c.gamma1, 0.0), 1.0)
    near_pole = d > c.zeta - c.gamma2
    if near_pole.any():
        num = 2.0 * c.gamma2 * c.zeta - c.gamma2**2
        den = c.zeta**2 - d[near_pole] ** 2
        grow = np.where(den > 0, num / np.where(den > 0, den, 1.0), np.inf)
        w[near_pole] = np.minimum(grow, c.a_max)
    return w


def edge_weights(d: NDArray[np.float64], c: CouplingSpec) -> NDArray[np.float64]:
    """Weights of edges whose endpoints are ``d`` apart, under the scenario's law."""
    if c.law == "fixed":
        return np.full(np.shape(d), c.weight)
    return variable_weight(d, c)

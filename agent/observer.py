"""The distributed observer, advanced exactly over one control period.

Continuous-time observer of follower i (the paper's eq. 11, hats = what was broadcast)::

    eta_i' = S eta_i + gamma z_i(t),
    z_i(t) = sum_j a_ij (eta_hat_j(t) - eta_hat_i(t)) + sum_k b_ki (v_hat_k(t) - eta_hat_i(t))

Over a period [t_k, t_k + dt) the weights are held and the hats follow the hold model:

* ``zoh``: hats constant, so z is constant and
  ``eta(t_k + dt) = Phi eta + gamma Gamma0 z`` with ``Phi = expm(S dt)`` and
  ``Gamma0 = int_0^dt expm(S r) dr``;
* ``model``: every hat follows ``expm(S tau)``, so ``z(t_k + tau) = expm(S tau) z`` and
  ``eta(t_k + dt) = Phi (eta + gamma dt z)``.

Both are exact solutions of the ODE (no integration error).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = [
    "ObserverDiscretisation",
    "control_input",
    "coupling_term",
    "discretise_observer",
    "observer_step",
    "predict",
]

Arr = NDArray[np.float64]


@dataclass(frozen=True)
class ObserverDiscretisation:
    dt_s: float
    Phi: Arr  # (n, n) expm(S dt)
    Gamma0: Arr  # (n, n) int_0^dt expm(S r) dr


def discretise_observer(S: Arr, dt_s: float) -> ObserverDiscretisation:
    """Phi and Gamma0 from one matrix exponential of ``[[S, I], [0, 0]] dt``."""
    n = S.shape[0]
    aug = np.zeros((2 * n, 2 * n))
    aug[:n, :n] = S
    aug[:n, n:] = np.eye(n)
    E = scipy.linalg.expm(aug * dt_s)
    Phi, Gamma0 = E[:n, :n].copy(), E[:n, n:].copy()
    Phi.setflags(write=False)
    Gamma0.setflags(write=False)
    return ObserverDiscretisation(dt_s, Phi, Gamma0)


def observer_step(eta: Arr, z: Arr, gamma: float, d: ObserverDiscretisation, hold: str) -> Arr:
    """eta at the end of the period; ``eta``, ``z`` of shape (..., n)."""
    if hold == "zoh":
        out: Arr = eta @ d.Phi.T + gamma * (z @ d.Gamma0.T)
    else:
        out = (eta + (gamma * d.dt_s) * z) @ d.Phi.T
    return out


def predict(hat: Arr, d: ObserverDiscretisation, hold: str) -> Arr:
    """A held value one period later under the hold model; shape (..., n)."""
    if hold == "zoh":
        return hat
    out: Arr = hat @ d.Phi.T
    return out


def coupling_term(hats_src: Arr, hats_dst: Arr, w: Arr, dst: NDArray[np.int64], p: int) -> Arr:
    """``z[i] = sum over edges e into i of w[e] (hats_src[e] - hats_dst[e])``, summed in
    edge order. Shapes: hats (E, n), w (E,), dst (E,) receiver index in 0..p-1; out (p, n).

    The engine (all receivers at once) and an agent (its own in-edges, ``dst = 0``) call
    this same function, so both add the same terms in the same order.
    """
    diff = w[:, None] * (hats_src - hats_dst)
    n = hats_src.shape[1] if hats_src.ndim == 2 else 0
    z = np.empty((p, n))
    for c in range(n):
        z[:, c] = np.bincount(dst, weights=diff[:, c], minlength=p)
    return z


def control_input(K1: Arr, K2: Arr, x: Arr, eta: Arr) -> Arr:
    """``u = K1 x + K2 eta`` for a batch: K (p, m, n), x and eta (p, n); out (p, m)."""
    out: Arr = np.einsum("pmn,pn->pm", K1, x) + np.einsum("pmn,pn->pm", K2, eta)
    return out

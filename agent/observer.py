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
    "times_t",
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


def times_t(a: Arr, M: Arr, by_row: bool = False) -> Arr:
    """``a @ M.T`` for rows ``a`` (p, n). ``by_row``: each row computed exactly as a batch
    of one computes it (numpy's stacked product; a plain product of several rows may
    round differently in the last bit), so that a host's vectorised followers
    (:mod:`agent.batch`) and one follower alone (:mod:`agent.core`) get the same bits."""
    if by_row and a.ndim == 2 and a.shape[0] > 1:
        rows: Arr = np.matmul(a[:, None, :], M.T)[:, 0, :]
        return rows
    out: Arr = a @ M.T
    return out


def observer_step(eta: Arr, z: Arr, gamma: float, d: ObserverDiscretisation, hold: str,
                  by_row: bool = False) -> Arr:
    """eta at the end of the period; ``eta``, ``z`` of shape (..., n). ``by_row``: see
    :func:`times_t`."""
    if hold == "zoh":
        out: Arr = times_t(eta, d.Phi, by_row) + gamma * times_t(z, d.Gamma0, by_row)
    else:
        out = times_t(eta + (gamma * d.dt_s) * z, d.Phi, by_row)
    return out


def predict(hat: Arr, d: ObserverDiscretisation, hold: str, by_row: bool = False) -> Arr:
    """A held value one period later under the hold model; shape (..., n). ``by_row``:
    see :func:`times_t`."""
    if hold == "zoh":
        return hat
    return times_t(hat, d.Phi, by_row)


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

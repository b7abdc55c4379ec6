"""Linear time-invariant plants, discretised exactly under a zero-order hold on u."""

from __future__ import annotations

import functools

import numpy as np
import scipy.linalg
from numpy.typing import NDArray

__all__ = ["LinearPlant", "step_batch", "zoh_discretise"]

Arr = NDArray[np.float64]


def zoh_discretise(A: Arr, B: Arr, dt_s: float) -> tuple[Arr, Arr]:
    """``(Ad, Bd)`` with ``x(t + dt) = Ad x(t) + Bd u`` for u held over the period,
    from one matrix exponential of ``[[A, B], [0, 0]] dt``. A (n, n), B (n, m).
    Fresh arrays each call; the exponential is computed once per distinct plant (a host
    of a thousand followers of a few models opens a thousand plants)."""
    A, B = np.asarray(A, dtype=np.float64), np.asarray(B, dtype=np.float64)
    Ad, Bd = _zoh(A.tobytes(), A.shape, B.tobytes(), B.shape, float(dt_s))
    return Ad.copy(), Bd.copy()


@functools.lru_cache(maxsize=256)
def _zoh(a: bytes, a_shape: tuple[int, ...], b: bytes, b_shape: tuple[int, ...],
         dt_s: float) -> tuple[Arr, Arr]:
    A = np.frombuffer(a).reshape(a_shape)
    B = np.frombuffer(b).reshape(b_shape)
    n, m = B.shape
    aug = np.zeros((n + m, n + m))
    aug[:n, :n] = A
    aug[:n, n:] = B
    E = scipy.linalg.expm(aug * dt_s)
    return E[:n, :n].copy(), E[:n, n:].copy()


def step_batch(Ad: Arr, Bd: Arr, x: Arr, u: Arr) -> Arr:
    """One period for a batch of plants: Ad (p, n, n), Bd (p, n, m), x (p, n), u (p, m)."""
    out: Arr = np.einsum("pij,pj->pi", Ad, x) + np.einsum("pij,pj->pi", Bd, u)
    return out


class LinearPlant:
    """``x' = A x + B u``, stepped one control period at a time.

    Not thread-safe: one loop owns it. ``x`` is the state at the current period start.
    """

    def __init__(self, A: Arr, B: Arr, dt_s: float, x0: Arr) -> None:
        self.Ad, self.Bd = zoh_discretise(np.asarray(A, float), np.asarray(B, float), dt_s)
        self.dt_s = dt_s
        self.x: Arr = np.array(x0, dtype=np.float64)
        if self.x.shape != (self.Ad.shape[0],):
            raise ValueError(f"x0: expected {self.Ad.shape[0]} entries, found {self.x.shape}")

    def step(self, u: Arr) -> Arr:
        """Hold ``u`` (m,) for one period; returns the new state (n,)."""
        u = np.asarray(u, dtype=np.float64)
        self.x = step_batch(self.Ad[None], self.Bd[None], self.x[None], u[None])[0]
        return self.x

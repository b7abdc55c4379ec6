"""Exact discretisation of plant and observer, checked against a fine RK4."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.linalg

from agent.observer import discretise_observer, observer_step
from sim_plant.linear import LinearPlant, zoh_discretise

S = np.array([[1.0, -3.0], [1.0, -1.0]])


def rk4(f: Callable[[float, np.ndarray], np.ndarray], y: np.ndarray, T: float,
        steps: int = 4000) -> np.ndarray:
    h = T / steps
    t = 0.0
    for _ in range(steps):
        k1 = f(t, y)
        k2 = f(t + h / 2, y + h / 2 * k1)
        k3 = f(t + h / 2, y + h / 2 * k2)
        k4 = f(t + h, y + h * k3)
        y = y + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        t += h
    return y


def test_observer_zoh_step_is_exact() -> None:
    dt, gamma = 0.05, 1.3
    d = discretise_observer(S, dt)
    eta, z = np.array([0.7, -1.2]), np.array([0.3, 0.9])
    ref = rk4(lambda t, e: S @ e + gamma * z, eta, dt)
    np.testing.assert_allclose(observer_step(eta, z, gamma, d, "zoh"), ref, atol=1e-13)


def test_observer_model_step_is_exact() -> None:
    dt, gamma = 0.05, 0.8
    d = discretise_observer(S, dt)
    eta, z = np.array([0.7, -1.2]), np.array([0.3, 0.9])
    ref = rk4(lambda t, e: S @ e + gamma * scipy.linalg.expm(S * t) @ z, eta, dt)
    np.testing.assert_allclose(observer_step(eta, z, gamma, d, "model"), ref, atol=1e-13)


def test_observer_step_is_batched() -> None:
    d = discretise_observer(S, 0.01)
    eta = np.arange(8.0).reshape(4, 2)
    z = np.ones((4, 2))
    for hold in ("zoh", "model"):
        batch = observer_step(eta, z, 1.0, d, hold)
        for i in range(4):
            np.testing.assert_allclose(batch[i], observer_step(eta[i], z[i], 1.0, d, hold),
                                       rtol=0, atol=1e-15)


def test_plant_zoh_is_exact() -> None:
    A = np.array([[1.0, -1.0], [1.0, 0.0]])
    B = np.array([[-2.0], [-1.0]])
    u = np.array([0.4])
    x0 = np.array([6.0, -4.0])
    ref = rk4(lambda t, x: A @ x + B @ u, x0, 0.1)
    plant = LinearPlant(A, B, 0.1, x0)
    np.testing.assert_allclose(plant.step(u), ref, atol=1e-12)
    Ad, Bd = zoh_discretise(A, B, 0.1)
    np.testing.assert_allclose(Ad @ x0 + Bd @ u, ref, atol=1e-12)

"""The scenario's ``[safety]`` table (docs/safety.md): its declaration, the defaults that
depend on the scenario's scale, and the rules a type cannot say. Beside the filter, as
the ``[vehicle]`` table lives with the vehicle vocabulary (:mod:`agent.vehicle`)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from typing import Any

from agent._validation import NonNegative, Positive, Table
from agent.vehicle import VehicleSpec

__all__ = ["RESPONSE_S", "SafetySpec", "fit_safety"]

#: a multirotor autopilot's velocity response to a setpoint, s: ArduCopter 4.7 SITL's
#: measured 0.15 s dead time and two 0.27 s lags (sim_plant._tracking), rounded up
RESPONSE_S = 0.7


class SafetySpec(Table, frozen=True):
    """The safety filter on every follower's command. What is not given is fitted to the
    scenario (:func:`fit_safety`): ``d_safe_m`` 2 m with vehicles, else
    ``coupling.beta_hat``; ``radius_m`` 5 ``d_safe_m``; ``alpha`` (1/s) 1 / (5 ``dt_s``);
    ``rate_hz`` (poses) 1 / ``dt_s``; ``pose_timeout_s`` 10 poses; ``speed_max_m_s`` (what
    a stale pose's disc grows at) the vehicles' horizontal limit, else unknown;
    ``response_s``: how long a vehicle takes to follow a velocity setpoint (its autopilot's
    loop and the bridge's latency; the filter then keeps apart the points ``p +
    response_s · v``, docs/safety.md), with velocity setpoints 0.7 s + ``dt_s`` (ArduCopter's
    measured response and a period), else 0."""

    enabled: bool = True
    d_safe_m: Positive = 0.3
    radius_m: Positive = 1.5
    alpha: Positive = 20.0
    rate_hz: Positive = 100.0
    pose_timeout_s: Positive = 0.1
    speed_max_m_s: Positive = math.inf
    response_s: NonNegative = 0.0

    def problems(self, dt_s: float) -> Iterator[str]:
        """What the types cannot say, each as ``safety.KEY: …``."""
        if self.radius_m <= self.d_safe_m:
            yield (f"safety.radius_m: expected more than d_safe_m ({self.d_safe_m:g}), "
                   f"found {self.radius_m:g}")
        if self.alpha * dt_s > 1:
            yield f"safety.alpha: expected at most 1 / dt_s ({1 / dt_s:g}), found {self.alpha:g}"
        if self.rate_hz * dt_s > 1 + 1e-9:
            yield (f"safety.rate_hz: expected at most one pose a period ({1 / dt_s:g}), "
                   f"found {self.rate_hz:g}")


def fit_safety(doc: dict[str, Any]) -> None:
    """Fill in the ``[safety]`` defaults of the scenario document ``doc`` (parsed TOML)
    that depend on its scale; values of the wrong type are left for the decoder to name."""
    safety = doc.setdefault("safety", {})
    if not isinstance(safety, dict):
        return
    num = (int, float)
    dt, vehicle = doc.get("dt_s", 0.01), doc.get("vehicle")
    coupling = c if isinstance(c := doc.get("coupling"), dict) else {}
    if isinstance(vehicle, dict):
        safety.setdefault("d_safe_m", 2.0)
        vmax = vehicle.get("max_velocity_m_s", VehicleSpec.max_velocity_m_s)
        if isinstance(vmax, list | tuple) and all(isinstance(v, num) for v in vmax[:2]):
            safety.setdefault("speed_max_m_s", math.hypot(*vmax[:2]))
        inputs = vehicle.get("input", ())
        if (isinstance(inputs, list | tuple) and inputs
                and all(isinstance(c, str) and c.startswith("v_") for c in inputs)
                and isinstance(dt, num)):
            # ArduCopter's velocity response, measured (0.15 s dead time and two 0.27 s
            # lags: 0.69 s), and one period of the follower's loop
            safety.setdefault("response_s", RESPONSE_S + dt)
    elif isinstance(beta := coupling.get("beta_hat", 0.3), num):
        safety.setdefault("d_safe_m", beta)
    if isinstance(d := safety.get("d_safe_m"), num):
        safety.setdefault("radius_m", 5.0 * d)
    if isinstance(dt, num) and dt > 0:
        safety.setdefault("alpha", 1.0 / (5.0 * dt))
        safety.setdefault("rate_hz", 1.0 / dt)
    if isinstance(rate := safety.get("rate_hz"), num) and rate > 0:
        safety.setdefault("pose_timeout_s", 10.0 / rate)

"""How closely a simulated vehicle follows its velocity commands: response models fitted to
the real autopilots (``../shared/autopilot-reference/``: a 1 m/s step north for 5 s at
altitude, take-off, landing), as :class:`~sim_plant.multirotor.MultirotorParams` fields.

* ``ideal`` -- the plain first-order lag (``tau_xy_s``, 0.3 s by default: 90 % of a step
  in 0.7 s), no delay, no drift: what the simulator did before it was fitted, and what a
  controller's own model of its plant says.
* ``arducopter`` -- ArduCopter 4.7 SITL: 0.15 s dead time, two 0.27 s lags, gain 0.99
  (10/50/90 % of a 1 m/s step at 0.30/0.62/1.24 s; real 0.32/0.62/1.22), no drift.
* ``px4-sih`` -- PX4 SITL with the SIH quad: 0.25 s dead time, a 0.28 s lag, gain 0.87
  of which 0.33 comes through a 2.6 s creep (50 % at 0.8 s, 0.83 m/s after 5 s; real
  0.69-0.83 s and 0.83-0.86 m/s, never 90 %), a vertical gain of 0.93 (1.4 m/s of a
  1.5 m/s climb), and a biased velocity estimate while airborne (0.1 m/s random per
  horizontal axis, 10 s correlation; 0.15 m/s down): commanded to hold still in velocity,
  it drifts sideways and sinks as the real one does (0.27-0.60 m and 0.44-0.92 m in 5 s).

Each preset is a mapping of field overrides; :func:`tracking_params` applies one to a
base :class:`~sim_plant.multirotor.MultirotorParams` (keeping its wind, noise and seed).
"""

from __future__ import annotations

from dataclasses import replace
from types import MappingProxyType
from typing import Any, Final

from sim_plant._errors import SimConfigError
from sim_plant.multirotor import MultirotorParams

__all__ = ["TRACKING_MODELS", "tracking_params"]

# ideal keeps the base's time constants (a scenario's plant model shapes them)
_IDEAL: Final = MappingProxyType({
    "delay_s": 0.0, "tau_pre_xy_s": 0.0, "tau_pre_z_s": 0.0, "gain_xy": 1.0, "gain_z": 1.0,
    "creep_xy": 0.0, "drift_std_m_s": 0.0, "sink_m_s": 0.0,
})
#: name -> MultirotorParams field overrides
TRACKING_MODELS: Final = MappingProxyType({
    "ideal": _IDEAL,
    "arducopter": MappingProxyType({
        **_IDEAL, "delay_s": 0.15, "tau_pre_xy_s": 0.271, "tau_xy_s": 0.271, "gain_xy": 0.99,
        "tau_z_s": 0.27,
    }),
    "px4-sih": MappingProxyType({
        **_IDEAL, "delay_s": 0.25, "tau_pre_xy_s": 0.28, "tau_xy_s": 0.05, "gain_xy": 0.87,
        "creep_xy": 0.33, "creep_tau_s": 2.6, "tau_z_s": 0.15, "gain_z": 0.93,
        "drift_std_m_s": 0.1, "drift_tau_s": 10.0, "sink_m_s": 0.15,
        "velocity_noise_std_m_s": 0.01,
    }),
})


def tracking_params(name: str, base: MultirotorParams) -> MultirotorParams:
    """``base`` with tracking model ``name``'s response (SimConfigError if unknown). Noise
    set on ``base`` (``--noise``) is kept where the model sets none."""
    model = TRACKING_MODELS.get(name)
    if model is None:
        raise SimConfigError(f"tracking: expected one of {', '.join(TRACKING_MODELS)}, "
                             f"found {name!r}")
    fields: dict[str, Any] = dict(model)
    if "velocity_noise_std_m_s" in fields:
        fields["velocity_noise_std_m_s"] = max(fields["velocity_noise_std_m_s"],
                                               base.velocity_noise_std_m_s)
    return replace(base, **fields)

"""Errors raised on purpose by sim_plant.

``sim_plant`` imports nothing from ``agent`` (the dependency rule), so its errors have
their own small root here instead of ``agent.errors.CorralError``. Each subclasses the
builtin it behaves like, so callers can catch ``ValueError`` for bad configuration.
"""

from __future__ import annotations

__all__ = ["SimConfigError", "SimPlantError", "SimStateError"]


class SimPlantError(Exception):
    """Root of every error sim_plant raises on purpose."""


class SimConfigError(SimPlantError, ValueError):
    """A model or simulator setting is out of range, non-finite or malformed."""


class SimStateError(SimPlantError, RuntimeError):
    """A simulator was used out of order: entered twice, used after close, or crashed."""

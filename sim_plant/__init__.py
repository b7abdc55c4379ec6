"""Dynamics only: the LTI plant (``linear``), the multirotor model (``multirotor``) and the
SITL-style MAVLink vehicle (``vehicle_sim``). Imports nothing from ``agent`` or ``bridge``."""

__all__ = ["linear", "multirotor", "vehicle_sim"]

"""Dynamics only: the LTI plant (``linear``), the multirotor model (``multirotor``) and the
SITL-style MAVLink vehicle (``vehicle_sim``), with the MAVLink vocabulary pymavlink does not
define (``mavlink_vocabulary``: mode tables, PX4's mode encoding, the signing epoch), which
the bridge uses too. Imports nothing from ``agent`` or ``bridge``."""

__all__ = ["linear", "mavlink_vocabulary", "multirotor", "vehicle_sim"]

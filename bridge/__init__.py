"""The MAVLink bridge: a follower's controller flies an ArduPilot or PX4 vehicle.

Plant URIs (``mavlink+tcp://``, ``mavlink+udp://``, ``mavlink+serial://``, registered as
``corral.plants`` entry points), the link and its I/O thread, the autopilots' procedures,
the lifecycle, failsafes, and the operator's fleet commands. Imports ``agent`` and
``sim_plant``; never ``corral``.
"""

__all__ = ["fleet", "mavlink"]

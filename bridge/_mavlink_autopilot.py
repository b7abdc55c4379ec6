"""What differs between ArduPilot and PX4 for the bridge: mode numbers and how to ask.

ArduCopter's ``custom_mode`` is its mode number (ArduCopter/mode.h): 4 GUIDED, 9 LAND,
17 BRAKE. PX4's is ``main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h): OFFBOARD
0x00060000, AUTO.LOITER (Hold) 0x03040000, AUTO.LAND 0x06040000, POSCTL 0x00030000.
Both take MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (plus
SAFETY_ARMED when armed, as MAVSDK sends it); ArduPilot reads param2 as the mode, PX4
param2 as the main mode and param3 as the sub mode. Nothing here has state.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

__all__ = ["ARDUPILOT", "DIALECTS", "MULTIROTOR_TYPES", "PX4", "Dialect"]

MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4 = 3, 12
#: MAV_TYPE values of multirotors: quadrotor, coaxial, helicopter, hexa, octo, tri, dodeca,
#: decarotor
MULTIROTOR_TYPES: Final = frozenset({2, 3, 4, 13, 14, 15, 29, 35})

_COPTER_MODES: Final = {
    0: "STABILIZE", 1: "ACRO", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL",
    7: "CIRCLE", 9: "LAND", 11: "DRIFT", 13: "SPORT", 14: "FLIP", 15: "AUTOTUNE",
    16: "POSHOLD", 17: "BRAKE", 18: "THROW", 19: "AVOID_ADSB", 20: "GUIDED_NOGPS",
    21: "SMART_RTL", 22: "FLOWHOLD", 23: "FOLLOW", 24: "ZIGZAG", 25: "SYSTEMID",
    26: "AUTOROTATE", 27: "AUTO_RTL", 28: "TURTLE",
}
_PX4_MAIN: Final = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD",
                    7: "STABILIZED", 8: "RATTITUDE"}
_PX4_AUTO: Final = {1: "READY", 2: "TAKEOFF", 3: "LOITER", 4: "MISSION", 5: "RTL", 6: "LAND",
                    8: "FOLLOW_TARGET", 9: "PRECLAND"}


def _px4(main: int, sub: int = 0) -> int:
    return (main << 16) | (sub << 24)


@dataclass(frozen=True)
class Dialect:
    """One autopilot family: the modes the bridge uses and how it asks for them.

    ``offboard`` is the mode in which the vehicle follows SET_POSITION_TARGET_LOCAL_NED
    (GUIDED, OFFBOARD); ``hold`` stops and holds position without RC or companion
    (BRAKE, Hold); ``land`` lands where it is. ``stream_first``: setpoints must already
    stream before the offboard mode can arm, and keep streaming in it (PX4, > 2 Hz).
    ``takeoff_command``: take off with MAV_CMD_NAV_TAKEOFF in the offboard mode
    (ArduCopter GUIDED); otherwise the bridge climbs on velocity setpoints.
    """

    name: str
    autopilot: int
    offboard: int
    hold: int
    land: int
    stream_first: bool
    takeoff_command: bool
    force_disarm: float = 21196.0  # param2 of MAV_CMD_COMPONENT_ARM_DISARM, both autopilots

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "ardupilot":
            return _COPTER_MODES.get(custom_mode, f"MODE{custom_mode}")
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        name = _PX4_MAIN.get(main, f"MAIN{main}")
        if main == 4:
            name += "." + _PX4_AUTO.get(sub, f"SUB{sub}")
        return name

    def same_mode(self, a: int, b: int) -> bool:
        """Whether two custom modes are the same mode (PX4: main and sub mode bytes)."""
        if self.name == "px4":
            return (a >> 16) & 0xFFFF == (b >> 16) & 0xFFFF
        return a == b

    def set_mode_params(self, custom_mode: int, armed: bool) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``custom_mode``."""
        base = 1.0 + (128.0 if armed else 0.0)  # CUSTOM_MODE_ENABLED | SAFETY_ARMED
        if self.name == "px4":
            return base, float((custom_mode >> 16) & 0xFF), float((custom_mode >> 24) & 0xFF)
        return base, float(custom_mode), 0.0


ARDUPILOT: Final = Dialect("ardupilot", MAV_AUTOPILOT_ARDUPILOTMEGA, offboard=4, hold=17, land=9,
                           stream_first=False, takeoff_command=True)
PX4: Final = Dialect("px4", MAV_AUTOPILOT_PX4, offboard=_px4(6), hold=_px4(4, 3),
                     land=_px4(4, 6), stream_first=True, takeoff_command=False)
#: HEARTBEAT.autopilot -> dialect
DIALECTS: Final = {d.autopilot: d for d in (ARDUPILOT, PX4)}

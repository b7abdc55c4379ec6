"""The MAVLink vocabulary that pymavlink leaves to each program, defined once for the
simulator and the bridge: ArduCopter's and PX4's mode names and numbers, PX4's
``custom_mode`` encoding, the MAVLink 2 signing clock, the force-disarm magic number.

Everything else (message ids, commands, results, flags, type masks) is pymavlink's
own: ``from pymavlink.dialects.v20 import ardupilotmega as mavlink``, then
``mavlink.MAVLINK_MSG_ID_*``, ``mavlink.MAV_CMD_*``, ``mavlink.MAV_RESULT_*``.

* ArduCopter's ``custom_mode`` is its mode number; the table is pymavlink's
  (``mavutil.mode_mapping_acm``, after ArduCopter/mode.h).
* PX4's is ``main_mode << 16 | sub_mode << 24`` (px4_custom_mode.h): OFFBOARD
  0x00060000, AUTO.LOITER (Hold) 0x03040000. The main and sub mode numbers are
  pymavlink's (``mavutil.PX4_CUSTOM_MAIN_MODE_*``, ``PX4_CUSTOM_SUB_MODE_AUTO_*``);
  pymavlink has no encoder to ``custom_mode`` (``mavutil.px4_map`` holds the parts), and
  its names (``interpret_px4_mode``) drop the ``AUTO.`` of the auto sub-modes that PX4's
  own tools show, so the names here are ``MAIN`` or ``AUTO.SUB``, as QGroundControl's
  logs and PX4's ``commander status`` print them.
* MAVLink 2 signing timestamps count 10 µs units from 2015-01-01 00:00 UTC (the
  signing spec; pymavlink's ``setup_signing`` has the same epoch, inline).
* Messages PX4 streams that pymavlink's dialects (2.4.x) do not define: their ids and
  CRC extras from MAVLink's common.xml and development.xml (``UNKNOWN_8``, ``_380``,
  ``_410``, ``_411`` to a pymavlink receiver, as the real PX4's are). CURRENT_MODE (436)
  is in pymavlink's development dialect only.

Nothing here has state; it imports nothing of ours.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Final

from pymavlink import mavutil

__all__ = [
    "COPTER_MODES",
    "CURRENT_EVENT_SEQUENCE",
    "CURRENT_MODE",
    "EVENT",
    "EXTRA_MESSAGES",
    "FORCE_DISARM",
    "LINK_NODE_STATUS",
    "PX4_AUTO_MODES",
    "PX4_MAIN_MODES",
    "SIGNING_EPOCH_S",
    "TIME_ESTIMATE_TO_TARGET",
    "copter_mode",
    "copter_mode_name",
    "px4_custom_mode",
    "px4_main_sub",
    "px4_mode",
    "px4_mode_name",
    "signing_timestamp",
]

#: MAVLink 2 signing's epoch, 2015-01-01 00:00:00 UTC, in Unix seconds
SIGNING_EPOCH_S: Final = 1420070400
#: param2 of MAV_CMD_COMPONENT_ARM_DISARM that disarms even in the air (ArduPilot and PX4)
FORCE_DISARM: Final = 21196.0

#: LINK_NODE_STATUS (development.xml)
LINK_NODE_STATUS: Final = 8
#: TIME_ESTIMATE_TO_TARGET (common.xml)
TIME_ESTIMATE_TO_TARGET: Final = 380
#: EVENT (common.xml)
EVENT: Final = 410
#: CURRENT_EVENT_SEQUENCE (common.xml)
CURRENT_EVENT_SEQUENCE: Final = 411
#: CURRENT_MODE (common.xml; pymavlink: the development dialect)
CURRENT_MODE: Final = 436
#: id -> (name, CRC extra) of the messages above that no pymavlink dialect defines
EXTRA_MESSAGES: Final[Mapping[int, tuple[str, int]]] = MappingProxyType({
    LINK_NODE_STATUS: ("LINK_NODE_STATUS", 117),
    TIME_ESTIMATE_TO_TARGET: ("TIME_ESTIMATE_TO_TARGET", 232),
    EVENT: ("EVENT", 160),
    CURRENT_EVENT_SEQUENCE: ("CURRENT_EVENT_SEQUENCE", 106),
})

#: ArduCopter mode number -> name (pymavlink's table)
COPTER_MODES: Final[Mapping[int, str]] = MappingProxyType(dict(mavutil.mode_mapping_acm))
_COPTER_NUMBERS: Final = {name: number for number, name in COPTER_MODES.items()}


def _named(prefix: str) -> dict[int, str]:
    return {value: name.removeprefix(prefix) for name, value in vars(mavutil).items()
            if name.startswith(prefix) and isinstance(value, int)}


#: PX4 main mode number -> name: MANUAL, ALTCTL, POSCTL, AUTO, ACRO, OFFBOARD, STABILIZED, ...
PX4_MAIN_MODES: Final[Mapping[int, str]] = MappingProxyType(_named("PX4_CUSTOM_MAIN_MODE_"))
#: PX4 sub mode of AUTO -> name: READY, TAKEOFF, LOITER, MISSION, RTL, LAND, ... (PRECLAND,
#: 9 in px4_custom_mode.h, is not in pymavlink's table)
PX4_AUTO_MODES: Final[Mapping[int, str]] = MappingProxyType(
    {**_named("PX4_CUSTOM_SUB_MODE_AUTO_"), 9: "PRECLAND"})
_PX4_AUTO: Final = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
_PX4_MAIN_NUMBERS: Final = {name: number for number, name in PX4_MAIN_MODES.items()}
_PX4_AUTO_NUMBERS: Final = {name: number for number, name in PX4_AUTO_MODES.items()}


def copter_mode(name: str) -> int:
    """ArduCopter's number of mode ``name`` ("GUIDED" -> 4); KeyError if it has none."""
    return _COPTER_NUMBERS[name]


def copter_mode_name(custom_mode: int) -> str:
    """The name of ArduCopter mode ``custom_mode`` ("MODE<n>" for one pymavlink lacks)."""
    return COPTER_MODES.get(custom_mode, f"MODE{custom_mode}")


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT.custom_mode of PX4 main mode ``main``, sub mode ``sub``."""
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """The main and sub mode bytes of a PX4 ``custom_mode``."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def px4_mode(name: str) -> int:
    """PX4's ``custom_mode`` of ``name`` ("OFFBOARD", "AUTO.LOITER"); KeyError if unknown."""
    main_name, _dot, sub_name = name.partition(".")
    main = _PX4_MAIN_NUMBERS[main_name]
    if (main == _PX4_AUTO) != bool(sub_name):
        raise KeyError(name)
    return px4_custom_mode(main, _PX4_AUTO_NUMBERS[sub_name] if sub_name else 0)


def px4_mode_name(custom_mode: int) -> str:
    """"POSCTL", "AUTO.LOITER" ... ("MAIN<n>", "AUTO.SUB<n>" for numbers without a name)."""
    main, sub = px4_main_sub(custom_mode)
    name = PX4_MAIN_MODES.get(main, f"MAIN{main}")
    if main == _PX4_AUTO:
        name += "." + PX4_AUTO_MODES.get(sub, f"SUB{sub}")
    return name


def signing_timestamp(unix_s: float) -> int:
    """The MAVLink 2 signing timestamp (10 µs units since 2015-01-01) at ``unix_s``."""
    return int((unix_s - SIGNING_EPOCH_S) * 1e5)

"""Outgoing MAVLink: message builders and the per-link stream scheduler.

ArduCopter streams almost nothing until asked; each link (TCP client, UDP peer) keeps
its own table of message intervals, as each ArduPilot channel does. Intervals are in
simulated seconds, and a stream due at ``t`` is stamped with ``t``.

pymavlink message objects are built here and never leave the simulator's modules.
Threading: owned by the simulator's loop thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_plant._autopilot import Autopilot
from sim_plant._personality import Behaviour, Personality
from sim_plant.multirotor import MultirotorState

__all__ = [
    "MAX_RATE_HZ",
    "REQUESTABLE",
    "STREAMABLE",
    "STREAM_GROUPS",
    "Geo",
    "Streams",
    "Telemetry",
]

MAX_RATE_HZ = 200.0
EARTH_RADIUS_M = 6378137.0
HEARTBEAT: Final[int] = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
SYS_STATUS: Final[int] = mavlink2.MAVLINK_MSG_ID_SYS_STATUS
GPS_RAW_INT: Final[int] = mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT
ATTITUDE: Final[int] = mavlink2.MAVLINK_MSG_ID_ATTITUDE
LOCAL_POSITION_NED: Final[int] = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
GLOBAL_POSITION_INT: Final[int] = mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
VFR_HUD: Final[int] = mavlink2.MAVLINK_MSG_ID_VFR_HUD
AUTOPILOT_VERSION: Final[int] = mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION
EKF_STATUS_REPORT: Final[int] = mavlink2.MAVLINK_MSG_ID_EKF_STATUS_REPORT
HOME_POSITION: Final[int] = mavlink2.MAVLINK_MSG_ID_HOME_POSITION
EXTENDED_SYS_STATE: Final[int] = mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE
STREAMABLE = frozenset(
    {
        HEARTBEAT,
        SYS_STATUS,
        GPS_RAW_INT,
        ATTITUDE,
        LOCAL_POSITION_NED,
        GLOBAL_POSITION_INT,
        VFR_HUD,
        EKF_STATUS_REPORT,
        HOME_POSITION,
        EXTENDED_SYS_STATE,
    }
)
REQUESTABLE = STREAMABLE | {AUTOPILOT_VERSION}
# REQUEST_DATA_STREAM stream ids (MAV_DATA_STREAM) -> messages, as ArduCopter groups them.
STREAM_GROUPS: dict[int, frozenset[int]] = {
    mavlink2.MAV_DATA_STREAM_EXTENDED_STATUS: frozenset(
        {SYS_STATUS, GPS_RAW_INT, EXTENDED_SYS_STATE}
    ),
    mavlink2.MAV_DATA_STREAM_POSITION: frozenset({GLOBAL_POSITION_INT, LOCAL_POSITION_NED}),
    mavlink2.MAV_DATA_STREAM_EXTRA1: frozenset({ATTITUDE}),
    mavlink2.MAV_DATA_STREAM_EXTRA2: frozenset({VFR_HUD}),
    mavlink2.MAV_DATA_STREAM_EXTRA3: frozenset({EKF_STATUS_REPORT}),
}
STREAM_GROUPS[mavlink2.MAV_DATA_STREAM_ALL] = frozenset().union(*STREAM_GROUPS.values())

_SENSORS = (
    mavlink2.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink2.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink2.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink2.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink2.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink2.MAV_SYS_STATUS_AHRS
)
_NEEDS_EKF = (
    mavlink2.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink2.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink2.MAV_SYS_STATUS_AHRS
)
_PREARM = mavlink2.MAV_SYS_STATUS_PREARM_CHECK
_EKF_READY_FLAGS = (
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_HORIZ
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_HORIZ_REL
    | mavlink2.EKF_POS_HORIZ_ABS
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_PRED_POS_HORIZ_REL
    | mavlink2.EKF_PRED_POS_HORIZ_ABS
)
_EKF_INIT_FLAGS = (  # attitude, vertical velocity and position, constant-position mode
    mavlink2.EKF_ATTITUDE
    | mavlink2.EKF_VELOCITY_VERT
    | mavlink2.EKF_POS_VERT_ABS
    | mavlink2.EKF_CONST_POS_MODE
)
_ENCODER = mavlink2.MAVLink(None)


@dataclass(frozen=True)
class Geo:
    """Home (the EKF origin): latitude and longitude in degrees, altitude AMSL in m."""

    lat_deg: float
    lon_deg: float
    alt_m: float

    def to_global(self, north_m: float, east_m: float, down_m: float) -> tuple[int, int, int]:
        """Flat-earth conversion to (lat 1e-7 deg, lon 1e-7 deg, alt AMSL mm)."""
        lat = self.lat_deg + math.degrees(north_m / EARTH_RADIUS_M)
        lon = self.lon_deg + math.degrees(
            east_m / (EARTH_RADIUS_M * math.cos(math.radians(self.lat_deg)))
        )
        return round(lat * 1e7), round(lon * 1e7), round((self.alt_m - down_m) * 1000.0)


class Streams:
    """Message intervals for one link, in simulated seconds."""

    def __init__(self, defaults_hz: tuple[tuple[int, float], ...]) -> None:
        self._defaults = {HEARTBEAT: 1.0, **dict(defaults_hz)}
        self._interval: dict[int, float] = {}
        self._due: dict[int, float] = {}
        for msg_id, hz in self._defaults.items():
            self._interval[msg_id] = 1.0 / hz
            self._due[msg_id] = 0.0

    def interval_s(self, msg_id: int) -> float | None:
        return self._interval.get(msg_id)

    def default_interval_s(self, msg_id: int) -> float | None:
        hz = self._defaults.get(msg_id)
        return 1.0 / hz if hz else None

    def set(self, msg_id: int, interval_s: float | None, now_s: float) -> None:
        """Stream ``msg_id`` every ``interval_s`` from now on; None stops it."""
        if interval_s is None:
            self._interval.pop(msg_id, None)
            self._due.pop(msg_id, None)
            return
        self._interval[msg_id] = interval_s
        self._due[msg_id] = now_s

    def due(self, now_s: float) -> list[int]:
        """Message ids due at ``now_s``; advances each one's schedule by its interval."""
        out = []
        for msg_id, due in self._due.items():
            if now_s + 1e-9 >= due:
                out.append(msg_id)
                interval = self._interval[msg_id]
                nxt = due + interval
                # Fell more than an interval behind (a stall): resynchronise, don't burst.
                self._due[msg_id] = nxt if nxt + 1e-9 > now_s else now_s + interval
        return out


class Telemetry:
    """Builds the vehicle's messages from the autopilot's state."""

    def __init__(self, autopilot: Autopilot, personality: Personality, home: Geo) -> None:
        self._ap = autopilot
        self._pers = personality
        self._home = home

    def build(self, msg_id: int, measured: MultirotorState) -> Any | None:
        """One message, or None if the vehicle would not send it now (no EKF yet)."""
        ap = self._ap
        ms = round(ap.time_s * 1000.0)
        p, v = measured.position_ned_m, measured.velocity_ned_m_s
        if msg_id == HEARTBEAT:
            return self.heartbeat()
        if msg_id == SYS_STATUS:
            health = _SENSORS if ap.ekf_ready else _SENSORS & ~_NEEDS_EKF
            prearm = _PREARM if ap.ekf_ready else 0
            return _ENCODER.sys_status_encode(
                _SENSORS | _PREARM, _SENSORS | _PREARM, health | prearm,
                100, 12600, 1000 if ap.armed else 50, 100, 0, 0, 0, 0, 0, 0,
            )  # fmt: skip
        if msg_id == ATTITUDE:
            return _ENCODER.attitude_encode(
                ms, measured.roll_rad, measured.pitch_rad, measured.yaw_rad,
                0.0, 0.0, measured.yaw_rate_rad_s,
            )  # fmt: skip
        if msg_id == EKF_STATUS_REPORT:
            flags = _EKF_READY_FLAGS if ap.ekf_ready else _EKF_INIT_FLAGS
            return _ENCODER.ekf_status_report_encode(flags, 0.02, 0.01, 0.01, 0.02, 0.0, 0.0)
        if msg_id == EXTENDED_SYS_STATE:
            return _ENCODER.extended_sys_state_encode(
                mavlink2.MAV_VTOL_STATE_UNDEFINED, ap.landed_state
            )
        if not ap.ekf_ready:
            return self._pre_ekf(msg_id, ms)
        lat, lon, alt_mm = self._home.to_global(*p)
        heading = math.degrees(measured.yaw_rad) % 360.0
        if msg_id == LOCAL_POSITION_NED:
            return _ENCODER.local_position_ned_encode(ms, p[0], p[1], p[2], v[0], v[1], v[2])
        if msg_id == GLOBAL_POSITION_INT:
            return _ENCODER.global_position_int_encode(
                ms, lat, lon, alt_mm, round(-p[2] * 1000.0),
                _cm(v[0]), _cm(v[1]), _cm(v[2]), round(heading * 100.0) % 36000,
            )  # fmt: skip
        if msg_id == GPS_RAW_INT:
            speed = math.hypot(v[0], v[1])
            cog = math.degrees(math.atan2(v[1], v[0])) % 360.0
            return _ENCODER.gps_raw_int_encode(
                round(ap.time_s * 1e6), mavlink2.GPS_FIX_TYPE_3D_FIX, lat, lon, alt_mm, 121, 200,
                round(speed * 100.0), round(cog * 100.0) % 36000, 10,
            )  # fmt: skip
        if msg_id == VFR_HUD:
            speed = math.hypot(v[0], v[1])
            throttle = 50 if ap.armed and not ap.landed else 0
            return _ENCODER.vfr_hud_encode(
                speed, speed, round(heading) % 360, throttle, alt_mm / 1000.0, -v[2]
            )
        if msg_id == HOME_POSITION:
            return self.home_position()
        if msg_id == AUTOPILOT_VERSION:
            return self.autopilot_version()
        return None

    def _pre_ekf(self, msg_id: int, ms: int) -> Any | None:
        if msg_id == GLOBAL_POSITION_INT:
            return _ENCODER.global_position_int_encode(ms, 0, 0, 0, 0, 0, 0, 0, 0)
        if msg_id == GPS_RAW_INT:
            return _ENCODER.gps_raw_int_encode(
                round(self._ap.time_s * 1e6), mavlink2.GPS_FIX_TYPE_NO_FIX,
                0, 0, 0, 9999, 9999, 0, 0, 0,
            )  # fmt: skip
        if msg_id == VFR_HUD:
            return _ENCODER.vfr_hud_encode(0.0, 0.0, 0, 0, 0.0, 0.0)
        if msg_id == AUTOPILOT_VERSION:
            return self.autopilot_version()
        return None  # LOCAL_POSITION_NED and HOME_POSITION need a position estimate

    def heartbeat(self) -> Any:
        ap = self._ap
        beh = ap.mode.behaviour
        base = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        if self._pers.is_px4:
            if beh is Behaviour.MANUAL or ap.mode.name == "POSCTL":
                base |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            else:
                base |= mavlink2.MAV_MODE_FLAG_AUTO_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        else:
            base |= mavlink2.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if beh in (Behaviour.GUIDED, Behaviour.HOLD, Behaviour.RTL):
                base |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if ap.armed:
            base |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        idle = ap.landed or not ap.armed
        status = mavlink2.MAV_STATE_STANDBY if idle else mavlink2.MAV_STATE_ACTIVE
        return _ENCODER.heartbeat_encode(
            mavlink2.MAV_TYPE_QUADROTOR, self._pers.autopilot, base, ap.mode.custom_mode, status
        )

    def home_position(self) -> Any:
        lat, lon, alt_mm = self._home.to_global(0.0, 0.0, 0.0)
        return _ENCODER.home_position_encode(
            lat, lon, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            round(self._ap.time_s * 1e6),
        )  # fmt: skip

    def autopilot_version(self) -> Any:
        caps = (
            mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
            | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
        )
        if self._pers.is_px4:
            caps |= mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 official
        else:
            caps |= mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
            version = (4 << 24) | (7 << 16) | (0 << 8) | 0  # 4.7.0-dev
        zeros8 = [0] * 8
        return _ENCODER.autopilot_version_encode(
            caps, version, 0, 0, 0, zeros8, zeros8, zeros8, 0, 0, 0, [0] * 18
        )

    @staticmethod
    def statustext(severity: int, text: str) -> Any:
        return _ENCODER.statustext_encode(severity, text.encode("ascii", "replace")[:50])

    @staticmethod
    def command_ack(command: int, result: int, sysid: int, compid: int) -> Any:
        return _ENCODER.command_ack_encode(command, result, 0, 0, sysid, compid)

    @staticmethod
    def message_interval(msg_id: int, interval_us: int) -> Any:
        return _ENCODER.message_interval_encode(msg_id, interval_us)

    @staticmethod
    def param_value(name: str, value: float, ptype: int, count: int, index: int) -> Any:
        return _ENCODER.param_value_encode(name.encode("ascii"), value, ptype, count, index)

    @staticmethod
    def timesync(tc1: int, ts1: int) -> Any:
        return _ENCODER.timesync_encode(tc1, ts1)


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, round(v_m_s * 100.0)))

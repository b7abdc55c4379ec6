"""Outgoing MAVLink: message builders and the per-link stream scheduler.

ArduCopter streams almost nothing until asked (HEARTBEAT from 1 s of boot); PX4 streams
36 message types at once on every link (:mod:`sim_plant._telemetry_px4` builds those the
two share no builder for). Each link (TCP client, UDP peer) keeps its own table of
message intervals, as each ArduPilot channel and PX4 mavlink instance does. Intervals are
in simulated seconds, and a stream due at ``t`` is stamped with ``t``.

pymavlink message objects are built here and never leave the simulator's modules.
Threading: owned by the simulator's loop thread.
"""

from __future__ import annotations

import math
import socket
from dataclasses import dataclass
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_plant._autopilot import Autopilot
from sim_plant._personality import Personality
from sim_plant._telemetry_px4 import PX4_BUILDERS, Px4Context, quaternion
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
GPS_GLOBAL_ORIGIN: Final[int] = mavlink2.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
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
    | set(PX4_BUILDERS)
)
REQUESTABLE = STREAMABLE | {AUTOPILOT_VERSION, GPS_GLOBAL_ORIGIN}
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
    """Message intervals for one link, in simulated seconds. ``defaults`` are (message id,
    Hz, from s): each starts at that time of the vehicle's boot, or at once (``now_s``)
    on a link opened later; HEARTBEAT is 1 Hz from ``heartbeat_from_s``."""

    def __init__(self, defaults: tuple[tuple[int, float, float], ...], now_s: float = 0.0,
                 heartbeat_from_s: float = 0.0) -> None:
        table = {HEARTBEAT: (1.0, heartbeat_from_s),
                 **{msg_id: (hz, start) for msg_id, hz, start in defaults}}
        self._defaults = {msg_id: hz for msg_id, (hz, _start) in table.items()}
        self._interval: dict[int, float] = {}
        self._due: dict[int, float] = {}
        for msg_id, (hz, start) in table.items():
            self._interval[msg_id] = 1.0 / hz
            self._due[msg_id] = max(start, now_s)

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
        self._text_id = 0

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
        px4_builder = PX4_BUILDERS.get(msg_id)
        if px4_builder is not None:
            ctx = Px4Context(ap.time_s, ap.armed, ap.landed_state, ap.mode.custom_mode,
                             measured, self._home.alt_m, self._home.to_global(*p))
            return px4_builder(ctx)
        if msg_id == AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == GPS_GLOBAL_ORIGIN:
            return self.gps_global_origin() if ap.boot.home_set(ap.time_s) else None
        if not ap.ekf_ready and not self._pers.is_px4:  # PX4 sends positions from boot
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
            return self.home_position() if ap.boot.home_set(ap.time_s) else None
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
        if msg_id == HOME_POSITION and self._ap.boot.home_set(self._ap.time_s):
            return self.home_position()
        return None  # LOCAL_POSITION_NED needs a position estimate

    def heartbeat(self) -> Any:
        ap = self._ap
        return _ENCODER.heartbeat_encode(mavlink2.MAV_TYPE_QUADROTOR, self._pers.autopilot,
                                         ap.base_mode, ap.mode.custom_mode, ap.system_status)

    def home_position(self) -> Any:
        lat, lon, alt_mm = self._home.to_global(0.0, 0.0, 0.0)
        # ArduCopter sends a NaN attitude; PX4 the identity
        q = quaternion(0.0, 0.0, 0.0) if self._pers.is_px4 else [math.nan] * 4
        return _ENCODER.home_position_encode(
            lat, lon, alt_mm, 0.0, 0.0, 0.0, q, 0.0, 0.0, 0.0, round(self._ap.time_s * 1e6),
        )

    def gps_global_origin(self) -> Any:
        lat, lon, alt_mm = self._home.to_global(0.0, 0.0, 0.0)
        return _ENCODER.gps_global_origin_encode(lat, lon, alt_mm, round(self._ap.time_s * 1e6))

    def autopilot_version(self) -> Any:
        ident = self._pers.identity
        uid2 = ident.uid2 or _machine_serial()
        return _ENCODER.autopilot_version_encode(
            ident.capabilities, ident.flight_sw_version, ident.middleware_sw_version,
            ident.os_sw_version, ident.board_version, list(ident.flight_custom_version),
            list(ident.middleware_custom_version), [0] * 8, 0, 0, ident.uid, list(uid2),
        )

    def statustext(self, severity: int, text: str, chunked: bool = False) -> list[Any]:
        """STATUSTEXT: cut at 50 characters (ArduPilot), or, ``chunked``, in 50-character
        pieces with a shared id and chunk numbers (PX4)."""
        raw = text.encode("ascii", "replace")
        if not chunked or len(raw) <= 50:
            return [_ENCODER.statustext_encode(severity, raw[:50])]
        self._text_id = self._text_id % 65535 + 1
        return [_ENCODER.statustext_encode(severity, raw[i:i + 50], self._text_id, n)
                for n, i in enumerate(range(0, len(raw), 50))]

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


def _machine_serial() -> bytes:
    """ArduPilot SITL's serial number (AUTOPILOT_VERSION.uid2): the first 17 characters
    of /etc/machine-id (the hostname where there is none), NUL-terminated in 18 bytes -- the
    same for every SITL instance on a machine, as for every simulated vehicle here."""
    for path in ("/etc/machine-id", "/var/lib/dbus/machine-id"):
        try:
            with open(path, "rb") as f:
                text = f.read(17).split(b"\n")[0]
        except OSError:
            continue
        if text:
            return text[:17].ljust(18, b"\0")
    return socket.gethostname().encode("ascii", "replace")[:17].ljust(18, b"\0")


def _cm(v_m_s: float) -> int:
    return max(-32768, min(32767, round(v_m_s * 100.0)))

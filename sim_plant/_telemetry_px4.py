"""The messages PX4 SITL streams by default on its offboard link, beyond the common ones
(:mod:`sim_plant._telemetry`): their builders from the simulated state, and the
encoder for the four message ids no pymavlink dialect defines.

The set and rates are PX4's, as measured (36 message types, ~385 msg/s; the table is
``default_streams`` in :mod:`sim_plant._personality`). The values are consistent with the
simulated state (attitude, position, velocity, altitude, pressure, battery) or constant
where nothing is simulated (vibration, servo outputs, Remote ID). pymavlink message
objects are built here and never leave the simulator's modules.
Threading: called on the simulator's loop thread.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2
from pymavlink.dialects.v20 import development as mavlink_dev

from sim_plant.mavlink_vocabulary import (
    CURRENT_EVENT_SEQUENCE,
    CURRENT_MODE,
    EXTRA_MESSAGES,
    LINK_NODE_STATUS,
    TIME_ESTIMATE_TO_TARGET,
)
from sim_plant.multirotor import GRAVITY_M_S2, MultirotorState

__all__ = ["PX4_BUILDERS", "RawMessage", "quaternion"]

_ENCODER = mavlink2.MAVLink(None)
_DEV = mavlink_dev.MAVLink(None)
_M = mavlink2
SEA_LEVEL_HPA = 1013.25
_NAN = float("nan")


class RawMessage(mavlink2.MAVLink_message):  # type: ignore[misc]
    """A message pymavlink's dialect lacks, framed (sequence, CRC extra, signing) by
    pymavlink's own packer: ``payload`` is its wire-order fields."""

    def __init__(self, msg_id: int, payload: bytes) -> None:
        name, self._crc_extra = EXTRA_MESSAGES[msg_id]
        super().__init__(msg_id, name)
        self._fieldnames: list[str] = []
        self._raw = payload

    def pack(self, mav: Any, force_mavlink1: bool = False) -> bytes:
        return bytes(self._pack(mav, self._crc_extra, self._raw, force_mavlink1=force_mavlink1))


def quaternion(roll: float, pitch: float, yaw: float) -> list[float]:
    """The attitude quaternion (w, x, y, z) of Euler angles in radians (ZYX)."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return [cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy]


class Px4Context:
    """What the builders read: the autopilot's time and status, the state, home."""

    def __init__(self, time_s: float, armed: bool, landed_state: int, custom_mode: int,
                 state: MultirotorState, home_alt_m: float, geo: tuple[int, int, int]) -> None:
        self.time_s, self.armed, self.landed_state = time_s, armed, landed_state
        self.custom_mode, self.s, self.home_alt_m, self.geo = custom_mode, state, home_alt_m, geo

    @property
    def ms(self) -> int:
        return round(self.time_s * 1000.0)

    @property
    def us(self) -> int:
        return round(self.time_s * 1e6)


def _pressure_hpa(alt_amsl_m: float) -> float:
    return float(SEA_LEVEL_HPA * (1.0 - 2.25577e-5 * alt_amsl_m) ** 5.25588)


def _altitude(c: Px4Context) -> Any:
    alt = -c.s.position_ned_m[2]
    amsl = c.home_alt_m + alt
    return _ENCODER.altitude_encode(c.us, amsl, amsl, alt, alt, _NAN, max(alt, 0.0))


def _attitude_quaternion(c: Px4Context) -> Any:
    s = c.s
    q = quaternion(s.roll_rad, s.pitch_rad, s.yaw_rad)
    return _ENCODER.attitude_quaternion_encode(c.ms, *q, 0.0, 0.0, s.yaw_rate_rad_s, [0.0] * 4)


def _attitude_target(c: Px4Context) -> Any:
    s = c.s
    thrust = 0.45 if c.armed else 0.0
    return _ENCODER.attitude_target_encode(c.ms, 0, quaternion(s.roll_rad, s.pitch_rad,
                                                               s.yaw_rad), 0.0, 0.0, 0.0, thrust)


def _battery_status(c: Px4Context) -> Any:
    cells = [4050] * 4 + [65535] * 6
    return _ENCODER.battery_status_encode(0, _M.MAV_BATTERY_FUNCTION_ALL, _M.MAV_BATTERY_TYPE_LIPO,
                                          2500, cells, 1000 if c.armed else 50, -1, -1, 100, 0,
                                          _M.MAV_BATTERY_CHARGE_STATE_OK, [0] * 4, 0, 0)


def _current_mode(c: Px4Context) -> Any:
    return _DEV.current_mode_encode(0, c.custom_mode, c.custom_mode)


def _distance_sensor(c: Px4Context) -> Any:
    alt_cm = round(max(-c.s.position_ned_m[2], 0.0) * 100.0)
    return _ENCODER.distance_sensor_encode(c.ms, 10, 4000, min(alt_cm + 10, 4000),
                                           _M.MAV_DISTANCE_SENSOR_LASER, 0,
                                           _M.MAV_SENSOR_ROTATION_PITCH_270, 0)


def _estimator_status(c: Px4Context) -> Any:
    flags = (_M.ESTIMATOR_ATTITUDE | _M.ESTIMATOR_VELOCITY_HORIZ | _M.ESTIMATOR_VELOCITY_VERT
             | _M.ESTIMATOR_POS_HORIZ_REL | _M.ESTIMATOR_POS_HORIZ_ABS | _M.ESTIMATOR_POS_VERT_ABS
             | _M.ESTIMATOR_PRED_POS_HORIZ_REL | _M.ESTIMATOR_PRED_POS_HORIZ_ABS)
    return _ENCODER.estimator_status_encode(c.us, flags, 0.1, 0.1, 0.1, 0.1, 0.0, 0.0, 0.5, 0.6)


def _highres_imu(c: Px4Context) -> Any:
    s = c.s
    a = s.acceleration_ned_m_s2
    press = _pressure_hpa(c.home_alt_m - s.position_ned_m[2])
    return _ENCODER.highres_imu_encode(c.us, a[0], a[1], a[2] - GRAVITY_M_S2, 0.0, 0.0,
                                       s.yaw_rate_rad_s, 0.22, 0.0, -0.41, press, 0.0,
                                       -s.position_ned_m[2] + c.home_alt_m, 35.0, 0x1FFF, 0)


def _mission_current(c: Px4Context) -> Any:
    return _ENCODER.mission_current_encode(0, 0, _M.MISSION_STATE_NO_MISSION, 0)


def _odometry(c: Px4Context) -> Any:
    s = c.s
    p, v = s.position_ned_m, s.velocity_ned_m_s
    q = quaternion(s.roll_rad, s.pitch_rad, s.yaw_rad)
    return _ENCODER.odometry_encode(c.us, _M.MAV_FRAME_LOCAL_NED, _M.MAV_FRAME_BODY_FRD,
                                    p[0], p[1], p[2], q, v[0], v[1], v[2], 0.0, 0.0,
                                    s.yaw_rate_rad_s, [_NAN] * 21, [_NAN] * 21, 0,
                                    _M.MAV_ESTIMATOR_TYPE_AUTOPILOT, 100)


def _odid_location(c: Px4Context) -> Any:
    s = c.s
    v = s.velocity_ned_m_s
    lat, lon, alt_mm = c.geo
    status = _M.MAV_ODID_STATUS_AIRBORNE if c.armed else _M.MAV_ODID_STATUS_GROUND
    direction_cdeg = round(math.degrees(math.atan2(v[1], v[0])) % 360.0 * 100) % 36000
    return _ENCODER.open_drone_id_location_encode(
        0, 0, [0] * 20, status, direction_cdeg, min(round(math.hypot(v[0], v[1]) * 100), 25425),
        max(-6200, min(6200, round(-v[2] * 100))), lat, lon,
        alt_mm / 1000.0, alt_mm / 1000.0, _M.MAV_ODID_HEIGHT_REF_OVER_TAKEOFF,
        -s.position_ned_m[2], _M.MAV_ODID_HOR_ACC_1_METER, _M.MAV_ODID_VER_ACC_1_METER,
        _M.MAV_ODID_VER_ACC_1_METER, _M.MAV_ODID_SPEED_ACC_1_METERS_PER_SECOND,
        (c.time_s % 3600.0), _M.MAV_ODID_TIME_ACC_0_1_SECOND)


def _odid_system(c: Px4Context) -> Any:
    lat, lon, alt_mm = c.geo
    return _ENCODER.open_drone_id_system_encode(
        0, 0, [0] * 20, _M.MAV_ODID_OPERATOR_LOCATION_TYPE_TAKEOFF,
        _M.MAV_ODID_CLASSIFICATION_TYPE_EU, lat, lon, 1, 0, -1000.0, -1000.0,
        _M.MAV_ODID_CATEGORY_EU_UNDECLARED, _M.MAV_ODID_CLASS_EU_UNDECLARED,
        alt_mm / 1000.0, 0)


def _ping(c: Px4Context) -> Any:
    return _ENCODER.ping_encode(c.us, int(c.time_s), 0, 0)


def _position_target(c: Px4Context) -> Any:
    p = c.s.position_ned_m
    return _ENCODER.position_target_local_ned_encode(c.ms, _M.MAV_FRAME_LOCAL_NED, 0, p[0], p[1],
                                                     p[2], 0.0, 0.0, 0.0, _NAN, _NAN, _NAN,
                                                     c.s.yaw_rad, 0.0)


def _scaled_pressure(c: Px4Context) -> Any:
    press = _pressure_hpa(c.home_alt_m - c.s.position_ned_m[2])
    return _ENCODER.scaled_pressure_encode(c.ms, press, 0.0, 3500, 0)


def _servo_output_raw(c: Px4Context) -> Any:
    pwm = 1500 if c.armed and c.landed_state != _M.MAV_LANDED_STATE_ON_GROUND else (
        1100 if c.armed else 900)
    return _ENCODER.servo_output_raw_encode(c.us & 0xFFFFFFFF, 0, pwm, pwm, pwm, pwm, 0, 0, 0, 0,
                                            0, 0, 0, 0, 0, 0, 0, 0)


def _system_time(c: Px4Context) -> Any:
    return _ENCODER.system_time_encode(round(time.time() * 1e6), c.ms)


def _timesync(c: Px4Context) -> Any:
    return _ENCODER.timesync_encode(0, round(c.time_s * 1e9))


def _vibration(c: Px4Context) -> Any:
    return _ENCODER.vibration_encode(c.us, 0.01, 0.01, 0.01, 0, 0, 0)


def _link_node_status(c: Px4Context) -> Any:
    payload = struct.pack("<QIIIIIHHHBB", c.us, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0)
    return RawMessage(LINK_NODE_STATUS, payload)


def _time_estimate(c: Px4Context) -> Any:
    return RawMessage(TIME_ESTIMATE_TO_TARGET, struct.pack("<iiiii", -1, -1, -1, -1, -1))


def _event_sequence(c: Px4Context) -> Any:
    return RawMessage(CURRENT_EVENT_SEQUENCE, struct.pack("<HB", 0, 0))


#: message id -> builder, for the PX4 streams the common telemetry does not build
PX4_BUILDERS: Final[dict[int, Callable[[Px4Context], Any]]] = {
    _M.MAVLINK_MSG_ID_ALTITUDE: _altitude,
    _M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: _attitude_quaternion,
    _M.MAVLINK_MSG_ID_ATTITUDE_TARGET: _attitude_target,
    _M.MAVLINK_MSG_ID_BATTERY_STATUS: _battery_status,
    CURRENT_MODE: _current_mode,
    _M.MAVLINK_MSG_ID_DISTANCE_SENSOR: _distance_sensor,
    _M.MAVLINK_MSG_ID_ESTIMATOR_STATUS: _estimator_status,
    _M.MAVLINK_MSG_ID_HIGHRES_IMU: _highres_imu,
    _M.MAVLINK_MSG_ID_MISSION_CURRENT: _mission_current,
    _M.MAVLINK_MSG_ID_ODOMETRY: _odometry,
    _M.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION: _odid_location,
    _M.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM: _odid_system,
    _M.MAVLINK_MSG_ID_PING: _ping,
    _M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: _position_target,
    _M.MAVLINK_MSG_ID_SCALED_PRESSURE: _scaled_pressure,
    _M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW: _servo_output_raw,
    _M.MAVLINK_MSG_ID_SYSTEM_TIME: _system_time,
    _M.MAVLINK_MSG_ID_TIMESYNC: _timesync,
    _M.MAVLINK_MSG_ID_VIBRATION: _vibration,
    LINK_NODE_STATUS: _link_node_status,
    TIME_ESTIMATE_TO_TARGET: _time_estimate,
    CURRENT_EVENT_SEQUENCE: _event_sequence,
}

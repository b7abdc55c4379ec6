"""What makes the simulator answer as ArduCopter or as PX4: modes, parameters, limits.

ArduCopter's ``custom_mode`` is the mode number (0 STABILIZE, 4 GUIDED, 9 LAND ...).
PX4's is ``main_mode << 16 | sub_mode << 24`` (POSCTL 0x00030000, OFFBOARD 0x00060000,
AUTO.LOITER 0x03040000, AUTO.LAND 0x06040000 ...). Both come from
:mod:`sim_plant.mavlink_vocabulary`: a mode is named here, its number looked up there.

Each mode maps to one of a few simulated :class:`Behaviour` s; the autopilot only knows
behaviours. Beside the modes and parameters, a personality holds what was measured of the
real autopilot (``../shared/autopilot-reference/``): its boot (:mod:`sim_plant._boot`),
its tracking model (:mod:`sim_plant._tracking`), take-off, landing and disarm timings,
its words (:class:`Texts`), its default streams, and what AUTOPILOT_VERSION says. The
tables are data: nothing here has state.

One concept, though over 400 lines: the two personalities' tables (ArduCopter's and PX4's
modes, parameters, limits and words) are most of it, and they are read side by side.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._boot import ARDUCOPTER_BOOT, PX4_BOOT, BootProfile
from sim_plant._params import ParamEncoding, ParamSpec, ParamTable, ParamType
from sim_plant.mavlink_vocabulary import (
    CURRENT_EVENT_SEQUENCE,
    CURRENT_MODE,
    LINK_NODE_STATUS,
    TIME_ESTIMATE_TO_TARGET,
    copter_mode,
    px4_mode,
)

__all__ = [
    "ARDUCOPTER",
    "PERSONALITIES",
    "PX4",
    "Behaviour",
    "Flight",
    "Identity",
    "Limits",
    "ModeSpec",
    "Personality",
    "Texts",
]


class Behaviour(Enum):
    """What the simulated flight controller does in a mode (no pilot sticks exist)."""

    MANUAL = "manual"  # no stick input: hold altitude, zero velocity, no position hold
    HOLD = "hold"  # brake, then hold the stopping point (LOITER, BRAKE, PX4 Hold)
    GUIDED = "guided"  # follow GCS setpoints and NAV_TAKEOFF (ArduCopter GUIDED)
    OFFBOARD = "offboard"  # follow the offboard setpoint stream (PX4 OFFBOARD)
    TAKEOFF = "takeoff"  # climb to the takeoff altitude, then hold (PX4 AUTO.TAKEOFF)
    LAND = "land"  # descend where it is, disarm after touchdown
    RTL = "rtl"  # climb to the return altitude, fly home, land


@dataclass(frozen=True)
class ModeSpec:
    custom_mode: int
    name: str
    behaviour: Behaviour
    can_arm: bool
    # False for modes that need a mission (AUTO): they can be selected on the ground only.
    selectable_armed: bool = True


@dataclass(frozen=True)
class Limits:
    """Flight-controller limits read from the parameters, in SI units."""

    speed_xy_m_s: float
    speed_up_m_s: float
    speed_down_m_s: float
    accel_xy_m_s2: float
    land_speed_m_s: float
    land_speed_high_m_s: float
    land_alt_low_m: float
    rtl_alt_m: float
    disarm_delay_s: float  # 0 disables auto-disarm on the ground
    land_disarm_delay_s: float
    setpoint_timeout_s: float
    fence_enabled: bool
    fence_radius_m: float  # 0 or less: no horizontal limit
    fence_alt_max_m: float  # 0 or less: no altitude limit
    takeoff_alt_default_m: float
    offboard_loss_s: float | None  # PX4 only


@dataclass(frozen=True)
class Texts:
    """What the autopilot says (STATUSTEXT) when it arms, disarms, lands, fails safe. ""
    where it says nothing."""

    armed: str
    armed_after: str  # said right after ``armed`` ("" none; PX4 starts a log)
    disarmed: str  # by command
    disarmed_landed: str  # by the land detector
    disarmed_preflight: str  # armed on the ground too long
    takeoff: str
    landed: str
    failsafe_offboard: str
    not_ready: str  # arming refused while booting (PX4: one text for every reason)
    not_armable: str  # arming refused in this mode: "{mode}" is its name
    touchdown: str  # "{speed}": the impact speed (ArduPilot SITL's own text)


@dataclass(frozen=True)
class Flight:
    """Timings of take-off and landing, as measured (simulated seconds, m, m/s)."""

    takeoff_spool_s: float  # NAV_TAKEOFF (ArduCopter) or arming (PX4) until it may lift off
    takeoff_accel_m_s2: float  # ArduCopter NAV_TAKEOFF: climb acceleration,
    takeoff_decel_m_s2: float  # and deceleration towards the take-off altitude
    takeoff_ramp_s: float  # PX4: climb setpoints from the ground ramp in over this
    takeoff_ramp_from_m_s: float  # PX4: ... from this vertical speed (down)
    land_detect_s: float  # on the ground this long before the land detector says landed
    land_detect_auto_s: float  # the same in the land mode (PX4 AUTO.LAND)
    land_speed_scale: float  # descent = the land-speed parameter x this (PX4 SIH: 0.93)
    failsafe_descent_m_s: float  # PX4 offboard loss without RC: descends at this
    failsafe_brake_m_s2: float  # ... braking horizontally at this
    failsafe_check_s: float  # the offboard-loss check runs this often (PX4 commander)
    after_land_mode: str | None  # the mode after disarming in the land mode (None: stays)


@dataclass(frozen=True)
class Identity:
    """AUTOPILOT_VERSION as the real one answers it."""

    capabilities: int
    flight_sw_version: int
    middleware_sw_version: int
    os_sw_version: int
    board_version: int
    flight_custom_version: bytes  # 8 bytes: the git hash
    middleware_custom_version: bytes
    uid: int
    uid2: bytes  # 18 bytes


@dataclass(frozen=True)
class Personality:
    name: str
    autopilot: int
    modes: tuple[ModeSpec, ...]
    boot_mode: int
    params: tuple[ParamSpec, ...]
    encoding: ParamEncoding
    sysid_param: str
    arm_denied_result: int
    is_px4: bool
    # Messages streamed without being asked: (message id, Hz, from s); HEARTBEAT 1 Hz.
    default_streams: tuple[tuple[int, float, float], ...]
    boot: BootProfile
    tracking: str  # the default tracking model (sim_plant._tracking)
    texts: Texts
    flight: Flight
    identity: Identity
    default_push_port: int | None  # PX4: pushes to UDP 14540 + instance from boot

    def mode(self, custom_mode: int) -> ModeSpec | None:
        for spec in self.modes:
            if spec.custom_mode == custom_mode:
                return spec
        return None

    def mode_by_behaviour(self, behaviour: Behaviour) -> ModeSpec:
        for spec in self.modes:
            if spec.behaviour is behaviour:
                return spec
        raise KeyError(behaviour)

    def new_params(self) -> ParamTable:
        return ParamTable(self.params, self.encoding)

    def limits(self, p: ParamTable) -> Limits:
        if self.is_px4:
            return Limits(
                speed_xy_m_s=p.get("MPC_XY_VEL_MAX"),
                speed_up_m_s=p.get("MPC_Z_VEL_MAX_UP"),
                speed_down_m_s=p.get("MPC_Z_VEL_MAX_DN"),
                accel_xy_m_s2=p.get("MPC_ACC_HOR"),
                land_speed_m_s=p.get("MPC_LAND_SPEED"),
                land_speed_high_m_s=p.get("MPC_Z_VEL_MAX_DN"),
                land_alt_low_m=p.get("MPC_LAND_ALT2"),
                rtl_alt_m=p.get("RTL_RETURN_ALT"),
                disarm_delay_s=p.get("COM_DISARM_PRFLT"),
                land_disarm_delay_s=p.get("COM_DISARM_LAND"),
                setpoint_timeout_s=p.get("COM_OF_LOSS_T"),
                fence_enabled=p.get("GF_ACTION") > 0,
                fence_radius_m=p.get("GF_MAX_HOR_DIST"),
                fence_alt_max_m=p.get("GF_MAX_VER_DIST"),
                takeoff_alt_default_m=p.get("MIS_TAKEOFF_ALT"),
                offboard_loss_s=p.get("COM_OF_LOSS_T"),
            )
        land_high = p.get("LAND_SPEED_HIGH")
        return Limits(
            speed_xy_m_s=p.get("WPNAV_SPEED") / 100.0,
            speed_up_m_s=p.get("WPNAV_SPEED_UP") / 100.0,
            speed_down_m_s=p.get("WPNAV_SPEED_DN") / 100.0,
            accel_xy_m_s2=p.get("WPNAV_ACCEL") / 100.0,
            land_speed_m_s=p.get("LAND_SPEED") / 100.0,
            land_speed_high_m_s=(land_high if land_high > 0 else p.get("WPNAV_SPEED_DN")) / 100.0,
            land_alt_low_m=p.get("LAND_ALT_LOW") / 100.0,
            rtl_alt_m=p.get("RTL_ALT") / 100.0,
            disarm_delay_s=p.get("DISARM_DELAY"),
            land_disarm_delay_s=0.0,
            setpoint_timeout_s=p.get("GUID_TIMEOUT"),
            fence_enabled=p.get("FENCE_ENABLE") > 0,
            fence_radius_m=p.get("FENCE_RADIUS"),
            fence_alt_max_m=p.get("FENCE_ALT_MAX"),
            takeoff_alt_default_m=1.0,
            offboard_loss_s=None,
        )


_B = Behaviour


def _copter(name: str, behaviour: Behaviour, can_arm: bool,
            selectable_armed: bool = True) -> ModeSpec:
    return ModeSpec(copter_mode(name), name, behaviour, can_arm, selectable_armed)


def _px4(name: str, behaviour: Behaviour, can_arm: bool,
         selectable_armed: bool = True) -> ModeSpec:
    return ModeSpec(px4_mode(name), name, behaviour, can_arm, selectable_armed)


_I8, _I16, _I32, _F = ParamType.INT8, ParamType.INT16, ParamType.INT32, ParamType.REAL32
#: What ArduCopter SITL announces unasked (PARAM_VALUE) as it boots, flies and lands, with
#: the values and types it gave (sim_plant._boot schedules them)
_ARDUCOPTER_SITL_PARAMS = (
    ParamSpec("ESC_CALIBRATION", _I8, 0, 0, 9),
    ParamSpec("RELAY1_FUNCTION", _I8, 1, 0, 20),
    ParamSpec("COMPASS_DEV_ID", _I32, 97539, 0, 2**31 - 1),
    ParamSpec("COMPASS_DEV_ID2", _I32, 131874, 0, 2**31 - 1),
    ParamSpec("COMPASS_DEV_ID3", _I32, 263178, 0, 2**31 - 1),
    ParamSpec("COMPASS_EXTERNAL", _I8, 1, 0, 2),
    ParamSpec("CAM1_TYPE", _I8, 0, 0, 20),
    ParamSpec("CAM2_TYPE", _I8, 0, 0, 20),
    ParamSpec("BARO_ALT_OFFSET", _F, 0.0, -1e4, 1e4),
    ParamSpec("BARO1_GND_PRESS", _F, 94502.828125, 0.0, 2e5),
    ParamSpec("BARO2_GND_PRESS", _F, 94502.5390625, 0.0, 2e5),
    ParamSpec("INS_GYR_ID", _I32, 2752772, 0, 2**31 - 1),
    ParamSpec("INS_ACC_ID", _I32, 2753028, 0, 2**31 - 1),
    ParamSpec("INS_GYR2_ID", _I32, 2752780, 0, 2**31 - 1),
    ParamSpec("INS_ACC2_ID", _I32, 2753036, 0, 2**31 - 1),
    ParamSpec("INS_GYROFFS_X", _F, 2.3449767e-05, -1.0, 1.0),
    ParamSpec("INS_GYROFFS_Y", _F, 2.5720374e-05, -1.0, 1.0),
    ParamSpec("INS_GYROFFS_Z", _F, 2.9012084e-05, -1.0, 1.0),
    ParamSpec("INS_GYR1_CALTEMP", _F, 25.018352508544922, -300.0, 200.0),
    ParamSpec("INS_GYR2OFFS_X", _F, 2.0153275e-05, -1.0, 1.0),
    ParamSpec("INS_GYR2OFFS_Y", _F, 2.7733695e-05, -1.0, 1.0),
    ParamSpec("INS_GYR2OFFS_Z", _F, 1.7050623e-05, -1.0, 1.0),
    ParamSpec("INS_GYR2_CALTEMP", _F, 25.018352508544922, -300.0, 200.0),
    ParamSpec("INS_GYR3OFFS_X", _F, 0.0, -1.0, 1.0),
    ParamSpec("INS_GYR3OFFS_Y", _F, 0.0, -1.0, 1.0),
    ParamSpec("INS_GYR3OFFS_Z", _F, 0.0, -1.0, 1.0),
    ParamSpec("INS_GYR3_ID", _I32, 0, 0, 2**31 - 1),
    ParamSpec("EK3_SRC1_POSXY", _I8, 3, 0, 6),
    ParamSpec("MIS_TOTAL", _I16, 0, 0, 32766),
    ParamSpec("STAT_RUNTIME", _I32, 0, 0, 2**31 - 1),
    ParamSpec("STAT_FLTTIME", _I32, 0, 0, 2**31 - 1),
    ParamSpec("MOT_THST_HOVER", _F, 0.39, 0.125, 0.6875),
)

ARDUCOPTER = Personality(
    name="arducopter",
    autopilot=mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
    modes=(
        _copter("STABILIZE", _B.MANUAL, can_arm=True),
        _copter("ACRO", _B.MANUAL, can_arm=True),
        _copter("ALT_HOLD", _B.MANUAL, can_arm=True),
        _copter("AUTO", _B.HOLD, can_arm=False, selectable_armed=False),
        _copter("GUIDED", _B.GUIDED, can_arm=True),
        _copter("LOITER", _B.HOLD, can_arm=True),
        _copter("RTL", _B.RTL, can_arm=False),
        _copter("CIRCLE", _B.HOLD, can_arm=False),
        _copter("LAND", _B.LAND, can_arm=False),
        _copter("POSHOLD", _B.HOLD, can_arm=True),
        _copter("BRAKE", _B.HOLD, can_arm=False),
    ),
    boot_mode=copter_mode("STABILIZE"),
    params=(
        ParamSpec("MAV_SYSID", ParamType.INT16, 1, 1, 255),
        ParamSpec("GUID_TIMEOUT", ParamType.REAL32, 3.0, 0.1, 5.0),
        ParamSpec("DISARM_DELAY", ParamType.INT8, 10, 0, 127),
        ParamSpec("FENCE_ENABLE", ParamType.INT8, 0, 0, 1),
        ParamSpec("FENCE_ACTION", ParamType.INT8, 1, 0, 7),
        ParamSpec("FENCE_RADIUS", ParamType.REAL32, 300.0, 30.0, 10000.0),
        ParamSpec("FENCE_ALT_MAX", ParamType.REAL32, 100.0, 10.0, 1000.0),
        ParamSpec("RTL_ALT", ParamType.INT32, 1500, 200, 300000),
        ParamSpec("LAND_SPEED", ParamType.INT16, 50, 30, 200),
        ParamSpec("LAND_SPEED_HIGH", ParamType.INT16, 0, 0, 500),
        ParamSpec("LAND_ALT_LOW", ParamType.INT16, 1000, 100, 10000),
        ParamSpec("WPNAV_SPEED", ParamType.REAL32, 1000.0, 10.0, 2000.0),
        ParamSpec("WPNAV_SPEED_UP", ParamType.REAL32, 250.0, 10.0, 1000.0),
        ParamSpec("WPNAV_SPEED_DN", ParamType.REAL32, 150.0, 10.0, 500.0),
        ParamSpec("WPNAV_ACCEL", ParamType.REAL32, 250.0, 50.0, 500.0),
        *_ARDUCOPTER_SITL_PARAMS,
    ),
    encoding=ParamEncoding.C_CAST,
    sysid_param="MAV_SYSID",
    arm_denied_result=mavlink.MAV_RESULT_FAILED,
    is_px4=False,
    default_streams=(),
    boot=ARDUCOPTER_BOOT,
    tracking="arducopter",
    texts=Texts(
        armed="Arming motors", armed_after="", disarmed="Disarming motors",
        disarmed_landed="Disarming motors", disarmed_preflight="Disarming motors",
        takeoff="", landed="", failsafe_offboard="", not_ready="",
        not_armable="Arm: {mode} mode not armable", touchdown="SIM Hit ground at {speed} m/s",
    ),
    flight=Flight(
        takeoff_spool_s=1.7, takeoff_accel_m_s2=1.4, takeoff_decel_m_s2=0.6,
        takeoff_ramp_s=0.0, takeoff_ramp_from_m_s=0.0, land_detect_s=2.0,
        land_detect_auto_s=2.0, land_speed_scale=1.0, failsafe_descent_m_s=0.0,
        failsafe_brake_m_s2=0.0, failsafe_check_s=0.0, after_land_mode=None,
    ),
    identity=Identity(
        capabilities=0xFBEF, flight_sw_version=0x04070000, middleware_sw_version=0,
        os_sw_version=0, board_version=0, flight_custom_version=b"90700977",
        middleware_custom_version=bytes(8), uid=0,
        uid2=b"",  # SITL's is /etc/machine-id's first 17 characters (see _telemetry)
    ),
    default_push_port=None,
)


_M = mavlink
#: PX4 SITL's offboard link (mavlink "onboard" mode), as measured: (id, Hz, from s). The
#: rates are PX4's in its own time (its SITL runs at 0.98x wall time, so received rates were
#: 2 % lower); the start times are when each first arrived.
_PX4_STREAMS: tuple[tuple[int, float, float], ...] = (
    (_M.MAVLINK_MSG_ID_GPS_RAW_INT, 8.0, 0.17),
    (_M.MAVLINK_MSG_ID_HIGHRES_IMU, 50.0, 0.19),
    (_M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 30.0, 0.26),
    (_M.MAVLINK_MSG_ID_ODOMETRY, 30.0, 0.26),
    (_M.MAVLINK_MSG_ID_ALTITUDE, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_ATTITUDE_TARGET, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_DISTANCE_SENSOR, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_TIMESYNC, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_VFR_HUD, 10.0, 0.27),
    (_M.MAVLINK_MSG_ID_SYS_STATUS, 5.0, 0.37),
    (_M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 5.0, 0.37),
    (CURRENT_EVENT_SEQUENCE, 0.4, 0.22),
    (_M.MAVLINK_MSG_ID_MISSION_CURRENT, 1.0, 1.0),
    (_M.MAVLINK_MSG_ID_ESTIMATOR_STATUS, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_OPEN_DRONE_ID_LOCATION, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_OPEN_DRONE_ID_SYSTEM, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_PING, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_SCALED_PRESSURE, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_SYSTEM_TIME, 1.0, 1.19),
    (LINK_NODE_STATUS, 1.0, 1.19),
    (_M.MAVLINK_MSG_ID_ATTITUDE, 100.0, 1.63),
    (_M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50.0, 1.63),
    (TIME_ESTIMATE_TO_TARGET, 0.5, 2.05),
    (_M.MAVLINK_MSG_ID_BATTERY_STATUS, 0.5, 2.2),
    (CURRENT_MODE, 0.5, 2.2),
    (_M.MAVLINK_MSG_ID_HOME_POSITION, 0.5, 2.2),
    (_M.MAVLINK_MSG_ID_VIBRATION, 0.5, 2.2),
    (_M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 50.0, 2.8),
)

PX4_POSCTL = px4_mode("POSCTL")
PX4_OFFBOARD = px4_mode("OFFBOARD")
PX4_AUTO_LOITER = px4_mode("AUTO.LOITER")
PX4_AUTO_TAKEOFF = px4_mode("AUTO.TAKEOFF")
PX4_AUTO_LAND = px4_mode("AUTO.LAND")

PX4 = Personality(
    name="px4",
    autopilot=mavlink.MAV_AUTOPILOT_PX4,
    modes=(
        _px4("MANUAL", _B.MANUAL, can_arm=True),
        _px4("ALTCTL", _B.MANUAL, can_arm=True),
        _px4("POSCTL", _B.HOLD, can_arm=True),
        _px4("AUTO.LOITER", _B.HOLD, can_arm=True),
        _px4("AUTO.TAKEOFF", _B.TAKEOFF, can_arm=True),
        _px4("AUTO.MISSION", _B.HOLD, can_arm=False, selectable_armed=False),
        _px4("AUTO.RTL", _B.RTL, can_arm=False),
        _px4("AUTO.LAND", _B.LAND, can_arm=False),
        _px4("ACRO", _B.MANUAL, can_arm=True),
        _px4("OFFBOARD", _B.OFFBOARD, can_arm=True),
        _px4("STABILIZED", _B.MANUAL, can_arm=True),
    ),
    boot_mode=PX4_AUTO_LOITER,
    params=(
        ParamSpec("MAV_SYS_ID", ParamType.INT32, 1, 1, 255),
        ParamSpec("COM_OF_LOSS_T", ParamType.REAL32, 1.0, 0.0, 60.0),
        ParamSpec("COM_OBL_RC_ACT", ParamType.INT32, 0, 0, 7),
        ParamSpec("COM_DISARM_LAND", ParamType.REAL32, 2.0, -1.0, 20.0),
        ParamSpec("COM_DISARM_PRFLT", ParamType.REAL32, 10.0, -1.0, 20.0),
        ParamSpec("GF_ACTION", ParamType.INT32, 2, 0, 5),
        ParamSpec("GF_MAX_HOR_DIST", ParamType.REAL32, 0.0, 0.0, 10000.0),
        ParamSpec("GF_MAX_VER_DIST", ParamType.REAL32, 0.0, 0.0, 10000.0),
        ParamSpec("MIS_TAKEOFF_ALT", ParamType.REAL32, 2.5, 0.0, 1000.0),
        ParamSpec("MPC_XY_VEL_MAX", ParamType.REAL32, 12.0, 0.0, 20.0),
        ParamSpec("MPC_Z_VEL_MAX_UP", ParamType.REAL32, 3.0, 0.5, 8.0),
        ParamSpec("MPC_Z_VEL_MAX_DN", ParamType.REAL32, 1.5, 0.5, 4.0),
        ParamSpec("MPC_ACC_HOR", ParamType.REAL32, 3.0, 2.0, 15.0),
        ParamSpec("MPC_LAND_SPEED", ParamType.REAL32, 0.7, 0.6, 4.0),
        ParamSpec("MPC_LAND_ALT2", ParamType.REAL32, 5.0, 0.0, 150.0),
        ParamSpec("RTL_RETURN_ALT", ParamType.REAL32, 60.0, 0.0, 150.0),
        # announced unasked at boot, as PX4 SITL does (sim_plant._boot)
        ParamSpec("CAL_BARO0_ID", ParamType.INT32, 6620172, 0, 2**31 - 1),
        ParamSpec("CAL_BARO0_OFF", ParamType.REAL32, 4.8828125, -1e6, 1e6),
        ParamSpec("CAL_BARO0_PRIO", ParamType.INT32, 50, -1, 100),
        ParamSpec("COM_FLIGHT_UUID", ParamType.INT32, 6, 0, 2**31 - 1),
    ),
    encoding=ParamEncoding.BYTEWISE,
    sysid_param="MAV_SYS_ID",
    arm_denied_result=mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
    is_px4=True,
    default_streams=_PX4_STREAMS,
    boot=PX4_BOOT,
    tracking="px4-sih",
    texts=Texts(
        armed="Armed by external command\t", armed_after="[logger] {log}\t",
        disarmed="Disarmed by external command\t", disarmed_landed="Disarmed by landing\t",
        disarmed_preflight="Disarmed by auto preflight disarming\t",
        takeoff="Takeoff detected\t", landed="Landing detected\t",
        failsafe_offboard="Failsafe activated\t",
        not_ready="Arming denied: Resolve system health failures first\t",
        not_armable="Arming denied: Resolve system health failures first\t", touchdown="",
    ),
    flight=Flight(
        takeoff_spool_s=1.0, takeoff_accel_m_s2=0.0, takeoff_decel_m_s2=0.0,
        takeoff_ramp_s=3.0, takeoff_ramp_from_m_s=1.2, land_detect_s=3.3,
        land_detect_auto_s=5.4, land_speed_scale=0.72, failsafe_descent_m_s=0.6,
        failsafe_brake_m_s2=0.6, failsafe_check_s=0.1, after_land_mode="AUTO.LOITER",
    ),
    identity=Identity(
        capabilities=0xE8FF, flight_sw_version=0x000000FF, middleware_sw_version=0x000000FF,
        os_sw_version=0x06122CFF, board_version=1,
        flight_custom_version=bytes([0, 0, 0, 27, 61, 205, 46, 117]),
        middleware_custom_version=bytes([0, 0, 0, 27, 61, 205, 46, 117]),
        uid=5283920058631409231, uid2=bytes(18),
    ),
    default_push_port=14540,
)

PERSONALITIES = {p.name: p for p in (ARDUCOPTER, PX4)}

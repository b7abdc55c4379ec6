"""What makes the simulator answer as ArduCopter or as PX4: modes, parameters, limits.

ArduCopter's ``custom_mode`` is the mode number (0 STABILIZE, 4 GUIDED, 9 LAND ...).
PX4's is ``main_mode << 16 | sub_mode << 24`` (POSCTL 0x00030000, OFFBOARD 0x00060000,
AUTO.LOITER 0x03040000, AUTO.LAND 0x06040000 ...). Both come from
:mod:`sim_plant.mavlink_vocabulary`: a mode is named here, its number looked up there.

Each mode maps to one of a few simulated :class:`Behaviour` s; the autopilot only knows
behaviours. The tables are data: nothing here has state.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._params import ParamEncoding, ParamSpec, ParamTable, ParamType
from sim_plant.mavlink_vocabulary import copter_mode, px4_mode

__all__ = [
    "ARDUCOPTER",
    "PERSONALITIES",
    "PX4",
    "Behaviour",
    "Limits",
    "ModeSpec",
    "Personality",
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
    # Messages streamed without being asked (message id -> Hz); HEARTBEAT always 1 Hz.
    default_rates_hz: tuple[tuple[int, float], ...]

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
    ),
    encoding=ParamEncoding.C_CAST,
    sysid_param="MAV_SYSID",
    arm_denied_result=mavlink.MAV_RESULT_FAILED,
    is_px4=False,
    default_rates_hz=(),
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
    ),
    encoding=ParamEncoding.BYTEWISE,
    sysid_param="MAV_SYS_ID",
    arm_denied_result=mavlink.MAV_RESULT_TEMPORARILY_REJECTED,
    is_px4=True,
    # PX4 streams a default set on every link (its "normal" mavlink mode, abridged).
    default_rates_hz=(
        (mavlink.MAVLINK_MSG_ID_SYS_STATUS, 1.0),
        (mavlink.MAVLINK_MSG_ID_ATTITUDE, 10.0),
        (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 10.0),
        (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 5.0),
        (mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE, 1.0),
    ),
)

PERSONALITIES = {p.name: p for p in (ARDUCOPTER, PX4)}

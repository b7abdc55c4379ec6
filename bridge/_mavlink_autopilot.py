"""The autopilots: what differs between ArduPilot and PX4, and the procedures the bridge
runs with either (commands and their ACKs, modes, telemetry rates, parameters, arming,
take-off).

Modes. ArduCopter's ``custom_mode`` is its mode number (4 GUIDED, 9 LAND, 17 BRAKE);
PX4's is ``main_mode << 16 | sub_mode << 24`` (OFFBOARD 0x00060000, AUTO.LOITER (Hold)
0x03040000, AUTO.LAND 0x06040000); both tables are :mod:`sim_plant.mavlink_vocabulary`'s.
Both take MAV_CMD_DO_SET_MODE with param1 = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (plus
SAFETY_ARMED when armed, as MAVSDK sends it); ArduPilot reads param2 as the mode, PX4
param2 as the main mode and param3 as the sub mode. A mode change counts only once a
HEARTBEAT that follows the COMMAND_ACK shows it (ArduCopter SITL was seen to ACK GUIDED and
go on reporting STABILIZE).

:class:`Dialect` is data. :class:`Autopilot` runs the procedures on the follower's loop
thread; each blocks (bounded by its timeout, in wall seconds scaled by the run's speed) and
raises :class:`~agent.errors.PlantError` saying what the vehicle answered.
"""

from __future__ import annotations

import logging
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.errors import PlantError
from agent.vehicle import VehicleSpec, wall_limit_s
from bridge._mavlink_link import MavLink, VehicleView
from sim_plant.mavlink_vocabulary import (
    FORCE_DISARM,
    copter_mode,
    copter_mode_name,
    px4_main_sub,
    px4_mode,
    px4_mode_name,
)

__all__ = ["ARDUPILOT", "DIALECTS", "MULTIROTOR_TYPES", "PX4", "Autopilot", "Dialect"]

_log = logging.getLogger("corral.mavlink")

#: HEARTBEAT.type of the multirotors the bridge flies
MULTIROTOR_TYPES: Final = frozenset({
    mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_TYPE_COAXIAL, mavlink.MAV_TYPE_HELICOPTER,
    mavlink.MAV_TYPE_HEXAROTOR, mavlink.MAV_TYPE_OCTOROTOR, mavlink.MAV_TYPE_TRICOPTER,
    mavlink.MAV_TYPE_DODECAROTOR, mavlink.MAV_TYPE_DECAROTOR})
_ACCEPTED: Final[int] = mavlink.MAV_RESULT_ACCEPTED
_IN_PROGRESS: Final[int] = mavlink.MAV_RESULT_IN_PROGRESS
_RESULT_NAMES: Final[dict[int, str]] = {
    value: entry.name.removeprefix("MAV_RESULT_")
    for value, entry in mavlink.enums["MAV_RESULT"].items()
    if not entry.name.endswith("_ENUM_END")}
_PX4_INTEGERS: Final = frozenset({mavlink.MAV_PARAM_TYPE_INT32, mavlink.MAV_PARAM_TYPE_UINT32})
ACK_WAIT_S = 1.0  # wall seconds for a COMMAND_ACK (a round trip, not vehicle time)
#: PX4 COM_OBL_RC_ACT values (commander_params.c): 0 Position, 1 Altitude, 2 Stabilized
#: (Manual before 1.14), 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm
COM_OBL_RC_ACT_NAMES: Final = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return",
                               4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}


def _describe(result: int | None) -> str:
    """A COMMAND_ACK result as people read it: "DENIED", or "no ACK" for None."""
    if result is None:
        return "no ACK"
    return _RESULT_NAMES.get(result, str(result))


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
    force_disarm: float = FORCE_DISARM  # param2 of MAV_CMD_COMPONENT_ARM_DISARM

    def mode_name(self, custom_mode: int) -> str:
        if self.name == "ardupilot":
            return copter_mode_name(custom_mode)
        return px4_mode_name(custom_mode)

    def same_mode(self, a: int, b: int) -> bool:
        """Whether two custom modes are the same mode (PX4: main and sub mode bytes)."""
        if self.name == "px4":
            return px4_main_sub(a) == px4_main_sub(b)
        return a == b

    def set_mode_params(self, custom_mode: int, armed: bool) -> tuple[float, float, float]:
        """param1..3 of MAV_CMD_DO_SET_MODE for ``custom_mode``."""
        flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if armed:
            flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if self.name == "px4":
            main, sub = px4_main_sub(custom_mode)
            return float(flags), float(main), float(sub)
        return float(flags), float(custom_mode), 0.0


ARDUPILOT: Final = Dialect("ardupilot", mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                           offboard=copter_mode("GUIDED"), hold=copter_mode("BRAKE"),
                           land=copter_mode("LAND"), stream_first=False, takeoff_command=True)
PX4: Final = Dialect("px4", mavlink.MAV_AUTOPILOT_PX4, offboard=px4_mode("OFFBOARD"),
                     hold=px4_mode("AUTO.LOITER"), land=px4_mode("AUTO.LAND"),
                     stream_first=True, takeoff_command=False)
#: HEARTBEAT.autopilot -> dialect
DIALECTS: Final = {d.autopilot: d for d in (ARDUPILOT, PX4)}


class Autopilot:
    """The procedures with one identified autopilot over ``link`` (the follower's loop
    thread; each blocks). ``speed`` is the run's: a duration in vehicle seconds waits
    ``wall_limit_s(duration, speed)``. ``warn`` reports what the run goes on despite (a
    ``warning`` event). :attr:`texts` holds the vehicle's newest STATUSTEXTs (appended by
    the plant's watch), quoted when a procedure fails."""

    def __init__(self, link: MavLink, dialect: Dialect, name: str, speed: float,
                 warn: Callable[[str], None]) -> None:
        self.link, self.dialect, self.name, self.speed = link, dialect, name, speed
        self._warn = warn
        self.texts: deque[str] = deque(maxlen=4)

    def wall(self, vehicle_s: float, floor: float = 1.0) -> float:
        """Wall seconds for a duration in vehicle seconds (:func:`agent.vehicle.wall_limit_s`)."""
        return wall_limit_s(vehicle_s, self.speed, floor)

    def _said(self) -> str:
        return "; " + "; ".join(self.texts) if self.texts else ""

    def heartbeat_mode(self) -> tuple[int, bool, int]:
        """The newest HEARTBEAT's custom mode and armed flag, and the HEARTBEAT count."""
        with self.link.cond:
            hb, count = self.link.view.heartbeat, self.link.view.heartbeats
        assert hb is not None
        return hb.custom_mode, hb.armed, count

    # -- commands ------------------------------------------------------------------------

    def command(self, command: int, params: tuple[float, ...], attempts: int = 3) -> int | None:
        """Send COMMAND_LONG until it is acknowledged; the result, or None if never."""
        link = self.link
        for attempt in range(attempts):
            serial = link.command_long(command, params, confirmation=attempt)

            def acked(v: VehicleView, serial: int = serial) -> bool:
                got = v.acks.get(command)
                return got is not None and got[1] > serial and got[0] != _IN_PROGRESS

            if link.wait(acked, ACK_WAIT_S):
                with link.cond:
                    return link.view.acks[command][0]
            if not link.view.link_up:
                break
        return None

    def send_mode(self, mode: int, armed: bool) -> None:
        """Ask for ``mode`` once, without waiting (any thread)."""
        self.link.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                               self.dialect.set_mode_params(mode, armed))

    def send_disarm(self, force: bool) -> None:
        """Ask to disarm once, without waiting; ``force``: in the air too (any thread)."""
        self.link.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                               (0.0, self.dialect.force_disarm if force else 0.0))

    def set_mode(self, mode: int, timeout_s: float) -> bool:
        """Ask for ``mode`` until a HEARTBEAT after the ACK shows it (the ACK alone is not
        enough: ArduCopter SITL was seen to ACK GUIDED and go on reporting STABILIZE)."""
        deadline = time.monotonic() + timeout_s
        while True:
            _mode, armed, _n = self.heartbeat_mode()
            result = self.command(mavlink.MAV_CMD_DO_SET_MODE,
                                  self.dialect.set_mode_params(mode, armed))
            _m, _a, beats = self.heartbeat_mode()
            if result not in (None, _ACCEPTED):
                _log.warning("%s: %s refused: %s", self.name, self.dialect.mode_name(mode),
                             _describe(result))
            def beat(v: VehicleView, after: int = beats) -> bool:
                return v.heartbeats > after

            if self.link.wait(beat, self.wall(1.5, floor=1.5)):
                now_mode, _a, _n = self.heartbeat_mode()
                if self.dialect.same_mode(now_mode, mode):
                    return True
            if time.monotonic() > deadline:
                return False

    def ensure_mode(self, mode: int, timeout_s: float) -> None:
        """Re-assert ``mode`` if the newest HEARTBEAT shows another; PlantError if it fails."""
        current, _a, _n = self.heartbeat_mode()
        if self.dialect.same_mode(current, mode):
            return
        if not self.set_mode(mode, timeout_s):
            current, _a, _n = self.heartbeat_mode()
            raise PlantError(f"{self.name}: vehicle did not switch to "
                             f"{self.dialect.mode_name(mode)} in {timeout_s:.3g} s (HEARTBEAT "
                             f"says {self.dialect.mode_name(current)}{self._said()})")

    def read_param(self, name: str) -> float | None:
        """A parameter's value, or None if the vehicle does not answer."""
        self.link.param_request_read(name)
        if not self.link.wait(lambda v: name in v.params, self.wall(2.0, floor=1.0)):
            return None
        with self.link.cond:
            raw, ptype = self.link.view.params[name]
        if self.dialect.name == "px4" and ptype in _PX4_INTEGERS:
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])  # bytewise INT32
        return raw

    # -- entering ------------------------------------------------------------------------

    def identify(self) -> str:
        """AUTOPILOT_VERSION's uid, where the vehicle gives one ("" where not); two uids =
        two vehicles share the sysid on this link: PlantError."""
        link = self.link
        result = self.command(mavlink.MAV_CMD_REQUEST_MESSAGE,
                              (float(mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION),), attempts=2)
        if result == _ACCEPTED:
            link.wait(lambda vw: vw.versions > 0, ACK_WAIT_S)
        with link.cond:
            uids = sorted(link.view.uids)
        if len(uids) > 1:
            raise PlantError(f"{self.name}: two vehicles answer as sysid {link.view.sysid} on "
                             f"{link.spec.describe()} (uids {', '.join(uids)}); refusing")
        return uids[0] if uids else ""

    def _request_interval(self, msg_id: int, hz: float, required: bool) -> None:
        result = self.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / hz))
        if result == _ACCEPTED:
            return
        text = f"SET_MESSAGE_INTERVAL for message {msg_id} at {hz:g} Hz: {_describe(result)}"
        if required:
            raise PlantError(f"{self.name}: {text}")
        self._warn(text)

    def start_telemetry(self, dt_s: float, vehicle: VehicleSpec, deadline: float) -> None:
        """Ask for the messages the bridge reads (MAV_CMD_SET_MESSAGE_INTERVAL, ACKs
        checked) and wait, until ``deadline`` (monotonic), for positions from a settled
        EKF (and, frame "gps", a GPS fix)."""
        m = mavlink
        self._request_interval(m.MAVLINK_MSG_ID_LOCAL_POSITION_NED, min(1.0 / dt_s, 50.0),
                               required=True)
        self._request_interval(m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 2.0,
                               required=vehicle.frame == "gps")
        self._request_interval(m.MAVLINK_MSG_ID_ATTITUDE, max(vehicle.telemetry_hz, 2.0),
                               required=False)
        for msg_id in (m.MAVLINK_MSG_ID_SYS_STATUS, m.MAVLINK_MSG_ID_EKF_STATUS_REPORT,
                       m.MAVLINK_MSG_ID_EXTENDED_SYS_STATE):
            self._request_interval(msg_id, 2.0, required=False)

        def flowing(vw: VehicleView) -> bool:
            ekf_ok = vw.ekf_flags is None or (vw.ekf_flags & m.EKF_POS_HORIZ_ABS
                                              and not vw.ekf_flags & m.EKF_CONST_POS_MODE)
            placed = vehicle.frame == "local" or vw.global_deg is not None
            return vw.locals >= 2 and bool(ekf_ok) and placed

        if not self.link.wait(flowing, deadline - time.monotonic()):
            vw = self.link.view
            raise PlantError(f"{self.name}: vehicle telemetry did not start in "
                             f"{vehicle.connect_timeout_s:g} s ({vw.locals} LOCAL_POSITION_NED, "
                             f"EKF flags {vw.ekf_flags if vw.ekf_flags is None else hex(vw.ekf_flags)}, "
                             f"GPS fix {'yes' if vw.global_deg else 'no'})")

    def check_failsafe_params(self) -> None:
        """Warn where the vehicle's own failsafe would do harm without RC (PX4
        COM_OBL_RC_ACT); log ArduPilot's GUID_TIMEOUT."""
        if self.dialect.name == "px4":
            act = self.read_param("COM_OBL_RC_ACT")
            if act is None or int(act) in (0, 1, 2):
                name = "unreadable" if act is None else f"{int(act)} ({COM_OBL_RC_ACT_NAMES[int(act)]})"
                self._warn(f"PX4 COM_OBL_RC_ACT is {name}: if setpoints stop for "
                           f"COM_OF_LOSS_T the vehicle switches to that mode, which "
                           f"without RC descends; set COM_OBL_RC_ACT to 5 (Hold) or 4 (Land)")
        else:
            timeout = self.read_param("GUID_TIMEOUT")
            if timeout is not None:
                _log.info("%s: ArduPilot GUID_TIMEOUT %.3g s", self.name, timeout)

    # -- prepare -------------------------------------------------------------------------

    def check_clock(self) -> None:
        """A vehicle whose clock runs at another rate than the run's speed is refused (e.g.
        a real vehicle with --speed 10)."""
        link = self.link
        link.wait(lambda vw: vw.first_local is not None
                  and vw.local_wall - vw.first_local[0] >= 1.0, 2.0)
        with link.cond:
            vw = link.view
            if vw.first_local is None or vw.local_wall - vw.first_local[0] < 0.5:
                return
            rate = (vw.local_boot_ms - vw.first_local[1]) / 1000.0 / (vw.local_wall - vw.first_local[0])
        if not 0.25 < rate / self.speed < 4.0:  # wide: a loaded simulator lags
            raise PlantError(f"{self.name}: the vehicle's clock runs at {rate:.2g}x wall time but "
                             f"the run's speed is {self.speed:g}; refusing to arm")

    def arm(self, timeout_s: float) -> None:
        """The offboard mode (confirmed), then arm (confirmed from HEARTBEAT), retried
        until ``timeout_s`` vehicle seconds; PlantError with the vehicle's reason."""
        deadline = time.monotonic() + self.wall(timeout_s, floor=5.0)
        result: int | None = None
        while True:
            self.ensure_mode(self.dialect.offboard, self.wall(10.0, floor=3.0))
            result = self.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0, 0.0))
            if result == _ACCEPTED and self.link.wait(
                    lambda vw: vw.heartbeat is not None and vw.heartbeat.armed,
                    self.wall(2.0, 1.5)):
                # ArduCopter reverts a mode set while it boots when it is ready: armed then
                # in its boot mode, it is asked again (a mode may change while armed)
                self.ensure_mode(self.dialect.offboard, self.wall(10.0, floor=3.0))
                return
            if time.monotonic() > deadline:
                raise PlantError(f"{self.name}: vehicle did not arm in {timeout_s:g} s "
                                 f"({_describe(result)}{self._said()})")
            time.sleep(self.wall(1.0, floor=0.2))

    def take_off(self, altitude_m: float, timeout_s: float,
                 taken: Callable[[], str] = lambda: "") -> None:
        """Climb to ``altitude_m``: ArduPilot with MAV_CMD_NAV_TAKEOFF in GUIDED, PX4 on
        the velocity setpoints the plant's watch streams. Blocks until there, or until
        ``taken()`` says why the vehicle is no longer ours (PlantError either way)."""
        alt = altitude_m
        deadline = time.monotonic() + self.wall(timeout_s, floor=5.0)
        if self.dialect.takeoff_command:
            self.ensure_mode(self.dialect.offboard, self.wall(10.0, floor=3.0))
            result = self.command(mavlink.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt))
            if result != _ACCEPTED:
                raise PlantError(f"{self.name}: MAV_CMD_NAV_TAKEOFF to {alt:g} m: "
                                 f"{_describe(result)}")
        tol = max(0.3, 0.05 * alt)
        by_home = self.dialect.takeoff_command

        def up(vw: VehicleView) -> bool:
            # NAV_TAKEOFF's altitude is above home, the EKF origin's may differ: either will do
            local = vw.position_ned_m is not None and -vw.position_ned_m[2] >= alt - tol
            home = vw.relative_alt_m is not None and vw.relative_alt_m >= alt - tol
            return local or (home and by_home) or bool(taken())

        reached = self.link.wait(up, deadline - time.monotonic())
        if taken():
            raise PlantError(f"{self.name}: take-off abandoned: {taken()}")
        if not reached:
            with self.link.cond:
                p = self.link.view.position_ned_m
            at = f" (at {-p[2]:.1f} m)" if p is not None else ""
            raise PlantError(f"{self.name}: not at {alt:g} m after {timeout_s:g} s{at}")

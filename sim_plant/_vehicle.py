"""One simulated vehicle on MAVLink: decode, validate, dispatch, acknowledge, stream.

Incoming pymavlink messages are translated into :class:`Autopilot` calls here and
nowhere else; bad input (garbage, bad CRC, unknown ids, wrong target, bad signature,
NaN setpoints, out-of-range commands) is ignored or NACKed as ArduCopter would, and
counted in :attr:`Vehicle.counts`.

Threading: owned by the simulator's loop thread.

One concept, the vehicle's MAVLink surface, though over 400 lines: a short handler per
message and command, all sharing the links, the stream intervals and the counts; the flight
logic behind them is :mod:`sim_plant._autopilot`'s.
"""

from __future__ import annotations

import logging
import math
import struct
import time
from collections import Counter
from collections.abc import Callable, Mapping
from typing import Any, ClassVar, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._autopilot import (
    ACCEPTED,
    DENIED,
    FAILED,
    UNSUPPORTED,
    Autopilot,
    PositionTarget,
    SetpointOutcome,
)
from sim_plant._boot import Boot, BootTimes
from sim_plant._errors import SimConfigError
from sim_plant._links import Link
from sim_plant._personality import Personality
from sim_plant._telemetry import (
    MAX_RATE_HZ,
    REQUESTABLE,
    STREAM_GROUPS,
    STREAMABLE,
    Geo,
    Streams,
    Telemetry,
)
from sim_plant._telemetry_px4 import RawMessage
from sim_plant.mavlink_vocabulary import EVENT, FORCE_DISARM, px4_custom_mode
from sim_plant.multirotor import Multirotor, MultirotorParams, MultirotorState, Vec3

__all__ = ["COUNT_NAMES", "Vehicle"]

_LOG = logging.getLogger(__name__)
COMPONENT_ID: Final = mavlink.MAV_COMP_ID_AUTOPILOT1
#: ArduPilot SITL writes its console to its first serial port (TCP 5760) before MAVLink
#: takes it: text a client meets at connect (the reference recorded it as non-MAVLink
#: bytes; its words are not recorded -- these are ArduPilot's boot banner's)
CONSOLE_BANNER: Final = b"\r\n\r\nInit ArduCopter V4.7.0-dev (90700977)\r\n\r\nFree RAM: 65536\r\n"
TIMESYNC_PERIOD_S: Final = 10.0  # ArduPilot's TIMESYNC requests
STATS_PERIOD_S: Final = 30.0  # ArduPilot saves STAT_RUNTIME (and STAT_FLTTIME) this often
UNSOLICITED_INDEX: Final = 65535  # PARAM_VALUE.param_index of an announcement
LEARNED_HOVER: Final = 0.3706  # MOT_THST_HOVER that SITL learned in the reference flight
FORCE_ARM_ARDUPILOT = 2989.0  # param2 of COMPONENT_ARM_DISARM that skips ArduPilot's checks
_LOCAL_FRAMES: Final = {  # frame -> is body frame
    mavlink.MAV_FRAME_LOCAL_NED: False,
    mavlink.MAV_FRAME_LOCAL_OFFSET_NED: False,
    mavlink.MAV_FRAME_BODY_NED: True,
    mavlink.MAV_FRAME_BODY_OFFSET_NED: True,
}
_CUSTOM_MODE_ENABLED: Final = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_IGNORE_POSITION: Final = (
    mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE
)
_IGNORE_VELOCITY: Final = (
    mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE
)
_IGNORE_ACCELERATION: Final = (
    mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
    | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE
)
COUNT_NAMES = (
    "garbage",
    "bad_crc",
    "malformed",
    "unknown_message",
    "bad_signature",
    "wrong_target",
    "invalid_setpoint",
    "unsupported_setpoint",
    "ignored_setpoint",
    "nacked_command",
    "handler_error",
)


class Vehicle:
    """Autopilot, parameters and telemetry of one vehicle, and its MAVLink links."""

    def __init__(
        self,
        personality: Personality,
        sysid: int,
        home: Geo,
        boot_times: BootTimes,
        model_params: MultirotorParams,
        initial_params: Mapping[str, float],
        signing_key: bytes | None,
    ) -> None:
        self.sysid = sysid
        self.personality = personality
        self.params = personality.new_params()
        for name, value in {personality.sysid_param: float(sysid), **initial_params}.items():
            reason = self.params.set(name, value)
            if reason is not None:
                raise SimConfigError(f"--param {name}: {reason}")
        self.model = Multirotor(model_params)
        self.boot = Boot(personality.boot, boot_times, home.alt_m)
        self.autopilot = Autopilot(
            personality, self.params, self.model, self.boot, home.alt_m, self._broadcast_text
        )
        self.telemetry = Telemetry(self.autopilot, personality, home)
        self.counts: Counter[str] = Counter()
        self._signing_key = signing_key
        self._links: list[Link] = []
        self._next_link_id = 0
        self._measured: MultirotorState | None = None
        px4 = personality.is_px4
        self._next_timesync = math.inf if px4 else TIMESYNC_PERIOD_S
        self._next_stats = math.inf if px4 else STATS_PERIOD_S + 0.45
        self._origin_due = personality.boot.heartbeat_from_s if px4 else math.inf
        self._event_bursts = list(personality.boot.event_bursts)
        self._event_seq = 0
        self._mode = self.autopilot.mode
        # what arrived when (simulated s): setpoints and commands handled, for observers
        self.rx_setpoints = 0
        self.rx_setpoint_s = 0.0
        self.rx_commands = 0
        self.rx_command_s = 0.0

    # -- links -----------------------------------------------------------------------

    def new_link(self, name: str, sender: Callable[[bytes], None]) -> Link:
        pers = self.personality
        link = Link(
            name,
            self.sysid,
            sender,
            self._signing_key,
            self._next_link_id,
            Streams(pers.default_streams, self.autopilot.time_s, pers.boot.heartbeat_from_s),
        )
        self._next_link_id += 1
        self._links.append(link)
        if not pers.is_px4 and name.startswith("tcp:"):
            link.send_raw(CONSOLE_BANNER)
        return link

    @property
    def link_count(self) -> int:
        return len(self._links)

    def closed_link(self, link: Link) -> None:
        if link in self._links:
            self._links.remove(link)

    # -- time ------------------------------------------------------------------------

    def step(self, dt_s: float) -> None:
        """Advance one physics step and send whatever streams are due."""
        ap = self.autopilot
        ap.tick(dt_s)
        self._measured = None
        now = ap.time_s
        self._announce(now)
        for link in self._links:
            for msg_id in link.streams.due(now):
                msg = self.telemetry.build(msg_id, self._measure())
                if msg is not None:
                    link.send(msg)

    def _announce(self, now: float) -> None:
        """What the vehicle sends unasked besides its streams (see the personality)."""
        ap = self.autopilot
        for event in ap.events:
            if event in ("home", "armed") and not self.personality.is_px4:
                self._broadcast(self.telemetry.gps_global_origin())
                self._broadcast(self.telemetry.home_position())
            elif event == "disarmed" and not self.personality.is_px4:
                if ap.total_flight_s > 0.0:
                    self.params.set("MOT_THST_HOVER", LEARNED_HOVER)
                self._broadcast(self._param_value("MOT_THST_HOVER", UNSOLICITED_INDEX))
        ap.events.clear()
        for notice in self.boot.notices_due(now):
            if notice.value is not None:
                self.params.set(notice.name, notice.value)
            # ArduPilot announces with index 65535; PX4 with the parameter's own
            index = None if self.personality.is_px4 else UNSOLICITED_INDEX
            self._broadcast(self._param_value(notice.name, index))
        if now >= self._next_timesync:
            self._next_timesync += TIMESYNC_PERIOD_S
            self._broadcast(self.telemetry.timesync(0, round(now * 1e9)))
        if now >= self._next_stats:
            self._next_stats += STATS_PERIOD_S
            if ap.total_flight_s > 0.0:
                self.params.set("STAT_FLTTIME", float(int(ap.total_flight_s)))
                self._broadcast(self._param_value("STAT_FLTTIME", UNSOLICITED_INDEX))
            self.params.set("STAT_RUNTIME", float(int(now)))
            self._broadcast(self._param_value("STAT_RUNTIME", UNSOLICITED_INDEX))
        if now >= self._origin_due:
            self._origin_due = math.inf
            self._broadcast(self.telemetry.gps_global_origin())
        if self.personality.is_px4:
            while self._event_bursts and self._event_bursts[0][0] <= now:
                self._events(self._event_bursts.pop(0)[1])
            if ap.mode is not self._mode:
                self._events(4)  # PX4 tells a mode change in events too
        elif ap.mode is not self._mode and now >= self.personality.boot.heartbeat_from_s:
            self._broadcast(self.telemetry.heartbeat())  # ArduPilot: at once on a mode change
        self._mode = ap.mode

    def _events(self, count: int) -> None:
        """PX4's EVENT messages (the events interface behind its STATUSTEXTs)."""
        ms = round(self.autopilot.time_s * 1000.0)
        for _ in range(count):
            self._event_seq = (self._event_seq + 1) & 0xFFFF
            payload = struct.pack("<IIHBBB40s", 0x10000 + self._event_seq, ms, self._event_seq,
                                  0, 0, 0x66, bytes(40))
            self._broadcast(RawMessage(EVENT, payload))

    def _broadcast(self, msg: Any) -> None:
        for link in self._links:
            link.send(msg)

    @property
    def event_sequence(self) -> int:
        return self._event_seq

    def _measure(self) -> MultirotorState:
        if self._measured is None:
            self._measured = self.model.measure()
        return self._measured

    # -- input -----------------------------------------------------------------------

    def receive(self, link: Link, data: bytes) -> None:
        for msg in link.parse(data):
            try:
                self._handle(link, msg)
            except Exception:  # a bad message must not stop the vehicle: count and log
                self.counts["handler_error"] += 1
                _LOG.exception("error handling %s from %s", msg.get_type(), link.name)

    def _handle(self, link: Link, msg: Any) -> None:
        kind = msg.get_type()
        if kind == "BAD_DATA":
            reason = str(getattr(msg, "reason", ""))
            if reason.startswith("Bad prefix"):
                self.counts["garbage"] += 1
            elif "CRC" in reason:
                self.counts["bad_crc"] += 1
            elif "signature" in reason:
                self.counts["bad_signature"] += 1
            else:
                self.counts["malformed"] += 1
            return
        if kind.startswith("UNKNOWN_"):
            self.counts["unknown_message"] += 1
            return
        handler = self._HANDLERS.get(kind)
        if handler is not None:
            handler(self, link, msg)
        elif _LOG.isEnabledFor(logging.DEBUG):
            _LOG.debug("%s: not handled: %s", link.name, msg)

    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        ok = target_system in (0, self.sysid) and target_component in (None, 0, COMPONENT_ID)
        if not ok:
            self.counts["wrong_target"] += 1
        return ok

    def _ack(self, link: Link, msg: Any, command: int, result: int) -> None:
        if result != ACCEPTED:
            self.counts["nacked_command"] += 1
        _LOG.debug("%s: %s -> result %d", link.name, msg, result)
        hdr = msg.get_header()
        link.send(self.telemetry.command_ack(command, result, hdr.srcSystem, hdr.srcComponent))

    def _command_long(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        self.rx_commands += 1
        self.rx_command_s = self.autopilot.time_s
        p = (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7)
        self._ack(link, msg, msg.command, self._command(link, msg.command, p))

    def _command_int(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        p = (msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z)
        self._ack(link, msg, msg.command, self._command(link, msg.command, p))

    def _command(self, link: Link, command: int, p: tuple[float, ...]) -> int:
        ap = self.autopilot
        px4 = self.personality.is_px4
        if command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(link, p[0], p[1])
        if command == mavlink.MAV_CMD_GET_MESSAGE_INTERVAL:
            return self._get_interval(link, p[0])
        if command == mavlink.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(link, p[0], p[1])
        if command == mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            link.send(self.telemetry.autopilot_version())
            return ACCEPTED
        if command == mavlink.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]) or not 0 <= p[1] < 2**24:
                return DENIED
            if not int(p[0]) & _CUSTOM_MODE_ENABLED:
                return DENIED  # MAV_MODE_FLAG_CUSTOM_MODE_ENABLED is required
            custom = px4_custom_mode(int(p[1]), int(p[2])) if px4 else int(p[1])
            return ap.set_mode(custom)
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] == 1.0:
                force = p[1] == (FORCE_DISARM if px4 else FORCE_ARM_ARDUPILOT)
                return ap.arm(force)
            if p[0] == 0.0:
                return ap.disarm(p[1] == FORCE_DISARM)
            return UNSUPPORTED
        if command == mavlink.MAV_CMD_NAV_TAKEOFF:
            return ap.takeoff(p[6])
        if command == mavlink.MAV_CMD_NAV_LAND:
            return ap.land()
        if command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return ap.return_to_launch()
        return UNSUPPORTED

    def _set_interval(self, link: Link, msg_id_f: float, interval_us: float) -> int:
        if not (math.isfinite(msg_id_f) and math.isfinite(interval_us)):
            return DENIED
        msg_id = int(msg_id_f)
        if msg_id not in STREAMABLE:
            self._broadcast_text(6, f"No ap_message for mavlink id ({msg_id})")
            return FAILED
        now = self.autopilot.time_s
        if interval_us == -1:
            link.streams.set(msg_id, None, now)
        elif interval_us == 0:
            link.streams.set(msg_id, link.streams.default_interval_s(msg_id), now)
        elif interval_us < 1e6 / MAX_RATE_HZ or interval_us < 0:
            return DENIED
        else:
            link.streams.set(msg_id, min(interval_us, 60e6) / 1e6, now)
        return ACCEPTED

    def _get_interval(self, link: Link, msg_id_f: float) -> int:
        msg_id = int(msg_id_f) if math.isfinite(msg_id_f) and 0 <= msg_id_f < 65536 else None
        if msg_id is None or msg_id not in STREAMABLE:
            link.send(self.telemetry.message_interval(msg_id or 0, 0))
            return FAILED
        interval = link.streams.interval_s(msg_id)
        us = -1 if interval is None else round(interval * 1e6)
        link.send(self.telemetry.message_interval(msg_id, us))
        return ACCEPTED

    def _request_message(self, link: Link, msg_id_f: float, param2: float) -> int:
        if not math.isfinite(msg_id_f):
            return DENIED
        msg_id = int(msg_id_f)
        if msg_id == mavlink.MAVLINK_MSG_ID_MESSAGE_INTERVAL:
            return self._get_interval(link, param2)
        if msg_id not in REQUESTABLE:
            return FAILED
        msg = self.telemetry.build(msg_id, self._measure())
        if msg is None:
            return FAILED
        link.send(msg)
        return ACCEPTED

    def _request_data_stream(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        group = STREAM_GROUPS.get(msg.req_stream_id)
        if group is None:
            return
        rate = min(float(msg.req_message_rate), MAX_RATE_HZ)
        now = self.autopilot.time_s
        for msg_id in group:
            on = msg.start_stop and rate > 0
            link.streams.set(msg_id, 1.0 / rate if on else None, now)

    def _set_mode(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system):
            return
        ok = msg.base_mode & _CUSTOM_MODE_ENABLED
        result = self.autopilot.set_mode(msg.custom_mode) if ok else DENIED
        self._ack(link, msg, mavlink.MAVLINK_MSG_ID_SET_MODE, result)

    def _position_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        self.rx_setpoints += 1
        self.rx_setpoint_s = self.autopilot.time_s
        decoded = _decode_target(msg, self.model.state, self.personality.is_px4)
        if decoded is None:
            self.counts["invalid_setpoint"] += 1
            return
        target, status = decoded
        if status == "reject":  # force bit with acceleration: ArduCopter drops it
            self.counts["unsupported_setpoint"] += 1
            return
        outcome = self.autopilot.position_target(target, status == "ok")
        if outcome is SetpointOutcome.IGNORED:
            self.counts["ignored_setpoint"] += 1
        elif outcome in (SetpointOutcome.BRAKED, SetpointOutcome.REJECTED):
            self.counts["unsupported_setpoint"] += 1

    def _param_request_list(self, link: Link, msg: Any) -> None:
        if self._for_me(msg.target_system, msg.target_component):
            for name in self.params.names:
                link.send(self._param_value(name))

    def _param_request_read(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = self.params.name_at(msg.param_index) if msg.param_index >= 0 else None
        if name is None:
            name = _param_name(msg.param_id)
        if self.params.spec(name) is not None:
            link.send(self._param_value(name))

    def _param_set(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        name = _param_name(msg.param_id)
        if self.params.spec(name) is None:
            return  # ArduPilot stays silent about parameters it does not have
        reason = self.params.set(name, self.params.decode(name, msg.param_value))
        if reason is not None:
            self._broadcast_text(4, f"Param set refused: {reason}"[:50])
        else:
            self.autopilot.params_changed()
        for each in self._links:
            each.send(self._param_value(name))

    def _param_value(self, name: str, index: int | None = None) -> Any:
        value, ptype = self.params.encode(name)
        count = len(self.params)
        at = self.params.index(name) if index is None else index
        return self.telemetry.param_value(name, value, ptype, count, at)

    def _timesync(self, link: Link, msg: Any) -> None:
        if msg.tc1 == 0:
            link.send(self.telemetry.timesync(time.monotonic_ns(), msg.ts1))

    def _broadcast_text(self, severity: int, text: str) -> None:
        for msg in self.telemetry.statustext(severity, text, chunked=self.personality.is_px4):
            self._broadcast(msg)
        if self.personality.is_px4:
            self._events(1)

    _HANDLERS: ClassVar[Mapping[str, Callable[[Vehicle, Link, Any], None]]] = {
        "COMMAND_LONG": _command_long,
        "COMMAND_INT": _command_int,
        "SET_MODE": _set_mode,
        "REQUEST_DATA_STREAM": _request_data_stream,
        "SET_POSITION_TARGET_LOCAL_NED": _position_target,
        "PARAM_REQUEST_LIST": _param_request_list,
        "PARAM_REQUEST_READ": _param_request_read,
        "PARAM_SET": _param_set,
        "TIMESYNC": _timesync,
    }


def _param_name(raw: Any) -> str:
    if isinstance(raw, bytes | bytearray):
        return raw.decode("ascii", "replace").rstrip("\0")
    return str(raw).rstrip("\0")


def _decode_target(msg: Any, now: MultirotorState, px4: bool) -> tuple[PositionTarget, str] | None:
    """Decode SET_POSITION_TARGET_LOCAL_NED; None if a used field is not finite.

    The status is "ok", "unsupported" (ArduCopter brakes; PX4 drops it) or "reject"
    (force bit with acceleration: dropped).
    """
    mask = int(msg.type_mask)
    use_pos = (mask & _IGNORE_POSITION) != _IGNORE_POSITION
    use_vel = (mask & _IGNORE_VELOCITY) != _IGNORE_VELOCITY
    use_acc = (mask & _IGNORE_ACCELERATION) != _IGNORE_ACCELERATION
    use_yaw = not mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE
    use_rate = not mask & mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
    body = _LOCAL_FRAMES.get(int(msg.coordinate_frame))
    fields = (
        [msg.x, msg.y, msg.z] * use_pos
        + [msg.vx, msg.vy, msg.vz] * use_vel
        + [msg.afx, msg.afy, msg.afz] * use_acc
        + [msg.yaw] * use_yaw
        + [msg.yaw_rate] * use_rate
    )
    if not all(math.isfinite(f) for f in fields):
        return None
    yaw0 = now.yaw_rad
    c, s = math.cos(yaw0), math.sin(yaw0)

    def rotate(x: float, y: float, z: float) -> Vec3:
        return (x * c - y * s, x * s + y * c, z) if body else (x, y, z)

    pos = rotate(msg.x, msg.y, msg.z) if use_pos else None
    if pos is not None and msg.coordinate_frame != mavlink.MAV_FRAME_LOCAL_NED:
        p0 = now.position_ned_m
        pos = (pos[0] + p0[0], pos[1] + p0[1], pos[2] + p0[2])
    target = PositionTarget(
        position_ned_m=pos,
        velocity_ned_m_s=rotate(msg.vx, msg.vy, msg.vz) if use_vel else None,
        acceleration_ned_m_s2=rotate(msg.afx, msg.afy, msg.afz) if use_acc else None,
        yaw_rad=(msg.yaw + yaw0 if body else msg.yaw) if use_yaw else None,
        yaw_rate_rad_s=msg.yaw_rate if use_rate else None,
    )
    if mask & mavlink.POSITION_TARGET_TYPEMASK_FORCE_SET and use_acc:
        return target, "reject"
    if body is None:
        return target, "unsupported"
    # ArduCopter: pos+vel(+acc), vel(+acc), acc alone, or pos alone; else it stops.
    ok = (use_pos or use_vel or use_acc) if px4 else (use_vel or use_pos != use_acc)
    return target, "ok" if ok else "unsupported"

"""One vehicle's MAVLink link: the codec, the I/O thread, and what the vehicle said.

Messages are MAVLink 2 (pymavlink's ardupilotmega dialect, a superset of common), sent
from the URI's ``source_system``/``source_component`` (:mod:`bridge._mavlink_uri`) over
a transport (:mod:`bridge._mavlink_transports`), signed if the URI gives a key.

:class:`MavLink` owns the transport and one thread (``mavlink-<id>``) that reads and
decodes, sends our HEARTBEAT (MAV_TYPE_ONBOARD_CONTROLLER) at 1 Hz, reconnects a lost
TCP link, and calls an ``on_tick`` hook at a fixed wall rate (the plant's watch). pymavlink
message objects stay in this module: what the vehicle said is kept as plain values in
:class:`VehicleView`, read under :attr:`MavLink.cond`. Sending is thread-safe (one lock
around the codec and the socket).
"""

from __future__ import annotations

import logging
import math
import select
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from bridge._mavlink_transports import LinkDown, Transport, open_transport
from bridge._mavlink_uri import LinkSpec
from sim_plant.mavlink_vocabulary import signing_timestamp

__all__ = ["Heartbeat", "MavLink", "VehicleView"]

_log = logging.getLogger("corral.mavlink")

#: HEARTBEAT.type of senders that are not vehicles (ground stations, companions, payloads)
_NOT_VEHICLES: Final = frozenset({mavlink2.MAV_TYPE_GCS, mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                  mavlink2.MAV_TYPE_GIMBAL, mavlink2.MAV_TYPE_ADSB,
                                  mavlink2.MAV_TYPE_CAMERA})
_ARMED: Final[int] = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_NO_VOLTAGE: Final = 0xFFFF  # SYS_STATUS.voltage_battery: UINT16_MAX, not sent by the vehicle


@dataclass(frozen=True)
class Heartbeat:
    type: int
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int

    @property
    def armed(self) -> bool:
        return bool(self.base_mode & _ARMED)


@dataclass
class VehicleView:
    """What the vehicle said last, as plain values (guarded by :attr:`MavLink.cond`).

    Positions are the vehicle's own LOCAL_POSITION_NED (m, from its EKF origin);
    ``*_wall`` are ``time.monotonic()`` of arrival; counters only grow.
    """

    sysid: int = 0
    compid: int = 0
    heartbeat: Heartbeat | None = None
    heartbeats: int = 0
    heartbeat_wall: float = 0.0
    position_ned_m: tuple[float, float, float] | None = None
    velocity_ned_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    local_boot_ms: int = 0
    local_wall: float = 0.0
    locals: int = 0
    first_local: tuple[float, int] | None = None  # (wall, time_boot_ms): the vehicle's clock rate
    global_deg: tuple[float, float] | None = None  # lat, lon of a fix
    global_local: tuple[float, float] | None = None  # local north, east at that fix
    relative_alt_m: float | None = None
    attitude_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    battery_v: float = -1.0
    battery_pct: int = -1
    ekf_flags: int | None = None
    landed_state: int | None = None
    uids: set[str] = field(default_factory=set)
    versions: int = 0
    acks: dict[int, tuple[int, int]] = field(default_factory=dict)  # command -> (result, serial)
    ack_serial: int = 0
    params: dict[str, tuple[float, int]] = field(default_factory=dict)  # name -> (raw, type)
    texts: deque[tuple[int, str]] = field(default_factory=lambda: deque(maxlen=64))
    other_sysids: set[int] = field(default_factory=set)
    received: int = 0
    lost: int = 0
    last_rx_wall: float = 0.0
    link_up: bool = True
    bad_frames: int = 0


class MavLink:
    """One vehicle over one transport, served by one I/O thread.

    Entering opens the transport (TCP retries until ``connect_deadline``) and starts the
    thread; leaving stops it and closes the transport. ``on_tick`` runs on the I/O thread
    every ``tick_s`` wall seconds and must not block.
    """

    def __init__(self, spec: LinkSpec, name: str, connect_deadline: float,
                 on_tick: Callable[[], None] | None = None, tick_s: float = 0.05) -> None:
        self.spec, self.name = spec, name
        self._deadline = connect_deadline
        self._on_tick = on_tick
        self._tick_s = tick_s
        self.cond = threading.Condition()
        self.view = VehicleView()
        self._tx = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._transport: Transport | None = None
        self._t0 = time.monotonic()
        self._seq: dict[tuple[int, int], int] = {}
        self.mav = mavlink2.MAVLink(self, spec.source_system, spec.source_component)
        self.mav.robust_parsing = True
        if spec.signing_key is not None:
            sig = self.mav.signing
            sig.secret_key = spec.signing_key
            sig.sign_outgoing = True
            sig.link_id = 0
            sig.timestamp = signing_timestamp(time.time())
        self.tick_errors = 0

    # -- lifetime --------------------------------------------------------------------

    def __enter__(self) -> MavLink:
        self._transport = open_transport(self.spec, self._deadline)
        self._thread = threading.Thread(target=self._run, name=f"mavlink-{self.name}", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=5.0)
        if self._transport is not None:
            self._transport.close()
            self._transport = None

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- sending (any thread) -----------------------------------------------------------

    def write(self, data: bytes) -> None:
        """pymavlink's codec calls this with one encoded frame (under :attr:`_tx`)."""
        if self._transport is not None:
            self._transport.write(bytes(data))

    def _send(self, msg: Any) -> None:
        with self._tx:
            self.mav.send(msg)

    def boot_ms(self) -> int:
        return int((time.monotonic() - self._t0) * 1000) & 0xFFFFFFFF

    def send_heartbeat(self) -> None:
        self._send(self.mav.heartbeat_encode(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                             mavlink2.MAV_AUTOPILOT_INVALID, 0, 0,
                                             mavlink2.MAV_STATE_ACTIVE))

    def command_long(self, command: int, params: tuple[float, ...], confirmation: int = 0) -> int:
        """Send COMMAND_LONG to the vehicle; returns the ack serial to wait beyond."""
        p = (*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)[:7]
        with self.cond:
            serial = self.view.ack_serial
            target = (self.view.sysid, self.view.compid)
        self._send(self.mav.command_long_encode(target[0], target[1], command, confirmation, *p))
        return serial

    def set_position_target(self, type_mask: int, position: tuple[float, float, float],
                            velocity: tuple[float, float, float],
                            acceleration: tuple[float, float, float]) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED, yaw and yaw rate ignored
        (both masks the bridge uses, 0x0DC7 and 0x0C3F, set bits 10 and 11)."""
        with self.cond:
            target = (self.view.sysid, self.view.compid)
        self._send(self.mav.set_position_target_local_ned_encode(
            self.boot_ms(), target[0], target[1], mavlink2.MAV_FRAME_LOCAL_NED, type_mask,
            *position, *velocity, *acceleration, 0.0, 0.0))

    def param_request_read(self, name: str) -> None:
        with self.cond:
            target = (self.view.sysid, self.view.compid)
        self._send(self.mav.param_request_read_encode(target[0], target[1], name.encode(), -1))

    # -- waiting (any thread but the I/O thread) ---------------------------------------

    def wait(self, predicate: Callable[[VehicleView], bool], timeout_s: float) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: predicate(self.view), timeout=max(0.0, timeout_s))

    # -- the I/O thread ---------------------------------------------------------------

    def _run(self) -> None:
        assert self._transport is not None
        next_hb = time.monotonic()
        next_tick = time.monotonic()
        down_since: float | None = None
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb:
                self.send_heartbeat()
                next_hb = max(next_hb + 1.0, now + 0.5)
            if now >= next_tick:
                next_tick = max(next_tick + self._tick_s, now + self._tick_s / 2)
                if self._on_tick is not None:
                    try:
                        self._on_tick()
                    except Exception:  # a bug in the hook must not stop the link: count, log
                        self.tick_errors += 1
                        _log.exception("%s: tick hook failed", self.name)
            if down_since is not None:
                if self._transport.reconnect():
                    down_since = None
                    with self.cond:
                        self.view.link_up = True
                        self.cond.notify_all()
                else:
                    self._stop.wait(0.2)
                continue
            timeout = max(0.0, min(next_hb, next_tick) - time.monotonic())
            try:
                ready, _, _ = select.select([self._transport.fileno()], [], [], min(timeout, 0.1))
            except (OSError, ValueError):
                if self._stop.is_set():
                    return
                raise
            if not ready:
                continue
            try:
                data = self._transport.read()
            except LinkDown as exc:
                _log.warning("%s: link down: %s", self.name, exc)
                down_since = time.monotonic()
                with self.cond:
                    self.view.link_up = False
                    self.cond.notify_all()
                continue
            if data:
                self._receive(data)

    def _receive(self, data: bytes) -> None:
        try:
            msgs = self.mav.parse_buffer(data) or []
        except (mavlink2.MAVError, ValueError, IndexError, TypeError):
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            with self.cond:
                self.view.bad_frames += 1
            return
        now = time.monotonic()
        with self.cond:
            for msg in msgs:
                self._decode(msg, now)
            self.cond.notify_all()

    def _decode(self, msg: Any, now: float) -> None:
        """Translate one message into the view (under :attr:`cond`)."""
        v = self.view
        kind = msg.get_type()
        if kind == "BAD_DATA" or kind.startswith("UNKNOWN"):
            v.bad_frames += 1
            return
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        if kind == "HEARTBEAT":
            is_vehicle = (msg.autopilot != mavlink2.MAV_AUTOPILOT_INVALID
                          and msg.type not in _NOT_VEHICLES)
            if not is_vehicle:
                return
            if v.sysid == 0 and (self.spec.sysid is None or src == self.spec.sysid):
                v.sysid, v.compid = src, comp
            elif src != v.sysid:
                v.other_sysids.add(src)
        if src != v.sysid or v.sysid == 0:
            return
        key = (src, comp)
        seq = msg.get_seq()
        last = self._seq.get(key)
        if last is not None:
            v.lost += (seq - last - 1) % 256
        self._seq[key] = seq
        v.received += 1
        v.last_rx_wall = now
        if comp != v.compid and kind != "STATUSTEXT":
            return
        if kind == "HEARTBEAT":
            v.heartbeat = Heartbeat(msg.type, msg.autopilot, msg.base_mode, msg.custom_mode,
                                    msg.system_status)
            v.heartbeats += 1
            v.heartbeat_wall = now
        elif kind == "LOCAL_POSITION_NED":
            vals = (msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)
            if not all(math.isfinite(f) for f in vals):
                v.bad_frames += 1
                return
            v.position_ned_m = (msg.x, msg.y, msg.z)
            v.velocity_ned_m_s = (msg.vx, msg.vy, msg.vz)
            v.local_boot_ms = msg.time_boot_ms
            v.local_wall = now
            v.locals += 1
            if v.first_local is None:
                v.first_local = (now, msg.time_boot_ms)
        elif kind == "GLOBAL_POSITION_INT":
            if (msg.lat or msg.lon) and v.position_ned_m is not None:
                v.global_deg = (msg.lat * 1e-7, msg.lon * 1e-7)
                v.global_local = (v.position_ned_m[0], v.position_ned_m[1])
            v.relative_alt_m = msg.relative_alt / 1000.0
        elif kind == "ATTITUDE":
            v.attitude_rad = (msg.roll, msg.pitch, msg.yaw)
        elif kind == "SYS_STATUS":
            v.battery_v = msg.voltage_battery / 1000.0 if msg.voltage_battery != _NO_VOLTAGE else -1.0
            v.battery_pct = msg.battery_remaining if 0 <= msg.battery_remaining <= 100 else -1
        elif kind == "EKF_STATUS_REPORT":
            v.ekf_flags = msg.flags
        elif kind == "EXTENDED_SYS_STATE":
            v.landed_state = msg.landed_state
        elif kind == "COMMAND_ACK":
            v.ack_serial += 1
            v.acks[msg.command] = (msg.result, v.ack_serial)
        elif kind == "AUTOPILOT_VERSION":
            v.versions += 1
            uid2 = bytes(getattr(msg, "uid2", b"") or b"")
            if msg.uid:
                v.uids.add(f"{msg.uid:016x}")
            elif any(uid2):
                v.uids.add(uid2.hex())
        elif kind == "PARAM_VALUE":
            name = msg.param_id.decode("ascii", "replace") if isinstance(msg.param_id, bytes) \
                else str(msg.param_id)
            v.params[name.rstrip("\0")] = (float(msg.param_value), int(msg.param_type))
        elif kind == "STATUSTEXT":
            text = msg.text.decode("ascii", "replace") if isinstance(msg.text, bytes) else str(msg.text)
            v.texts.append((int(msg.severity), text.rstrip("\0")))

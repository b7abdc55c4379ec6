"""The MAVLink plant backend: the follower's controller flies an ArduPilot or PX4 multirotor.

``open_mavlink_plant(uri, spec, dt_s, port)`` is what :func:`agent.plant.open_plant`
calls for ``mavlink+tcp://``, ``mavlink+udp://`` and ``mavlink+serial://`` (URI syntax in
:mod:`bridge._mavlink_link`). The plant's :class:`~agent.vehicle.Lifecycle` is a state machine,
each transition published (``corral/<swarm>/lifecycle/<id>``) and so recorded::

    CONNECTING  entering: our HEARTBEAT at 1 Hz, the vehicle's heard, autopilot identified
                (HEARTBEAT.autopilot 3 ArduPilot, 12 PX4), AUTOPILOT_VERSION uid asked,
                telemetry requested with MAV_CMD_SET_MESSAGE_INTERVAL (ACKs checked)
    READY       telemetry flowing, position known in the swarm frame
    ARMED       prepare(): no other follower claims this vehicle (sysid, uid); ArduPilot:
                GUIDED (confirmed from HEARTBEAT.custom_mode), arm; PX4: setpoints
                streamed first, then OFFBOARD, then arm; the mode re-asserted before each
    AIRBORNE    ArduPilot: MAV_CMD_NAV_TAKEOFF; PX4: velocity setpoints up; at altitude
    ENGAGED     engage(): the controller's u goes out every period as a setpoint
    HOLDING     hold(): BRAKE / Hold (AUTO.LOITER), zero velocity streamed until confirmed
    LANDING     land(): LAND / AUTO.LAND, confirmed from HEARTBEAT
    DONE        disarmed on the ground, refused, killed, or closed

Every mode change is confirmed from a HEARTBEAT that follows the COMMAND_ACK, not from
the ACK alone. Commands are saturated per axis and kept inside the companion-side
geofence (a follower about to leave it is stopped at it, and a ``fence`` event is
published). A controller output that is NaN or beyond ``reject_factor`` x its limit holds
the vehicle and is never sent; vehicle telemetry silent for ``telemetry_timeout_s`` stops
all commanding and raises :class:`~agent.errors.PlantError` from :meth:`state`; an
``apply`` that stops coming (the loop stalled) holds the vehicle. Leaving the context,
normally or by exception, leaves the vehicle landing (or holding: ``exit_action``).

Threads: the follower's loop calls the public methods; the link's I/O thread runs
:meth:`_tick` (streams hold setpoints where the vehicle needs a stream, resends
unconfirmed mode changes, watches for silence, publishes :class:`VehicleState`). They
share ``self._lock``.
"""

from __future__ import annotations

import logging
import math
import struct
import threading
import time
from collections import deque
from types import TracebackType
from typing import Final, Self

import numpy as np
from numpy.typing import NDArray

from agent.errors import PlantError
from agent.plant import PlantPort, VehiclePlant
from agent.scenario import FollowerSpec, VehicleSpec
from agent.vehicle import FLYING, TRANSITIONS, Lifecycle, wall_limit_s
from agent.wire import Lifecycle as LifecycleRecord
from agent.wire import VehicleEvent, VehicleState
from bridge._mavlink_autopilot import DIALECTS, MULTIROTOR_TYPES, Dialect
from bridge._mavlink_control import Setpoint, StateMap, flat_ne, limit_to_fence
from bridge._mavlink_link import LinkSpec, MavLink, VehicleView, parse_uri

__all__ = ["LifecycleError", "MavlinkPlant", "open_mavlink_plant"]

_log = logging.getLogger("corral.mavlink")
Arr = NDArray[np.float64]
Vec3 = tuple[float, float, float]

CMD_NAV_TAKEOFF, CMD_DO_SET_MODE, CMD_ARM_DISARM = 22, 176, 400
CMD_SET_MESSAGE_INTERVAL, CMD_REQUEST_MESSAGE = 511, 512
ACCEPTED, IN_PROGRESS = 0, 5
RESULTS: Final = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED",
                  4: "FAILED", 5: "IN_PROGRESS", 6: "CANCELLED"}
MSG_SYS_STATUS, MSG_ATTITUDE, MSG_LOCAL_POSITION_NED, MSG_GLOBAL_POSITION_INT = 1, 30, 32, 33
MSG_AUTOPILOT_VERSION, MSG_EKF_STATUS_REPORT, MSG_EXTENDED_SYS_STATE = 148, 193, 245
EKF_POS_HORIZ_ABS, EKF_CONST_POS_MODE = 0x10, 0x80
LANDED_ON_GROUND = 1
ACK_WAIT_S = 1.0  # wall seconds for a COMMAND_ACK (a round trip, not vehicle time)
CLAIM_WAIT_S = 0.5  # wall seconds (at least) to hear other followers' vehicles before arming
#: PX4 COM_OBL_RC_ACT values (commander_params.c): 0 Position, 1 Altitude, 2 Stabilized
#: (Manual before 1.14), 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm
COM_OBL_RC_ACT_NAMES: Final = {0: "Position", 1: "Altitude", 2: "Stabilized", 3: "Return",
                               4: "Land", 5: "Hold", 6: "Terminate", 7: "Disarm"}


class LifecycleError(PlantError):
    """A lifecycle step asked for in the wrong state (e.g. engage before take-off)."""


def open_mavlink_plant(uri: str, spec: FollowerSpec, dt_s: float,
                       port: PlantPort | None = None) -> MavlinkPlant:
    """The plant for ``uri``, not yet connected (entering connects). Bad URIs and
    scenarios without a ``[vehicle]`` table raise PlantError before anything is sent."""
    return MavlinkPlant(parse_uri(uri), spec, dt_s, port or PlantPort(agent_id=spec.id))


class MavlinkPlant(VehiclePlant):
    """One follower's vehicle over MAVLink (see the module docstring): a
    :class:`~agent.plant.VehiclePlant`."""

    wall_clock = True

    def __init__(self, link: LinkSpec, spec: FollowerSpec, dt_s: float, port: PlantPort) -> None:
        if spec.vehicle is None:
            raise PlantError(f"{spec.id}: plant {link.uri!r} needs the scenario's [vehicle] "
                             f"table (state map, input map, limits)")
        if spec.altitude_m is None:
            raise PlantError(f"{spec.id}: plant {link.uri!r} needs followers.{spec.id}.altitude_m")
        if spec.vehicle.frame == "gps" and spec.vehicle.origin is None:
            raise PlantError(f"{spec.id}: vehicle.frame gps needs vehicle.origin")
        if not (math.isfinite(port.speed) and port.speed > 0):
            raise PlantError(f"{spec.id}: speed must be positive, found {port.speed}")
        self.link_spec, self.spec, self.dt_s, self.port = link, spec, dt_s, port
        self.vehicle: VehicleSpec = spec.vehicle
        self.altitude_m = spec.altitude_m
        self.map = StateMap(spec.vehicle)
        self.id = spec.id
        self.state_ = Lifecycle.CONNECTING
        self.dialect: Dialect | None = None
        self.uid = ""
        self._lock = threading.RLock()
        self._link: MavLink | None = None
        self._offset = (0.0, 0.0)
        self._hold_point: Vec3 = (0.0, 0.0, -self.altitude_m)
        self._stream = False  # the I/O thread streams hold setpoints towards _hold_point
        self._pending: tuple[str, int, float, float] | None = None  # what, mode, first, last
        self._silent = False
        self._hands_off = ""  # why the bridge no longer commands anything (a pilot took over)
        self._last_apply = 0.0
        self._read_locals = 0  # the LOCAL_POSITION_NED count when state() last read one
        self._engaged_at = 0.0
        self._fence_limited = ""
        self._next_state_pub = 0.0
        self._texts: deque[str] = deque(maxlen=4)
        self._warned: set[str] = set()
        self.transitions: list[tuple[Lifecycle, str]] = []

    # -- small helpers ------------------------------------------------------------------

    def _w(self, vehicle_s: float, floor: float = 1.0) -> float:
        """Wall seconds for a duration in vehicle seconds (:func:`agent.vehicle.wall_limit_s`)."""
        return wall_limit_s(vehicle_s, self.port.speed, floor)

    @property
    def lifecycle(self) -> Lifecycle:
        return self.state_

    @property
    def engaged(self) -> bool:
        return self.state_ is Lifecycle.ENGAGED

    @property
    def link(self) -> MavLink:
        if self._link is None:
            raise LifecycleError(f"{self.id}: not connected (use the plant as a context manager)")
        return self._link

    def _emit_event(self, event: str, detail: str) -> None:
        self.port.emit(VehicleEvent(self.id, time.time_ns(), event, detail[:200]))
        (_log.warning if event in ("failsafe", "fence", "warning") else _log.info)(
            "%s: %s: %s", self.id, event, detail)

    def _warn_once(self, key: str, detail: str) -> None:
        if key not in self._warned:
            self._warned.add(key)
            self._emit_event("warning", detail)

    def _go(self, new: Lifecycle, reason: str = "") -> None:
        with self._lock:
            old = self.state_
            if new is old:
                return
            if new not in TRANSITIONS[old]:
                raise LifecycleError(f"{self.id}: lifecycle {old.value} -> {new.value} is not a "
                                     f"transition (allowed: {sorted(s.value for s in TRANSITIONS[old])})")
            self.state_ = new
            self.transitions.append((new, reason))
        _log.info("%s: %s -> %s%s", self.id, old.value, new.value, f" ({reason})" if reason else "")
        self.port.emit(LifecycleRecord(self.id, time.time_ns(), new.value, old.value, reason[:200]))

    def _require(self, *states: Lifecycle) -> None:
        if self.state_ not in states:
            raise LifecycleError(f"{self.id}: expected lifecycle {'/'.join(s.value for s in states)}, "
                                 f"found {self.state_.value}")

    def _view(self) -> VehicleView:
        return self.link.view

    def _position(self) -> tuple[Vec3, Vec3]:
        """Swarm-frame position and velocity from the newest LOCAL_POSITION_NED."""
        with self.link.cond:
            p, v = self._view().position_ned_m, self._view().velocity_ned_m_s
        if p is None:
            raise PlantError(f"{self.id}: no LOCAL_POSITION_NED from the vehicle yet")
        return (p[0] + self._offset[0], p[1] + self._offset[1], p[2]), v

    def _heartbeat_mode(self) -> tuple[int, bool, int]:
        with self.link.cond:
            hb, count = self._view().heartbeat, self._view().heartbeats
        assert hb is not None
        return hb.custom_mode, hb.armed, count

    def _mode_name(self, custom_mode: int) -> str:
        assert self.dialect is not None
        return self.dialect.mode_name(custom_mode)

    # -- commands (loop thread) -------------------------------------------------------------

    def _command(self, command: int, params: tuple[float, ...], attempts: int = 3) -> int | None:
        """Send COMMAND_LONG until it is acknowledged; the result, or None if never."""
        link = self.link
        for attempt in range(attempts):
            serial = link.command_long(command, params, confirmation=attempt)

            def acked(v: VehicleView, serial: int = serial) -> bool:
                got = v.acks.get(command)
                return got is not None and got[1] > serial and got[0] != IN_PROGRESS

            if link.wait(acked, ACK_WAIT_S):
                with link.cond:
                    return link.view.acks[command][0]
            if not link.view.link_up:
                break
        return None

    def _set_mode(self, mode: int, timeout_s: float) -> bool:
        """Ask for ``mode`` until a HEARTBEAT after the ACK shows it (the ACK alone is not
        enough: ArduCopter SITL was seen to ACK GUIDED and go on reporting STABILIZE)."""
        assert self.dialect is not None
        deadline = time.monotonic() + timeout_s
        while True:
            _mode, armed, _n = self._heartbeat_mode()
            result = self._command(CMD_DO_SET_MODE, self.dialect.set_mode_params(mode, armed))
            _m, _a, beats = self._heartbeat_mode()
            if result not in (None, ACCEPTED):
                _log.warning("%s: %s refused: %s", self.id, self._mode_name(mode),
                             RESULTS.get(result, result))
            def beat(v: VehicleView, after: int = beats) -> bool:
                return v.heartbeats > after

            if self.link.wait(beat, self._w(1.5, floor=1.5)):
                now_mode, _a, _n = self._heartbeat_mode()
                if self.dialect.same_mode(now_mode, mode):
                    return True
            if time.monotonic() > deadline:
                return False

    def _ensure_mode(self, mode: int, timeout_s: float) -> None:
        """Re-assert ``mode`` if the newest HEARTBEAT shows another; PlantError if it fails."""
        assert self.dialect is not None
        current, _a, _n = self._heartbeat_mode()
        if self.dialect.same_mode(current, mode):
            return
        if not self._set_mode(mode, timeout_s):
            current, _a, _n = self._heartbeat_mode()
            raise PlantError(f"{self.id}: vehicle did not switch to {self._mode_name(mode)} in "
                             f"{timeout_s:.3g} s (HEARTBEAT says {self._mode_name(current)}"
                             f"{'; ' + '; '.join(self._texts) if self._texts else ''})")

    def _request_interval(self, msg_id: int, hz: float, required: bool) -> None:
        result = self._command(CMD_SET_MESSAGE_INTERVAL, (float(msg_id), 1e6 / hz))
        if result == ACCEPTED:
            return
        text = (f"SET_MESSAGE_INTERVAL for message {msg_id} at {hz:g} Hz: "
                f"{'no ACK' if result is None else RESULTS.get(result, result)}")
        if required:
            raise PlantError(f"{self.id}: {text}")
        self._emit_event("warning", text)

    def _read_param(self, name: str) -> float | None:
        self.link.param_request_read(name)
        if not self.link.wait(lambda v: name in v.params, self._w(2.0, floor=1.0)):
            return None
        with self.link.cond:
            raw, ptype = self.link.view.params[name]
        if self.dialect is not None and self.dialect.name == "px4" and ptype in (5, 6):
            return float(struct.unpack("<i", struct.pack("<f", raw))[0])  # bytewise INT32
        return raw

    # -- entering: CONNECTING -> READY -----------------------------------------------------

    def __enter__(self) -> Self:
        try:
            self._connect()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def _connect(self) -> None:
        v = self.vehicle
        deadline = time.monotonic() + self._w(v.connect_timeout_s, floor=2.0)
        tick = min(max(self.dt_s / self.port.speed, 0.005), 0.1)
        self._link = MavLink(self.link_spec, self.id, deadline, self._tick, tick)
        link = self._link.__enter__()
        where = self.link_spec.describe()
        if not link.wait(lambda vw: vw.heartbeat is not None, deadline - time.monotonic()):
            others = sorted(link.view.other_sysids)
            raise PlantError(f"{self.id}: no vehicle HEARTBEAT on {where}"
                             + (f" with sysid {self.link_spec.sysid}" if self.link_spec.sysid else "")
                             + (f" (heard sysid {others})" if others else "")
                             + f" in {v.connect_timeout_s:g} s")
        hb = link.view.heartbeat
        assert hb is not None
        self.dialect = DIALECTS.get(hb.autopilot)
        if self.dialect is None:
            raise PlantError(f"{self.id}: HEARTBEAT.autopilot {hb.autopilot} is neither ArduPilot "
                             f"(3) nor PX4 (12); not flying it")
        if hb.type not in MULTIROTOR_TYPES:
            raise PlantError(f"{self.id}: MAV_TYPE {hb.type} is not a multirotor; not flying it")
        _log.info("%s: %s sysid %d on %s", self.id, self.dialect.name, link.view.sysid, where)
        self._identify()
        rate = min(1.0 / self.dt_s, 50.0)
        self._request_interval(MSG_LOCAL_POSITION_NED, rate, required=True)
        self._request_interval(MSG_GLOBAL_POSITION_INT, 2.0, required=v.frame == "gps")
        self._request_interval(MSG_ATTITUDE, max(v.telemetry_hz, 2.0), required=False)
        for msg_id in (MSG_SYS_STATUS, MSG_EKF_STATUS_REPORT, MSG_EXTENDED_SYS_STATE):
            self._request_interval(msg_id, 2.0, required=False)

        def flowing(vw: VehicleView) -> bool:
            ekf_ok = vw.ekf_flags is None or (vw.ekf_flags & EKF_POS_HORIZ_ABS
                                              and not vw.ekf_flags & EKF_CONST_POS_MODE)
            placed = v.frame == "local" or vw.global_deg is not None
            return vw.locals >= 2 and bool(ekf_ok) and placed

        if not link.wait(flowing, deadline - time.monotonic()):
            vw = link.view
            raise PlantError(f"{self.id}: vehicle telemetry did not start in "
                             f"{v.connect_timeout_s:g} s ({vw.locals} LOCAL_POSITION_NED, "
                             f"EKF flags {vw.ekf_flags if vw.ekf_flags is None else hex(vw.ekf_flags)}, "
                             f"GPS fix {'yes' if vw.global_deg else 'no'})")
        with link.cond:
            if v.frame == "gps":
                assert v.origin is not None and link.view.global_deg and link.view.global_local
                n, e = flat_ne(*link.view.global_deg, v.origin)
                ln, le = link.view.global_local
                self._offset = (n - ln, e - le)
            else:
                self._offset = self.spec.origin_ned_m
        self._check_failsafe_params()
        self._go(Lifecycle.READY, f"{self.dialect.name} sysid {link.view.sysid}, "
                                  f"offset {self._offset[0]:.1f} N {self._offset[1]:.1f} E")

    def _identify(self) -> None:
        """AUTOPILOT_VERSION's uid, where the vehicle gives one; two uids = two vehicles
        share the sysid on this link."""
        link = self.link
        result = self._command(CMD_REQUEST_MESSAGE, (float(MSG_AUTOPILOT_VERSION),), attempts=2)
        if result == ACCEPTED:
            link.wait(lambda vw: vw.versions > 0, ACK_WAIT_S)
        with link.cond:
            uids = sorted(link.view.uids)
        if len(uids) > 1:
            raise PlantError(f"{self.id}: two vehicles answer as sysid {link.view.sysid} on "
                             f"{self.link_spec.describe()} (uids {', '.join(uids)}); refusing")
        self.uid = uids[0] if uids else ""

    def _check_failsafe_params(self) -> None:
        assert self.dialect is not None
        if self.dialect.name == "px4":
            act = self._read_param("COM_OBL_RC_ACT")
            if act is None or int(act) in (0, 1, 2):
                name = "unreadable" if act is None else f"{int(act)} ({COM_OBL_RC_ACT_NAMES[int(act)]})"
                self._emit_event("warning", f"PX4 COM_OBL_RC_ACT is {name}: if setpoints stop for "
                                 f"COM_OF_LOSS_T the vehicle switches to that mode, which "
                                 f"without RC descends; set COM_OBL_RC_ACT to 5 (Hold) or 4 (Land)")
        else:
            timeout = self._read_param("GUID_TIMEOUT")
            if timeout is not None:
                _log.info("%s: ArduPilot GUID_TIMEOUT %.3g s", self.id, timeout)

    # -- prepare: READY -> ARMED -> AIRBORNE ---------------------------------------------

    def prepare(self) -> None:
        """Claim the vehicle, arm and take off to ``altitude_m``. Blocks."""
        self._require(Lifecycle.READY)
        try:
            self._claim()
            self._check_clock()
            self._check_inside_fence()
        except PlantError as exc:
            self._go(Lifecycle.DONE, str(exc))
            raise
        assert self.dialect is not None
        v = self.vehicle
        pos, _vel = self._position()
        with self._lock:
            self._hold_point = pos
            self._stream = self.dialect.stream_first
        if self.dialect.stream_first:  # PX4: >= 2 Hz of setpoints before OFFBOARD can arm
            time.sleep(self._w(1.0, floor=0.3))
        self._arm(v.arm_timeout_s)
        self._go(Lifecycle.ARMED)
        try:
            self._take_off(v.takeoff_timeout_s)
        except PlantError as exc:
            self.land(f"take-off failed: {exc}")
            raise
        self._go(Lifecycle.AIRBORNE, f"at {-self._position()[0][2]:.1f} m")

    def _claim(self) -> None:
        with self.link.cond:
            sysid = self.link.view.sysid
        # our VehicleState goes out meanwhile and theirs come in: two of their periods at least
        time.sleep(max(CLAIM_WAIT_S, 2.5 / (self.vehicle.telemetry_hz * self.port.speed)))
        for fid, peer in sorted(self.port.peers().items()):
            if fid == self.id:
                continue
            if peer.sysid == sysid or (self.uid and peer.uid == self.uid):
                same = " (the same autopilot uid: both followers point at one vehicle)" \
                    if self.uid and peer.uid == self.uid else ""
                raise PlantError(f"{self.id}: sysid {sysid} is also {fid}'s vehicle{same}; "
                                 f"give each vehicle its own system id; refusing to arm")

    def _check_clock(self) -> None:
        """A vehicle whose clock runs at another rate than --speed is refused (e.g. a real
        vehicle with --speed 10)."""
        link = self.link
        link.wait(lambda vw: vw.first_local is not None
                  and vw.local_wall - vw.first_local[0] >= 1.0, 2.0)
        with link.cond:
            vw = link.view
            if vw.first_local is None or vw.local_wall - vw.first_local[0] < 0.5:
                return
            rate = (vw.local_boot_ms - vw.first_local[1]) / 1000.0 / (vw.local_wall - vw.first_local[0])
        if not 0.25 < rate / self.port.speed < 4.0:  # wide: a loaded simulator lags
            raise PlantError(f"{self.id}: the vehicle's clock runs at {rate:.2g}x wall time but "
                             f"the run's speed is {self.port.speed:g}; refusing to arm")

    def _check_inside_fence(self) -> None:
        pos, vel = self._position()
        _sp, check = limit_to_fence(Setpoint(0x0DC7, (0.0, 0.0, 0.0)), self.vehicle.geofence,
                                    pos, vel, self.vehicle.max_acceleration_m_s2, 1.0,
                                    vertical=False)
        if check.outside:
            raise PlantError(f"{self.id}: at {pos[0]:.1f} N {pos[1]:.1f} E, outside the geofence; "
                             f"refusing to arm")

    def _arm(self, timeout_s: float) -> None:
        assert self.dialect is not None
        deadline = time.monotonic() + self._w(timeout_s, floor=5.0)
        result: int | None = None
        while True:
            self._ensure_mode(self.dialect.offboard, self._w(10.0, floor=3.0))
            result = self._command(CMD_ARM_DISARM, (1.0, 0.0))
            if result == ACCEPTED and self.link.wait(
                    lambda vw: vw.heartbeat is not None and vw.heartbeat.armed, self._w(2.0, 1.5)):
                return
            if time.monotonic() > deadline:
                why = "no ACK" if result is None else RESULTS.get(result, str(result))
                raise PlantError(f"{self.id}: vehicle did not arm in {timeout_s:g} s ({why}"
                                 f"{'; ' + '; '.join(self._texts) if self._texts else ''})")
            time.sleep(self._w(1.0, floor=0.2))

    def _take_off(self, timeout_s: float) -> None:
        assert self.dialect is not None
        alt = self.altitude_m
        deadline = time.monotonic() + self._w(timeout_s, floor=5.0)
        pos, _v = self._position()
        with self._lock:
            self._hold_point = (pos[0], pos[1], -alt)
        if self.dialect.takeoff_command:
            self._ensure_mode(self.dialect.offboard, self._w(10.0, floor=3.0))
            result = self._command(CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, alt))
            if result != ACCEPTED:
                raise PlantError(f"{self.id}: MAV_CMD_NAV_TAKEOFF to {alt:g} m: "
                                 f"{'no ACK' if result is None else RESULTS.get(result, result)}")
        tol = max(0.3, 0.05 * alt)

        def up(vw: VehicleView) -> bool:
            # NAV_TAKEOFF's altitude is above home, the EKF origin's may differ: either will do
            local = vw.position_ned_m is not None and -vw.position_ned_m[2] >= alt - tol
            home = vw.relative_alt_m is not None and vw.relative_alt_m >= alt - tol
            return local or (home and self.dialect is not None and self.dialect.takeoff_command)

        if not self.link.wait(up, deadline - time.monotonic()):
            raise PlantError(f"{self.id}: not at {alt:g} m after {timeout_s:g} s "
                             f"(at {-self._position()[0][2]:.1f} m)")

    # -- the run ---------------------------------------------------------------------------

    def engage(self) -> None:
        """The controller takes command; from now on every :meth:`apply` is sent. A
        vehicle already held, landing or done (an operator's command, a failsafe) stays so."""
        if self.state_ in (Lifecycle.HOLDING, Lifecycle.LANDING, Lifecycle.DONE):
            _log.warning("%s: not engaging: %s", self.id, self.state_.value)
            return
        self._require(Lifecycle.AIRBORNE)
        pos, _v = self._position()
        with self._lock:
            self._hold_point = (pos[0], pos[1], -self.altitude_m)
            self._last_apply = self._engaged_at = time.monotonic()
            self._stream = False
            self._go(Lifecycle.ENGAGED)

    def state(self) -> Arr:
        """x (n,) from the newest telemetry; PlantError once it has been silent too long."""
        link = self.link
        limit = self._w(self.vehicle.telemetry_timeout_s)
        with link.cond:
            age = time.monotonic() - link.view.local_wall
        if self._silent or age > limit:
            self._telemetry_lost(age)
            raise PlantError(f"{self.id}: vehicle telemetry silent for {age:.2f} s "
                             f"(limit {limit:.2f} s); stopped commanding")
        with link.cond:  # the count and the position it counts, together
            self._read_locals = link.view.locals
            pos, vel = self._position()
        return self.map.x(pos, vel)

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for a LOCAL_POSITION_NED newer than :meth:`state`'s,
        arrived at or after wall time ``after_ns``; the wall time (ns) it arrived, or None."""
        seen = self._read_locals
        to_wall = time.time_ns() - time.monotonic() * 1e9  # arrival stamps are monotonic
        after = (after_ns - to_wall) / 1e9
        if not self.link.wait(lambda vw: vw.locals > seen and vw.local_wall >= after, timeout_s):
            return None
        with self.link.cond:
            return round(self.link.view.local_wall * 1e9 + to_wall)

    def apply(self, u: Arr) -> None:
        """Send ``u`` as this period's setpoint (ENGAGED only; otherwise nothing is sent).
        A NaN or out-of-range ``u`` holds the vehicle instead."""
        if self.state_ is not Lifecycle.ENGAGED or self._silent:
            return
        u = np.asarray(u, dtype=np.float64)
        fault = self.map.input_fault(u)
        if fault is not None:
            self._emit_event("failsafe", f"{fault}; not sent, holding")
            self.hold(f"{fault}; not sent")
            return
        pos, vel = self._position()
        with self._lock:
            sp = self.map.setpoint(u, pos, vel, self._hold_point)
            self._send_limited(sp, pos, vel)
            self._last_apply = time.monotonic()

    def _send_limited(self, sp: Setpoint, pos: Vec3, vel: Vec3) -> None:
        v = self.vehicle
        sp, check = limit_to_fence(sp, v.geofence, pos, vel, v.max_acceleration_m_s2,
                                   v.hold_gain_per_s)
        if check.limited != self._fence_limited:
            if check.limited:
                self._emit_event("fence", f"stopped at the geofence ({check.limited}) at "
                                          f"{pos[0]:.1f} N {pos[1]:.1f} E {-pos[2]:.1f} m up")
            else:
                self._emit_event("fence", "clear of the geofence")
            self._fence_limited = check.limited
        self.link.set_position_target(
            sp.type_mask, (0.0, 0.0, 0.0),
            sp.vector if sp.is_velocity else (0.0, 0.0, 0.0),
            (0.0, 0.0, 0.0) if sp.is_velocity else sp.vector)

    def hold(self, reason: str) -> None:
        """Stop at once and hold (BRAKE / Hold), for the rest of the run; zero velocity is
        streamed until the HEARTBEAT confirms the mode."""
        with self._lock:
            if self.state_ not in (Lifecycle.AIRBORNE, Lifecycle.ENGAGED):
                return
            self._go(Lifecycle.HOLDING, reason)
            self._begin_mode("hold")

    def land(self, reason: str) -> None:
        """Start landing where it is (LAND / AUTO.LAND); :meth:`finish` waits for it."""
        with self._lock:
            if self.state_ in (Lifecycle.CONNECTING, Lifecycle.READY):
                self._go(Lifecycle.DONE, reason)
                return
            if self.state_ not in (Lifecycle.ARMED, Lifecycle.AIRBORNE, Lifecycle.ENGAGED,
                                   Lifecycle.HOLDING):
                return
            self._go(Lifecycle.LANDING, reason)
            self._begin_mode("land")

    def kill(self, reason: str) -> None:
        """Disarm at once, in the air too (MAV_CMD_COMPONENT_ARM_DISARM, param2 21196)."""
        with self._lock:
            if self._link is None or self.state_ is Lifecycle.DONE:
                return
            assert self.dialect is not None
            self._stream = False
            self._pending = ("kill", 0, time.monotonic(), time.monotonic())
            self.link.command_long(CMD_ARM_DISARM, (0.0, self.dialect.force_disarm))
            self._go(Lifecycle.DONE, f"killed: {reason}")

    def _begin_mode(self, what: str) -> None:
        """Switch to the hold or land mode without blocking (under ``_lock``): send it
        now, stream zero velocity until a HEARTBEAT confirms it, resend meanwhile."""
        assert self.dialect is not None
        mode = self.dialect.hold if what == "hold" else self.dialect.land
        _m, armed, _n = self._heartbeat_mode()
        if not self._silent:
            pos, _v = self._position()
            self._hold_point = pos
            self._stream = True
        # telemetry lost: no more setpoints, but the mode is asked for once, blind
        self.link.command_long(CMD_DO_SET_MODE, self.dialect.set_mode_params(mode, armed))
        now = time.monotonic()
        self._pending = (what, mode, now, now)

    def finish(self) -> None:
        """The run is over: land (if not already) and wait until disarmed. Blocks. A
        vehicle someone else took over is left to them."""
        if self._hands_off and self.state_ is not Lifecycle.DONE:
            self._go(Lifecycle.DONE, f"left to the pilot ({self._hands_off})")
            return
        if self.state_ in (Lifecycle.AIRBORNE, Lifecycle.ENGAGED, Lifecycle.HOLDING,
                           Lifecycle.ARMED):
            self.land("run over")
        if self.state_ in (Lifecycle.CONNECTING, Lifecycle.READY):
            self._go(Lifecycle.DONE, "run over")
        if self.state_ is not Lifecycle.LANDING:
            return
        limit = self._w(self.vehicle.land_timeout_s, floor=5.0)
        on_ground_since: list[float] = []

        def down(vw: VehicleView) -> bool:
            if vw.heartbeat is not None and not vw.heartbeat.armed:
                return True
            if vw.landed_state == LANDED_ON_GROUND and not on_ground_since:
                on_ground_since.append(time.monotonic())
            return bool(self._silent)

        deadline = time.monotonic() + limit
        while not self.link.wait(down, min(1.0, max(0.0, deadline - time.monotonic()))):
            if on_ground_since and time.monotonic() - on_ground_since[0] > self._w(5.0, 2.0):
                self.link.command_long(CMD_ARM_DISARM, (0.0, 0.0))  # landed, not auto-disarmed
            if time.monotonic() > deadline:
                self._go(Lifecycle.DONE, f"landing not confirmed in {self.vehicle.land_timeout_s:g} "
                                         f"s; left in land mode")
                return
        self._go(Lifecycle.DONE, "landed, disarmed" if not self._silent else "telemetry lost")

    def close(self) -> None:
        """Leave the vehicle landing (or holding, ``exit_action``), then disconnect."""
        if self._link is None:
            return
        try:
            if self._hands_off and self.state_ is not Lifecycle.DONE:
                self._go(Lifecycle.DONE, f"left to the pilot ({self._hands_off})")
            if self.state_ in (Lifecycle.AIRBORNE, Lifecycle.ENGAGED, Lifecycle.ARMED) or (
                    self.state_ is Lifecycle.HOLDING and self.vehicle.exit_action == "land"):
                if self.vehicle.exit_action == "hold" and self.state_ is not Lifecycle.ARMED:
                    self.hold("bridge closing")
                else:
                    self.land("bridge closing")
            if self.state_ in (Lifecycle.HOLDING, Lifecycle.LANDING) and not self._silent:
                pending = self._pending
                if pending is not None and self.dialect is not None:
                    mode = pending[1]
                    assert self.dialect is not None
                    self.link.wait(lambda vw: vw.heartbeat is not None and self.dialect is not None
                                   and self.dialect.same_mode(vw.heartbeat.custom_mode, mode),
                                   self._w(3.0, floor=2.0))
            if self.state_ is not Lifecycle.DONE:
                left = self.state_.value
                self._go(Lifecycle.DONE, f"bridge closed; vehicle left {left}")
        finally:
            link, self._link = self._link, None
            link.close()

    # -- the I/O thread's tick ---------------------------------------------------------------

    def _tick(self) -> None:
        """Every link tick (I/O thread): silence watch, hold streaming, pending modes,
        the apply watchdog, mode-taken-away watch, texts, and VehicleState."""
        link = self._link
        if link is None or self.dialect is None:
            return
        now = time.monotonic()
        with link.cond:
            vw = link.view
            texts = list(vw.texts)
            vw.texts.clear()
            age = now - vw.local_wall if vw.local_wall else 0.0
            hb = vw.heartbeat
        for sev, text in texts:
            self._texts.append(text)
            self.port.emit(VehicleEvent(self.id, time.time_ns(), "statustext",
                                        f"[{sev}] {text}"[:200]))
        with self._lock:
            state = self.state_
            if (state in FLYING and not self._silent and vw.local_wall
                    and age > self._w(self.vehicle.telemetry_timeout_s)):
                self._telemetry_lost(age)
            if self._silent:
                self._stream = False
            if self._stream and vw.position_ned_m is not None:
                pos, vel = self._position()
                sp = self.map.hold_setpoint(pos, vel, self._hold_point)
                self.link.set_position_target(sp.type_mask, (0.0, 0.0, 0.0), sp.vector,
                                              (0.0, 0.0, 0.0))
            self._pending_tick(now, hb)
            if state is Lifecycle.ENGAGED and not self._silent:
                stalled = now - self._last_apply
                if stalled > self._w(max(5 * self.dt_s, 1.0)):
                    self._emit_event("failsafe", f"no controller output for {stalled:.2f} s")
                    self.hold(f"controller silent for {stalled:.2f} s")
                elif (hb is not None and vw.heartbeat_wall > self._engaged_at + 0.05
                      and not self.dialect.same_mode(hb.custom_mode, self.dialect.offboard)):
                    name = self.dialect.mode_name(hb.custom_mode)
                    self._emit_event("failsafe", f"vehicle left {self._mode_name(self.dialect.offboard)}"
                                                 f" for {name} (pilot or autopilot failsafe); "
                                                 f"no longer commanding")
                    self._hands_off = f"mode taken: {name}"
                    self._go(Lifecycle.HOLDING, self._hands_off)
        if now >= self._next_state_pub:
            self._next_state_pub = now + 1.0 / (self.vehicle.telemetry_hz * self.port.speed)
            self._publish_state(age)

    def _pending_tick(self, now: float, hb: object) -> None:
        """Resend an unconfirmed hold/land mode (or kill) once a vehicle second (under _lock)."""
        if self._pending is None or self._silent or self.dialect is None:
            return
        what, mode, first, last = self._pending
        with self.link.cond:
            beat = self.link.view.heartbeat
        if beat is None:
            return
        if what == "kill":
            if not beat.armed:
                self._pending = None
            elif now - last > self._w(1.0, 0.3):
                self.link.command_long(CMD_ARM_DISARM, (0.0, self.dialect.force_disarm))
                self._pending = (what, mode, first, now)
            return
        if self.dialect.same_mode(beat.custom_mode, mode) and self.link.view.heartbeat_wall > first:
            self._pending = None
            self._stream = False
            return
        if now - last > self._w(1.0, 0.3):
            self.link.command_long(CMD_DO_SET_MODE, self.dialect.set_mode_params(mode, beat.armed))
            self._pending = (what, mode, first, now)
        if now - first > self._w(10.0, 3.0):
            self._warn_once(f"mode-{mode}", f"vehicle has not switched to {self._mode_name(mode)} "
                                            f"for {now - first:.1f} s; streaming zero velocity")

    def _telemetry_lost(self, age: float) -> None:
        with self._lock:
            if self._silent:
                return
            self._silent = True
            self._stream = False
        self._emit_event("failsafe", f"vehicle telemetry silent for {age:.2f} s; stopped commanding")

    def _publish_state(self, age: float) -> None:
        link = self._link
        if link is None or self.dialect is None:
            return
        with link.cond:
            vw = link.view
            if vw.position_ned_m is None or vw.heartbeat is None:
                return
            p = vw.position_ned_m
            pos = (p[0] + self._offset[0], p[1] + self._offset[1], p[2])
            total = vw.received + vw.lost
            rec = VehicleState(
                self.id, time.time_ns(), vw.sysid, self.dialect.name, self.uid,
                self.state_.value, self.dialect.mode_name(vw.heartbeat.custom_mode)[:32],
                vw.heartbeat.armed, pos, vw.velocity_ned_m_s, vw.attitude_rad, vw.battery_v,
                vw.battery_pct, vw.received / total if total else 1.0, max(0.0, age))
        self.port.emit(rec)

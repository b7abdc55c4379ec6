"""The MAVLink plant backend: the follower's controller flies an ArduPilot or PX4 multirotor.

``open_mavlink_plant(uri, spec, dt_s, port)`` is what :func:`agent.plant.open_plant`
calls for ``mavlink+tcp://``, ``mavlink+udp://`` and ``mavlink+serial://`` (URI syntax in
:mod:`bridge._mavlink_uri`). The plant's :class:`~agent.vehicle.Lifecycle` is a state machine,
each transition published (``corral/<swarm>/lifecycle/<id>``) and so recorded::

    CONNECTING  entering: our HEARTBEAT at 1 Hz, the vehicle's heard, autopilot identified
                (HEARTBEAT.autopilot 3 ArduPilot, 12 PX4), AUTOPILOT_VERSION uid asked,
                telemetry requested with MAV_CMD_SET_MESSAGE_INTERVAL (ACKs checked)
    READY       telemetry flowing, position known in the swarm frame
    ARMED       prepare(): no other follower claims this vehicle (sysid); ArduPilot:
                GUIDED (confirmed from HEARTBEAT.custom_mode), arm; PX4: setpoints
                streamed first, then OFFBOARD, then arm; the mode re-asserted before each
    AIRBORNE    ArduPilot: MAV_CMD_NAV_TAKEOFF; PX4: velocity setpoints up; at altitude
    ENGAGED     engage(): the controller's u goes out every period as a setpoint
    HOLDING     hold(): BRAKE / Hold (AUTO.LOITER), zero velocity streamed until confirmed;
                resume() (an operator's) back to ENGAGED once GUIDED / OFFBOARD is confirmed;
                or let go: the vehicle left the mode it was put in (a pilot, a failsafe)
    LANDING     land(): LAND / AUTO.LAND, confirmed from HEARTBEAT
    DONE        disarmed on the ground, refused, killed, closed, or let go: the vehicle
                disarmed on its own (the bridge never re-arms it)

Every mode change is confirmed from a HEARTBEAT that follows the COMMAND_ACK, not from
the ACK alone. Commands are saturated per axis and kept inside the companion-side
geofence (a follower about to leave it is stopped at it, and a ``fence`` event is
published). A controller output that is NaN or beyond ``reject_factor`` x its limit holds
the vehicle and is never sent; vehicle telemetry silent for ``telemetry_timeout_s`` stops
all commanding and raises :class:`~agent.errors.PlantError` from :meth:`state`; an
``apply`` that stops coming (the loop stalled) holds the vehicle. Leaving the context,
normally or by exception, leaves the vehicle landing (or holding: ``exit_action``).

Threads: the follower's loop calls the public methods; the link's I/O thread runs the
watch (:mod:`bridge._mavlink_watch`: streams hold setpoints where the vehicle needs a
stream, resends unconfirmed mode changes, watches for silence, publishes
:class:`~agent.wire.VehicleState`). They share ``self._lock``.

The modules under it, one concept each: :mod:`bridge._mavlink_uri` (URI syntax),
:mod:`bridge._mavlink_transports` (TCP, UDP, serial), :mod:`bridge._mavlink_link` (the
codec and the I/O thread), :mod:`bridge._mavlink_autopilot` (ArduPilot and PX4: modes and
procedures), :mod:`bridge._mavlink_control` (setpoints, geofence),
:mod:`bridge._mavlink_lifecycle` (the plant's state and lifecycle) and
:mod:`bridge._mavlink_watch` (non-blocking stops, the I/O thread's watch).
"""

from __future__ import annotations

import logging
import time
from types import TracebackType
from typing import Final, Self

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.errors import PlantError
from agent.plant import PlantPort, VehiclePlant
from agent.scenario import FollowerSpec
from agent.vehicle import Lifecycle
from bridge._mavlink_autopilot import DIALECTS, MULTIROTOR_TYPES, Autopilot
from bridge._mavlink_control import VELOCITY_MASK, Setpoint, Vec3, flat_ne, limit_to_fence
from bridge._mavlink_lifecycle import LifecycleError
from bridge._mavlink_link import MavLink, VehicleView
from bridge._mavlink_uri import parse_uri
from bridge._mavlink_watch import PlantWatch

__all__ = ["LifecycleError", "MavlinkPlant", "open_mavlink_plant"]

_log = logging.getLogger("corral.mavlink")
Arr = NDArray[np.float64]

CLAIM_WAIT_S = 0.5  # wall seconds (at least) to hear other followers' vehicles before arming
_ON_GROUND: Final[int] = mavlink.MAV_LANDED_STATE_ON_GROUND


def open_mavlink_plant(uri: str, spec: FollowerSpec, dt_s: float,
                       port: PlantPort | None = None) -> MavlinkPlant:
    """The plant for ``uri``, not yet connected (entering connects). Bad URIs and
    scenarios without a ``[vehicle]`` table raise PlantError before anything is sent."""
    return MavlinkPlant(parse_uri(uri), spec, dt_s, port or PlantPort(agent_id=spec.id))


class MavlinkPlant(PlantWatch, VehiclePlant):
    """One follower's vehicle over MAVLink (see the module docstring): a
    :class:`~agent.plant.VehiclePlant`."""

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
        dialect = DIALECTS.get(hb.autopilot)
        if dialect is None:
            raise PlantError(f"{self.id}: HEARTBEAT.autopilot {hb.autopilot} is neither ArduPilot "
                             f"({mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA}) nor PX4 "
                             f"({mavlink.MAV_AUTOPILOT_PX4}); not flying it")
        ap = Autopilot(link, dialect, self.id, self.port.speed,
                       lambda text: self._emit_event("warning", text))
        self.dialect, self.autopilot = dialect, ap
        if hb.type not in MULTIROTOR_TYPES:
            raise PlantError(f"{self.id}: MAV_TYPE {hb.type} is not a multirotor; not flying it")
        _log.info("%s: %s sysid %d on %s", self.id, dialect.name, link.view.sysid, where)
        self.uid = ap.identify()
        ap.start_telemetry(self.dt_s, v, deadline)
        with link.cond:
            if v.frame == "gps":
                assert v.origin is not None and link.view.global_deg and link.view.global_local
                n, e = flat_ne(*link.view.global_deg, v.origin)
                ln, le = link.view.global_local
                self._offset = (n - ln, e - le)
            else:
                self._offset = self.spec.origin_ned_m
        ap.check_failsafe_params()
        self._go(Lifecycle.READY, f"{dialect.name} sysid {link.view.sysid}, "
                                  f"offset {self._offset[0]:.1f} N {self._offset[1]:.1f} E")

    # -- prepare: READY -> ARMED -> AIRBORNE ---------------------------------------------

    def prepare(self) -> None:
        """Claim the vehicle, arm and take off to ``altitude_m``. Blocks."""
        self._require(Lifecycle.READY)
        ap = self.autopilot
        assert ap is not None
        try:
            self._claim()
            ap.check_clock()
            self._check_inside_fence()
        except PlantError as exc:
            self._go(Lifecycle.DONE, str(exc))
            raise
        v = self.vehicle
        pos, _vel = self._position()
        with self._lock:
            self._hold_point = pos
            self._stream = ap.dialect.stream_first
        if ap.dialect.stream_first:  # PX4: >= 2 Hz of setpoints before OFFBOARD can arm
            time.sleep(self._w(1.0, floor=0.3))
        ap.arm(v.arm_timeout_s)
        with self._lock:
            now = time.monotonic()
            self._armed_since = now  # from here on, a vehicle that disarms or leaves the
            self._expected = (ap.dialect.offboard, now)  # offboard mode does so on its own
            self._go(Lifecycle.ARMED)
        try:
            pos, _vel = self._position()
            with self._lock:  # PX4 climbs on the setpoints streamed towards it
                self._hold_point = (pos[0], pos[1], -self.altitude_m)
            ap.take_off(self.altitude_m, v.takeoff_timeout_s, lambda: self._hands_off)
        except PlantError as exc:
            if not self._hands_off:  # a vehicle someone else took is left to them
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
            # One vehicle has one sysid: the same sysid is the refusal. A uid alone is not:
            # SITL builds share theirs (ArduPilot's is the machine's id, PX4's a constant), so
            # a swarm of simulated vehicles has one uid; it only says more about a clash.
            if peer.sysid == sysid:
                same = " (the same autopilot uid: both followers point at one vehicle)" \
                    if self.uid and peer.uid == self.uid else ""
                raise PlantError(f"{self.id}: sysid {sysid} is also {fid}'s vehicle{same}; "
                                 f"give each vehicle its own system id; refusing to arm")

    def _check_inside_fence(self) -> None:
        pos, vel = self._position()
        _sp, check = limit_to_fence(Setpoint(VELOCITY_MASK, (0.0, 0.0, 0.0)), self.vehicle.geofence,
                                    pos, vel, self.vehicle.max_acceleration_m_s2, 1.0,
                                    vertical=False)
        if check.outside:
            raise PlantError(f"{self.id}: at {pos[0]:.1f} N {pos[1]:.1f} E, outside the geofence; "
                             f"refusing to arm")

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
            if vw.landed_state == _ON_GROUND and not on_ground_since:
                on_ground_since.append(time.monotonic())
            return bool(self._silent)

        deadline = time.monotonic() + limit
        while not self.link.wait(down, min(1.0, max(0.0, deadline - time.monotonic()))):
            if on_ground_since and time.monotonic() - on_ground_since[0] > self._w(5.0, 2.0):
                assert self.autopilot is not None
                self.autopilot.send_disarm(force=False)  # landed, not auto-disarmed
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

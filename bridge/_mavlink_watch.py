"""Stopping a MAVLink vehicle without blocking, and the I/O thread's watch over it.

:meth:`PlantWatch.hold`, :meth:`~PlantWatch.land` and :meth:`~PlantWatch.kill` are what a
failsafe, an operator's command or leaving the run calls, from any thread and without
waiting: they send the mode (or the disarm) once and leave the rest to the watch.

The watch is :meth:`PlantWatch._tick`, run by the link's I/O thread every link tick
(:class:`~bridge._mavlink_link.MavLink`'s ``on_tick``; it must not block). It

* streams hold setpoints (zero velocity towards the hold point) while the vehicle needs a
  stream: PX4 before and in OFFBOARD, and any vehicle until it confirms a hold or land mode;
* resends an unconfirmed hold or land mode, and a kill, once a vehicle second, until a
  HEARTBEAT confirms it;
* stops all commanding when telemetry is silent for ``telemetry_timeout_s``;
* holds the vehicle when ``apply`` stops coming (the follower's loop stalled);
* lets go when the vehicle leaves the offboard mode (a pilot or the autopilot's own
  failsafe took it): the bridge commands nothing more;
* forwards the vehicle's STATUSTEXTs as events and publishes
  :class:`~agent.wire.VehicleState` at ``telemetry_hz``.

It shares the plant's state with the follower's loop under ``_lock``.
"""

from __future__ import annotations

import time

from agent.vehicle import FLYING, Lifecycle
from agent.wire import VehicleEvent, VehicleState
from bridge._mavlink_lifecycle import PlantBase

__all__ = ["PlantWatch"]


class PlantWatch(PlantBase):
    """The plant's non-blocking stops and its I/O thread's watch (see the module docstring)."""

    # -- stopping, from any thread ---------------------------------------------------------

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
            assert self.autopilot is not None
            self._stream = False
            self._pending = ("kill", 0, time.monotonic(), time.monotonic())
            self.autopilot.send_disarm(force=True)
            self._go(Lifecycle.DONE, f"killed: {reason}")

    def _begin_mode(self, what: str) -> None:
        """Switch to the hold or land mode without blocking (under ``_lock``): send it
        now, stream zero velocity until a HEARTBEAT confirms it, resend meanwhile."""
        ap = self.autopilot
        assert ap is not None
        mode = ap.dialect.hold if what == "hold" else ap.dialect.land
        _m, armed, _n = ap.heartbeat_mode()
        if not self._silent:
            pos, _v = self._position()
            self._hold_point = pos
            self._stream = True
        # telemetry lost: no more setpoints, but the mode is asked for once, blind
        ap.send_mode(mode, armed)
        now = time.monotonic()
        self._pending = (what, mode, now, now)

    # -- the I/O thread's watch ----------------------------------------------------------

    def _tick(self) -> None:
        """Every link tick (I/O thread): silence watch, hold streaming, pending modes,
        the apply watchdog, mode-taken-away watch, texts, and VehicleState."""
        link, ap = self._link, self.autopilot
        if link is None or ap is None:
            return
        now = time.monotonic()
        with link.cond:
            vw = link.view
            texts = list(vw.texts)
            vw.texts.clear()
            age = now - vw.local_wall if vw.local_wall else 0.0
            hb = vw.heartbeat
        for sev, text in texts:
            ap.texts.append(text)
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
                      and not ap.dialect.same_mode(hb.custom_mode, ap.dialect.offboard)):
                    name = ap.dialect.mode_name(hb.custom_mode)
                    self._emit_event("failsafe", f"vehicle left {ap.dialect.mode_name(ap.dialect.offboard)}"
                                                 f" for {name} (pilot or autopilot failsafe); "
                                                 f"no longer commanding")
                    self._hands_off = f"mode taken: {name}"
                    self._go(Lifecycle.HOLDING, self._hands_off)
        if now >= self._next_state_pub:
            self._next_state_pub = now + 1.0 / (self.vehicle.telemetry_hz * self.port.speed)
            self._publish_state(age)

    def _pending_tick(self, now: float, hb: object) -> None:
        """Resend an unconfirmed hold/land mode (or kill) once a vehicle second (under _lock)."""
        ap = self.autopilot
        if self._pending is None or self._silent or ap is None:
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
                ap.send_disarm(force=True)
                self._pending = (what, mode, first, now)
            return
        if ap.dialect.same_mode(beat.custom_mode, mode) and self.link.view.heartbeat_wall > first:
            self._pending = None
            self._stream = False
            return
        if now - last > self._w(1.0, 0.3):
            ap.send_mode(mode, beat.armed)
            self._pending = (what, mode, first, now)
        if now - first > self._w(10.0, 3.0):
            self._warn_once(f"mode-{mode}", f"vehicle has not switched to {ap.dialect.mode_name(mode)} "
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


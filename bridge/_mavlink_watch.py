"""Stopping a MAVLink vehicle without blocking, and the I/O thread's watch over it.

:meth:`PlantWatch.hold`, :meth:`~PlantWatch.land` and :meth:`~PlantWatch.kill` are what a
failsafe, an operator's command or leaving the run calls, from any thread and without
waiting: they send the mode (or the disarm) once and leave the rest to the watch.
:meth:`~PlantWatch.resume` takes a held vehicle back to the offboard mode (an operator's
command), refused unless it is still in the hold mode the bridge put it in, armed and
airborne; the follower is engaged again once a HEARTBEAT confirms the mode.

The watch is :meth:`PlantWatch._tick`, run by the link's I/O thread every link tick
(:class:`~bridge._mavlink_link.MavLink`'s ``on_tick``; it must not block). It

* streams hold setpoints (zero velocity towards the hold point) while the vehicle needs a
  stream: PX4 before and in OFFBOARD, and any vehicle until it confirms a hold or land mode;
* resends an unconfirmed hold, land or resumed offboard mode, and a kill, once a vehicle
  second, until a HEARTBEAT confirms it (a resume not confirmed in 5 vehicle seconds is
  given up: the vehicle holds);
* stops all commanding when telemetry is silent for ``telemetry_timeout_s``;
* holds the vehicle when ``apply`` stops coming (the follower's loop stalled);
* lets go when the vehicle leaves the mode the bridge put it in (a pilot, or the
  autopilot's own failsafe: PX4's offboard loss, ArduPilot's) or disarms on its own, from
  arming on: the bridge commands nothing more, ever, and says so (a ``failsafe`` event). A
  vehicle that the failsafe landed and disarmed and that then reports OFFBOARD again (as
  PX4 does) stays let go: the bridge never re-arms or re-enters a mode by itself;
* forwards the vehicle's STATUSTEXTs as events and publishes
  :class:`~agent.wire.VehicleState` at ``telemetry_hz``.

It shares the plant's state with the follower's loop under ``_lock``.
"""

from __future__ import annotations

import time
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.vehicle import FLYING, Lifecycle
from agent.wire import VehicleEvent, VehicleState
from bridge._mavlink_lifecycle import PlantBase
from bridge._mavlink_link import Heartbeat

__all__ = ["PlantWatch"]

_ON_GROUND: Final[int] = mavlink.MAV_LANDED_STATE_ON_GROUND
AIRBORNE_M = 0.5  # a resume needs the vehicle at least this high (and not landed)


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
        """Start landing where it is (LAND / AUTO.LAND); :meth:`finish` waits for it. A
        vehicle someone else took is left to them."""
        with self._lock:
            if self._hands_off:
                self._warn_once("land-hands-off", f"not landing ({reason}): the vehicle is "
                                                  f"left to the pilot ({self._hands_off})")
                return
            if self.state_ in (Lifecycle.CONNECTING, Lifecycle.READY):
                self._go(Lifecycle.DONE, reason)
                return
            if self.state_ not in (Lifecycle.ARMED, Lifecycle.AIRBORNE, Lifecycle.ENGAGED,
                                   Lifecycle.HOLDING):
                return
            self._go(Lifecycle.LANDING, reason)
            self._begin_mode("land")

    def resume(self, reason: str) -> str | None:
        """Take a held vehicle back to the offboard mode, without blocking: None once under
        way (ENGAGED when a HEARTBEAT confirms it), else why it was refused."""
        with self._lock:
            refused = self._resume_refusal()
            if refused is not None:
                self._emit_event("warning", f"resume refused: {refused}")
                return refused
            ap = self.autopilot
            assert ap is not None
            pos, _v = self._position()
            self._hold_point = pos
            self._stream = True  # PX4 takes OFFBOARD only on a setpoint stream already there
            self._expected = None
            now = time.monotonic()
            if not ap.dialect.stream_first:
                ap.send_mode(ap.dialect.offboard, True)
            # (PX4: the first request goes out a vehicle second into the stream)
            self._pending = ("resume", ap.dialect.offboard, now, now)
            self._resume_reason = reason
            return None

    def _resume_refusal(self) -> str | None:
        """Why a resume is refused now (under ``_lock``), or None."""
        if self.state_ is not Lifecycle.HOLDING:
            return f"not holding (lifecycle {self.state_.value})"
        if self._hands_off:
            return f"the vehicle is left to the pilot ({self._hands_off})"
        if self._silent:
            return "vehicle telemetry lost"
        ap = self.autopilot
        assert ap is not None and self._link is not None
        with self._link.cond:
            vw = self._link.view
            hb, landed, pos = vw.heartbeat, vw.landed_state, vw.position_ned_m
        expected = self._expected
        if self._pending is not None or expected is None:
            return "the hold is not confirmed yet"
        if hb is None or not ap.dialect.same_mode(hb.custom_mode, expected[0]):
            now_in = ap.dialect.mode_name(hb.custom_mode) if hb is not None else "unknown"
            return (f"the vehicle is in {now_in}, not the {ap.dialect.mode_name(expected[0])} "
                    f"the bridge commanded")
        if not hb.armed:
            return "the vehicle is disarmed"
        on_ground = landed == _ON_GROUND or (pos is not None and -pos[2] < AIRBORNE_M)
        if on_ground:
            return "the vehicle is not airborne"
        return None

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
        self._expected = None  # changing it: the watch waits for the confirmation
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
            if hb is not None and not self._silent and not self._hands_off:
                self._watch_taken(hb, vw.heartbeat_wall)
        if now >= self._next_state_pub:
            self._next_state_pub = now + 1.0 / (self.vehicle.telemetry_hz * self.port.speed)
            self._publish_state(age)

    def _watch_taken(self, hb: Heartbeat, beat_wall: float) -> None:
        """Let go of a vehicle that disarmed, or left the mode the bridge had it in, on its
        own (under ``_lock``; see the module docstring)."""
        ap = self.autopilot
        assert ap is not None
        state = self.state_
        if state not in (Lifecycle.ARMED, Lifecycle.AIRBORNE, Lifecycle.ENGAGED,
                         Lifecycle.HOLDING, Lifecycle.LANDING):
            return
        name = ap.dialect.mode_name(hb.custom_mode)
        if state is Lifecycle.LANDING and not hb.armed:
            return  # landed: what it reports now (PX4: Hold) is finish()'s to read
        if (not hb.armed and self._armed_since is not None
                and beat_wall > self._armed_since + 0.05):
            self._let_go(f"disarmed by the vehicle, in {name}", Lifecycle.DONE)
            return
        expected = self._expected
        if expected is None or beat_wall <= expected[1] + 0.05 \
                or ap.dialect.same_mode(hb.custom_mode, expected[0]):
            return
        was = ap.dialect.mode_name(expected[0])
        self._emit_event("failsafe", f"vehicle left {was} for {name} (pilot or autopilot "
                                     f"failsafe); no longer commanding")
        to = Lifecycle.HOLDING if state in (Lifecycle.AIRBORNE, Lifecycle.ENGAGED,
                                            Lifecycle.HOLDING) else Lifecycle.DONE
        self._let_go(f"mode taken: {name}", to)

    def _let_go(self, why: str, to: Lifecycle) -> None:
        """From now on the bridge commands nothing (under ``_lock``)."""
        self._hands_off = why
        self._stream = False
        self._pending = None
        self._expected = None
        if why.startswith("disarmed"):
            self._emit_event("failsafe", f"vehicle {why}; no longer commanding")
        if to is Lifecycle.DONE:
            self._go(to, f"left to the pilot ({why})")
        else:
            self._go(to, why)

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
            self._expected = (mode, now)
            if what == "resume":
                self._last_apply = self._engaged_at = now
                self._go(Lifecycle.ENGAGED, self._resume_reason, by="resume")
            return
        if what == "resume" and now - first > self._w(5.0, 2.0):
            self._pending = None
            self._stream = False
            hold = ap.dialect.hold
            self._expected = (hold, now) if ap.dialect.same_mode(beat.custom_mode, hold) else None
            self._emit_event("warning", f"resume not confirmed in {now - first:.1f} s; "
                                        f"still holding")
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


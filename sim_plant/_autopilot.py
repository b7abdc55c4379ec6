"""The simulated flight controller: boot, modes, arming, failsafes, land detection, and
what it says (STATUSTEXT) and reports (HEARTBEAT ``base_mode`` / ``system_status``).

It sits between MAVLink and :class:`~sim_plant.multirotor.Multirotor`: each
:meth:`Autopilot.tick` runs the boot schedule and the failsafes, turns the current mode
and targets into a command for the model (:class:`~sim_plant._guidance.Guidance`, the layer
below), steps it, and watches for touchdown. Everything is in simulated time.

Behaviour follows ArduCopter 4.7 SITL or PX4 SITL with the SIH quad, by
:class:`Personality`, as measured (``../shared/autopilot-reference/``); docs/vehicle-sim.md
tabulates what is modelled and what is not. In particular:

* ArduCopter: a mode set while booting is accepted and reverted at "ArduPilot Ready";
  arming is refused with the phase's texts until the EKF has a position; LAND keeps the
  GUIDED flag in ``base_mode`` and disarms 2 s after touchdown.
* PX4: when offboard setpoints stop for COM_OF_LOSS_T it fails safe by COM_OBL_RC_ACT;
  without RC (always, here) the Position/Altitude/Manual choices descend in place at
  0.65 m/s while reporting that mode and CRITICAL, land, disarm COM_DISARM_LAND after the
  land detector, and then report OFFBOARD (the mode asked for) while disarmed. AUTO.LAND
  disarms the same way and then reports AUTO.LOITER.

Threading: owned by the simulator's loop thread; nothing here locks.

One concept, the flight controller's state machine, though over 400 lines: modes, arming,
failsafes and land detection read and change the same state each tick, so they stay
together; the guidance below it (:mod:`sim_plant._guidance`), the boot schedule
(:mod:`sim_plant._boot`) and the autopilots' tables (:mod:`sim_plant._personality`) are apart.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from enum import Enum
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._boot import Boot, Phase
from sim_plant._guidance import Guidance, PositionTarget, Sub
from sim_plant._params import ParamTable
from sim_plant._personality import (
    PX4_AUTO_LOITER,
    PX4_AUTO_TAKEOFF,
    Behaviour,
    ModeSpec,
    Personality,
)
from sim_plant.mavlink_vocabulary import copter_mode, px4_mode
from sim_plant.multirotor import Multirotor, MultirotorState, Vec3

__all__ = ["Autopilot", "PositionTarget", "SetpointOutcome"]

ACCEPTED: Final[int] = mavlink.MAV_RESULT_ACCEPTED
DENIED: Final[int] = mavlink.MAV_RESULT_DENIED
UNSUPPORTED: Final[int] = mavlink.MAV_RESULT_UNSUPPORTED
FAILED: Final[int] = mavlink.MAV_RESULT_FAILED
SEV_CRITICAL: Final[int] = mavlink.MAV_SEVERITY_CRITICAL
SEV_WARNING: Final[int] = mavlink.MAV_SEVERITY_WARNING
SEV_INFO: Final[int] = mavlink.MAV_SEVERITY_INFO
_ON_GROUND: Final[int] = mavlink.MAV_LANDED_STATE_ON_GROUND
_IN_AIR: Final[int] = mavlink.MAV_LANDED_STATE_IN_AIR
_TAKING_OFF: Final[int] = mavlink.MAV_LANDED_STATE_TAKEOFF
_LANDING: Final[int] = mavlink.MAV_LANDED_STATE_LANDING
_CUSTOM: Final[int] = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
_STAB: Final[int] = mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
_GUIDED_F: Final[int] = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
_AUTO_F: Final[int] = mavlink.MAV_MODE_FLAG_AUTO_ENABLED
_MANUAL_F: Final[int] = mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
_ARMED_F: Final[int] = mavlink.MAV_MODE_FLAG_SAFETY_ARMED
_BOOT: Final[int] = mavlink.MAV_STATE_BOOT
_UNINIT: Final[int] = mavlink.MAV_STATE_UNINIT
_STANDBY: Final[int] = mavlink.MAV_STATE_STANDBY
_ACTIVE: Final[int] = mavlink.MAV_STATE_ACTIVE
_CRITICAL: Final[int] = mavlink.MAV_STATE_CRITICAL
#: PX4 COM_OBL_RC_ACT -> the mode it falls back to (6 terminate and 7 disarm: none)
_OBL_MODES: Final = {0: "POSCTL", 1: "ALTCTL", 2: "MANUAL", 3: "AUTO.RTL", 4: "AUTO.LAND",
                     5: "AUTO.LOITER"}
_ZERO: Vec3 = (0.0, 0.0, 0.0)


class SetpointOutcome(Enum):
    APPLIED = "applied"
    STORED = "stored"  # PX4: refreshes the offboard stream but OFFBOARD is not active
    IGNORED = "ignored"  # outside GUIDED: silently ignored, as ArduCopter does
    BRAKED = "braked"  # a mask or frame ArduCopter does not support: the vehicle stops
    REJECTED = "rejected"  # unusable (force bit): dropped without effect


class Autopilot(Guidance):
    """Flight-mode logic over a :class:`Multirotor`; call :meth:`tick` at a fixed rate.

    ``send_text(severity, text)`` is called (on the owner's thread) for STATUSTEXT.
    Command methods return a MAV_RESULT value. :attr:`events` collects what the vehicle
    announces unasked ("home": the home position was set; "armed"; "disarmed"), drained
    by its owner.
    """

    def __init__(
        self,
        personality: Personality,
        params: ParamTable,
        model: Multirotor,
        boot: Boot,
        home_alt_amsl_m: float,
        send_text: Callable[[int, str], None],
    ) -> None:
        super().__init__(personality, params, model)
        self.boot = boot
        self._home_alt_amsl_m = home_alt_amsl_m
        self._send_text = send_text
        self.events: list[str] = []
        self.failsafe = False
        self._intent: ModeSpec | None = None  # PX4: the mode to return to after a failsafe
        self._set_while_booting = False
        self._booted = False
        self._home = False
        self._ground_s = 0.0
        self._landed_s = 0.0
        self._flight_s = 0.0  # airborne since the last arming
        self.total_flight_s = 0.0
        self._fence_breached = False
        self._offboard: PositionTarget | None = None
        self._offboard_ever = False
        self._offboard_last_s = -math.inf
        self._next_check_s = 0.0
        model.set_motors(False)

    # -- queries ---------------------------------------------------------------------

    @property
    def ekf_ready(self) -> bool:
        """The EKF has a position estimate (positions are sent, arming is possible): not
        before the autopilot has booted, however short ``--ekf-delay``."""
        return self.boot.position(self.time_s) and self.boot.booted(self.time_s)

    @property
    def booted(self) -> bool:
        return self.boot.booted(self.time_s)

    @property
    def state(self) -> MultirotorState:
        return self._model.state

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: on ground, in air, taking off, landing."""
        beh = self.mode.behaviour
        if self.landed or not self.armed:
            return _ON_GROUND
        if beh is Behaviour.LAND or (beh is Behaviour.RTL and self._rtl_phase >= 2) \
                or self._descend_from is not None:
            return _LANDING
        taking_off = self._sub is Sub.TAKEOFF or self.mode.behaviour is Behaviour.TAKEOFF
        return _TAKING_OFF if taking_off else _IN_AIR

    @property
    def base_mode(self) -> int:
        """HEARTBEAT.base_mode as the real autopilot sets it. ArduCopter: 89 (manual input,
        stabilize, guided, custom) in every mode measured, +128 armed. PX4: from its control
        flags: manual modes 81, AUTO 29, OFFBOARD 17 once it has had a setpoint (1 before)."""
        armed = _ARMED_F if self.armed else 0
        if not self._pers.is_px4:
            return _MANUAL_F | _STAB | _GUIDED_F | _CUSTOM | armed
        beh, name = self.mode.behaviour, self.mode.name
        if beh is Behaviour.OFFBOARD:
            flags = _STAB if self._offboard_ever else 0
        elif name == "ACRO":
            flags = _MANUAL_F
        elif beh is Behaviour.MANUAL or name == "POSCTL":
            flags = _MANUAL_F | _STAB
        else:
            flags = _AUTO_F | _GUIDED_F | _STAB
        return _CUSTOM | flags | armed

    @property
    def system_status(self) -> int:
        """HEARTBEAT.system_status. ArduCopter: BOOT while booting, ACTIVE flying, else
        STANDBY. PX4: ACTIVE armed (CRITICAL in a failsafe), STANDBY when its pre-flight
        checks pass, UNINIT when not (booting, OFFBOARD without setpoints)."""
        if not self._pers.is_px4:
            if not self.booted:
                return _BOOT
            return _ACTIVE if self.armed and not self.landed else _STANDBY
        if self.armed:
            return _CRITICAL if self.failsafe else _ACTIVE
        return _STANDBY if not self._arm_refusal() else _UNINIT

    def params_changed(self) -> None:
        self._limits = self._pers.limits(self._params)

    # -- commands --------------------------------------------------------------------

    def set_mode(self, custom_mode: int) -> int:
        spec = self._pers.mode(custom_mode)
        if spec is None:
            self._text(SEV_WARNING, f"Unknown mode {custom_mode}")
            return FAILED
        if self.failsafe and spec is not self.mode:
            self._end_failsafe()  # the pilot (or the companion) takes over
        if spec is self.mode:
            return ACCEPTED
        if self.armed and not spec.selectable_armed:
            self._text(SEV_WARNING, f"Mode change to {spec.name} failed: no mission")
            return FAILED
        if not self.booted:
            self._set_while_booting = True
        self._enter(spec)
        return ACCEPTED

    def arm(self, force: bool) -> int:
        if self.armed:
            return ACCEPTED
        if not force:
            reasons = self._arm_refusal()
            if reasons:
                for reason in reasons:
                    self._text(SEV_CRITICAL, reason)
                return self._pers.arm_denied_result
        self.armed = True
        self.landed = self._model.state.on_ground
        self._landed_s = 0.0
        self._armed_s = self.time_s
        self._flight_s = 0.0
        self._integral = [0.0, 0.0, 0.0]
        self._climb_from_s = None
        self._model.set_motors(True)
        self._model.command_velocity(_ZERO)
        self._enter(self.mode, force=True)
        texts = self._pers.texts
        self._text(SEV_INFO, texts.armed)
        if texts.armed_after:
            self._text(SEV_INFO, texts.armed_after.format(log=self.boot.log_name))
        self.events.append("armed")
        return ACCEPTED

    def disarm(self, force: bool) -> int:
        if not self.armed:
            return ACCEPTED
        if not (self.landed or force):
            self._text(SEV_CRITICAL, "Disarm refused: not landed")
            return self._pers.arm_denied_result
        self._disarm(self._pers.texts.disarmed)
        return ACCEPTED

    def takeoff(self, param7: float) -> int:
        if not math.isfinite(param7):
            if not self._pers.is_px4:
                return DENIED
            param7 = math.nan
        if self._pers.is_px4:
            # PX4: param7 is AMSL; NaN or below home means MIS_TAKEOFF_ALT above home.
            rel = param7 - self._home_alt_amsl_m if math.isfinite(param7) else math.nan
            self._takeoff_alt_m = rel if rel > 0.5 else self._limits.takeoff_alt_default_m
            if not self.landed:
                return DENIED
            spec = self._pers.mode(PX4_AUTO_TAKEOFF)
            assert spec is not None
            self._enter(spec, force=True)
            return ACCEPTED
        if self.mode.behaviour is not Behaviour.GUIDED or not self.armed or not self.landed:
            return FAILED
        if param7 <= 0.0:
            return FAILED
        self._start_takeoff(param7)
        return ACCEPTED

    def land(self) -> int:
        return self.set_mode(self._pers.mode_by_behaviour(Behaviour.LAND).custom_mode)

    def return_to_launch(self) -> int:
        return self.set_mode(self._pers.mode_by_behaviour(Behaviour.RTL).custom_mode)

    def position_target(self, target: PositionTarget, supported: bool) -> SetpointOutcome:
        """Apply a decoded SET_POSITION_TARGET_LOCAL_NED; ``supported`` = mask and frame ok."""
        if self._pers.is_px4:
            if not supported:
                return SetpointOutcome.REJECTED
            self._offboard_last_s = self.time_s
            self._offboard = target
            self._offboard_ever = True
            if self.mode.behaviour is not Behaviour.OFFBOARD or self.failsafe:
                return SetpointOutcome.STORED
            self._apply_target(target)
            return SetpointOutcome.APPLIED
        if self.mode.behaviour is not Behaviour.GUIDED:
            return SetpointOutcome.IGNORED
        if not supported:
            self._brake()
            return SetpointOutcome.BRAKED
        self._apply_target(target)
        return SetpointOutcome.APPLIED

    # -- the loop --------------------------------------------------------------------

    def tick(self, dt_s: float) -> None:
        """Run boot, failsafes and guidance for one step of ``dt_s`` simulated seconds."""
        self.time_s += dt_s
        self._boot_tick()
        if self.armed:
            self._failsafes()
        climbing = False
        if self.armed:
            climbing = self._guide(dt_s)
            if self.landed and not climbing:
                self._model.command_velocity(_ZERO)
            elif self.landed:
                self.landed = False
                self._landed_s = 0.0
                if self._pers.texts.takeoff:
                    self._text(SEV_INFO, self._pers.texts.takeoff)
        falling = self._model.state.velocity_ned_m_s[2]
        self._model.step(dt_s)
        if self.armed:
            if not self.landed:
                self._flight_s += dt_s
                self.total_flight_s += dt_s
            self._detect_landing(dt_s, climbing, falling)

    # -- internals -------------------------------------------------------------------

    def _text(self, severity: int, text: str) -> None:
        for sev, said in self.boot.say(self.time_s, severity, text):
            self._send_text(sev, said)

    def _boot_tick(self) -> None:
        t = self.time_s
        for sev, text in self.boot.due(t):
            self._send_text(sev, text)
        if not self._booted and self.booted:
            self._booted = True
            if self._set_while_booting and self.boot.profile.revert_mode_at_ready \
                    and not self.armed:
                boot_mode = self._pers.mode(self._pers.boot_mode)
                assert boot_mode is not None
                self._enter(boot_mode)  # silently, as ArduCopter's init does
        if not self._home and self.boot.home_set(t):
            self._home = True
            self.events.append("home")
        if not self.armed and self.boot.prearm_due(t):
            # the pre-arm checks, not the arming ones: a mode that cannot arm is not said
            reasons = self._arm_refusal(prearm=True)
            if reasons:
                first = reasons[0].removeprefix("Arm: ")
                self._text(SEV_CRITICAL, self.boot.profile.prearm_prefix + first)

    def _arm_refusal(self, prearm: bool = False) -> list[str]:
        """Why arming is refused now, in the autopilot's words ([] = it would arm);
        ``prearm``: only ArduPilot's pre-arm checks (the periodic report), not the mode."""
        texts = self._pers.texts
        phase = self.boot.phase(self.time_s)
        out: list[str] = []
        if self._pers.is_px4:
            if phase is not Phase.READY or not self.mode.can_arm or (
                    self.mode.behaviour is Behaviour.OFFBOARD and not self._offboard_ok()):
                out.append(texts.not_ready)
            return out
        t = self.time_s
        if phase in (Phase.BOOTING, Phase.ALIGNING):
            out += ["Arm: Need Alt Estimate", "Arm: Accels inconsistent",
                    "Arm: EKF attitude is bad", "Arm: AHRS: waiting for home"]
        elif phase is Phase.NO_HOME:
            a = self.boot.anchors
            # SITL's IMUs disagree as they warm up: first the accelerometers, then the gyros
            late = t >= a["init"] + 0.6 * (a["gps"] - a["init"])
            out += ["Arm: Gyros inconsistent" if late else "Arm: Accels inconsistent",
                    "Arm: AHRS: waiting for home"]
        elif phase is Phase.NO_POSITION:
            out.append("Arm: Need Position Estimate")
        if not self.mode.can_arm and not prearm:
            out.append(texts.not_armable.format(mode=self.mode.name))
        return out

    def _offboard_ok(self) -> bool:
        """PX4's offboard signal is valid while the newest setpoint is younger than
        COM_OF_LOSS_T (its offboard-availability check; hence "stream at 2 Hz or more")."""
        return self.time_s - self._offboard_last_s <= (self._limits.offboard_loss_s or 1.0)

    def _disarm(self, text: str) -> None:
        self.armed = False
        self._model.set_motors(False)
        self._sub = Sub.HOLD
        self._hold = None
        self._descend_from = None
        if self._pers.is_px4:
            after = self._pers.flight.after_land_mode
            if self.failsafe and self._intent is not None:
                self._enter(self._intent)  # the failsafe ends; the mode asked for is back
            elif self.mode.behaviour is Behaviour.LAND and after is not None:
                spec = self._pers.mode(px4_mode(after))
                assert spec is not None
                self._enter(spec)
            self.failsafe = False
            self._intent = None
        self._text(SEV_INFO, text)
        self.events.append("disarmed")

    def _enter(self, spec: ModeSpec, force: bool = False) -> None:
        if spec is self.mode and not force:
            return
        self.mode = spec
        p = self.estimate.position_ned_m
        self._fence_breached = False
        self._descend_from = None
        if spec.behaviour in (Behaviour.GUIDED, Behaviour.HOLD, Behaviour.MANUAL):
            self._brake()
        elif spec.behaviour is Behaviour.LAND:
            self._land_xy = (p[0], p[1])
        elif spec.behaviour is Behaviour.RTL:
            self._rtl_phase = 0
        elif spec.behaviour is Behaviour.TAKEOFF:
            self._target_pos = (p[0], p[1], -self._takeoff_alt_m)
        elif spec.behaviour is Behaviour.OFFBOARD:
            self._brake()
            if self._offboard is not None and self._offboard_ok():
                self._apply_target(self._offboard)

    def _takeoff_done(self) -> None:
        spec = self._pers.mode(PX4_AUTO_LOITER)
        assert spec is not None
        self._enter(spec)

    def _end_failsafe(self) -> None:
        self.failsafe = False
        self._intent = None
        self._descend_from = None

    def _failsafes(self) -> None:
        lim = self._limits
        beh = self.mode.behaviour
        f = self._pers.flight
        if (beh is Behaviour.OFFBOARD and not self.failsafe and lim.offboard_loss_s is not None
                and self.time_s >= self._next_check_s):
            self._next_check_s = self.time_s + f.failsafe_check_s
            if self.time_s - self._offboard_last_s > lim.offboard_loss_s:
                self._offboard_lost()
        if not lim.fence_enabled or self.landed or beh in (Behaviour.LAND, Behaviour.RTL):
            return
        p = self.estimate.position_ned_m
        outside = (lim.fence_radius_m > 0.0 and math.hypot(p[0], p[1]) > lim.fence_radius_m) or (
            lim.fence_alt_max_m > 0.0 and -p[2] > lim.fence_alt_max_m
        )
        if outside and not self._fence_breached:
            self._fence_breached = True
            self._fence_action()

    def _offboard_lost(self) -> None:
        """PX4: offboard setpoints stopped for COM_OF_LOSS_T; act by COM_OBL_RC_ACT."""
        action = int(self._params.get("COM_OBL_RC_ACT"))
        self._text(SEV_CRITICAL, self._pers.texts.failsafe_offboard)
        intent = self.mode
        if action == 7:  # disarm, in the air too
            self._disarm(self._pers.texts.disarmed)
            return
        if action == 6:  # flight termination: the motors stop
            self._disarm(self._pers.texts.disarmed)
            return
        spec = self._pers.mode(px4_mode(_OBL_MODES.get(action, "POSCTL")))
        assert spec is not None
        self._enter(spec)
        self.failsafe, self._intent = True, intent
        if action in (0, 1, 2):  # a mode that needs RC, and there is none: descend in place
            self._descend_from = (self.time_s, self._model.state.velocity_ned_m_s)

    def _fence_action(self) -> None:
        pers = self._pers
        rtl = pers.mode_by_behaviour(Behaviour.RTL).custom_mode
        land = pers.mode_by_behaviour(Behaviour.LAND).custom_mode
        code: int | None
        if pers.is_px4:
            self._text(SEV_CRITICAL, "Geofence breached")
            action = int(self._params.get("GF_ACTION"))
            code = {2: PX4_AUTO_LOITER, 3: rtl, 5: land}.get(action)
        else:
            self._text(SEV_CRITICAL, "Fence Breached")
            action = int(self._params.get("FENCE_ACTION"))
            brake = copter_mode("BRAKE")
            code = rtl if action not in (0, 2, 4) else {0: None, 2: land, 4: brake}[action]
        spec = pers.mode(code) if code is not None else None
        if spec is not None:
            self._enter(spec)

    def _detect_landing(self, dt_s: float, climbing: bool, falling_m_s: float) -> None:
        s = self._model.state
        f = self._pers.flight
        landing = self.mode.behaviour in (Behaviour.LAND, Behaviour.RTL) \
            or self._descend_from is not None
        if not self.landed:
            if s.on_ground and not climbing:
                if self._ground_s == 0.0 and self._pers.texts.touchdown:
                    self._text(SEV_INFO, self._pers.texts.touchdown.format(
                        speed=f"{max(falling_m_s, 0.0):.6f}"))
                self._ground_s += dt_s
                detect = f.land_detect_auto_s if self.mode.behaviour is Behaviour.LAND \
                    else f.land_detect_s
                if self._ground_s >= detect:
                    self.landed = True
                    self._landed_s = 0.0
                    self._hold = None
                    if self._pers.texts.landed:
                        self._text(SEV_INFO, self._pers.texts.landed)
            else:
                self._ground_s = 0.0
            if not self.landed:
                return
            # just landed: a disarm due at once (ArduCopter's LAND) is in this same step, so
            # no HEARTBEAT says landed and armed (the real one never did)
        else:
            self._landed_s += dt_s
        self._ground_s = 0.0
        lim = self._limits
        auto_disarm = lim.disarm_delay_s > 0 and self._landed_s >= lim.disarm_delay_s
        texts = self._pers.texts
        if landing and self._landed_s >= lim.land_disarm_delay_s:
            self._disarm(texts.disarmed_landed)
        elif auto_disarm:
            self._disarm(texts.disarmed_preflight if self._flight_s == 0.0
                         else texts.disarmed_landed)

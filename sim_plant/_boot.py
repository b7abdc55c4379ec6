"""How a simulated autopilot boots: its phases, the texts it says on the way, and why it
refuses to arm in each phase, after the real ones (``../shared/autopilot-reference/``).

ArduCopter 4.7 SITL, measured: HEARTBEAT from 1.0 s with ``system_status`` BOOT; a mode
set while booting is ACCEPTED and then silently reverted at "ArduPilot Ready" (2.45 s);
the EKF initialises at 4.4 s, has the GPS origin (and home) at 20.0 s and a position
estimate at 41.6 s, when it first sends LOCAL_POSITION_NED and arms. Each phase refuses
arming with its own texts ("Arm: Need Alt Estimate", "Arm: AHRS: waiting for home",
"Arm: Need Position Estimate", ...), and every 30 s of boot the pre-arm check repeats
the first failure as "PreArm: ...".

PX4 SITL (SIH quad), measured: streams from 0.2 s, HEARTBEAT from 1.2 s with
``system_status`` UNINIT until its pre-flight checks pass at 4.3 s; arming before that is
TEMPORARILY_REJECTED, and its "Arming denied: ..." text is held until the logger has
started (2.6 s), as the real one's event queue does.

:class:`BootProfile` is data (one per personality); :class:`BootTimes` the three times a
user tunes (``--boot-delay``, ``--gps-delay``, ``--ekf-delay``, ``--realistic``);
:class:`Boot` the schedule of one vehicle. Times are simulated seconds since start.
Threading: owned by the simulator's loop thread.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import Final

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = [
    "ARDUCOPTER_BOOT",
    "PX4_BOOT",
    "Boot",
    "BootNotice",
    "BootProfile",
    "BootText",
    "BootTimes",
    "Phase",
]

_INFO: Final[int] = mavlink.MAV_SEVERITY_INFO
_DEBUG: Final[int] = mavlink.MAV_SEVERITY_DEBUG
PREARM_PERIOD_S: Final = 30.0  # ArduPilot's PREARM_DISPLAY_PERIOD


@dataclass(frozen=True)
class BootTimes:
    """``ready_s``: booted (ArduCopter leaves BOOT; PX4's checks may pass); ``gps_s``: GPS
    fix, EKF origin and home; ``ekf_s``: a position estimate (positions sent, armable)."""

    ready_s: float
    gps_s: float
    ekf_s: float


@dataclass(frozen=True)
class BootText:
    """A STATUSTEXT said at ``offset_s`` after the phase ``anchor`` begins ("start",
    "ready", "init", "gps", "ekf")."""

    anchor: str
    offset_s: float
    severity: int
    text: str


@dataclass(frozen=True)
class BootNotice:
    """A PARAM_VALUE sent unasked at ``offset_s`` after ``anchor``, the parameter first set
    to ``value`` where one is given (ArduCopter re-measures its ground pressure at home)."""

    anchor: str
    offset_s: float
    name: str
    value: float | None = None


@dataclass(frozen=True)
class BootProfile:
    """One autopilot's boot, as measured (see the module docstring)."""

    heartbeat_from_s: float
    streams_from_s: float
    real: BootTimes
    fast_ekf_s: float  # the default EKF delay without --realistic
    init_after_ready_s: float  # the EKF initialises this long after ready
    revert_mode_at_ready: bool  # a mode set while booting is reverted when booted
    boot_status_is_boot: bool  # HEARTBEAT says BOOT (ArduCopter) rather than UNINIT (PX4)
    texts: tuple[BootText, ...]
    notices: tuple[BootNotice, ...]  # parameters announced unasked (PARAM_VALUE)
    prearm_prefix: str  # "" where the autopilot repeats no pre-arm failures
    texts_held_until_s: float  # texts said before this are held until then (PX4)
    event_bursts: tuple[tuple[float, int], ...] = ()  # PX4: (time, count) of boot EVENTs

    def times(self, boot_s: float | None, gps_s: float | None, ekf_s: float | None,
              realistic: bool) -> BootTimes:
        """The boot of one vehicle: each time given, or the real one (``realistic``) or
        the fast default; an unset GPS time keeps its real share of the EKF delay."""
        real = self.real
        ekf = ekf_s if ekf_s is not None else real.ekf_s if realistic else self.fast_ekf_s
        ready = boot_s if boot_s is not None else real.ready_s
        gps = gps_s if gps_s is not None else min(real.gps_s, ekf * real.gps_s / real.ekf_s)
        return BootTimes(ready, gps, ekf)


class Phase:
    """Names of the boot phases, in order."""

    BOOTING = "booting"  # before ready
    ALIGNING = "aligning"  # ready, EKF not yet initialised
    NO_HOME = "no_home"  # EKF running, waiting for the GPS origin and home
    NO_POSITION = "no_position"  # home set, no position estimate yet
    READY = "ready"


class Boot:
    """One vehicle's boot schedule: :meth:`due` gives the texts whose time has come."""

    def __init__(self, profile: BootProfile, times: BootTimes, home_alt_m: float) -> None:
        self.profile, self.times = profile, times
        init = min(times.ready_s + profile.init_after_ready_s, times.gps_s)
        self.anchors = {"start": 0.0, "ready": times.ready_s, "init": max(init, times.ready_s),
                        "gps": times.gps_s, "ekf": times.ekf_s}
        self.log_name = time.strftime("./log/%Y-%m-%d/%H_%M_%S.ulg")
        fields = {"home_alt": f"{home_alt_m:.0f}", "log": self.log_name}

        def at(t: BootText) -> float:
            when = self.anchors[t.anchor] + t.offset_s
            # a phase that a short delay puts before "ready" still speaks after it
            return max(when, times.ready_s) if t.anchor in ("init", "gps", "ekf") else when

        schedule = sorted((max(0.0, at(t)), i, t) for i, t in enumerate(profile.texts))
        self._pending = [(when, t.severity, t.text.format(**fields)) for when, _i, t in schedule]
        notices = sorted((max(0.0, self.anchors[n.anchor] + n.offset_s), i, n)
                         for i, n in enumerate(profile.notices))
        self._notices = [(when, n) for when, _i, n in notices]
        self._held: list[tuple[int, str]] = []
        self._next_prearm = PREARM_PERIOD_S

    def phase(self, t: float) -> str:
        a = self.anchors
        if t < a["ready"]:
            return Phase.BOOTING
        if t < a["init"]:
            return Phase.ALIGNING
        if t < a["gps"]:
            return Phase.NO_HOME
        if t < a["ekf"]:
            return Phase.NO_POSITION
        return Phase.READY

    def booted(self, t: float) -> bool:
        return t >= self.anchors["ready"]

    def home_set(self, t: float) -> bool:
        return t >= self.anchors["gps"]

    def position(self, t: float) -> bool:
        return t >= self.anchors["ekf"]

    def due(self, t: float) -> list[tuple[int, str]]:
        """The boot texts (severity, text) due by ``t``, each once, in order."""
        out: list[tuple[int, str]] = []
        while self._pending and self._pending[0][0] <= t:
            _at, severity, text = self._pending.pop(0)
            out.append((severity, text))
        if self._held and t >= self.profile.texts_held_until_s:
            out += self._held
            self._held = []
        return out

    def notices_due(self, t: float) -> list[BootNotice]:
        """The parameter announcements due by ``t``, each once, in order."""
        out = []
        while self._notices and self._notices[0][0] <= t:
            out.append(self._notices.pop(0)[1])
        return out

    def say(self, t: float, severity: int, text: str) -> list[tuple[int, str]]:
        """A text said now: returned to send, or held until the autopilot can send it."""
        if t < self.profile.texts_held_until_s:
            self._held.append((severity, text))
            return []
        return [(severity, text)]

    def prearm_due(self, t: float) -> bool:
        """Whether the periodic pre-arm report is due (ArduPilot: every 30 s of boot)."""
        if not self.profile.prearm_prefix or t < self._next_prearm:
            return False
        self._next_prearm += PREARM_PERIOD_S * math.ceil((t - self._next_prearm + 1e-9)
                                                         / PREARM_PERIOD_S)
        return True


def _ap(anchor: str, offset_s: float, text: str, severity: int = _INFO) -> BootText:
    return BootText(anchor, offset_s, severity, text)


def _notices(anchor: str, offset_s: float, *names: str) -> tuple[BootNotice, ...]:
    return tuple(BootNotice(anchor, offset_s, n) for n in names)


_GYRO_CAL = ("INS_GYROFFS_X", "INS_GYROFFS_Y", "INS_GYROFFS_Z", "INS_GYR_ID",
             "INS_GYR1_CALTEMP", "INS_GYR2OFFS_X", "INS_GYR2OFFS_Y", "INS_GYR2OFFS_Z",
             "INS_GYR2_ID", "INS_GYR2_CALTEMP", "INS_GYR3OFFS_X", "INS_GYR3OFFS_Y",
             "INS_GYR3OFFS_Z", "INS_GYR3_ID")
_COMPASS = ("COMPASS_DEV_ID", "COMPASS_DEV_ID2", "COMPASS_DEV_ID3")


#: ArduCopter 4.7.0-dev SITL (times: probe time + 0.21 s, the vehicle's boot before it)
ARDUCOPTER_BOOT: Final = BootProfile(
    heartbeat_from_s=1.0,
    streams_from_s=0.2,
    real=BootTimes(ready_s=2.45, gps_s=20.02, ekf_s=41.6),
    fast_ekf_s=5.0,
    init_after_ready_s=1.96,
    revert_mode_at_ready=True,
    boot_status_is_boot=True,
    texts=(
        _ap("start", 0.21, "RCInput: decoding UDP (Pulses)", _DEBUG),
        _ap("start", 0.32, "Calibrating barometer"),
        _ap("ready", -0.53, "Barometer 1 calibration complete"),
        _ap("ready", -0.53, "Barometer 2 calibration complete"),
        _ap("ready", 0.0, "ArduPilot Ready"),
        _ap("ready", 0.0, "AHRS: DCM active"),
        _ap("ready", 0.3, "RC7: SaveWaypoint LOW"),
        _ap("init", 0.0, "EKF3 IMU0 initialised"),
        _ap("init", 0.0, "EKF3 IMU1 initialised"),
        _ap("init", 0.0, "AHRS: EKF3 active"),
        _ap("init", 1.4, "EKF3 IMU0 tilt alignment complete"),
        _ap("init", 1.4, "EKF3 IMU1 tilt alignment complete"),
        _ap("init", 1.5, "EKF3 IMU0 MAG0 initial yaw alignment complete"),
        _ap("init", 1.5, "EKF3 IMU1 MAG0 initial yaw alignment complete"),
        _ap("gps", -10.21, "GPS 1: probing for u-blox at 230400 baud"),
        _ap("gps", -10.2, "GPS 1: detected u-blox"),
        _ap("gps", 0.0, "EKF3 IMU0 origin set"),
        _ap("gps", 0.03, "Field Elevation Set: {home_alt}m"),
        _ap("gps", 0.19, "EKF3 IMU1 origin set"),
        _ap("ekf", 0.0, "EKF3 IMU0 is using GPS"),
        _ap("ekf", 0.0, "EKF3 IMU1 is using GPS"),
    ),
    notices=(
        *_notices("start", 0.21, "ESC_CALIBRATION", "RELAY1_FUNCTION", *_COMPASS,
                  "COMPASS_EXTERNAL", *_COMPASS),
        *_notices("start", 0.32, "CAM1_TYPE", "CAM2_TYPE", "BARO_ALT_OFFSET"),
        *_notices("ready", -0.53, "BARO1_GND_PRESS", "BARO2_GND_PRESS", "INS_GYR_ID",
                  "INS_ACC_ID", "INS_GYR2_ID", "INS_ACC2_ID"),
        *_notices("ready", 0.0, *_GYRO_CAL),
        *_notices("ready", 1.0, "EK3_SRC1_POSXY"),
        BootNotice("gps", 0.0, "MIS_TOTAL", 1.0),
        BootNotice("gps", 0.03, "BARO1_GND_PRESS", 101325.0625),
        BootNotice("gps", 0.03, "BARO2_GND_PRESS", 101323.640625),
    ),
    prearm_prefix="PreArm: ",
    texts_held_until_s=0.0,
)

#: PX4 SITL, SIH quad (times: probe time + 0.17 s)
PX4_BOOT: Final = BootProfile(
    heartbeat_from_s=1.19,
    streams_from_s=0.17,
    real=BootTimes(ready_s=4.3, gps_s=2.2, ekf_s=4.3),
    fast_ekf_s=4.3,
    init_after_ready_s=0.0,
    revert_mode_at_ready=False,
    boot_status_is_boot=False,
    texts=(_ap("start", 2.57, "[logger] {log}\t"),),
    notices=_notices("start", 5.4, "CAL_BARO0_ID", "CAL_BARO0_OFF", "CAL_BARO0_PRIO",
                     "COM_FLIGHT_UUID"),
    prearm_prefix="",
    texts_held_until_s=2.62,
    event_bursts=((0.23, 1), (1.21, 1), (2.13, 8), (4.24, 5), (4.53, 1), (5.13, 1), (9.26, 5)),
)

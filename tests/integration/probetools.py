"""The reference probe's timeline (``../shared/autopilot-reference/probe.py``), run against an
in-process corral vehicle-sim faster than real time, and the figures its ``analyze.py``
prints, computed the same way.

:func:`run_probe` is probe.py's ``main()`` step for step (the same commands, in the same
order, after the same waits), with every duration in the vehicle's seconds: it reads the
simulator's clock (:meth:`VehicleSim.snapshot`) instead of the wall clock, so the record
it returns has probe.py's layout and its times mean what the reference's do (``t`` = 0 at
the first message). ArduCopter is probed over TCP, PX4 on the UDP port its offboard link
pushes to, as the reference did (``udpin:127.0.0.1:14540``).

:mod:`tests.integration.test_conformance` compares the figures with the reference's
(``tests/data/autopilot_reference.json``). Every wait is bounded in wall time.
"""

from __future__ import annotations

import math
import select
import socket
import struct
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_plant.vehicle_sim import Endpoint, SimConfig, VehicleSim

M = mavlink2
WALL_LIMIT_S = 120.0  # the whole timeline, in wall seconds
KEEP = {"HEARTBEAT", "COMMAND_ACK", "STATUSTEXT", "PARAM_VALUE", "AUTOPILOT_VERSION",
        "EXTENDED_SYS_STATE", "SYS_STATUS", "MESSAGE_INTERVAL", "HOME_POSITION",
        "EKF_STATUS_REPORT", "GPS_RAW_INT", "DISTANCE_SENSOR", "ALTITUDE", "ESTIMATOR_STATUS"}


class _Link:
    """TCP client (ArduCopter) or UDP listener (PX4's push) on pymavlink's codec."""

    def __init__(self, sim: VehicleSim, udp: socket.socket | None) -> None:
        self.udp = udp
        self.peer: Any = None
        if udp is None:
            self.sock = socket.create_connection(("127.0.0.1", sim.tcp_port), timeout=5.0)
            self.sock.setblocking(False)
        else:
            self.sock = udp
        self.mav = M.MAVLink(self, 255, 190)
        self.mav.robust_parsing = True

    def write(self, data: bytes) -> None:
        if self.udp is None:
            self.sock.sendall(data)
        elif self.peer is not None:
            self.sock.sendto(data, self.peer)

    def read(self, timeout_s: float) -> list[Any]:
        ready, _, _ = select.select([self.sock], [], [], timeout_s)
        if not ready:
            return []
        out: list[Any] = []
        for _ in range(64):
            try:
                if self.udp is None:
                    data = self.sock.recv(65536)
                else:
                    data, self.peer = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            if not data:
                break
            out += self.mav.parse_buffer(data) or []
            if self.udp is None:
                break
        return out

    def close(self) -> None:
        if self.udp is None:
            self.sock.close()


class Probe:
    """probe.py against one simulator; :meth:`run` returns its record (see the module)."""

    def __init__(self, sim: VehicleSim, profile: str, udp: socket.socket | None = None) -> None:
        self.sim, self.profile = sim, profile
        self.link = _Link(sim, udp)
        self.m = self.link.mav
        self.sp_log: list[tuple[int, float]] = []  # (setpoints handled, vehicle time)
        self._stream_t: float | None = None  # the newest time_boot_ms received (probe time)
        self._sent_t = 0.0  # when we last sent something (probe time)
        self.R: dict[str, Any] = {"profile": profile, "events": []}
        self.log: list[tuple[float, str, int, int, float | None]] = []
        self.detail: dict[str, list[dict[str, Any]]] = {k: [] for k in KEEP}
        self.lpn: list[tuple[float, int, float, float, float, float, float, float]] = []
        self.st: dict[str, Any] = dict(t0=None, tgt=None, hb=None, hb_key=None, sp=None,
                                       last_sp=-1.0, last_sp_sent=None, last_gcs_hb=-1.0,
                                       lpn=None, hb_changes=[], n_sp=0)
        self.wall_deadline = time.monotonic() + WALL_LIMIT_S

    # -- clocks -------------------------------------------------------------------------

    def vehicle_s(self) -> float:
        return self.sim.snapshot().sim_time_s

    def now(self) -> float:
        t0 = self.st["t0"]
        return self.vehicle_s() - (t0 if t0 is not None else 0.0)

    def stamp(self, x: Any, now: float) -> float:
        """When the vehicle sent ``x``: by the newest ``time_boot_ms`` in the stream before
        it (PX4 stamps 100 a second), but not before what we sent last, nor after ``now``
        (when it was read); a busy machine that reads late then does not move it."""
        t0 = self.st["t0"]
        tb = getattr(x, "time_boot_ms", None)
        if t0 is None:
            return now
        if tb is not None:
            self._stream_t = min(tb / 1000.0 - t0, now)
            return self._stream_t
        if self._stream_t is not None and now - self._stream_t < 0.5:
            return max(self._stream_t, self._sent_t)
        return now

    # -- probe.py, with vehicle time ----------------------------------------------------

    def handle(self, x: Any, tr: float) -> None:
        t = x.get_type()
        st, R = self.st, self.R
        if t == "BAD_DATA":
            self.log.append((tr, t, 0, 0, None))
            return
        if t == "HEARTBEAT" and x.type == M.MAV_TYPE_GCS:
            return
        ss, sc = x.get_srcSystem(), x.get_srcComponent()
        if st["t0"] is None:
            st["t0"] = self.vehicle_s()
            tr = 0.0
            R["first_msg_type"] = t
        tb = getattr(x, "time_boot_ms", None)
        if tb is None and hasattr(x, "time_usec"):
            tb = x.time_usec / 1000.0
        self.log.append((tr, t, ss, sc, tb))
        if t == "HEARTBEAT" and sc == 1:
            if st["tgt"] is None:
                st["tgt"] = ss
            key = (x.type, x.autopilot, x.base_mode, x.custom_mode, x.system_status)
            if st["hb"] is None or key != st["hb_key"]:
                st["hb_changes"].append([tr, *key])
            st["hb"], st["hb_key"] = x, key
        if t in KEEP:
            d = x.to_dict()
            d["_t"] = tr
            self.detail[t].append(d)
        if t == "LOCAL_POSITION_NED":
            st["lpn"] = x
            # stamped by the vehicle's clock: what arrival means on a link without latency
            ts = x.time_boot_ms / 1000.0 - st["t0"]
            self.lpn.append((ts, x.time_boot_ms, x.x, x.y, x.z, x.vx, x.vy, x.vz))
        if t == "STATUSTEXT":
            text = x.text if isinstance(x.text, str) else x.text.decode("ascii", "replace")
            R["events"].append([tr, "STATUSTEXT", x.severity, text])

    def send_sp(self) -> None:
        vx, vy, vz = self.st["sp"]
        self.m.set_position_target_local_ned_send(0, self.st["tgt"] or 1, 1, M.MAV_FRAME_LOCAL_NED,
                                                  0x0DC7, 0, 0, 0, vx, vy, vz, 0, 0, 0, 0, 0)
        self.st["n_sp"] += 1
        self.st["last_sp_sent"] = self.now()

    def pump(self, dur: float, until: Callable[[], bool] | None = None) -> bool:
        st = self.st
        end = self.vehicle_s() + dur
        while True:
            if time.monotonic() > self.wall_deadline:
                raise TimeoutError("probe timeline over its wall-time limit")
            msgs = self.link.read(0.001)
            now = self.now()
            for x in msgs:
                first = self.st["t0"] is None
                self.handle(x, self.stamp(x, now))
                if first and self.st["t0"] is not None:
                    now = self.now()  # times from the first message on
            snap = self.sim.snapshot()
            if not self.sp_log or snap.setpoints_received != self.sp_log[-1][0]:
                self.sp_log.append((snap.setpoints_received, snap.last_setpoint_s))
            if until is not None and until():
                return True
            v = self.vehicle_s()
            if v >= end:
                return until is None
            t = self.now()
            if st["sp"] is not None and t - st["last_sp"] >= 0.05:
                self.send_sp()
                st["last_sp"] = t
            if t - st["last_gcs_hb"] >= 1.0:
                self.m.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0,
                                      M.MAV_STATE_ACTIVE)
                st["last_gcs_hb"] = t

    def pump_until_t(self, trel: float) -> None:
        d = trel - self.now()
        if d > 0:
            self.pump(d)

    def acks_for(self, c: int, since: float) -> list[dict[str, Any]]:
        return [a for a in self.detail["COMMAND_ACK"] if a["command"] == c and a["_t"] >= since]

    def texts_since(self, t: float) -> list[list[Any]]:
        return [[s["_t"], s["severity"], s["text"]] for s in self.detail["STATUSTEXT"]
                if s["_t"] >= t]

    def cmd(self, label: str, c: int, *p: float, wait: float = 3.0,
            extra_wait: float = 0.3) -> int | None:
        params = [*p, *[0.0] * (7 - len(p))]
        t_send = self.now()
        handled = self.sim.snapshot().commands_received
        self._sent_t = t_send
        self.m.command_long_send(self.st["tgt"] or 1, 1, c, 0, *params)

        def fin() -> bool:
            return any(a["result"] != M.MAV_RESULT_IN_PROGRESS for a in self.acks_for(c, t_send))

        self.pump(wait, fin)
        snap = self.sim.snapshot()
        if snap.commands_received > handled:  # when the vehicle had it: no transport lag
            t_send = min(t_send, snap.last_command_s - self.st["t0"])
        self.pump(extra_wait)
        acks = self.acks_for(c, t_send)
        self.R.setdefault("commands", []).append({
            "label": label, "cmd": c, "params": params, "t": round(t_send, 3),
            "acks": [[round(a["_t"] - t_send, 3), a["result"]] for a in acks],
            "texts": self.texts_since(t_send)})
        finals = [a for a in acks if a["result"] != M.MAV_RESULT_IN_PROGRESS]
        return int(finals[0]["result"]) if finals else None

    def hb_snap(self, label: str) -> None:
        self.pump(1.2)
        h = self.st["hb"]
        snaps = self.R.setdefault("hb_snaps", [])
        if h is None:
            snaps.append([label, None])
            return
        snaps.append([label, round(self.now(), 2), h.type, h.autopilot, h.base_mode,
                      h.custom_mode, h.system_status])

    def armed(self) -> bool:
        hb = self.st["hb"]
        return hb is not None and bool(hb.base_mode & M.MAV_MODE_FLAG_SAFETY_ARMED)

    def alt(self) -> float | None:
        lpn = self.st["lpn"]
        return -lpn.z if lpn is not None else None

    def set_mode(self, label: str, *p: float) -> int | None:
        return self.cmd(label, M.MAV_CMD_DO_SET_MODE, *p)

    def ensure_probe_mode(self) -> None:
        want, p = (4, (1, 4)) if self.profile == "ap" else (0x03040000, (1, 4, 3))
        hb = self.st["hb"]
        if hb is not None and hb.custom_mode != want:
            self.R.setdefault("mode_reverted", []).append([round(self.now(), 2), hb.custom_mode])
            self.set_mode("re-assert probe mode", *p)
            self.pump(2.5, lambda: self.st["hb"].custom_mode == want)

    def arm_probe(self, label: str) -> int | None:
        self.ensure_probe_mode()
        self.R["arm_probes"].append(["mode", self.st["hb"].custom_mode])
        r = self.cmd(label, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, wait=3.0)
        self.R["arm_probes"].append([round(self.now(), 2), r])
        if r == M.MAV_RESULT_ACCEPTED:
            self.R.setdefault("first_arm_accepted_s", round(self.now(), 2))
            self.pump(0.3)
            self.cmd(label + "-disarm", M.MAV_CMD_COMPONENT_ARM_DISARM, 0, wait=3.0)
            self.pump(2.0, lambda: not self.armed())
        return r

    def param_read(self, name: str) -> None:
        t_send = self.now()
        self._sent_t = t_send
        self.m.param_request_read_send(self.st["tgt"] or 1, 1, name.encode(), -1)

        def got() -> bool:
            return any(p["param_id"] == name and p["_t"] >= t_send
                       for p in self.detail["PARAM_VALUE"])

        self.pump(3.0, got)
        ps = [p for p in self.detail["PARAM_VALUE"] if p["param_id"] == name and p["_t"] >= t_send]
        params = self.R.setdefault("params", {})
        if not ps:
            params[name] = None
            return
        p = ps[0]
        asint = struct.unpack("<i", struct.pack("<f", p["param_value"]))[0]
        params[name] = {"value": p["param_value"], "type": p["param_type"], "bytewise_int": asint}

    def probe_until(self, tend: float) -> None:
        while self.now() < tend and "first_arm_accepted_s" not in self.R:
            self.pump(max(0.0, min(3.0, tend - self.now())))
            if self.now() < tend:
                self.arm_probe("arm-probe")

    def main(self) -> None:  # probe.py's main(), line by line
        R, ap = self.R, self.profile == "ap"
        R["arm_probes"] = []
        self.pump(20.0, lambda: self.st["hb"] is not None)
        if self.st["hb"] is None:
            R["error"] = "no heartbeat"
            return
        R["boot_hb_t"] = round(self.now(), 3)
        h = self.st["hb"]
        R["hb_boot"] = [h.type, h.autopilot, h.base_mode, h.custom_mode, h.system_status]
        self.pump_until_t(1.0)
        if ap:
            self.set_mode("GUIDED(disarmed,boot)", 1, 4)
            self.hb_snap("after GUIDED (disarmed)")
        self.arm_probe("arm-before-ready")
        self.probe_until(19.5)
        self.pump_until_t(20.0)
        R["t_interval_req"] = round(self.now(), 3)
        self.cmd("SET_MESSAGE_INTERVAL LPN 50Hz", M.MAV_CMD_SET_MESSAGE_INTERVAL, 32, 20000)
        self.probe_until(26.0)
        self.pump_until_t(26.0)
        self.cmd("unknown 31999", 31999, wait=3.0)
        self.cmd("REQUEST_MESSAGE AUTOPILOT_VERSION", M.MAV_CMD_REQUEST_MESSAGE, 148, wait=3.0,
                 extra_wait=1.0)
        self.cmd("GET_MESSAGE_INTERVAL LPN", M.MAV_CMD_GET_MESSAGE_INTERVAL, 32)
        names = ["GUID_TIMEOUT", "WPNAV_SPEED", "DISARM_DELAY", "LAND_SPEED"] if ap else \
            ["COM_OF_LOSS_T", "COM_OBL_RC_ACT", "MPC_XY_VEL_MAX", "COM_DISARM_LAND",
             "COM_DISARM_PRFLT"]
        for n in names:
            self.param_read(n)
        while "first_arm_accepted_s" not in R and self.now() < 140:
            self.arm_probe("arm-probe")
            self.pump(2.0)
        if "first_arm_accepted_s" not in R:
            R["error"] = "never armable"
            return
        self.pump(1.0)
        if ap:
            self._fly_arducopter()
        else:
            self._fly_px4()

    def _fly_arducopter(self) -> None:
        R = self.R
        self.set_mode("LAND(disarmed)", 1, 9)
        self.hb_snap("after LAND (disarmed)")
        self.cmd("arm-in-LAND", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if self.armed():
            self.cmd("disarm", M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            self.pump(1.5)
        self.set_mode("GUIDED(disarmed)", 1, 4)
        self.hb_snap("after GUIDED (disarmed, 2nd)")
        r = self.cmd("arm-after-ready(GUIDED)", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        R["t_armed"] = round(self.now(), 3)
        self.hb_snap("armed (GUIDED, on ground)")
        if r != 0:
            R["error"] = "arm failed"
            return
        self.cmd("NAV_TAKEOFF 5m", M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5)
        t_to = self.R["commands"][-1]["t"]  # when the vehicle had it (vehicle time)
        self.pump(30.0, lambda: (self.alt() or 0.0) >= 4.7)
        # by the vehicle's stamp of the first position at 4.7 m, not when it was read: a
        # busy machine that reads late does not move it
        at = next((ts for ts, _tb, _x, _y, z, *_ in self.lpn if ts >= t_to and -z >= 4.7), None)
        R["takeoff_time_to_4.7m_s"] = round(at - t_to, 2) if at is not None else None
        self.pump(3.0)
        self._leg_and_loss()
        R["alt_before_land"] = self.alt()
        R["t_land_cmd"] = round(self.now(), 3)
        self.set_mode("LAND(in air)", 1, 9)
        self._landed()

    def _fly_px4(self) -> None:
        R, st = self.R, self.st
        self.set_mode("OFFBOARD(no setpoints, ready)", 1, 6, 0)
        self.hb_snap("after OFFBOARD request, no setpoints (ready)")
        self.hb_snap("+1.2 s")
        self.hb_snap("+2.4 s")
        r = self.cmd("arm-in-offboard-no-setpoints", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        if r == 0:
            self.pump(0.3)
            self.cmd("disarm", M.MAV_CMD_COMPONENT_ARM_DISARM, 0)
            self.pump(1.5)
        self.set_mode("AUTO.LOITER(disarmed)", 1, 4, 3)
        self.hb_snap("after AUTO.LOITER (disarmed)")
        st["sp"] = (0.0, 0.0, 0.0)
        self.pump(1.5)
        self.set_mode("OFFBOARD(with setpoints)", 1, 6, 0)
        self.hb_snap("after OFFBOARD (setpoints streaming, disarmed)")
        r = self.cmd("arm-after-ready(OFFBOARD)", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
        R["t_armed"] = round(self.now(), 3)
        self.hb_snap("armed (OFFBOARD, on ground)")
        if r != 0:
            R["error"] = "arm failed"
            return
        st["sp"] = (0.0, 0.0, -1.5)
        t_to = self.now()
        self.pump(20.0, lambda: (self.alt() or 0.0) >= 4.6)
        st["sp"] = (0.0, 0.0, 0.0)
        R["takeoff_time_to_4.6m_s"] = round(self.now() - t_to, 2)
        self.pump(4.0)
        self._leg_and_loss()
        R["after_loss_armed"] = self.armed()
        st["sp"] = (0.0, 0.0, 0.0)
        self.pump(1.5)
        self.set_mode("OFFBOARD(recover)", 1, 6, 0)
        self.pump(1.5)
        if not self.armed():
            self.cmd("re-arm(OFFBOARD)", M.MAV_CMD_COMPONENT_ARM_DISARM, 1)
            self.pump(1.0)
        st["sp"] = (0.0, 0.0, -1.5)
        t_to = self.now()
        self.pump(20.0, lambda: (self.alt() or 0.0) >= 4.6)
        R["climb2_time_s"] = round(self.now() - t_to, 2)
        st["sp"] = (0.0, 0.0, 0.0)
        self.pump(3.0)
        self.set_mode("AUTO.LOITER(in air)", 1, 4, 3)
        st["sp"] = None
        self.hb_snap("after AUTO.LOITER (in air)")
        self.pump(1.0)
        R["alt_before_land"] = self.alt()
        R["t_land_cmd"] = round(self.now(), 3)
        self.set_mode("AUTO.LAND(in air)", 1, 4, 6)
        self._landed()

    def _leg_and_loss(self) -> None:
        R, st = self.R, self.st
        self.hb_snap("in flight (hover)")
        R["alt_before_leg"] = self.alt()
        R["t_leg_start"] = round(self.now(), 3)
        before = st["n_sp"]
        st["sp"] = (1.0, 0.0, 0.0)
        st["last_sp"] = -1.0
        self.pump(5.0)
        st["sp"] = None
        sent = st["n_sp"]
        R["t_last_sp"] = st["last_sp_sent"]
        self.pump(12.0)
        # when the vehicle had the leg's first and the last setpoint (no transport lag)
        t0 = st["t0"]
        R["t_leg_start"] = next((t - t0 for n, t in self.sp_log if n > before), R["t_leg_start"])
        R["t_last_sp"] = next((t - t0 for n, t in self.sp_log if n >= sent), R["t_last_sp"])
        self.hb_snap("after setpoint loss")

    def _landed(self) -> None:
        R = self.R
        self.hb_snap("landing (in air)")
        self.pump(45.0, lambda: not self.armed())
        R["t_disarmed"] = round(self.now(), 3) if not self.armed() else None
        self.pump(2.0)
        self.hb_snap("landed (after auto-disarm)")

    def run(self) -> dict[str, Any]:
        # The simulator's thread and this one share the GIL: switch often, so that what
        # arrives is read (and stamped) within a millisecond or so of wall time.
        interval = sys.getswitchinterval()
        sys.setswitchinterval(0.0005)
        try:
            self.main()
        finally:
            sys.setswitchinterval(interval)
            self.link.close()
        R = self.R
        R["hb_changes"] = self.st["hb_changes"]
        R["lpn"] = self.lpn
        R["detail"] = self.detail
        R["msgs"] = [list(x) for x in self.log if x[1] != "LOCAL_POSITION_NED"]
        R["n_setpoints_sent"] = self.st["n_sp"]
        return R


def run_probe(config: SimConfig) -> dict[str, Any]:
    """Start a simulator from ``config`` and run the probe's timeline against it, over TCP
    (ArduCopter) or on the UDP port its offboard link pushes to (PX4, whose ``push`` is
    set here); its record."""
    px4 = config.personality == "px4"
    config = replace(config, slip=True)  # timed by the vehicle's clock: slip, never burst
    udp: socket.socket | None = None
    if px4:
        udp = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        udp.bind(("127.0.0.1", 0))
        udp.setblocking(False)
        config = replace(config, push=(Endpoint("udp", "127.0.0.1", udp.getsockname()[1]),))
    try:
        with VehicleSim(config) as sim:
            return Probe(sim, "px4" if px4 else "ap", udp).run()
    finally:
        if udp is not None:
            udp.close()


# -- analyze.py's figures ------------------------------------------------------------------


def window_rates(R: dict[str, Any], a: float, b: float) -> dict[str, float]:
    """Message type -> received per second in [a, b) (component 1; LPN included)."""
    out: dict[str, int] = {}
    for (t, ty, _ss, sc, _tb) in R["msgs"]:
        if a <= t < b and (sc == 1 or ty.startswith("UNKNOWN_")):
            out[ty] = out.get(ty, 0) + 1
    out["LOCAL_POSITION_NED"] = sum(1 for r in R["lpn"] if a <= r[0] < b)
    if not out["LOCAL_POSITION_NED"]:
        del out["LOCAL_POSITION_NED"]
    return {k: v / (b - a) for k, v in out.items()}


def unknown_ids(R: dict[str, Any], a: float, b: float) -> int:
    """How many messages pymavlink could not name (UNKNOWN_n) arrived in [a, b)."""
    return sum(1 for (t, ty, *_r) in R["msgs"] if a <= t < b and ty.startswith("UNKNOWN_"))


def leg_figures(R: dict[str, Any]) -> dict[str, float | None]:
    """The 1 m/s north leg: times to 10/50/90 %, max and final speed, travel, drift."""
    a = R["t_leg_start"]
    L = R["lpn"]
    pre = [r for r in L if a - 0.5 <= r[0] < a]
    leg = [r for r in L if a <= r[0] < a + 5.0]
    x0, y0, z0 = pre[-1][2], pre[-1][3], pre[-1][4]

    def first(th: float) -> float | None:
        return next((r[0] - a for r in leg if r[5] >= th), None)

    end = [r for r in leg if r[0] >= a + 4.0]
    return {"t10": first(0.1), "t50": first(0.5), "t90": first(0.9),
            "vmax": max(r[5] for r in leg), "vend": sum(r[5] for r in end) / len(end),
            "travel": leg[-1][2] - x0, "lateral": max(abs(r[3] - y0) for r in leg),
            "vertical": max(abs(r[4] - z0) for r in leg)}


def loss_figures(R: dict[str, Any]) -> dict[str, Any]:
    """After the last setpoint: when the speed falls below 0.9/0.1 m/s, the coast, the
    HEARTBEAT changes and STATUSTEXTs (relative to the last setpoint)."""
    tl = R["t_last_sp"]
    post = [r for r in R["lpn"] if r[0] >= tl]

    def below(th: float) -> float | None:
        return next((r[0] - tl for r in post if math.hypot(r[5], r[6]) < th), None)

    stop = next((r for r in post if math.hypot(r[5], r[6]) < 0.05), None)
    return {"below_0.9": below(0.9), "below_0.5": below(0.5), "below_0.1": below(0.1),
            "coast": (stop[2] - post[0][2]) if stop else None,
            "hb": [[c[0] - tl, *c[1:]] for c in R["hb_changes"] if c[0] >= tl - 0.5],
            "texts": [[e[0] - tl, e[3]] for e in R["events"]
                      if e[1] == "STATUSTEXT" and tl - 0.5 <= e[0] <= tl + 14],
            "descent": _median([r[7] for r in post if 2.5 <= r[0] - tl <= 5.0])}


def land_figures(R: dict[str, Any]) -> dict[str, Any]:
    """The land command: touchdown (as analyze.py finds it), disarm, and the modes."""
    tlc, td = R["t_land_cmd"], R["t_disarmed"]
    post = [r for r in R["lpn"] if r[0] >= tlc]
    zg = [r for r in post if td and td - 0.5 <= r[0] <= td + 1.5]
    zfinal = sum(r[4] for r in zg) / len(zg) if zg else post[-1][4]
    touch = next((r for r in post if r[4] >= zfinal - 0.08 and abs(r[7]) < 0.15), None)
    texts = [(e[0] - tlc, e[3]) for e in R["events"] if e[1] == "STATUSTEXT" and e[0] >= tlc]
    disarm_text = next((t for t, text in texts if "isarm" in text), None)
    landed_text = next((t for t, text in texts if text.startswith("Landing detected")), None)
    return {"touchdown": touch[0] - tlc if touch else None,
            "disarmed_hb": td - tlc if td else None, "disarm_text": disarm_text,
            "landed_text": landed_text,
            "hb": [[c[0] - tlc, *c[1:]] for c in R["hb_changes"] if c[0] >= tlc - 0.5],
            "descent": _median([r[7] for r in post if touch and r[0] < touch[0] - 1.0])}


def _median(values: list[float]) -> float | None:
    return sorted(values)[len(values) // 2] if values else None


def texts(R: dict[str, Any]) -> list[tuple[float, str]]:
    return [(e[0], e[3]) for e in R["events"] if e[1] == "STATUSTEXT"]


def command(R: dict[str, Any], label: str) -> dict[str, Any]:
    return next(c for c in R["commands"] if c["label"] == label)

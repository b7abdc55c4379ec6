"""corral vehicle-sim against the real autopilots: the reference probe's timeline
(``../shared/autopilot-reference/probe.py``, ported in :mod:`tests.integration.probetools`)
run against each personality, its figures compared with the reference's
(``tests/data/autopilot_reference.json``: ArduCopter 4.7.0-dev SITL; PX4 SITL with the
SIH quad, runs 2 and 3).

One test per item of the reference README's list of differences, and per item where they
already agreed; each states its tolerance. A PX4 figure is compared with the range of the
two reference runs, widened by the tolerance. Times are seconds from the probe's first
message, as the reference's. The ArduCopter run uses ``--realistic`` (the real 42 s to
armable) at 10x; the PX4 run (36 message types at ~385 msg/s, all read) at 3x (at 5x a
loaded machine held the reader back past PX4's offboard-loss time). Each timeline runs
once per module.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from sim_plant.vehicle_sim import Endpoint, SimConfig
from tests.integration import probetools as pt

pytestmark = pytest.mark.slow
REF = json.loads((Path(__file__).parents[1] / "data" / "autopilot_reference.json").read_text())
AP_REF: dict[str, Any] = REF["arducopter"]
PX4_REF: list[dict[str, Any]] = REF["px4"]
ACCEPTED, TEMPORARILY_REJECTED, UNSUPPORTED, FAILED = 0, 1, 3, 4
STABILIZE, GUIDED, LAND = 0, 4, 9
POSCTL, OFFBOARD, HOLD, AUTO_LAND = 0x00030000, 0x00060000, 0x03040000, 0x06040000
BOOT, UNINIT, STANDBY, ACTIVE, CRITICAL = 1, 0, 3, 4, 5
TCP = (Endpoint("tcp", "127.0.0.1", 0),)


@pytest.fixture(scope="module")
def ap() -> dict[str, Any]:
    record = pt.run_probe(SimConfig(listen=TCP, speedup=10.0, realistic=True))
    assert record.get("error") is None, record.get("error")
    return record


@pytest.fixture(scope="module")
def px4() -> dict[str, Any]:
    record = pt.run_probe(SimConfig(listen=TCP, speedup=3.0, personality="px4"))
    assert record.get("error") is None, record.get("error")
    return record


def within(value: float | None, low: float, high: float, tol: float) -> bool:
    return value is not None and low - tol <= value <= high + tol


def px4_range(*path: str) -> tuple[float, float]:
    values = []
    for run in PX4_REF:
        v: Any = run
        for key in path:
            v = v[key]
        values.append(float(v))
    return min(values), max(values)


def text_at(record: dict[str, Any], text: str, after: float = 0.0) -> float | None:
    return next((t for t, x in pt.texts(record) if x == text and t >= after), None)


def hb_after(record: dict[str, Any], t: float) -> list[list[Any]]:
    return [c for c in record["hb_changes"] if c[0] >= t]


# -- 1. PX4 offboard loss ---------------------------------------------------------------


def test_px4_offboard_loss_fails_safe_after_com_of_loss_t(px4: dict[str, Any]) -> None:
    """Reference: "Failsafe activated" 1.05-1.10 s after the last setpoint; +-0.15 s."""
    loss = pt.loss_figures(px4)
    t = next(t for t, x in loss["texts"] if x == "Failsafe activated\t")
    assert within(t, 1.05, 1.10, 0.15), t


def test_px4_offboard_loss_reports_position_and_critical(px4: dict[str, Any]) -> None:
    """Reference: HEARTBEAT POSCTL, base_mode 209, system_status CRITICAL; exact."""
    after = [c for c in pt.loss_figures(px4)["hb"] if c[0] > 0]
    assert after[0][3:] == [209, POSCTL, CRITICAL]


def test_px4_offboard_loss_descends(px4: dict[str, Any]) -> None:
    """Reference: descends at ~0.65 m/s (LPN vz 2.5-5 s after the loss: 0.67 and 0.66);
    +-0.15 m/s."""
    low, high = px4_range("loss", "descent")
    descent = pt.loss_figures(px4)["descent"]
    assert within(descent, low, high, 0.15), descent


def test_px4_offboard_loss_lands_and_disarms(px4: dict[str, Any]) -> None:
    """Reference: "Landing detected" 10.43-10.74 s and "Disarmed by landing" 12.48-12.78 s
    after the last setpoint; +-1.5 s each (they depend on the altitude it began at), and
    the disarm 2.0 s after the landing (COM_DISARM_LAND), +-0.2 s."""
    texts = dict((x, t) for t, x in reversed(pt.loss_figures(px4)["texts"]))
    landed, disarmed = texts.get("Landing detected\t"), texts.get("Disarmed by landing\t")
    assert within(landed, 10.43, 10.74, 1.5), landed
    assert within(disarmed, 12.48, 12.78, 1.5), disarmed
    assert disarmed is not None and landed is not None
    assert disarmed - landed == pytest.approx(2.0, abs=0.2)


def test_px4_reports_offboard_while_disarmed_after_the_failsafe(px4: dict[str, Any]) -> None:
    """Reference: once disarmed, HEARTBEAT says OFFBOARD (the mode asked for), base_mode 17,
    UNINIT (no setpoints), then STANDBY when setpoints come again; exact."""
    after = [c for c in pt.loss_figures(px4)["hb"] if c[0] > 5]
    assert after[0][3:] == [17, OFFBOARD, UNINIT]
    assert after[1][3:] == [17, OFFBOARD, STANDBY]


# -- 2. ArduCopter boot -----------------------------------------------------------------


def test_arducopter_reports_boot_until_ready(ap: dict[str, Any]) -> None:
    """Reference: HEARTBEAT system_status BOOT until 2.24 s ("ArduPilot Ready"); +-0.3 s."""
    assert ap["hb_boot"][4] == BOOT
    standby = next(c[0] for c in ap["hb_changes"] if c[5] == STANDBY)
    ready = text_at(ap, "ArduPilot Ready")
    assert within(standby, 2.24, 2.24, 0.3) and within(ready, 2.24, 2.24, 0.3), (standby, ready)


def test_arducopter_early_guided_is_accepted_then_reverted(ap: dict[str, Any]) -> None:
    """Reference: GUIDED set at 1.0 s is ACCEPTED and shown (BOOT), then STABILIZE at ready,
    without a word; the probe had to set it again. Exact, the revert +-0.3 s."""
    assert pt.command(ap, "GUIDED(disarmed,boot)")["acks"][0][1] == ACCEPTED
    changes = [(round(c[0], 2), c[4], c[5]) for c in ap["hb_changes"]]
    guided_booting = next(t for t, mode, status in changes if mode == GUIDED and status == BOOT)
    reverted = next(t for t, mode, status in changes if t > guided_booting and mode == STABILIZE)
    assert within(reverted, 2.24, 2.24, 0.3), changes
    assert ap.get("mode_reverted"), "the probe found the mode reverted and set it again"


def test_arducopter_arms_after_the_real_delay_with_realistic(ap: dict[str, Any]) -> None:
    """Reference: the position estimate at 41.41 s (its first LOCAL_POSITION_NED; +-0.5 s),
    refused every time before, armed at the first try after (42.07 s; the probe tries every
    2.3 s, so within 2.5 s of the position)."""
    first = ap["lpn"][0][0]
    assert within(first, AP_REF["lpn_first_t"], AP_REF["lpn_first_t"], 0.5), first
    refused = [c["t"] for c in ap["commands"] if c["label"] == "arm-probe"
               and c["acks"] and c["acks"][-1][1] == FAILED]
    assert refused and max(refused) < first
    assert first <= ap["first_arm_accepted_s"] <= first + 2.5, ap["first_arm_accepted_s"]


def test_arducopter_refuses_arming_in_its_own_words(ap: dict[str, Any]) -> None:
    """Reference: each phase's refusal texts, LAND's, and "Arming motors"; exact words."""
    ref = AP_REF["commands_texts"]
    ours = {c["label"]: [t[2] for t in c["texts"]] for c in ap["commands"]}  # the last of each
    words = {w for w in AP_REF["arm_texts"] if w.startswith("Arm")}
    said = {t[2] for c in ap["commands"] if "arm" in c["label"] for t in c["texts"]
            if t[2].startswith("Arm")}
    assert said <= words, said - words
    assert {"Arm: Need Alt Estimate", "Arm: EKF attitude is bad", "Arm: AHRS: waiting for home",
            "Arm: Need Position Estimate", "Arm: LAND mode not armable", "Arming motors"} <= said
    assert ours["arm-in-LAND"] == ref["arm-in-LAND"] == ["Arm: LAND mode not armable"]
    assert ours["arm-before-ready"][:4] == ref["arm-before-ready"]


def test_arducopter_repeats_its_prearm_failure_every_30_s(ap: dict[str, Any]) -> None:
    """Reference: "PreArm: Need Position Estimate" at 30.24 s; +-0.5 s."""
    t = text_at(ap, "PreArm: Need Position Estimate")
    assert within(t, 30.24, 30.24, 0.5), t


# -- 3. tracking --------------------------------------------------------------------------


def test_arducopter_velocity_step_response(ap: dict[str, Any]) -> None:
    """Reference, 1 m/s north for 5 s: 50 % at 0.62 s, 90 % at 1.22 s (+-0.1 s), 0.990 m/s
    (+-0.01), 4.30 m travelled (+-0.15 m), lateral 0.013 m and vertical 0.003 m (< 0.05 m)."""
    leg, ref = pt.leg_figures(ap), AP_REF["leg"]
    assert within(leg["t50"], ref["t50"], ref["t50"], 0.1), leg
    assert within(leg["t90"], ref["t90"], ref["t90"], 0.1), leg
    assert leg["vmax"] == pytest.approx(ref["vmax"], abs=0.01)
    assert leg["travel"] == pytest.approx(ref["travel"], abs=0.15)
    assert leg["lateral"] is not None and leg["lateral"] < 0.05
    assert leg["vertical"] is not None and leg["vertical"] < 0.05


def test_arducopter_takeoff_time(ap: dict[str, Any]) -> None:
    """Reference: NAV_TAKEOFF 5 m reaches 4.7 m in 5.65 s; +-0.5 s."""
    assert within(ap["takeoff_time_to_4.7m_s"], 5.65, 5.65, 0.5), ap["takeoff_time_to_4.7m_s"]


def test_px4_sih_velocity_step_response(px4: dict[str, Any]) -> None:
    """Reference (runs 2, 3): never 90 % of 1 m/s; max 0.83-0.85 m/s (+-0.04); 50 % at
    0.75-0.83 s (+-0.1 s). Its drift is random (seeded): travel 2.51-3.12 m (+-0.8 m),
    lateral 0.36-0.60 m (+-0.25 m), sink 0.44-0.45 m, the README's 0.44-0.92 m (+-0.2 m)."""
    leg = pt.leg_figures(px4)
    assert leg["t90"] is None, leg
    assert within(leg["vmax"], *px4_range("leg", "vmax"), 0.04), leg
    assert within(leg["t50"], *px4_range("leg", "t50"), 0.1), leg
    assert within(leg["travel"], *px4_range("leg", "travel"), 0.8), leg
    assert within(leg["lateral"], *px4_range("leg", "lateral"), 0.25), leg
    assert within(leg["vertical"], 0.44, 0.92, 0.2), leg


def test_px4_climb_time(px4: dict[str, Any]) -> None:
    """Reference: 1.5 m/s up from the ground reaches 4.6 m in 6.17-6.18 s; +-0.6 s."""
    assert within(px4["takeoff_time_to_4.6m_s"], 6.17, 6.18, 0.6), px4["takeoff_time_to_4.6m_s"]


# -- 4. PX4 transport and traffic, ArduCopter's unsolicited messages ---------------------


def test_px4_pushes_to_its_offboard_port_from_boot(px4: dict[str, Any]) -> None:
    """Reference: the probe only listens (udpin); the first message, GPS_RAW_INT, comes by
    itself, and the first LOCAL_POSITION_NED within 0.1 s of it; exact, +-0.2 s."""
    assert px4["first_msg_type"] == PX4_REF[0]["first_msg_type"] == "GPS_RAW_INT"
    assert within(px4["lpn"][0][0], 0.085, 0.11, 0.2), px4["lpn"][0][0]


def _names(rates: dict[str, float]) -> dict[str, float]:
    # pymavlink names 436 only in its development dialect; the reference's decoder knew it
    return {("CURRENT_MODE" if k == "UNKNOWN_436" else k): v for k, v in rates.items()}


def test_px4_default_streams_and_rates(px4: dict[str, Any]) -> None:
    """Reference [0, 20) s: the same 36 message types at ~385 msg/s (+-10 %), each at its
    rate (+-12 %, or +-0.25 Hz for those under 2 Hz)."""
    ours = _names(pt.window_rates(px4, 0, 20))
    refs = [r["rates_0_20"] for r in PX4_REF]
    assert set(ours) == set(refs[0]), set(ours) ^ set(refs[0])
    assert len(ours) == 36
    total = sum(ours.values())
    assert within(total, *sorted(sum(r.values()) for r in refs), 0.1 * 385), total
    for name, rate in ours.items():
        low, high = min(r[name] for r in refs), max(r[name] for r in refs)
        tol = 0.25 if high < 2.0 else 0.12 * high
        assert within(rate, low, high, tol), (name, rate, low, high)


def test_arducopter_unsolicited_messages(ap: dict[str, Any]) -> None:
    """Reference [0, 20) s: 36 PARAM_VALUE (+-4), TIMESYNC every 10 s (2), HOME_POSITION and
    GPS_GLOBAL_ORIGIN once the origin is set (19.8 s, +-1 s), non-MAVLink bytes at connect."""
    ref = AP_REF["unsolicited_0_20"]
    ours = {k: sum(1 for m in ap["msgs"] if m[1] == k and m[0] < 20) for k in ref}
    assert abs(ours["PARAM_VALUE"] - ref["PARAM_VALUE"]) <= 4, ours
    assert ours["TIMESYNC"] == ref["TIMESYNC"] == 2
    home = next(m[0] for m in ap["msgs"] if m[1] == "HOME_POSITION")
    origin = next(m[0] for m in ap["msgs"] if m[1] == "GPS_GLOBAL_ORIGIN")
    assert within(home, AP_REF["home_first_t"], AP_REF["home_first_t"], 1.0), home
    assert abs(origin - home) < 0.1
    assert any(m[1] == "BAD_DATA" and m[0] < 0.5 for m in ap["msgs"])


# -- 5. state semantics -------------------------------------------------------------------


def test_px4_heartbeat_semantics(px4: dict[str, Any]) -> None:
    """Reference: base_mode / custom_mode / system_status at each snapshot (OFFBOARD 1
    without setpoints and UNINIT, 17 disarmed, 145 armed and ACTIVE on the ground, Hold
    29 / 157, ...); exact."""
    ref = PX4_REF[0]["hb_snaps"]
    ours = {s[0]: [s[4], s[5], s[6]] for s in px4["hb_snaps"] if s[1] is not None}
    assert ours == ref


def test_px4_auto_land_timings_and_mode_after(px4: dict[str, Any]) -> None:
    """Reference, AUTO.LAND from 5.3-5.6 m: "Landing detected" 13.76-13.92 s (+-1.5 s),
    disarmed 2.0 s later (+-0.2 s), then Hold (29, AUTO.LOITER, STANDBY; exact); touchdown
    ~8.3 s (README; +-1.0 s)."""
    land = pt.land_figures(px4)
    assert within(land["landed_text"], *px4_range("land", "landed_text"), 1.5), land
    assert land["disarm_text"] - land["landed_text"] == pytest.approx(2.0, abs=0.2)
    assert land["hb"][-1][3:] == [29, HOLD, STANDBY]
    assert within(land["touchdown"], 8.3, 8.3, 1.0), land


def test_arducopter_land_semantics(ap: dict[str, Any]) -> None:
    """Reference, LAND from 4.98 m: touchdown at 10.46 s (analyze's criterion; +-0.4 s),
    "Disarming motors" 2.02 s after it (+-0.3 s); base_mode 217 in the air and 89 landed,
    the mode still LAND; exact."""
    land, ref = pt.land_figures(ap), AP_REF["land"]
    assert within(land["touchdown"], ref["touchdown"], ref["touchdown"], 0.4), land
    assert land["disarm_text"] - land["touchdown"] == pytest.approx(
        ref["disarm_text"] - ref["touchdown"], abs=0.3)
    assert [c[3:] for c in land["hb"]] == [c[1:] for c in ref["hb"]] == [[217, LAND, ACTIVE],
                                                                         [89, LAND, STANDBY]]


def test_arducopter_heartbeat_semantics(ap: dict[str, Any]) -> None:
    """Reference: base_mode 89 disarmed and 217 armed in STABILIZE, GUIDED and LAND; STANDBY
    armed on the ground, ACTIVE flying; exact."""
    ref = AP_REF["hb_snaps"]
    ours = {s[0]: [s[4], s[5], s[6]] for s in ap["hb_snaps"] if s[1] is not None}
    assert ours == ref


# -- 6. AUTOPILOT_VERSION -----------------------------------------------------------------


@pytest.mark.parametrize("which", ["ap", "px4"])
def test_autopilot_version(which: str, request: pytest.FixtureRequest) -> None:
    """Reference: capabilities, versions and ids as each answered; exact (ArduCopter's uid2
    is the machine's id, as SITL's is: any non-empty ASCII string)."""
    record = request.getfixturevalue(which)
    ref = AP_REF["autopilot_version"] if which == "ap" else PX4_REF[0]["autopilot_version"]
    ours = record["detail"]["AUTOPILOT_VERSION"][0]
    for key in ("capabilities", "flight_sw_version", "middleware_sw_version", "os_sw_version",
                "board_version", "flight_custom_version", "uid", "vendor_id", "product_id"):
        assert list(ours[key]) == list(ref[key]) if isinstance(ref[key], list) \
            else ours[key] == ref[key], key
    if which == "ap":
        uid2 = bytes(ours["uid2"]).rstrip(b"\0")
        assert uid2 and uid2.isascii() and len(ours["uid2"]) == 18
    else:
        assert list(ours["uid2"]) == ref["uid2"]


# -- where they already agreed -------------------------------------------------------------


@pytest.mark.parametrize("which", ["ap", "px4"])
def test_every_command_is_answered_as_the_real_one_answers(
    which: str, request: pytest.FixtureRequest
) -> None:
    """Reference: the COMMAND_ACK result of every command the probe sent; exact."""
    record = request.getfixturevalue(which)
    ref = AP_REF["commands"] if which == "ap" else PX4_REF[0]["commands"]
    ours = {}
    for c in record["commands"]:
        finals = [a for a in c["acks"] if a[1] != 5]
        ours.setdefault(c["label"], finals[0][1] if finals else None)
    common = set(ours) & set(ref)
    assert {"SET_MESSAGE_INTERVAL LPN 50Hz", "unknown 31999", "REQUEST_MESSAGE AUTOPILOT_VERSION",
            "arm-before-ready"} <= common
    assert {k: ours[k] for k in common} == {k: ref[k] for k in common}


@pytest.mark.parametrize("which", ["ap", "px4"])
def test_parameter_values_and_types(which: str, request: pytest.FixtureRequest) -> None:
    """Reference: each parameter the probe read, its value and MAV_PARAM_TYPE; exact."""
    record = request.getfixturevalue(which)
    ref = AP_REF["params"] if which == "ap" else PX4_REF[0]["params"]
    ours = {k: [v["value"], v["type"]] for k, v in record["params"].items()}
    assert ours == ref


@pytest.mark.parametrize("which", ["ap", "px4"])
def test_local_position_at_50hz_on_request(which: str, request: pytest.FixtureRequest) -> None:
    """Reference: LOCAL_POSITION_NED at 50 Hz (by time_boot_ms) during the leg; +-1 Hz."""
    record = request.getfixturevalue(which)
    a = record["t_leg_start"]
    stamps = [r[1] for r in record["lpn"] if a <= r[0] < a + 5.0]
    rate = (len(stamps) - 1) / ((stamps[-1] - stamps[0]) / 1000.0)
    assert rate == pytest.approx(50.0, abs=1.0)


def test_arducopter_guided_setpoint_loss_brake(ap: dict[str, Any]) -> None:
    """Reference: brakes below 0.9 m/s 3.29 s after the last setpoint (+-0.3 s), below
    0.1 m/s at 4.16 s (+-0.4 s), having coasted 3.68 m (+-0.4 m), still GUIDED."""
    loss, ref = pt.loss_figures(ap), AP_REF["loss"]
    assert within(loss["below_0.9"], ref["below_0.9"], ref["below_0.9"], 0.3), loss
    assert within(loss["below_0.1"], ref["below_0.1"], ref["below_0.1"], 0.4), loss
    assert loss["coast"] == pytest.approx(ref["coast"], abs=0.4)
    assert not [c for c in loss["hb"] if 0 < c[0] < 12 and c[4] != GUIDED]


def test_px4_arming_before_and_after_ready(px4: dict[str, Any]) -> None:
    """Reference: TEMPORARILY_REJECTED at 1.0 s, first armed at 4.63-4.65 s; exact, +-0.6 s."""
    assert pt.command(px4, "arm-before-ready")["acks"][-1][1] == TEMPORARILY_REJECTED
    assert within(px4["first_arm_accepted_s"], *px4_range("first_arm_accepted_s"), 0.6)
    assert math.isfinite(px4["first_arm_accepted_s"])

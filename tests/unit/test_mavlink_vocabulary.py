"""The MAVLink vocabulary pymavlink leaves to us (sim_plant.mavlink_vocabulary), checked
against what the real autopilots send (/work/shared/autopilot-reference: ArduCopter 4.7
SITL and PX4 SIH HEARTBEATs) and against pymavlink's own tables."""

from __future__ import annotations

import pytest
from pymavlink import mavutil

from sim_plant.mavlink_vocabulary import (
    COPTER_MODES,
    SIGNING_EPOCH_S,
    copter_mode,
    copter_mode_name,
    px4_custom_mode,
    px4_main_sub,
    px4_mode,
    px4_mode_name,
    signing_timestamp,
)

#: HEARTBEAT.custom_mode as PX4 SIH sent it in these modes (the reference's hb_changes)
PX4_SEEN = {"OFFBOARD": 0x00060000, "AUTO.LOITER": 0x03040000, "POSCTL": 0x00030000,
            "AUTO.LAND": 0x06040000}
#: ... and as ArduCopter SITL sent it
COPTER_SEEN = {"STABILIZE": 0, "GUIDED": 4, "LAND": 9}


@pytest.mark.parametrize(("name", "custom_mode"), sorted(PX4_SEEN.items()))
def test_px4_modes_are_the_numbers_px4_sends(name: str, custom_mode: int) -> None:
    assert px4_mode(name) == custom_mode
    assert px4_mode_name(custom_mode) == name


def test_px4_encoding_is_pymavlinks_main_and_sub_modes() -> None:
    for name, (_base, main, sub) in mavutil.px4_map.items():
        assert px4_main_sub(px4_custom_mode(main, sub)) == (main, sub), name
    assert px4_mode_name(px4_custom_mode(4, 9)) == "AUTO.PRECLAND"
    assert px4_mode_name(px4_custom_mode(4, 99)) == "AUTO.SUB99"
    assert px4_mode_name(px4_custom_mode(42)) == "MAIN42"


@pytest.mark.parametrize("name", ["AUTO", "OFFBOARD.LOITER", "HOLD", "AUTO.NOPE", ""])
def test_px4_mode_refuses_what_px4_has_not(name: str) -> None:
    with pytest.raises(KeyError):
        px4_mode(name)


def test_copter_modes_are_pymavlinks_table() -> None:
    assert dict(COPTER_MODES) == mavutil.mode_mapping_acm
    assert {name: copter_mode(name) for name in COPTER_SEEN} == COPTER_SEEN
    assert copter_mode("BRAKE") == 17  # ArduCopter/mode.h; the bridge's hold
    assert copter_mode_name(4) == "GUIDED" and copter_mode_name(250) == "MODE250"
    with pytest.raises(KeyError):
        copter_mode("OFFBOARD")


def test_signing_clock_counts_10us_from_2015() -> None:
    assert SIGNING_EPOCH_S == 1420070400  # 2015-01-01T00:00:00Z
    assert signing_timestamp(SIGNING_EPOCH_S + 1.0) == 100_000

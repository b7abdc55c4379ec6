"""Every plant is a Plant; only one on the wall clock is a VehiclePlant (agent.plant)."""

from __future__ import annotations

from types import TracebackType
from typing import Self

import numpy as np
import pytest

from agent.errors import PlantError
from agent.plant import VehiclePlant, check_input, open_plant, vehicle_of
from agent.scenario import load_scenario
from tests.conftest import PAPER

VEHICLE_ONLY = ("engaged", "await_fresh", "prepare", "engage", "hold", "land", "kill", "finish")


class WallClockOnly:
    """A third party's plant on the wall clock without a vehicle's lifecycle."""

    wall_clock = True

    def state(self) -> np.ndarray:
        return np.zeros(2)

    def apply(self, u: np.ndarray) -> None:
        pass

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        pass


class WallClockVehicle(WallClockOnly):
    engaged = True

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        return None

    def prepare(self) -> None:
        pass

    def engage(self) -> None:
        pass

    def hold(self, reason: str) -> None:
        pass

    def resume(self, reason: str) -> str | None:
        return None

    def land(self, reason: str) -> None:
        pass

    def kill(self, reason: str) -> None:
        pass

    def finish(self) -> None:
        pass


def test_the_linear_plant_is_no_vehicle_and_stubs_nothing() -> None:
    sc = load_scenario(PAPER)
    plant = open_plant("linear:", sc.followers[0], sc.dt_s)
    assert vehicle_of(plant) is None
    assert not isinstance(plant, VehiclePlant)
    assert [name for name in VEHICLE_ONLY if hasattr(plant, name)] == []


def test_a_wall_clock_plant_must_be_a_vehicle() -> None:
    with pytest.raises(PlantError, match="WallClockOnly runs on the wall clock but is no "
                                         "VehiclePlant"):
        vehicle_of(WallClockOnly())
    vehicle = WallClockVehicle()
    assert vehicle_of(vehicle) is vehicle


def test_a_non_finite_input_is_refused() -> None:
    check_input("F1", np.array([0.0, 1.0]))
    with pytest.raises(PlantError, match=r"F1: controller output is not finite \(\[0.0, nan\]\)"):
        check_input("F1", np.array([0.0, np.nan]))

"""A plant backend for fault tests, registered as a third party registers one (an entry
point of the group ``corral.plants``, in ``corral_test_plants-0.dist-info``): put this
directory on ``PYTHONPATH`` and ``--plant F4=faulty:?fail_at=150`` gives follower F4 its
linear plant, which raises at the start of period 150 -- an exception in one agent."""

from __future__ import annotations

from types import TracebackType
from typing import Self
from urllib.parse import parse_qs, urlsplit

import numpy as np
from numpy.typing import NDArray

from agent.errors import PlantError
from agent.plant import LinearBackend, PlantPort
from agent.scenario import FollowerSpec

PLUGINS = __file__.rsplit("/", 1)[0]


class FaultyPlant:
    """The follower's linear plant, not a :class:`LinearBackend` (so a host steps it on
    its own), failing at period ``fail_at``."""

    wall_clock = False

    def __init__(self, spec: FollowerSpec, dt_s: float, fail_at: int) -> None:
        self._plant = LinearBackend(spec, dt_s)
        self.fail_at, self.period = fail_at, 0

    def state(self) -> NDArray[np.float64]:
        if self.period >= self.fail_at:
            raise PlantError(f"faulty plant: failing at period {self.period}, as asked")
        return self._plant.state()

    def apply(self, u: NDArray[np.float64]) -> None:
        self._plant.apply(u)
        self.period += 1

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def open_faulty(uri: str, spec: FollowerSpec, dt_s: float, port: PlantPort) -> FaultyPlant:
    query = parse_qs(urlsplit(uri).query)
    return FaultyPlant(spec, dt_s, int(query.get("fail_at", ["0"])[0]))

"""Plant backends, chosen by URI scheme through one explicit registry.

A follower's controller talks to its plant only through :class:`Plant`. Schemes:

* ``linear:`` -- the in-process LTI plant of the follower's own ``A``, ``B``
  (:mod:`sim_plant.linear`), stepped exactly once per control period;
* ``mavlink+tcp://``, ``mavlink+udp://``, ``mavlink+serial://`` -- a vehicle through the
  MAVLink bridge (:mod:`bridge.mavlink`, loaded only when asked for).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from types import TracebackType
from typing import Protocol, Self

import numpy as np
from numpy.typing import NDArray

from agent.errors import PlantError
from agent.scenario import FollowerSpec
from sim_plant.linear import LinearPlant

__all__ = ["LinearBackend", "Plant", "open_plant", "scheme_of"]

Arr = NDArray[np.float64]


class Plant(Protocol):
    """What a follower's loop needs from its plant. Called from that loop only."""

    def state(self) -> Arr:
        """The state x (n,) at the start of the current control period."""
        ...

    def apply(self, u: Arr) -> None:
        """Hold input u (m,) over the current period, which then ends."""
        ...

    def close(self) -> None:
        """Leave the plant safe (for a vehicle: holding or landing)."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


class LinearBackend:
    """``linear:`` -- the follower's ``x' = A x + B u`` simulated in-process."""

    def __init__(self, spec: FollowerSpec, dt_s: float) -> None:
        self._plant = LinearPlant(spec.A, spec.B, dt_s, spec.x0)

    def state(self) -> Arr:
        x = self._plant.x
        if not np.all(np.isfinite(x)):
            raise PlantError(f"plant state is not finite: {x.tolist()}")
        return x.copy()

    def apply(self, u: Arr) -> None:
        self._plant.step(u)

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def scheme_of(uri: str) -> str:
    return uri.split(":", 1)[0] if ":" in uri else uri


def _linear(uri: str, spec: FollowerSpec, dt_s: float) -> Plant:
    if uri not in ("linear:", "linear"):
        raise PlantError(f"plant {uri!r}: the linear backend takes no arguments ('linear:')")
    return LinearBackend(spec, dt_s)


def _mavlink(uri: str, spec: FollowerSpec, dt_s: float) -> Plant:
    try:
        module = importlib.import_module("bridge.mavlink")
    except ModuleNotFoundError:
        raise PlantError(f"plant {uri!r}: the MAVLink bridge is not available yet") from None
    opener: Callable[[str, FollowerSpec, float], Plant] = module.open_mavlink_plant
    return opener(uri, spec, dt_s)


#: scheme -> opener; the one place plant backends are registered
_REGISTRY: dict[str, Callable[[str, FollowerSpec, float], Plant]] = {
    "linear": _linear,
    "mavlink+tcp": _mavlink,
    "mavlink+udp": _mavlink,
    "mavlink+serial": _mavlink,
}


def open_plant(uri: str, spec: FollowerSpec, dt_s: float) -> Plant:
    """Open the plant backend named by ``uri``; raises PlantError for unknown schemes."""
    opener = _REGISTRY.get(scheme_of(uri))
    if opener is None:
        raise PlantError(f"plant {uri!r}: unknown scheme (known: {', '.join(sorted(_REGISTRY))})")
    return opener(uri, spec, dt_s)

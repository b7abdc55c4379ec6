"""Plant backends, found by URI scheme through Python entry points.

A follower's controller talks to its plant only through :class:`Plant`. A backend is an
*opener* ``(uri, spec, dt_s, port) -> Plant`` registered under the entry-point group
``corral.plants`` with its scheme as the name, the way pytest finds plugins; Corral's own
``pyproject.toml`` registers ``linear`` (the in-process LTI plant of the follower's own
``A``, ``B``, stepped exactly once per control period, :class:`LinearBackend`) and the
MAVLink bridge's ``mavlink+tcp``, ``mavlink+udp`` and ``mavlink+serial``. A third party
adds a backend (a Crazyflie, a ROS 2 node) by declaring one in its own package::

    [project.entry-points."corral.plants"]
    crazyflie = "mypkg.plant:open_crazyflie"

This module names no backend but its own linear one; an unknown scheme lists the schemes
installed.

A plant on the wall clock (a vehicle) has a lifecycle the runtime drives around the
control loop: entering connects; :meth:`Plant.prepare` makes it ready to be commanded
(arm, take off) before the follower joins the swarm; :meth:`Plant.engage` hands it to the
controller when the run starts; :meth:`Plant.hold`, :meth:`Plant.land` and
:meth:`Plant.kill` take it back (failsafes, operator commands); :meth:`Plant.finish` ends
the flight; leaving the context leaves it holding or landing. The linear backend
implements them all as nothing.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import entry_points
from types import TracebackType
from typing import Protocol, Self

import numpy as np
from numpy.typing import NDArray

from agent.errors import PlantError
from agent.scenario import FollowerSpec
from agent.wire import Record, VehicleState
from sim_plant.linear import LinearPlant

__all__ = ["PLANT_GROUP", "LinearBackend", "Plant", "PlantPort", "open_linear", "open_plant",
           "plant_schemes", "scheme_of"]

Arr = NDArray[np.float64]


def _drop(_rec: Record) -> None:
    pass


def _nobody() -> Mapping[str, VehicleState]:
    return {}


@dataclass(frozen=True)
class PlantPort:
    """What a follower's runtime lends its plant backend.

    ``emit`` publishes a record under the follower's own key (thread-safe: a vehicle
    bridge calls it from its I/O thread too); ``peers`` returns the newest
    :class:`~agent.wire.VehicleState` heard from every other follower (thread-safe);
    ``speed`` is the run's simulated seconds per wall second (``--speed``; 1 for a real
    vehicle), by which a bridge divides its vehicle-time limits.
    """

    agent_id: str = ""
    speed: float = 1.0
    emit: Callable[[Record], None] = field(default=_drop)
    peers: Callable[[], Mapping[str, VehicleState]] = field(default=_nobody)


class Plant(Protocol):
    """What a follower's loop needs from its plant. Called from that loop only."""

    @property
    def wall_clock(self) -> bool:
        """True for a plant that runs on wall time (a vehicle): it needs the realtime
        clock, and the runtime's failsafes (bus lost, operator commands) apply to it."""
        ...

    @property
    def engaged(self) -> bool:
        """Whether :meth:`apply` is in command (False once held, landing or done)."""
        ...

    def state(self) -> Arr:
        """The state x (n,) at the start of the current control period."""
        ...

    def apply(self, u: Arr) -> None:
        """Hold input u (m,) over the current period, which then ends."""
        ...

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for a state newer than the last :meth:`state` gave that
        arrived at or after wall time ``after_ns`` (a vehicle's next telemetry): the wall
        time (ns) it arrived, or None. At once (now) for a plant that :meth:`apply` steps."""
        ...

    def prepare(self) -> None:
        """Make the plant ready to be commanded (a vehicle: arm and take off). Blocks."""
        ...

    def engage(self) -> None:
        """The run starts: from now on :meth:`apply` commands the plant."""
        ...

    def hold(self, reason: str) -> None:
        """Stop following :meth:`apply` and hold where it is, for the rest of the run."""
        ...

    def land(self, reason: str) -> None:
        """Start landing (does not wait; :meth:`finish` does)."""
        ...

    def kill(self, reason: str) -> None:
        """Stop the motors at once (an operator's emergency stop)."""
        ...

    def finish(self) -> None:
        """The run is over: land, and wait until landed. Blocks."""
        ...

    def close(self) -> None:
        """Leave the plant safe (for a vehicle: holding or landing)."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


class LinearBackend:
    """``linear:`` -- the follower's ``x' = A x + B u`` simulated in-process."""

    wall_clock = False
    engaged = True

    def __init__(self, spec: FollowerSpec, dt_s: float) -> None:
        self._plant = LinearPlant(spec.A, spec.B, dt_s, spec.x0)

    def prepare(self) -> None:
        pass

    def engage(self) -> None:
        pass

    def hold(self, reason: str) -> None:
        pass

    def land(self, reason: str) -> None:
        pass

    def kill(self, reason: str) -> None:
        pass

    def finish(self) -> None:
        pass

    def state(self) -> Arr:
        x = self._plant.x
        if not np.all(np.isfinite(x)):
            raise PlantError(f"plant state is not finite: {x.tolist()}")
        return x.copy()

    def apply(self, u: Arr) -> None:
        self._plant.step(u)

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        return time.time_ns()

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def scheme_of(uri: str) -> str:
    return uri.split(":", 1)[0] if ":" in uri else uri


Opener = Callable[[str, FollowerSpec, float, PlantPort], Plant]
#: the entry-point group plant backends are registered under
PLANT_GROUP = "corral.plants"


def open_linear(uri: str, spec: FollowerSpec, dt_s: float, port: PlantPort) -> Plant:
    """The opener of ``linear:`` (entry point ``corral.plants``: ``linear``)."""
    if uri not in ("linear:", "linear"):
        raise PlantError(f"plant {uri!r}: the linear backend takes no arguments ('linear:')")
    return LinearBackend(spec, dt_s)


def plant_schemes() -> dict[str, str]:
    """Every installed plant scheme -> its opener's ``module:function`` (entry points)."""
    return {ep.name: ep.value for ep in entry_points(group=PLANT_GROUP)}


def _opener(uri: str) -> Opener:
    scheme = scheme_of(uri)
    found = [ep for ep in entry_points(group=PLANT_GROUP) if ep.name == scheme]
    if not found:
        raise PlantError(f"plant {uri!r}: unknown scheme (known: "
                         f"{', '.join(sorted(plant_schemes()))})")
    try:
        opener: Opener = found[0].load()
    except (ImportError, AttributeError) as exc:
        raise PlantError(f"plant {uri!r}: its backend {found[0].value!r} does not load: "
                         f"{exc}") from None
    return opener


def open_plant(uri: str, spec: FollowerSpec, dt_s: float, port: PlantPort | None = None) -> Plant:
    """Open the plant backend named by ``uri`` (not yet entered: entering connects);
    raises PlantError for unknown schemes and bad URIs."""
    return _opener(uri)(uri, spec, dt_s, port or PlantPort(agent_id=spec.id))

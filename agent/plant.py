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

Every plant is a :class:`Plant`: its state, an input held over a period, whether it runs
on the wall clock, and a context manager (entering connects, leaving leaves it safe). A
plant on the wall clock (a vehicle) is also a :class:`VehiclePlant`, with a lifecycle the
runtime drives around the control loop: :meth:`VehiclePlant.prepare` makes it ready to be
commanded (arm, take off) before the follower joins the swarm;
:meth:`VehiclePlant.engage` hands it to the controller when the run starts;
:meth:`VehiclePlant.hold`, :meth:`VehiclePlant.land` and :meth:`VehiclePlant.kill` take
it back (failsafes, operator commands); :meth:`VehiclePlant.finish` ends the flight;
leaving the context leaves it holding or landing. The runtime asks one question,
:func:`vehicle_of`: ``wall_clock`` says whether a plant is a vehicle, and a plant that says
so must implement :class:`VehiclePlant`. The linear backend is no vehicle and implements
none of it.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from importlib.metadata import EntryPoint, entry_points
from types import TracebackType
from typing import Protocol, Self, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from agent.errors import PlantError
from agent.scenario import FollowerSpec
from agent.wire import Record, VehicleState
from sim_plant.linear import LinearPlant

__all__ = ["PLANT_GROUP", "LinearBackend", "Plant", "PlantPort", "VehiclePlant", "check_input",
           "open_linear", "open_plant", "plant_schemes", "scheme_of", "vehicle_of"]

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
    """What a follower's loop needs from every plant. Called from that loop only."""

    @property
    def wall_clock(self) -> bool:
        """True for a plant that runs on wall time (a vehicle, a :class:`VehiclePlant`): it
        needs the realtime clock, and the runtime's failsafes (bus lost, operator
        commands) apply to it."""
        ...

    def state(self) -> Arr:
        """The state x (n,) at the start of the current control period."""
        ...

    def apply(self, u: Arr) -> None:
        """Hold input u (m,) over the current period, which then ends. A plant that is no
        vehicle is given only finite inputs (the runtime checks, :func:`check_input`)."""
        ...

    def close(self) -> None:
        """Leave the plant safe (for a vehicle: holding or landing)."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


@runtime_checkable
class VehiclePlant(Plant, Protocol):
    """A plant on the wall clock (``wall_clock`` True): a vehicle with a lifecycle, driven
    by the runtime around the control loop. Called from the follower's loop only; the
    blocking steps say so. :meth:`Plant.apply` checks its input itself (a bad one holds,
    never sent)."""

    @property
    def engaged(self) -> bool:
        """Whether :meth:`apply` is in command (False once held, landing or done)."""
        ...

    def await_fresh(self, after_ns: int, timeout_s: float) -> int | None:
        """Wait up to ``timeout_s`` for a state newer than the last :meth:`state` gave that
        arrived at or after wall time ``after_ns`` (the vehicle's next telemetry): the
        wall time (ns) it arrived, or None. Blocks (at most ``timeout_s``)."""
        ...

    def prepare(self) -> None:
        """Make the plant ready to be commanded (arm and take off). Blocks."""
        ...

    def engage(self) -> None:
        """The run starts: from now on :meth:`apply` commands the plant."""
        ...

    def hold(self, reason: str) -> None:
        """Stop following :meth:`apply` and hold where it is (until :meth:`resume`)."""
        ...

    def resume(self, reason: str) -> str | None:
        """A held plant follows :meth:`apply` again (an operator's command): None once it
        is under way (it does not wait), else why it was refused."""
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


def vehicle_of(plant: Plant) -> VehiclePlant | None:
    """``plant`` as a vehicle if it runs on the wall clock, else None: the one way the
    runtime tells a vehicle. Raises PlantError for a wall-clock plant that is no
    :class:`VehiclePlant` (a backend's bug: the runtime could not take it back)."""
    if not plant.wall_clock:
        return None
    if not isinstance(plant, VehiclePlant):
        raise PlantError(f"plant {type(plant).__name__} runs on the wall clock but is no "
                         f"VehiclePlant (it lacks prepare, engage, hold, land, kill or finish)")
    return plant


def check_input(agent_id: str, u: Arr) -> None:
    """Raise PlantError unless every component of the input u (m,) is finite (what the
    runtime checks before :meth:`Plant.apply` on a plant that is no vehicle)."""
    if not np.all(np.isfinite(u)):
        raise PlantError(f"{agent_id}: controller output is not finite ({u.tolist()}); "
                         f"not applied")


class LinearBackend:
    """``linear:`` -- the follower's ``x' = A x + B u`` simulated in-process."""

    wall_clock = False

    def __init__(self, spec: FollowerSpec, dt_s: float) -> None:
        self._plant = LinearPlant(spec.A, spec.B, dt_s, spec.x0)

    @property
    def model(self) -> LinearPlant:
        """The discretised plant (``Ad``, ``Bd``, the state ``x``): a host steps the
        linear plants of its followers together from these (agent.batch.HostPlants)."""
        return self._plant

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
    return {ep.name: ep.value for ep in _installed()}


@functools.lru_cache(maxsize=1)
def _installed() -> tuple[EntryPoint, ...]:
    """The group's entry points, read once per process (reading every distribution's
    metadata takes tens of milliseconds; a host opens a plant per follower)."""
    return tuple(entry_points(group=PLANT_GROUP))


def _opener(uri: str) -> Opener:
    scheme = scheme_of(uri)
    found = [ep for ep in _installed() if ep.name == scheme]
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

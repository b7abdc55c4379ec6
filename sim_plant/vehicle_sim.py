"""``corral vehicle-sim``: a SITL-style MAVLink 2 multirotor that answers like ArduCopter.

One :class:`VehicleSim` is one vehicle: a background thread that steps the
:mod:`sim_plant.multirotor` model at a fixed simulated rate and serves MAVLink on TCP
and UDP (by default ``127.0.0.1:5760 + 10 * instance``, both, like ArduCopter SITL;
sysid ``instance + 1``). ``speedup`` runs simulated time faster than the wall clock;
message rates, timeouts and delays all follow simulated time (which, with ``slip``, falls
behind the wall clock on a machine too busy to keep up, rather than catching up in bursts).
docs/vehicle-sim.md
describes the protocol surface and what is simplified.

Programmatic use::

    cfg = SimConfig(listen=(Endpoint.parse("tcp:127.0.0.1:0"),), speedup=10, ekf_delay_s=1)
    with VehicleSim(cfg) as sim:
        connect_to(sim.address)          # "tcp:127.0.0.1:<free port>"
        sim.wait_for(lambda s: s.ekf_ready, timeout_s=5)

From a shell: ``corral vehicle-sim --instance 0`` or ``python -m sim_plant.vehicle_sim``.

One concept, the simulator process, though over 400 lines: the loop thread, its sockets,
the :class:`Fleet` of several and the command line that starts them; what one vehicle says
is :mod:`sim_plant._vehicle`'s.
"""

from __future__ import annotations

import contextlib
import logging
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from enum import Enum
from types import FrameType, TracebackType

from sim_plant._config import (
    SimConfig,
    UsageError,
    build_parser,
    config_from_args,
    read_signing_key,
)
from sim_plant._errors import SimConfigError, SimStateError
from sim_plant._links import Endpoint, Transport
from sim_plant._personality import PERSONALITIES
from sim_plant._telemetry import Geo
from sim_plant._vehicle import COUNT_NAMES, Vehicle
from sim_plant.multirotor import Vec3

__all__ = [
    "BadInputCounts",
    "Endpoint",
    "Fleet",
    "Geo",
    "SimConfig",
    "SimConfigError",
    "SimStateError",
    "VehicleSim",
    "VehicleSnapshot",
    "main",
    "read_signing_key",
]

_LOG = logging.getLogger(__name__)
_BATCH_WALL_S = 0.02
# With ``SimConfig.slip``, behind the wall clock by more than this (a loaded machine, the
# process descheduled), the clock slips instead of catching up in a burst: simulated time
# then runs slower than ``speedup`` times the wall clock, and a client timed by the
# vehicle's clock stays in step with it. Without (the default), it catches up, serving its
# sockets every _BATCH_WALL_S, so that on average it keeps ``speedup``, which a client
# timed by the wall clock (the bridge: its run's speed) relies on.
MAX_BEHIND_WALL_S = 0.05


@dataclass(frozen=True)
class BadInputCounts:
    """How much bad input the vehicle has ignored or NACKed, by kind."""

    garbage: int = 0
    bad_crc: int = 0
    malformed: int = 0
    unknown_message: int = 0
    bad_signature: int = 0
    wrong_target: int = 0
    invalid_setpoint: int = 0
    unsupported_setpoint: int = 0
    ignored_setpoint: int = 0
    nacked_command: int = 0
    handler_error: int = 0


@dataclass(frozen=True)
class VehicleSnapshot:
    """The vehicle's true state at ``sim_time_s`` (no sensor noise)."""

    sim_time_s: float
    sysid: int
    custom_mode: int
    mode_name: str
    armed: bool
    landed: bool
    ekf_ready: bool
    booted: bool
    system_status: int
    failsafe: bool
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    yaw_rad: float
    links: int
    counts: BadInputCounts
    setpoints_received: int = 0  # SET_POSITION_TARGET_LOCAL_NED for this vehicle, so far
    last_setpoint_s: float = 0.0  # simulated time the newest of them arrived
    commands_received: int = 0  # COMMAND_LONG for this vehicle, so far
    last_command_s: float = 0.0


class _State(Enum):
    NEW = "new"
    RUNNING = "running"
    CLOSED = "closed"


class VehicleSim:
    """One simulated vehicle serving MAVLink from a background thread.

    Entering binds the sockets (so :attr:`endpoints` holds the real ports, also for
    port 0) and starts the thread; leaving stops and joins it and closes every socket.
    A VehicleSim runs once: entering it again raises :class:`SimStateError`.
    """

    def __init__(self, config: SimConfig | None = None) -> None:
        self.config = config if config is not None else SimConfig()
        self._state = _State.NEW
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._snapshot: VehicleSnapshot | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self._transport: Transport | None = None
        self._vehicle: Vehicle | None = None
        self.endpoints: tuple[Endpoint, ...] = ()
        self.pushing: tuple[Endpoint, ...] = ()

    def __enter__(self) -> VehicleSim:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close(raise_error=exc is None)

    @property
    def sysid(self) -> int:
        return self.config.resolved_sysid

    def endpoint(self, scheme: str) -> Endpoint:
        for ep in self.endpoints:
            if ep.scheme == scheme:
                return ep
        raise SimStateError(
            f"no {scheme} endpoint: listening on {', '.join(map(str, self.endpoints))}"
        )

    @property
    def tcp_port(self) -> int:
        return self.endpoint("tcp").port

    @property
    def udp_port(self) -> int:
        return self.endpoint("udp").port

    @property
    def address(self) -> str:
        """The first endpoint as ``tcp:HOST:PORT`` (what pymavlink's mavutil accepts)."""
        if not self.endpoints:
            raise SimStateError("vehicle sim is not running")
        return str(self.endpoints[0])

    def start(self) -> None:
        if self._state is not _State.NEW:
            raise SimStateError(f"vehicle sim already {self._state.value}: it runs once")
        cfg = self.config
        vehicle = Vehicle(
            PERSONALITIES[cfg.personality],
            cfg.resolved_sysid,
            cfg.home,
            cfg.boot_times,
            cfg.resolved_model,
            dict(cfg.params),
            cfg.signing_key,
        )
        self._transport = Transport(cfg.resolved_listen, vehicle.new_link, vehicle.closed_link,
                                    cfg.resolved_push)
        self._vehicle = vehicle
        self.endpoints = tuple(self._transport.bound)
        self.pushing = tuple(self._transport.pushing)
        self._publish()
        self._state = _State.RUNNING
        self._thread = threading.Thread(
            target=self._run, name=f"vehicle-sim-{cfg.resolved_sysid}", daemon=True
        )
        self._thread.start()

    def close(self, raise_error: bool = True) -> None:
        """Stop the thread and close the sockets; idempotent. Re-raises a loop crash."""
        if self._state is _State.RUNNING:
            self._stop.set()
            assert self._transport is not None and self._thread is not None
            self._transport.wake()
            self._thread.join(timeout=10.0)
            if self._thread.is_alive():
                raise SimStateError("vehicle sim loop did not stop within 10 s")
        self._state = _State.CLOSED
        if raise_error and self._error is not None:
            raise SimStateError(f"vehicle sim loop crashed: {self._error!r}") from self._error

    def snapshot(self) -> VehicleSnapshot:
        """The latest state, published by the loop after every batch of steps."""
        with self._cond:
            if self._error is not None:
                raise SimStateError(f"vehicle sim loop crashed: {self._error!r}")
            if self._snapshot is None:
                raise SimStateError("vehicle sim has not started")
            return self._snapshot

    def wait_for(
        self, predicate: Callable[[VehicleSnapshot], bool], timeout_s: float
    ) -> VehicleSnapshot:
        """Block until ``predicate(snapshot)`` holds; TimeoutError after ``timeout_s`` wall s."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while True:
                snap = self.snapshot()
                if predicate(snap):
                    return snap
                left = deadline - time.monotonic()
                if left <= 0 or self._state is not _State.RUNNING:
                    raise TimeoutError(f"condition not met within {timeout_s} s; last: {snap}")
                self._cond.wait(left)

    # -- the loop thread -------------------------------------------------------------

    def _publish(self) -> None:
        v = self._vehicle
        assert v is not None
        ap = v.autopilot
        s = ap.state
        counts = BadInputCounts(**{name: v.counts.get(name, 0) for name in COUNT_NAMES})
        snap = VehicleSnapshot(
            sim_time_s=ap.time_s,
            sysid=v.sysid,
            custom_mode=ap.mode.custom_mode,
            mode_name=ap.mode.name,
            armed=ap.armed,
            landed=ap.landed,
            ekf_ready=ap.ekf_ready,
            booted=ap.booted,
            system_status=ap.system_status,
            failsafe=ap.failsafe,
            position_ned_m=s.position_ned_m,
            velocity_ned_m_s=s.velocity_ned_m_s,
            yaw_rad=s.yaw_rad,
            links=v.link_count,
            counts=counts,
            setpoints_received=v.rx_setpoints,
            last_setpoint_s=v.rx_setpoint_s,
            commands_received=v.rx_commands,
            last_command_s=v.rx_command_s,
        )
        with self._cond:
            self._snapshot = snap
            self._cond.notify_all()

    def _run(self) -> None:
        vehicle, transport = self._vehicle, self._transport
        assert vehicle is not None and transport is not None
        dt_s = 1.0 / self.config.physics_rate_hz
        speedup = self.config.speedup
        try:
            # ArduPilot SITL boots only once its first client has connected (SERIAL0 is
            # "tcp:0:wait"): the vehicle's clock starts then, as the reference's did.
            while self.config.waits_for_client and not vehicle.link_count \
                    and not self._stop.is_set():
                for link, data in transport.poll(0.05):
                    vehicle.receive(link, data)
                transport.flush()
            wall0 = time.monotonic()
            while not self._stop.is_set():
                behind_s = time.monotonic() - wall0 - vehicle.autopilot.time_s / speedup
                if self.config.slip and behind_s > MAX_BEHIND_WALL_S:
                    wall0 += behind_s - MAX_BEHIND_WALL_S
                target_s = (time.monotonic() - wall0) * speedup
                batch_end = time.monotonic() + _BATCH_WALL_S
                steps = 0
                while vehicle.autopilot.time_s + dt_s <= target_s + 1e-9:
                    vehicle.step(dt_s)
                    steps += 1
                    if steps % 16 == 0 and time.monotonic() > batch_end:
                        break  # behind the wall clock: serve the sockets, then catch up
                # Publish before flushing, so a client that sees a reply also sees its effect.
                if steps:
                    self._publish()
                transport.flush()
                ahead_s = vehicle.autopilot.time_s + dt_s - (time.monotonic() - wall0) * speedup
                received = transport.poll(min(max(ahead_s / speedup, 0.0), 0.05))
                for link, data in received:
                    vehicle.receive(link, data)
                if received:
                    self._publish()
                transport.flush()
        except BaseException as exc:  # recorded, logged and re-raised by close()
            _LOG.exception("vehicle sim loop crashed")
            with self._cond:
                self._error = exc
                self._cond.notify_all()
        finally:
            transport.close()


class Fleet:
    """Several vehicles in one process, one set of sockets each (``--count N``)."""

    def __init__(self, configs: Sequence[SimConfig]) -> None:
        self.sims = [VehicleSim(c) for c in configs]
        self._stack = contextlib.ExitStack()

    @staticmethod
    def configs(base: SimConfig, count: int) -> list[SimConfig]:
        """``count`` configs from ``base``: instances, sysids and non-zero ports step on."""
        if not 1 <= count <= 250:
            raise SimConfigError(f"count: expected 1..250, found {count}")
        out = []
        for k in range(count):
            listen = tuple(
                Endpoint(e.scheme, e.host, e.port + 10 * k if e.port else 0) for e in base.listen
            )
            sysid = base.sysid + k if base.sysid is not None else None
            push = None if base.push is None else tuple(
                Endpoint(e.scheme, e.host, e.port + k) for e in base.push)  # PX4: +1 each
            out.append(replace(base, instance=base.instance + k, sysid=sysid, listen=listen,
                               push=push))
        return out

    def __enter__(self) -> Fleet:
        with self._stack:
            for sim in self.sims:
                self._stack.enter_context(sim)
            self._stack = self._stack.pop_all()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self._stack.close()


# -- command line ------------------------------------------------------------------------


@contextlib.contextmanager
def _stop_on_signals(stop: threading.Event) -> Iterator[None]:
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, handler) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    """Run ``corral vehicle-sim``; returns the exit status (2 for bad arguments)."""
    try:
        ns = build_parser(__doc__.split("\n\n")[0]).parse_args(argv)
        logging.basicConfig(level=ns.log_level, format="%(levelname)s %(name)s: %(message)s")
        base = config_from_args(ns)
        configs = Fleet.configs(base, ns.count)
        stop = threading.Event()
        with _stop_on_signals(stop), Fleet(configs) as fleet:
            for sim in fleet.sims:
                where = " ".join(str(e) for e in sim.endpoints)
                if sim.pushing:
                    where += ", sending to " + " ".join(str(e) for e in sim.pushing)
                print(
                    f"vehicle-sim: sysid {sim.sysid} ({sim.config.personality}) listening on {where}"
                )
            sys.stdout.flush()
            while not stop.wait(0.2):
                for sim in fleet.sims:
                    sim.snapshot()  # surfaces a crashed loop as SimStateError
    except SystemExit as exc:  # --help / --version
        return int(exc.code or 0)
    except (UsageError, SimConfigError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except SimStateError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

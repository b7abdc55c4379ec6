"""Configuration of a simulated vehicle, and its command-line form.

:class:`SimConfig` is validated once, on construction, and never changes; the
``corral vehicle-sim`` flags map onto it in :func:`config_from_args`. Errors are
:class:`SimConfigError` with one line that names the setting, the expected range and
what was found.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import math
from dataclasses import dataclass, field
from pathlib import Path

from sim_plant._boot import BootTimes
from sim_plant._errors import SimConfigError
from sim_plant._links import Endpoint
from sim_plant._personality import PERSONALITIES, Personality
from sim_plant._telemetry import Geo
from sim_plant._tracking import TRACKING_MODELS, tracking_params
from sim_plant.multirotor import MultirotorParams

__all__ = [
    "CMAC_HOME",
    "SimConfig",
    "UsageError",
    "build_parser",
    "config_from_args",
    "read_signing_key",
]

CMAC_HOME = Geo(-35.363261, 149.165230, 584.0)  # ArduPilot SITL's default location


@dataclass(frozen=True)
class SimConfig:
    """Everything one simulated vehicle needs; validated on construction."""

    instance: int = 0
    sysid: int | None = None  # default: instance + 1
    listen: tuple[Endpoint, ...] = ()  # default: tcp and udp on 127.0.0.1:base_port+10*instance
    base_port: int = 5760
    speedup: float = 1.0
    home: Geo = CMAC_HOME
    ekf_delay_s: float | None = None  # default: the personality's (fast, or real)
    personality: str = "arducopter"
    signing_key: bytes | None = None
    model: MultirotorParams = field(default_factory=MultirotorParams)
    params: tuple[tuple[str, float], ...] = ()
    physics_rate_hz: float = 400.0
    boot_delay_s: float | None = None  # default: the personality's (ArduCopter 2.45 s)
    gps_delay_s: float | None = None  # default: the real share of the EKF delay
    realistic: bool = False  # the real EKF and GPS delays (ArduCopter 41.6 s, 20.0 s)
    tracking: str | None = None  # default: the personality's model (sim_plant._tracking)
    push: tuple[Endpoint, ...] | None = None  # default: PX4 udp:127.0.0.1:14540+instance
    wait_for_client: bool | None = None  # default: ArduCopter yes (SITL's SERIAL0), PX4 no
    slip: bool = False  # behind the wall clock: slip (True) or catch up (see vehicle_sim)

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 254:
            raise SimConfigError(f"instance: expected 0..254, found {self.instance}")
        if self.sysid is not None and not 1 <= self.sysid <= 255:
            raise SimConfigError(f"sysid: expected 1..255, found {self.sysid}")
        if not 1 <= self.base_port + 10 * self.instance <= 65535:
            raise SimConfigError(f"base port {self.base_port} + 10 * instance is not a port")
        if not (math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0):
            raise SimConfigError(f"speedup: expected 0 < X <= 1000, found {self.speedup}")
        for name, value in (("ekf delay", self.ekf_delay_s), ("gps delay", self.gps_delay_s),
                            ("boot delay", self.boot_delay_s)):
            if value is not None and not (math.isfinite(value) and 0.0 <= value <= 3600.0):
                raise SimConfigError(f"{name}: expected 0..3600 s, found {value}")
        if self.tracking is not None and self.tracking not in TRACKING_MODELS:
            raise SimConfigError(f"tracking: expected one of {', '.join(TRACKING_MODELS)}, "
                                 f"found {self.tracking!r}")
        for ep in self.push or ():
            if ep.scheme != "udp" or not ep.port:
                raise SimConfigError(f"push: expected udp:HOST:PORT with a port, found {ep}")
        if self.personality not in PERSONALITIES:
            known = ", ".join(sorted(PERSONALITIES))
            raise SimConfigError(
                f"personality: expected one of {known}, found {self.personality!r}"
            )
        if self.signing_key is not None and len(self.signing_key) != 32:
            raise SimConfigError(f"signing key: expected 32 bytes, found {len(self.signing_key)}")
        if not (math.isfinite(self.physics_rate_hz) and 50.0 <= self.physics_rate_hz <= 2000.0):
            raise SimConfigError(
                f"physics rate: expected 50..2000 Hz, found {self.physics_rate_hz}"
            )
        h = self.home
        if not (-90.0 <= h.lat_deg <= 90.0 and -180.0 <= h.lon_deg <= 180.0):
            raise SimConfigError(f"home: latitude/longitude out of range: {h.lat_deg}, {h.lon_deg}")
        if not math.isfinite(h.alt_m) or abs(h.alt_m) > 10000.0:
            raise SimConfigError(f"home: altitude {h.alt_m} m out of range")

    @property
    def persona(self) -> Personality:
        return PERSONALITIES[self.personality]

    @property
    def boot_times(self) -> BootTimes:
        """When this vehicle leaves BOOT, has GPS and home, and a position estimate."""
        return self.persona.boot.times(self.boot_delay_s, self.gps_delay_s, self.ekf_delay_s,
                                       self.realistic)

    @property
    def resolved_model(self) -> MultirotorParams:
        """``model`` with the tracking model's response (``tracking`` or the personality's)."""
        return tracking_params(self.tracking or self.persona.tracking, self.model)

    @property
    def waits_for_client(self) -> bool:
        """Whether the clock starts only at the first connection (ArduCopter SITL's boot
        waits for its first client on SERIAL0, TCP 5760; PX4 SITL boots at once)."""
        if self.wait_for_client is not None:
            return self.wait_for_client
        return not self.persona.is_px4

    @property
    def resolved_push(self) -> tuple[Endpoint, ...]:
        """Where the vehicle sends MAVLink from boot (PX4's offboard link: 14540+instance)."""
        if self.push is not None:
            return self.push
        port = self.persona.default_push_port
        return (Endpoint("udp", "127.0.0.1", port + self.instance),) if port else ()

    @property
    def resolved_sysid(self) -> int:
        return self.sysid if self.sysid is not None else self.instance + 1

    @property
    def resolved_listen(self) -> tuple[Endpoint, ...]:
        if self.listen:
            return self.listen
        port = self.base_port + 10 * self.instance
        return (Endpoint("tcp", "127.0.0.1", port), Endpoint("udp", "127.0.0.1", port))


class UsageError(Exception):
    """A command-line argument argparse itself refused."""

    pass


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UsageError(message)


def _floats(text: str, n: int, what: str) -> tuple[float, ...]:
    parts = text.split(",")
    try:
        values = tuple(float(p) for p in parts)
    except ValueError:
        raise SimConfigError(
            f"{what}: expected {n} comma-separated numbers, found {text!r}"
        ) from None
    if len(values) != n or not all(math.isfinite(v) for v in values):
        raise SimConfigError(f"{what}: expected {n} finite comma-separated numbers, found {text!r}")
    return values


def read_signing_key(path: Path) -> bytes:
    """A key file holds 32 raw bytes, 64 hex digits, or a passphrase (SHA-256, as MAVProxy)."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise SimConfigError(f"signing key {path}: {exc.strerror or exc}") from None
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", "replace").strip()
    if not text:
        raise SimConfigError(f"signing key {path}: file is empty")
    if len(text) == 64:
        with contextlib.suppress(ValueError):
            return bytes.fromhex(text)
    return hashlib.sha256(text.encode("utf-8")).digest()


def build_parser(description: str) -> _Parser:
    p = _Parser(prog="corral vehicle-sim", description=description)
    p.add_argument(
        "--instance", type=int, default=0, help="SITL instance: port 5760+10*N, sysid N+1"
    )
    p.add_argument("--count", type=int, default=1, help="run N vehicles in this process")
    p.add_argument("--sysid", type=int, help="MAVLink system id (default instance+1)")
    p.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="URL",
        help="tcp:HOST:PORT or udp:HOST:PORT (repeatable; port 0 = any free port)",
    )
    p.add_argument("--base-port", type=int, default=5760, help="port of instance 0 (default 5760)")
    p.add_argument("--speedup", type=float, default=1.0, help="simulated seconds per wall second")
    p.add_argument("--home", default="-35.363261,149.165230,584", metavar="LAT,LON,ALT")
    p.add_argument(
        "--ekf-delay",
        type=float,
        metavar="S",
        help="simulated seconds until the EKF has a position estimate and the vehicle arms "
        "(default: ArduCopter 5, PX4 4.3; --realistic: ArduCopter 41.6)",
    )
    p.add_argument("--gps-delay", type=float, metavar="S",
                   help="simulated seconds until GPS fix, EKF origin and home "
                   "(default: its real share of the EKF delay; ArduCopter really 20.0)")
    p.add_argument("--boot-delay", type=float, metavar="S",
                   help="simulated seconds until booted (ArduCopter: HEARTBEAT BOOT, and a "
                   "mode set meanwhile reverts then; default 2.45)")
    p.add_argument("--realistic", action="store_true",
                   help="the real autopilot's EKF and GPS delays (ArduCopter: armable at 41.6 s)")
    p.add_argument("--tracking", choices=sorted(TRACKING_MODELS),
                   help="velocity response model (default: the personality's, fitted to it)")
    p.add_argument("--push", action="append", default=None, metavar="URL",
                   help="udp:HOST:PORT to send MAVLink to from boot (repeatable; 'none' for no "
                   "push; default: PX4 udp:127.0.0.1:14540+instance, ArduCopter none)")
    p.add_argument("--no-wait", action="store_true",
                   help="start the clock at once (default: ArduCopter boots at its first "
                   "connection, as ArduPilot SITL waits for its first client; PX4 at once)")
    p.add_argument("--personality", choices=sorted(PERSONALITIES), default="arducopter")
    p.add_argument("--signing-key", type=Path, metavar="FILE", help="enable MAVLink 2 signing")
    p.add_argument("--seed", type=int, default=0, help="seed for wind gusts and sensor noise")
    p.add_argument("--wind", default="0,0,0", metavar="N,E,D", help="mean wind, m/s")
    p.add_argument("--gust", type=float, default=0.0, metavar="STD", help="gust std dev, m/s")
    p.add_argument("--noise", type=float, default=0.0, metavar="STD_M", help="position noise, m")
    p.add_argument(
        "--param",
        action="append",
        default=[],
        metavar="NAME=VALUE",
        help="initial parameter value (repeatable)",
    )
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p  # fmt: skip


def config_from_args(ns: argparse.Namespace) -> SimConfig:
    lat, lon, alt = _floats(ns.home, 3, "--home")
    wind = _floats(ns.wind, 3, "--wind")
    params = []
    for item in ns.param:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise SimConfigError(f"--param: expected NAME=VALUE, found {item!r}")
        params.append((name.strip(), _floats(value, 1, f"--param {name}")[0]))
    model = MultirotorParams(
        wind_ned_m_s=(wind[0], wind[1], wind[2]),
        gust_std_m_s=ns.gust,
        position_noise_std_m=ns.noise,
        velocity_noise_std_m_s=ns.noise / 2.0,
        seed=ns.seed,
    )
    push: tuple[Endpoint, ...] | None = None
    if ns.push is not None:
        push = () if ns.push == ["none"] else tuple(Endpoint.parse(u) for u in ns.push)
    return SimConfig(
        instance=ns.instance,
        sysid=ns.sysid,
        listen=tuple(Endpoint.parse(u) for u in ns.listen),
        base_port=ns.base_port,
        speedup=ns.speedup,
        home=Geo(lat, lon, alt),
        ekf_delay_s=ns.ekf_delay,
        gps_delay_s=ns.gps_delay,
        boot_delay_s=ns.boot_delay,
        realistic=ns.realistic,
        tracking=ns.tracking,
        push=push,
        wait_for_client=False if ns.no_wait else None,
        personality=ns.personality,
        signing_key=read_signing_key(ns.signing_key) if ns.signing_key else None,
        model=model,
        params=tuple(params),
    )

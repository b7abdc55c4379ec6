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

from sim_plant._errors import SimConfigError
from sim_plant._links import Endpoint
from sim_plant._personality import PERSONALITIES
from sim_plant._telemetry import Geo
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
    ekf_delay_s: float = 5.0
    personality: str = "arducopter"
    signing_key: bytes | None = None
    model: MultirotorParams = field(default_factory=MultirotorParams)
    params: tuple[tuple[str, float], ...] = ()
    physics_rate_hz: float = 400.0

    def __post_init__(self) -> None:
        if not 0 <= self.instance <= 254:
            raise SimConfigError(f"instance: expected 0..254, found {self.instance}")
        if self.sysid is not None and not 1 <= self.sysid <= 255:
            raise SimConfigError(f"sysid: expected 1..255, found {self.sysid}")
        if not 1 <= self.base_port + 10 * self.instance <= 65535:
            raise SimConfigError(f"base port {self.base_port} + 10 * instance is not a port")
        if not (math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0):
            raise SimConfigError(f"speedup: expected 0 < X <= 1000, found {self.speedup}")
        if not (math.isfinite(self.ekf_delay_s) and 0.0 <= self.ekf_delay_s <= 3600.0):
            raise SimConfigError(f"ekf delay: expected 0..3600 s, found {self.ekf_delay_s}")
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
        default=5.0,
        metavar="S",
        help="simulated seconds until the EKF has a position estimate",
    )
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
    return SimConfig(
        instance=ns.instance,
        sysid=ns.sysid,
        listen=tuple(Endpoint.parse(u) for u in ns.listen),
        base_port=ns.base_port,
        speedup=ns.speedup,
        home=Geo(lat, lon, alt),
        ekf_delay_s=ns.ekf_delay,
        personality=ns.personality,
        signing_key=read_signing_key(ns.signing_key) if ns.signing_key else None,
        model=model,
        params=tuple(params),
    )

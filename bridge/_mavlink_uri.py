"""MAVLink plant URIs: their syntax, parsed once into a :class:`LinkSpec`.

URIs (query parameters are optional; unknown ones are errors)::

    mavlink+tcp://HOST:PORT?sysid=N                  ArduPilot SITL: tcp 127.0.0.1:5760
    mavlink+udp://HOST:PORT?mode=udpin               listen (default; PX4 SITL's offboard
                                                     link sends to 14540: 0.0.0.0:14540)
    mavlink+udp://HOST:PORT?mode=udpout              send to HOST:PORT first (vehicle-sim)
    mavlink+serial:///dev/ttyACM0?baud=921600        a flight controller's serial port
    ... &source_system=255&source_component=191      our own ids (MAV_COMP_ID_ONBOARD_COMPUTER)
    ... &key=/path/to/keyfile                        MAVLink 2 signing (32 bytes, 64 hex
                                                     digits, or a passphrase as MAVProxy)

``sysid`` is the vehicle's system id: the link talks to that vehicle only (without it,
to the first autopilot it hears). A bad URI raises :class:`~agent.errors.PlantError`
naming what is wrong, before anything is opened or sent.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Final
from urllib.parse import parse_qsl, urlsplit

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from agent.errors import PlantError

__all__ = ["LinkSpec", "parse_uri"]

_QUERY_KEYS = frozenset({"sysid", "mode", "baud", "source_system", "source_component", "key"})
#: our own system id: a ground station's by convention (ArduPilot's SYSID_MYGCS default)
_SOURCE_SYSTEM: Final = 255
_SOURCE_COMPONENT: Final[int] = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER


@dataclass(frozen=True)
class LinkSpec:
    """A parsed plant URI."""

    uri: str
    transport: str  # "tcp" | "udpin" | "udpout" | "serial"
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 115200
    sysid: int | None = None
    source_system: int = _SOURCE_SYSTEM
    source_component: int = _SOURCE_COMPONENT
    signing_key: bytes | None = None

    def describe(self) -> str:
        if self.transport == "serial":
            return f"serial {self.device} at {self.baud} baud"
        return f"{self.transport} {self.host}:{self.port}"


def _read_key(uri: str, path: str) -> bytes:
    """The key file format is the simulator's (32 raw bytes, 64 hex digits, or a
    passphrase hashed with SHA-256 as MAVProxy does): one reader for both ends."""
    from sim_plant._errors import SimPlantError  # the simulator only when a key is given
    from sim_plant.vehicle_sim import read_signing_key

    try:
        return read_signing_key(Path(path))
    except SimPlantError as exc:
        raise PlantError(f"plant {uri!r}: {exc}") from None


def parse_uri(uri: str) -> LinkSpec:
    """Parse a ``mavlink+...`` URI; raises PlantError naming what is wrong."""

    def bad(msg: str) -> PlantError:
        return PlantError(f"plant {uri!r}: {msg}")

    try:
        parts = urlsplit(uri)
        port = parts.port
    except ValueError as exc:
        raise bad(f"not a URI ({exc})") from None
    scheme = parts.scheme
    query = dict(parse_qsl(parts.query, keep_blank_values=True, strict_parsing=False))
    unknown = sorted(set(query) - _QUERY_KEYS)
    if unknown:
        raise bad(f"unknown parameter {unknown[0]!r} (known: {', '.join(sorted(_QUERY_KEYS))})")
    if parts.fragment:
        raise bad("a fragment (#...) means nothing here")

    def integer(name: str, lo: int, hi: int, default: int | None) -> int | None:
        if name not in query:
            return default
        try:
            value = int(query[name])
        except ValueError:
            raise bad(f"{name}: expected an integer, found {query[name]!r}") from None
        if not lo <= value <= hi:
            raise bad(f"{name}: expected {lo}..{hi}, found {value}")
        return value

    sysid = integer("sysid", 1, 255, None)
    src_sys = integer("source_system", 1, 255, _SOURCE_SYSTEM)
    src_comp = integer("source_component", 1, 255, _SOURCE_COMPONENT)
    assert src_sys is not None and src_comp is not None
    key = _read_key(uri, query["key"]) if "key" in query else None
    common: dict[str, Any] = {"uri": uri, "sysid": sysid, "source_system": src_sys,
                              "source_component": src_comp, "signing_key": key}
    if scheme in ("mavlink+tcp", "mavlink+udp"):
        if "baud" in query:
            raise bad("baud is for mavlink+serial")
        if not parts.hostname or port is None or parts.path not in ("", "/"):
            raise bad("expected HOST:PORT, e.g. mavlink+tcp://127.0.0.1:5760")
        if port == 0:
            raise bad("port 0 is not a vehicle's port")
        if scheme == "mavlink+tcp":
            if "mode" in query:
                raise bad("mode is for mavlink+udp (udpin or udpout)")
            return LinkSpec(transport="tcp", host=parts.hostname, port=port, **common)
        mode = query.get("mode", "udpin")
        if mode not in ("udpin", "udpout"):
            raise bad(f"mode: expected udpin or udpout, found {mode!r}")
        return LinkSpec(transport=mode, host=parts.hostname, port=port, **common)
    if scheme == "mavlink+serial":
        if parts.netloc or not parts.path.startswith("/"):
            raise bad("expected mavlink+serial:///dev/DEVICE?baud=N")
        if "mode" in query:
            raise bad("mode is for mavlink+udp (udpin or udpout)")
        baud = integer("baud", 50, 20_000_000, 115200)
        assert baud is not None
        return LinkSpec(transport="serial", device=parts.path, baud=baud, **common)
    raise bad("expected mavlink+tcp://, mavlink+udp:// or mavlink+serial://")

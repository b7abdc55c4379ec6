"""The simulated autopilot's parameter table, as PARAM_VALUE / PARAM_SET see it.

ArduPilot sends every value as a float cast from the integer ("C cast" encoding);
PX4 copies an integer's four bytes into the float field ("bytewise" encoding). The
table keeps Python numbers and converts only at the wire, in :meth:`ParamTable.encode`
and :meth:`ParamTable.decode`.

Threading: owned by the simulator's loop thread.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass
from enum import Enum

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_plant._errors import SimConfigError

__all__ = ["ParamEncoding", "ParamSpec", "ParamTable", "ParamType"]


class ParamType(Enum):
    """MAVLink MAV_PARAM_TYPE values used here."""

    INT8 = mavlink.MAV_PARAM_TYPE_INT8
    INT16 = mavlink.MAV_PARAM_TYPE_INT16
    INT32 = mavlink.MAV_PARAM_TYPE_INT32
    REAL32 = mavlink.MAV_PARAM_TYPE_REAL32


class ParamEncoding(Enum):
    C_CAST = "c_cast"
    BYTEWISE = "bytewise"


@dataclass(frozen=True)
class ParamSpec:
    """One parameter: name (<= 16 chars), type, default and inclusive range."""

    name: str
    type: ParamType
    default: float
    minimum: float
    maximum: float

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= 16:
            raise SimConfigError(f"parameter name {self.name!r}: expected 1..16 characters")
        if not self.minimum <= self.default <= self.maximum:
            raise SimConfigError(f"parameter {self.name}: default outside its range")


class ParamTable:
    """Named values with types and ranges; iteration order is the wire index order."""

    def __init__(self, specs: tuple[ParamSpec, ...], encoding: ParamEncoding) -> None:
        names = [s.name for s in specs]
        if len(set(names)) != len(names):
            raise SimConfigError("parameter table: duplicate names")
        self._specs = {s.name: s for s in specs}
        self._order = names
        self._values = {s.name: s.default for s in specs}
        self._encoding = encoding

    def __len__(self) -> int:
        return len(self._order)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._order)

    def get(self, name: str) -> float:
        """The current value; raises KeyError for an unknown name."""
        return self._values[name]

    def index(self, name: str) -> int:
        return self._order.index(name)

    def name_at(self, index: int) -> str | None:
        return self._order[index] if 0 <= index < len(self._order) else None

    def spec(self, name: str) -> ParamSpec | None:
        return self._specs.get(name)

    def set(self, name: str, value: float) -> str | None:
        """Set a value; returns None on success or a one-line reason it was refused."""
        spec = self._specs.get(name)
        if spec is None:
            return f"unknown parameter {name!r}"
        if not math.isfinite(value):
            return f"{name}: non-finite value"
        if spec.type is not ParamType.REAL32:
            if value != round(value):
                return f"{name}: expected an integer, found {value!r}"
            value = float(round(value))
        if not spec.minimum <= value <= spec.maximum:
            return f"{name}: {value:g} outside [{spec.minimum:g}, {spec.maximum:g}]"
        self._values[name] = value
        return None

    def encode(self, name: str) -> tuple[float, int]:
        """The wire ``(param_value, param_type)`` for a parameter."""
        spec = self._specs[name]
        value = self._values[name]
        if spec.type is ParamType.REAL32 or self._encoding is ParamEncoding.C_CAST:
            return float(value), spec.type.value
        raw = struct.pack("<i", int(value))
        return float(struct.unpack("<f", raw)[0]), spec.type.value

    def decode(self, name: str, wire_value: float) -> float:
        """Inverse of :meth:`encode` for a PARAM_SET value (NaN stays NaN)."""
        spec = self._specs.get(name)
        if spec is None or spec.type is ParamType.REAL32 or self._encoding is ParamEncoding.C_CAST:
            return wire_value
        raw = struct.pack("<f", wire_value)
        return float(struct.unpack("<i", raw)[0])

"""Wire records: what agents say to each other, and what a session records.

Every record is a small frozen dataclass with a schema version. The same bytes travel
on Zenoh and are stored in MCAP (JSON, schema encoding ``jsonschema``), so a recorder
writes what it receives without re-encoding it, and Foxglove opens the file.

Times are integers in nanoseconds (``stamp_ns``): simulated time from the start of the
run for ``corral sim`` and lockstep swarms, wall-clock UNIX time for realtime swarms.
State vectors (``x``, ``eta``, ``v``, ``position``) are in the scenario's own units.

Key expressions (and MCAP topics), under a swarm name ``<swarm>``::

    corral/<swarm>/beacon/<id>      Beacon        follower's event-triggered observer state
    corral/<swarm>/leader/<id>      LeaderState   leader's exosystem state, every tick
    corral/<swarm>/telemetry/<id>   Telemetry     follower's x, u, eta, weights, every tick
    corral/<swarm>/topology         TopologyEvent active graph, on every switch
    corral/<swarm>/clock            ClockTick     the clock's word to every agent
    corral/<swarm>/ack/<id>         Ack           an agent's word to the clock
    corral/<swarm>/alive/<id>       (liveliness token; recorded as Presence)
    corral/<swarm>/vehicle/<id>     VehicleState  a MAVLink follower's vehicle: pose, mode, battery
    corral/<swarm>/lifecycle/<id>   Lifecycle     a vehicle follower's lifecycle transition
    corral/<swarm>/event/<id>       VehicleEvent  geofence, failsafe, operator command, autopilot text
    corral/<swarm>/cmd/<id>         Command       an operator's land / hold / kill for follower <id>

Decoding validates type, shape, finiteness and schema version, and raises
:class:`WireError`; callers on a control loop count and drop, they never re-raise.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass
from typing import Any, ClassVar, Final

from agent.errors import WireError
from agent.vehicle import Lifecycle as _Lifecycle

__all__ = [  # noqa: RUF022 (plain sorted(), as tests/unit/test_layout.py checks)
    "ACK_PHASES",
    "Ack",
    "Beacon",
    "CLOCK_PHASES",
    "COMMAND_ACTIONS",
    "ClockTick",
    "Command",
    "Dims",
    "ID_PATTERN",
    "LIFECYCLE_STATES",
    "LeaderState",
    "Lifecycle",
    "MAX_PAYLOAD_BYTES",
    "Presence",
    "Record",
    "SCHEMA_VERSION",
    "TRIGGER_REASONS",
    "Telemetry",
    "TopologyEvent",
    "VEHICLE_EVENTS",
    "VehicleEvent",
    "VehicleState",
    "decode",
    "decode_keyed",
    "encode",
    "json_schema",
    "key",
    "parse_key",
    "to_obj",
]

SCHEMA_VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 64 * 1024
#: an agent id (and a swarm name): a letter, then up to 63 letters, digits, _ or -
ID_PATTERN: Final = r"^[A-Za-z][A-Za-z0-9_\-]{0,63}$"
_ID_RE: Final = re.compile(ID_PATTERN)
TRIGGER_REASONS: Final = ("initial", "event", "periodic", "heartbeat")


def _vec(value: Any, field: str, dim: int | None) -> tuple[float, ...]:
    if not isinstance(value, list | tuple):
        raise WireError(f"{field}: expected a list of numbers, found {type(value).__name__}")
    out = []
    for item in value:
        if isinstance(item, bool) or not isinstance(item, int | float):
            raise WireError(f"{field}: expected numbers, found {type(item).__name__}")
        try:
            f = float(item)
        except OverflowError:  # a JSON integer of hundreds of digits
            raise WireError(f"{field}: entry out of range") from None
        if not math.isfinite(f):
            raise WireError(f"{field}: non-finite entry {item!r}")
        out.append(f)
    if dim is not None and len(out) != dim:
        raise WireError(f"{field}: expected {dim} entries, found {len(out)}")
    return tuple(out)


def _int(value: Any, field: str, minimum: int = 0) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise WireError(f"{field}: expected an integer, found {type(value).__name__}")
    if value < minimum or value > 2**63 - 1:
        raise WireError(f"{field}: {value} out of range")
    return value


def _ident(value: Any, field: str) -> str:
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise WireError(f"{field}: expected an agent id, found {value!r}")
    return value


def _text(value: Any, field: str, max_len: int) -> str:
    if not isinstance(value, str) or len(value) > max_len:
        raise WireError(f"{field}: expected a string of at most {max_len} characters, "
                        f"found {value!r:.80}")
    return value


def _choice(value: Any, field: str, options: tuple[str, ...]) -> str:
    if value not in options:
        raise WireError(f"{field}: expected one of {options}, found {value!r:.80}")
    return str(value)


def _num(value: Any, field: str) -> float:
    (f,) = _vec([value], field, 1)
    return f


def _bool(value: Any, field: str) -> bool:
    if not isinstance(value, bool):
        raise WireError(f"{field}: expected a boolean, found {type(value).__name__}")
    return value


@dataclass(frozen=True, slots=True)
class Beacon:
    """A follower's broadcast of its observer state ``eta`` (event-triggered)."""

    kind: ClassVar[str] = "beacon"
    agent_id: str
    seq: int
    tick: int
    stamp_ns: int
    eta: tuple[float, ...]
    position: tuple[float, ...]
    reason: str
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Beacon:
        reason = obj.get("reason")
        if reason not in TRIGGER_REASONS:
            raise WireError(f"reason: expected one of {TRIGGER_REASONS}, found {reason!r}")
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            seq=_int(obj.get("seq"), "seq"),
            tick=_int(obj.get("tick"), "tick"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            eta=_vec(obj.get("eta"), "eta", dims.eta if dims else None),
            position=_vec(obj.get("position"), "position", dims.position if dims else None),
            reason=reason,
        )


@dataclass(frozen=True, slots=True)
class LeaderState:
    """A leader's exosystem state ``v`` at ``stamp_ns`` (published every tick)."""

    kind: ClassVar[str] = "leader"
    agent_id: str
    seq: int
    tick: int
    stamp_ns: int
    v: tuple[float, ...]
    position: tuple[float, ...]
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> LeaderState:
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            seq=_int(obj.get("seq"), "seq"),
            tick=_int(obj.get("tick"), "tick"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            v=_vec(obj.get("v"), "v", dims.eta if dims else None),
            position=_vec(obj.get("position"), "position", dims.position if dims else None),
        )


@dataclass(frozen=True, slots=True)
class Telemetry:
    """A follower's state at the start of a control period and the input it applied.

    ``x`` is the plant state at ``stamp_ns``, ``u`` the input held over the period that
    starts there, ``eta`` the observer state at ``stamp_ns``, ``graph`` the name of the
    graph the follower used for that period and ``weights`` the coupling weight of each
    in-neighbour (sender id -> a_ij or b_ki) in it.
    """

    kind: ClassVar[str] = "telemetry"
    agent_id: str
    tick: int
    stamp_ns: int
    x: tuple[float, ...]
    u: tuple[float, ...]
    eta: tuple[float, ...]
    graph: str
    weights: tuple[tuple[str, float], ...]
    deadline_misses: int = 0
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Telemetry:
        raw_w = obj.get("weights")
        if not isinstance(raw_w, dict):
            raise WireError("weights: expected an object of sender -> weight")
        weights = []
        for sender, w in raw_w.items():
            (wf,) = _vec([w], f"weights.{sender}", 1)
            if wf < 0:
                raise WireError(f"weights.{sender}: negative weight {wf}")
            weights.append((_ident(sender, "weights key"), wf))
        graph = obj.get("graph")
        if not isinstance(graph, str) or len(graph) > 64:
            raise WireError(f"graph: expected a graph name, found {graph!r}")
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            tick=_int(obj.get("tick"), "tick"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            x=_vec(obj.get("x"), "x", dims.x if dims else None),
            u=_vec(obj.get("u"), "u", dims.u if dims else None),
            eta=_vec(obj.get("eta"), "eta", dims.eta if dims else None),
            graph=graph,
            weights=tuple(weights),
            deadline_misses=_int(obj.get("deadline_misses", 0), "deadline_misses"),
        )

    def to_obj(self) -> dict[str, Any]:
        obj = _plain(self)
        obj["weights"] = dict(self.weights)
        return obj


@dataclass(frozen=True, slots=True)
class TopologyEvent:
    """The active communication graph changed at ``stamp_ns`` (schedule or range)."""

    kind: ClassVar[str] = "topology"
    tick: int
    stamp_ns: int
    graph: str
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> TopologyEvent:
        graph = obj.get("graph")
        if not isinstance(graph, str) or len(graph) > 64:
            raise WireError(f"graph: expected a graph name, found {graph!r}")
        return cls(
            tick=_int(obj.get("tick"), "tick"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            graph=graph,
        )


CLOCK_PHASES: Final = ("trigger", "update", "start", "stop")
ACK_PHASES: Final = ("hello", "trigger", "done")


@dataclass(frozen=True, slots=True)
class ClockTick:
    """The clock's word to every agent (``corral/<swarm>/clock``).

    Lockstep: ``trigger`` (tick 0 only: check your trigger at t_0, broadcast, ack);
    ``update`` (advance period ``tick`` using exactly the beacons numbered ``seqs``, then
    check the trigger of the next period and ack); ``stop``. Realtime: ``start`` (run
    period k at wall time ``stamp_ns + k dt``), then ``stop``.
    """

    kind: ClassVar[str] = "clock"
    tick: int
    stamp_ns: int
    phase: str = "update"
    seqs: tuple[tuple[str, int], ...] = ()
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> ClockTick:
        raw = obj.get("seqs", {})
        if not isinstance(raw, dict):
            raise WireError("seqs: expected an object of agent id -> sequence number")
        phase = obj.get("phase")
        if phase not in CLOCK_PHASES:
            raise WireError(f"phase: expected one of {CLOCK_PHASES}, found {phase!r}")
        return cls(
            tick=_int(obj.get("tick"), "tick"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            phase=phase,
            seqs=tuple((_ident(k, "seqs key"), _int(v, f"seqs.{k}")) for k, v in raw.items()),
        )

    def to_obj(self) -> dict[str, Any]:
        obj = _plain(self)
        obj["seqs"] = dict(self.seqs)
        return obj


@dataclass(frozen=True, slots=True)
class Ack:
    """An agent's word to the clock (``corral/<swarm>/ack/<id>``): ``hello`` (subscribed
    and ready), ``trigger`` (period ``tick``'s trigger checked; ``seq`` is the number of
    its newest broadcast), ``done`` (last period finished). ``deadline_misses`` counts
    realtime loop overruns so far."""

    kind: ClassVar[str] = "ack"
    agent_id: str
    tick: int
    seq: int
    phase: str
    stamp_ns: int = 0
    deadline_misses: int = 0
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Ack:
        phase = obj.get("phase")
        if phase not in ACK_PHASES:
            raise WireError(f"phase: expected one of {ACK_PHASES}, found {phase!r}")
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            tick=_int(obj.get("tick"), "tick"),
            seq=_int(obj.get("seq"), "seq"),
            phase=phase,
            stamp_ns=_int(obj.get("stamp_ns", 0), "stamp_ns"),
            deadline_misses=_int(obj.get("deadline_misses", 0), "deadline_misses"),
        )


@dataclass(frozen=True, slots=True)
class Presence:
    """Recorded when an agent's liveliness token appears or goes (topic
    ``corral/<swarm>/alive/<id>``); ``stamp_ns`` is the run's time when it was seen."""

    kind: ClassVar[str] = "presence"
    agent_id: str
    alive: bool
    stamp_ns: int
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Presence:
        alive = obj.get("alive")
        if not isinstance(alive, bool):
            raise WireError("alive: expected a boolean")
        return cls(_ident(obj.get("agent_id"), "agent_id"), alive,
                   _int(obj.get("stamp_ns"), "stamp_ns"))


#: a vehicle follower's lifecycle states (agent.vehicle.Lifecycle), in order of a normal flight
LIFECYCLE_STATES: Final = tuple(s.value for s in _Lifecycle)
VEHICLE_EVENTS: Final = ("fence", "failsafe", "command", "warning", "statustext", "exit")
COMMAND_ACTIONS: Final = ("land", "hold", "kill")


@dataclass(frozen=True, slots=True)
class VehicleState:
    """A MAVLink follower's vehicle as its bridge last heard it (``vehicle/<id>``).

    Frames: ``position_ned_m`` and ``velocity_ned_m_s`` are in the swarm's NED frame
    (metres north, east, down of the scenario's origin; altitude is ``-down``);
    ``attitude_rad`` is roll, pitch, yaw (yaw from north, clockwise). ``battery_v`` < 0
    and ``battery_pct`` = -1 mean unknown; ``link_quality`` is the fraction of the
    vehicle's frames received (from sequence gaps); ``uid`` is AUTOPILOT_VERSION's uid in
    hex, or "" where the vehicle does not give one.
    """

    kind: ClassVar[str] = "vehicle"
    agent_id: str
    stamp_ns: int
    sysid: int
    autopilot: str
    uid: str
    lifecycle: str
    mode: str
    armed: bool
    position_ned_m: tuple[float, ...]
    velocity_ned_m_s: tuple[float, ...]
    attitude_rad: tuple[float, ...]
    battery_v: float = -1.0
    battery_pct: int = -1
    link_quality: float = 1.0
    telemetry_age_s: float = 0.0
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> VehicleState:
        sysid = _int(obj.get("sysid"), "sysid")
        if sysid > 255:
            raise WireError(f"sysid: {sysid} out of range")
        pct = obj.get("battery_pct", -1)
        if isinstance(pct, bool) or not isinstance(pct, int) or not -1 <= pct <= 100:
            raise WireError(f"battery_pct: expected -1..100, found {pct!r:.40}")
        quality = _num(obj.get("link_quality", 1.0), "link_quality")
        if not 0.0 <= quality <= 1.0:
            raise WireError(f"link_quality: expected 0..1, found {quality}")
        age = _num(obj.get("telemetry_age_s", 0.0), "telemetry_age_s")
        if age < 0:
            raise WireError(f"telemetry_age_s: negative {age}")
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            sysid=sysid,
            autopilot=_text(obj.get("autopilot"), "autopilot", 32),
            uid=_text(obj.get("uid"), "uid", 64),
            lifecycle=_choice(obj.get("lifecycle"), "lifecycle", LIFECYCLE_STATES),
            mode=_text(obj.get("mode"), "mode", 32),
            armed=_bool(obj.get("armed"), "armed"),
            position_ned_m=_vec(obj.get("position_ned_m"), "position_ned_m", 3),
            velocity_ned_m_s=_vec(obj.get("velocity_ned_m_s"), "velocity_ned_m_s", 3),
            attitude_rad=_vec(obj.get("attitude_rad"), "attitude_rad", 3),
            battery_v=_num(obj.get("battery_v", -1.0), "battery_v"),
            battery_pct=pct,
            link_quality=quality,
            telemetry_age_s=age,
        )


@dataclass(frozen=True, slots=True)
class Lifecycle:
    """A vehicle follower moved from ``previous`` to ``state`` (``lifecycle/<id>``)."""

    kind: ClassVar[str] = "lifecycle"
    agent_id: str
    stamp_ns: int
    state: str
    previous: str
    reason: str = ""
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Lifecycle:
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            state=_choice(obj.get("state"), "state", LIFECYCLE_STATES),
            previous=_choice(obj.get("previous"), "previous", LIFECYCLE_STATES),
            reason=_text(obj.get("reason", ""), "reason", 200),
        )


@dataclass(frozen=True, slots=True)
class VehicleEvent:
    """Something a vehicle follower's bridge did or saw (``event/<id>``): it stopped at
    the geofence, a failsafe fired, an operator command arrived, a warning, or a
    STATUSTEXT from the autopilot; or (``exit``, from ``corral swarm``) an agent's
    process left the run, and why."""

    kind: ClassVar[str] = "event"
    agent_id: str
    stamp_ns: int
    event: str
    detail: str
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> VehicleEvent:
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            event=_choice(obj.get("event"), "event", VEHICLE_EVENTS),
            detail=_text(obj.get("detail"), "detail", 200),
        )


@dataclass(frozen=True, slots=True)
class Command:
    """An operator's command to follower ``agent_id`` (``cmd/<id>``): ``land``, ``hold``
    (stop where it is and keep holding) or ``kill`` (disarm at once, even in the air)."""

    kind: ClassVar[str] = "cmd"
    agent_id: str
    stamp_ns: int
    action: str
    source: str = "operator"
    schema: int = SCHEMA_VERSION

    @classmethod
    def from_obj(cls, obj: dict[str, Any], dims: Dims | None = None) -> Command:
        return cls(
            agent_id=_ident(obj.get("agent_id"), "agent_id"),
            stamp_ns=_int(obj.get("stamp_ns"), "stamp_ns"),
            action=_choice(obj.get("action"), "action", COMMAND_ACTIONS),
            source=_text(obj.get("source", "operator"), "source", 64),
        )


Record = (Beacon | LeaderState | Telemetry | TopologyEvent | ClockTick | Ack | Presence
          | VehicleState | Lifecycle | VehicleEvent | Command)
_TYPES: Final[dict[str, type[Record]]] = {
    t.kind: t for t in (Beacon, LeaderState, Telemetry, TopologyEvent, ClockTick, Ack, Presence,
                        VehicleState, Lifecycle, VehicleEvent, Command)
}


@dataclass(frozen=True, slots=True)
class Dims:
    """Expected vector lengths, for decoders that know the scenario."""

    x: int | None = None
    u: int | None = None
    eta: int | None = None
    position: int | None = None


def _plain(rec: Record) -> dict[str, Any]:
    obj = {}
    for name in rec.__slots__:  # dataclass(slots=True): the fields, in order
        value = getattr(rec, name)
        obj[name] = list(value) if isinstance(value, tuple) else value
    return obj


def to_obj(rec: Record) -> dict[str, Any]:
    """The JSON object of a record (the ``to_obj`` method where a type has one)."""
    method = getattr(rec, "to_obj", None)
    return method() if method is not None else _plain(rec)  # type: ignore[no-any-return]


def encode(rec: Record) -> bytes:
    """Encode a record as compact JSON. Floats use the shortest repr that round-trips,
    so decoding gives back exactly the same numbers."""
    return json.dumps(to_obj(rec), separators=(",", ":"), allow_nan=False).encode()


def decode(kind: str, payload: bytes, dims: Dims | None = None) -> Record:
    """Decode and validate one record of ``kind``; raises :class:`WireError`."""
    cls = _TYPES.get(kind)
    if cls is None:
        raise WireError(f"unknown record kind {kind!r}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        obj = _JSON.decode(payload.decode("utf-8"))
    except (ValueError, UnicodeDecodeError, RecursionError) as exc:
        raise WireError(f"not valid JSON: {exc}") from None
    if not isinstance(obj, dict):
        raise WireError(f"expected a JSON object, found {type(obj).__name__}")
    version = obj.get("schema")
    if type(version) is not int or version != SCHEMA_VERSION:  # True == 1 in Python
        raise WireError(f"schema version {version!r}, expected {SCHEMA_VERSION}")
    return cls.from_obj(obj, dims)


def decode_keyed(k: str, payload: bytes, dims: Dims | None = None) -> tuple[str, str | None, Record]:
    """Decode a payload received on key expression ``k``: ``(kind, sender, record)``.
    The kind comes from the key, and a record's ``agent_id`` must be the key's id (an
    agent publishes only under its own id); raises :class:`WireError`."""
    _swarm, kind, sender = parse_key(k)
    if kind == "alive":
        raise WireError(f"{k}: liveliness keys carry no payload")
    rec = decode(kind, payload, dims)
    if sender is not None and getattr(rec, "agent_id", sender) != sender:
        raise WireError(f"agent_id {getattr(rec, 'agent_id', None)!r} differs from the "
                        f"key's {sender!r}")
    return kind, sender, rec


def _reject_constant(name: str) -> float:
    raise WireError(f"non-finite constant {name} in payload")


#: one decoder for every payload (``json.loads`` with an argument builds one per call)
_JSON: Final = json.JSONDecoder(parse_constant=_reject_constant)


_VEC = {"type": "array", "items": {"type": "number"}}
_COMMON = {"schema": {"type": "integer", "const": SCHEMA_VERSION}}
_SCHEMAS: Final[dict[str, dict[str, Any]]] = {
    "beacon": {
        "agent_id": {"type": "string"},
        "seq": {"type": "integer"},
        "tick": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "eta": _VEC,
        "position": _VEC,
        "reason": {"type": "string", "enum": list(TRIGGER_REASONS)},
    },
    "leader": {
        "agent_id": {"type": "string"},
        "seq": {"type": "integer"},
        "tick": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "v": _VEC,
        "position": _VEC,
    },
    "telemetry": {
        "agent_id": {"type": "string"},
        "tick": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "x": _VEC,
        "u": _VEC,
        "eta": _VEC,
        "graph": {"type": "string"},
        "weights": {"type": "object", "additionalProperties": {"type": "number"}},
        "deadline_misses": {"type": "integer"},
    },
    "presence": {
        "agent_id": {"type": "string"},
        "alive": {"type": "boolean"},
        "stamp_ns": {"type": "integer"},
    },
    "topology": {
        "tick": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "graph": {"type": "string"},
    },
    "clock": {
        "tick": {"type": "integer"},
        "stamp_ns": {"type": "integer"},
        "phase": {"type": "string", "enum": list(CLOCK_PHASES)},
        "seqs": {"type": "object", "additionalProperties": {"type": "integer"}},
    },
    "ack": {
        "agent_id": {"type": "string"},
        "tick": {"type": "integer"},
        "seq": {"type": "integer"},
        "phase": {"type": "string", "enum": list(ACK_PHASES)},
        "stamp_ns": {"type": "integer"},
        "deadline_misses": {"type": "integer"},
    },
    "vehicle": {
        "agent_id": {"type": "string"},
        "stamp_ns": {"type": "integer"},
        "sysid": {"type": "integer"},
        "autopilot": {"type": "string"},
        "uid": {"type": "string"},
        "lifecycle": {"type": "string", "enum": list(LIFECYCLE_STATES)},
        "mode": {"type": "string"},
        "armed": {"type": "boolean"},
        "position_ned_m": _VEC,
        "velocity_ned_m_s": _VEC,
        "attitude_rad": _VEC,
        "battery_v": {"type": "number"},
        "battery_pct": {"type": "integer"},
        "link_quality": {"type": "number"},
        "telemetry_age_s": {"type": "number"},
    },
    "lifecycle": {
        "agent_id": {"type": "string"},
        "stamp_ns": {"type": "integer"},
        "state": {"type": "string", "enum": list(LIFECYCLE_STATES)},
        "previous": {"type": "string", "enum": list(LIFECYCLE_STATES)},
        "reason": {"type": "string"},
    },
    "event": {
        "agent_id": {"type": "string"},
        "stamp_ns": {"type": "integer"},
        "event": {"type": "string", "enum": list(VEHICLE_EVENTS)},
        "detail": {"type": "string"},
    },
    "cmd": {
        "agent_id": {"type": "string"},
        "stamp_ns": {"type": "integer"},
        "action": {"type": "string", "enum": list(COMMAND_ACTIONS)},
        "source": {"type": "string"},
    },
}


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of a record kind, as stored in MCAP (``corral.<Kind>``)."""
    props = {**_SCHEMAS[kind], **_COMMON}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": f"corral.{_TYPES[kind].__name__}",
        "type": "object",
        "properties": props,
        "required": sorted(props),
    }


_KINDS_WITH_ID: Final = ("beacon", "leader", "telemetry", "ack", "alive", "cmd", "vehicle",
                         "lifecycle", "event")
_KINDS_WITHOUT_ID: Final = ("topology", "clock")


def key(swarm: str, kind: str, agent_id: str | None = None) -> str:
    """The key expression (and MCAP topic) of a record kind, e.g. ``corral/s/beacon/F1``."""
    _ident(swarm, "swarm")
    if kind in _KINDS_WITH_ID:
        if agent_id is None:
            raise ValueError(f"key kind {kind!r} needs an agent id")
        return f"corral/{swarm}/{kind}/{_ident(agent_id, 'agent_id')}"
    if kind in _KINDS_WITHOUT_ID:
        return f"corral/{swarm}/{kind}"
    raise ValueError(f"unknown key kind {kind!r}")


def parse_key(k: str) -> tuple[str, str, str | None]:
    """Split a key expression into (swarm, kind, agent id or None); raises WireError."""
    parts = k.split("/")
    if len(parts) == 4 and parts[0] == "corral" and parts[2] in _KINDS_WITH_ID:
        return parts[1], parts[2], _ident(parts[3], "agent id in key")
    if len(parts) == 3 and parts[0] == "corral" and parts[2] in _KINDS_WITHOUT_ID:
        return parts[1], parts[2], None
    raise WireError(f"not a corral key: {k!r}")

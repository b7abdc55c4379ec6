"""Wire records: what agents say to each other, and what a session records.

Each record is a frozen :class:`msgspec.Struct`, each field declared once with its type
and bounds, which give the validated decode and the JSON Schema (:func:`json_schema`, for
MCAP and Foxglove). The same JSON bytes travel on Zenoh, on ``corral/<swarm>/<kind>/<id>``
(``topology``, ``clock``: no id; docs/design.md's table), and are stored in MCAP.
``stamp_ns``: time since the run's start (``corral sim``, lockstep) or UNIX time (realtime).
:func:`decode` checks the types, then what they cannot say (payload size, lengths from the
scenario: :class:`Dims`; :func:`decode_keyed`: the key's id is the record's), and raises
:class:`WireError` with the field's path (``eta[2]``, ``weights.F1``), which a control
loop counts and drops. :func:`encode` refuses a NaN or an infinity.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Annotated, Any, ClassVar, Final, Literal, get_args

import msgspec
from msgspec import Meta

from agent._validation import ID_PATTERN, WireId, check_ids, checked_id, explain, said, says
from agent.errors import WireError
from agent.vehicle import LIFECYCLE_STATES, LifecycleState

__all__ = [  # noqa: RUF022 (plain sorted())
    "ACK_PHASES", "Ack", "AckPhase", "Action", "Beacon", "CLOCK_PHASES", "COMMAND_ACTIONS",
    "ClockPhase", "ClockTick", "Command", "Dims", "EventKind", "ID_PATTERN", "KIND_OF_SCHEMA",
    "LIFECYCLE_STATES", "LeaderState", "LifecycleChange", "LifecycleState", "MAX_PAYLOAD_BYTES",
    "Pose", "Presence", "Reason", "Record", "SCHEMA_VERSION", "SafetyAction", "TRIGGER_REASONS",
    "Telemetry", "TopologyEvent", "VEHICLE_EVENTS", "VehicleEvent", "VehicleState", "decode",
    "decode_keyed", "encode", "json_schema", "key", "parse_key",
]

SCHEMA_VERSION: Final = 1
MAX_PAYLOAD_BYTES: Final = 64 * 1024


@dataclass(frozen=True, slots=True)
class Dims:
    """Expected vector lengths, for decoders that know the scenario."""
    x: int | None = None
    u: int | None = None
    eta: int | None = None
    position: int | None = None


Count = Annotated[int, Meta(ge=0, le=2**63 - 1)]  # seq, tick, stamp_ns, deadline_misses
Vec3 = Annotated[tuple[float, ...], Meta(min_length=3, max_length=3)]
XVec = Annotated[tuple[float, ...], says(dim="x")]
UVec = Annotated[tuple[float, ...], says(dim="u")]
EtaVec = Annotated[tuple[float, ...], says(dim="eta")]  # v too
PosVec = Annotated[tuple[float, ...], says(dim="position")]
Text64 = Annotated[str, Meta(max_length=64)]  # and a graph name
Reason = Literal["initial", "event", "periodic", "heartbeat"]
ClockPhase = Literal["trigger", "update", "start", "stop"]
AckPhase = Literal["hello", "trigger", "done", "join"]
EventKind = Literal["fence", "failsafe", "command", "warning", "statustext", "exit"]
Action = Literal["land", "hold", "kill", "resume"]
TRIGGER_REASONS: Final[tuple[Reason, ...]] = get_args(Reason)
CLOCK_PHASES: Final[tuple[ClockPhase, ...]] = get_args(ClockPhase)
ACK_PHASES: Final[tuple[AckPhase, ...]] = get_args(AckPhase)
VEHICLE_EVENTS: Final[tuple[EventKind, ...]] = get_args(EventKind)
COMMAND_ACTIONS: Final[tuple[Action, ...]] = get_args(Action)


class _Record(msgspec.Struct, frozen=True, gc=False, tag_field="schema", tag=SCHEMA_VERSION):
    kind: ClassVar[str]  # set from _TYPES; the schema version is msgspec's tag, written first


class _Version0(msgspec.Struct, frozen=True, tag_field="schema", tag=0):
    """Never valid; in each decoder's union, as msgspec requires the tag only in one."""


class Beacon(_Record, frozen=True):
    """A follower's broadcast of its observer state ``eta`` (event-triggered)."""
    agent_id: WireId
    seq: Count
    tick: Count
    stamp_ns: Count
    eta: EtaVec
    position: PosVec
    reason: Reason


class LeaderState(_Record, frozen=True):
    """A leader's exosystem state ``v`` at ``stamp_ns`` (published every tick)."""
    agent_id: WireId
    seq: Count
    tick: Count
    stamp_ns: Count
    v: EtaVec
    position: PosVec


class Telemetry(_Record, frozen=True):
    """A follower's ``x`` and ``eta`` at the start of a period, the ``u`` held over it, the
    graph it used and each in-neighbour's weight in it (sender -> a_ij or b_ki, in order).
    ``seq``: its newest beacon when sent -- lockstep sends a period's telemetry after the
    next period's trigger check, so it names the beacon used in period ``tick + 1`` (0: not
    given, as in sessions recorded before)."""
    agent_id: WireId
    tick: Count
    stamp_ns: Count
    x: XVec
    u: UVec
    eta: EtaVec
    graph: Text64
    weights: dict[WireId, Annotated[float, Meta(ge=0.0)]]
    deadline_misses: Count = 0
    seq: Count = 0


class Pose(_Record, frozen=True):
    """A follower's position, velocity, reach and drift in period ``tick`` (docs/safety.md)."""
    agent_id: WireId
    tick: Count
    stamp_ns: Count
    position: PosVec
    velocity: PosVec
    reach: tuple[float, ...] = ()  # ΓΓᵀ of its command map, row-major (empty: not known)
    drift: tuple[float, ...] = ()  # its move over a period without command (empty: not known)


class SafetyAction(_Record, frozen=True):
    """The safety filter changed ``u_nominal`` in period ``tick`` (``braked``: nothing was safe)."""
    agent_id: WireId
    tick: Count
    stamp_ns: Count
    u_nominal: UVec
    braked: bool


class TopologyEvent(_Record, frozen=True):
    """The active communication graph changed at ``stamp_ns`` (schedule or range)."""
    tick: Count
    stamp_ns: Count
    graph: Text64


class ClockTick(_Record, frozen=True):
    """The clock's word: ``start`` (lockstep: run from period 0, ``stamp_ns`` 0; realtime:
    period k at wall time ``stamp_ns + k dt``), then ``stop``. ``trigger`` and ``update``
    (``seqs``: the beacons a period used) are the lockstep words before agent hosts, still
    read in sessions recorded then."""
    tick: Count
    stamp_ns: Count
    phase: ClockPhase
    seqs: dict[WireId, Count] = {}


class Ack(_Record, frozen=True):
    """An agent's word to the clock and its neighbours: ``hello`` (ready), ``join``
    (restarted in a run in progress: it runs from period ``tick``), ``done`` (``tick``
    periods run; ``seq``: its newest broadcast). Misses: loop overruns. ``trigger``: the
    lockstep word before agent hosts, read in old sessions."""
    agent_id: WireId
    tick: Count
    seq: Count
    phase: AckPhase
    stamp_ns: Count = 0
    deadline_misses: Count = 0


class Presence(_Record, frozen=True):
    """An agent's liveliness token appeared or went (``alive/<id>``), seen at ``stamp_ns``."""
    agent_id: WireId
    alive: bool
    stamp_ns: Count


class VehicleState(_Record, frozen=True):
    """A MAVLink follower's vehicle as its bridge last heard it (swarm NED frame; yaw from
    north; battery < 0, -1 %: unknown; link quality: frames received; uid: hex, or "")."""
    agent_id: WireId
    stamp_ns: Count
    sysid: Annotated[int, Meta(ge=0, le=255)]
    autopilot: Annotated[str, Meta(max_length=32)]
    uid: Text64
    lifecycle: LifecycleState
    mode: Annotated[str, Meta(max_length=32)]
    armed: bool
    position_ned_m: Vec3
    velocity_ned_m_s: Vec3
    attitude_rad: Vec3
    battery_v: float = -1.0
    battery_pct: Annotated[int, Meta(ge=-1, le=100)] = -1
    link_quality: Annotated[float, Meta(ge=0.0, le=1.0)] = 1.0
    telemetry_age_s: Annotated[float, Meta(ge=0.0)] = 0.0


class LifecycleChange(_Record, frozen=True):
    """A vehicle follower moved from ``previous`` to ``state``."""
    agent_id: WireId
    stamp_ns: Count
    state: LifecycleState
    previous: LifecycleState
    reason: Annotated[str, Meta(max_length=200)] = ""


class VehicleEvent(_Record, frozen=True):
    """What a vehicle follower's bridge did or saw (geofence stop, failsafe, operator
    command, warning, the autopilot's STATUSTEXT), or ``exit``: an agent's process left
    the run, and why (from ``corral swarm``)."""
    agent_id: WireId
    stamp_ns: Count
    event: EventKind
    detail: Annotated[str, Meta(max_length=200)]


class Command(_Record, frozen=True):
    """An operator's ``land``, ``hold`` (stop and keep holding), ``kill`` (disarm at
    once, even in the air) or ``resume`` (a held follower back to engaged) for follower
    ``agent_id``."""
    agent_id: WireId
    stamp_ns: Count
    action: Action
    source: Text64 = "operator"


Record = (Beacon | LeaderState | Telemetry | TopologyEvent | ClockTick | Ack | Presence
          | VehicleState | LifecycleChange | VehicleEvent | Command | Pose | SafetyAction)
_TYPES: Final[dict[str, type[Record]]] = {  # kind (as in its key) -> type, and type.kind
    "beacon": Beacon, "leader": LeaderState, "telemetry": Telemetry, "topology": TopologyEvent,
    "clock": ClockTick, "ack": Ack, "presence": Presence, "vehicle": VehicleState, "pose": Pose,
    "lifecycle": LifecycleChange, "event": VehicleEvent, "cmd": Command, "safety": SafetyAction}
for _kind, _type in _TYPES.items():
    _type.kind = _kind
_DECODERS: Final = {k: msgspec.json.Decoder(t | _Version0) for k, t in _TYPES.items()}
_SIZED: Final = {t: tuple(said(t, "dim").items()) for t in _TYPES.values()}  # field, Dims
#: schema name in MCAP -> record kind (``corral.Lifecycle``: LifecycleChange's first name)
KIND_OF_SCHEMA: Final = {"corral.Lifecycle" if t is LifecycleChange else f"corral.{t.__name__}": k
                         for k, t in _TYPES.items()}
_TITLE: Final = {k: title for title, k in KIND_OF_SCHEMA.items()}
_ENCODER: Final = msgspec.json.Encoder(enc_hook=float.__float__)  # numpy.float64, as json did
_LOOSE: Final = msgspec.json.Decoder(float_hook=lambda s: f if math.isfinite(f := float(s)) else s)


def encode(rec: Record) -> bytes:
    """Compact JSON: ``schema``, then the fields in declaration order; floats in the
    shortest form that round-trips. Raises :class:`WireError` for a NaN or infinity."""
    payload = _ENCODER.encode(rec)
    if b"null" in payload:  # no field is nullable: msgspec wrote a NaN or infinity as null
        for name, v in msgspec.structs.asdict(rec).items():
            xs = v.values() if isinstance(v, dict) else v if isinstance(v, tuple) else (v,)
            if any(isinstance(x, float) and not math.isfinite(x) for x in xs):
                raise WireError(f"{name}: a NaN or infinity cannot be encoded")
    return payload


def decode(kind: str, payload: bytes, dims: Dims | None = None) -> Record:
    """Decode and validate one record of ``kind``; raises :class:`WireError`."""
    decoder = _DECODERS.get(kind)
    if decoder is None:
        raise WireError(f"unknown record kind {kind!r}")
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(f"payload of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        rec: Record | _Version0 = decoder.decode(payload)
    except msgspec.ValidationError as exc:
        try:  # out-of-range numbers as their text, which then fails the float's type
            doc = _LOOSE.decode(payload)
        except (msgspec.DecodeError, RecursionError):  # invalid past the field that failed
            doc = msgspec.UNSET
        text = explain(exc, doc, functools.partial(msgspec.convert, type=decoder.type))
        if text.startswith(("schema:", "missing key 'schema'")):
            text = f"schema version: expected {SCHEMA_VERSION} ({text})"
        raise WireError(text) from None
    except (msgspec.DecodeError, RecursionError) as exc:
        at = re.search(r"\(byte (\d+)\)", str(exc))
        if at and payload[int(at[1]):].lstrip(b"-").startswith((b"NaN", b"Infinity")):
            raise WireError(f"non-finite constant at byte {at[1]} (not JSON)") from None
        raise WireError(f"not valid JSON: {exc}") from None
    if isinstance(rec, _Version0):
        raise WireError(f"schema version 0, expected {SCHEMA_VERSION}")
    check_ids(rec, WireError)
    for name, dim in _SIZED[type(rec)] if dims is not None else ():
        if (want := getattr(dims, dim)) is not None and (n := len(getattr(rec, name))) != want:
            raise WireError(f"{name}: expected {want} entries, found {n}")
    return rec


def decode_keyed(k: str, payload: bytes, dims: Dims | None = None) -> tuple[str, str | None, Record]:
    """Decode a payload received on key ``k``: ``(kind, sender, record)``; the kind comes
    from the key, whose id must be the record's ``agent_id``. Raises :class:`WireError`."""
    _swarm, kind, sender = parse_key(k)  # "alive" too: an unknown record kind
    rec = decode(kind, payload, dims)
    if sender is not None and (found := getattr(rec, "agent_id", sender)) != sender:
        raise WireError(f"agent_id {found!r} differs from the key's {sender!r}")
    return kind, sender, rec


def json_schema(kind: str) -> dict[str, Any]:
    """The JSON Schema of a record kind as stored in MCAP (``corral.<Kind>``), from its
    declaration: no field is a struct or an enum class, so it has no ``$ref``. KeyError."""
    cls = _TYPES[kind]
    body = msgspec.json.schema_components([cls])[1][cls.__name__]
    for prop in body["properties"].values():  # Foxglove's reader needs a type on each field
        if "enum" in prop:  # and properties on each object
            prop["type"] = "string" if isinstance(prop["enum"][0], str) else "integer"
        elif prop["type"] == "object":
            prop["properties"] = {}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", **body,
            "title": _TITLE[kind]}


#: key kinds (a record's, and ``alive``: liveliness tokens), and whether they end in an id
_KEY_KINDS: Final = {k: "agent_id" in t.__struct_fields__ for k, t in _TYPES.items()
                     if t is not Presence} | {"alive": True}


def _ident(value: str, field: str) -> str:
    return checked_id(value, field, WireError)


def key(swarm: str, kind: str, agent_id: str | None = None) -> str:
    """The key expression (and MCAP topic) of a record kind, e.g. ``corral/s/beacon/F1``."""
    head, with_id = f"corral/{_ident(swarm, 'swarm')}/{kind}", _KEY_KINDS.get(kind)
    if with_id is None:
        raise ValueError(f"unknown key kind {kind!r}")
    if with_id and agent_id is None:
        raise ValueError(f"key kind {kind!r} needs an agent id")
    return f"{head}/{_ident(agent_id, 'agent_id')}" if with_id and agent_id is not None else head


@functools.lru_cache(maxsize=4096)  # a swarm's keys repeat: each is checked once
def parse_key(k: str) -> tuple[str, str, str | None]:
    """Split a key expression into (swarm, kind, agent id or None); raises WireError."""
    parts = k.split("/")
    with_id = _KEY_KINDS.get(parts[2]) if len(parts) in (3, 4) and parts[0] == "corral" else None
    if with_id is None or with_id != (len(parts) == 4):
        raise WireError(f"not a corral key: {k!r}")
    return parts[1], parts[2], _ident(parts[3], "agent id in key") if with_id else None

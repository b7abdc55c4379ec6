"""Wire records: every record type round-trips exactly, and bad payloads are WireErrors."""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent.errors import WireError
from agent.wire import (
    ACK_PHASES,
    CLOCK_PHASES,
    COMMAND_ACTIONS,
    LIFECYCLE_STATES,
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    TRIGGER_REASONS,
    VEHICLE_EVENTS,
    Ack,
    Beacon,
    ClockTick,
    Command,
    Dims,
    LeaderState,
    Lifecycle,
    Presence,
    Record,
    Telemetry,
    TopologyEvent,
    VehicleEvent,
    VehicleState,
    decode,
    encode,
)

# ------------------------------------------------------------------ strategies

ids = st.from_regex(r"[A-Za-z][A-Za-z0-9_\-]{0,63}", fullmatch=True)
u63 = st.integers(min_value=0, max_value=2**63 - 1)
finite = st.floats(allow_nan=False, allow_infinity=False)  # -0.0 and subnormals included
vectors = st.lists(finite, max_size=12).map(tuple)
graph_names = st.text(max_size=64)
reasons = st.sampled_from(TRIGGER_REASONS)

beacons = st.builds(Beacon, agent_id=ids, seq=u63, tick=u63, stamp_ns=u63, eta=vectors,
                    position=vectors, reason=reasons)
leaders = st.builds(LeaderState, agent_id=ids, seq=u63, tick=u63, stamp_ns=u63, v=vectors,
                    position=vectors)
weights = st.dictionaries(ids, st.floats(min_value=0.0, allow_nan=False, allow_infinity=False),
                          max_size=8).map(lambda d: tuple(d.items()))
telemetries = st.builds(Telemetry, agent_id=ids, tick=u63, stamp_ns=u63, x=vectors, u=vectors,
                        eta=vectors, graph=graph_names, weights=weights, deadline_misses=u63)
topologies = st.builds(TopologyEvent, tick=u63, stamp_ns=u63, graph=graph_names)
clock_ticks = st.builds(ClockTick, tick=u63, stamp_ns=u63, phase=st.sampled_from(CLOCK_PHASES),
                        seqs=st.dictionaries(ids, u63, max_size=8).map(lambda d: tuple(d.items())))
acks = st.builds(Ack, agent_id=ids, tick=u63, seq=u63, phase=st.sampled_from(ACK_PHASES),
                 stamp_ns=u63, deadline_misses=u63)
presences = st.builds(Presence, agent_id=ids, alive=st.booleans(), stamp_ns=u63)
vec3 = st.tuples(finite, finite, finite)
short_text = st.text(max_size=32)
vehicles = st.builds(VehicleState, agent_id=ids, stamp_ns=u63,
                     sysid=st.integers(min_value=0, max_value=255), autopilot=short_text,
                     uid=st.text(alphabet="0123456789abcdef", max_size=64),
                     lifecycle=st.sampled_from(LIFECYCLE_STATES), mode=short_text,
                     armed=st.booleans(), position_ned_m=vec3, velocity_ned_m_s=vec3,
                     attitude_rad=vec3, battery_v=finite,
                     battery_pct=st.integers(min_value=-1, max_value=100),
                     link_quality=st.floats(min_value=0.0, max_value=1.0),
                     telemetry_age_s=st.floats(min_value=0.0, allow_infinity=False))
lifecycles = st.builds(Lifecycle, agent_id=ids, stamp_ns=u63,
                       state=st.sampled_from(LIFECYCLE_STATES),
                       previous=st.sampled_from(LIFECYCLE_STATES), reason=st.text(max_size=200))
events = st.builds(VehicleEvent, agent_id=ids, stamp_ns=u63, event=st.sampled_from(VEHICLE_EVENTS),
                   detail=st.text(max_size=200))
commands = st.builds(Command, agent_id=ids, stamp_ns=u63, action=st.sampled_from(COMMAND_ACTIONS),
                     source=st.text(max_size=64))
records = st.one_of(beacons, leaders, telemetries, topologies, clock_ticks, acks, presences,
                    vehicles, lifecycles, events, commands)


def test_the_strategies_cover_every_record_type() -> None:
    assert set(Record.__args__) == {Beacon, LeaderState, Telemetry, TopologyEvent,  # type: ignore[attr-defined]
                                    ClockTick, Ack, Presence, VehicleState, Lifecycle,
                                    VehicleEvent, Command}


def bits(value: Any) -> Any:
    """``value`` with every float replaced by its IEEE bits, so -0.0 differs from 0.0."""
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, tuple | list):
        return tuple(bits(v) for v in value)
    return value


def fields(rec: Record) -> tuple[Any, ...]:
    return tuple(bits(getattr(rec, name)) for name in rec.__dataclass_fields__)


def beacon_obj(**changes: Any) -> dict[str, Any]:
    obj: dict[str, Any] = {"agent_id": "F1", "seq": 3, "tick": 7, "stamp_ns": 70_000_000,
                           "eta": [0.5, -1.25], "position": [1.0, 2.0, 3.0],
                           "reason": "event", "schema": SCHEMA_VERSION}
    obj.update(changes)
    return obj


def raw(obj: Any) -> bytes:
    return json.dumps(obj, allow_nan=True).encode()


# ------------------------------------------------------------------ round trip


@given(records)
def test_every_record_round_trips_exactly(rec: Record) -> None:
    back = decode(rec.kind, encode(rec))
    assert back == rec
    assert type(back) is type(rec)
    assert fields(back) == fields(rec)


@given(records)
def test_encoding_is_canonical_compact_json(rec: Record) -> None:
    payload = encode(rec)
    assert payload == json.dumps(json.loads(payload), separators=(",", ":")).encode()


@given(beacons)
def test_decoding_with_the_right_dims_accepts(rec: Beacon) -> None:
    dims = Dims(eta=len(rec.eta), position=len(rec.position))
    assert decode("beacon", encode(rec), dims) == rec


def test_integers_in_vectors_decode_as_floats() -> None:
    rec = decode("beacon", raw(beacon_obj(eta=[1, -2])))
    assert isinstance(rec, Beacon)
    assert rec.eta == (1.0, -2.0)
    assert all(type(v) is float for v in rec.eta)


# ------------------------------------------------------------------ rejection


@given(records, st.data())
def test_every_truncation_is_rejected(rec: Record, data: st.DataObject) -> None:
    payload = encode(rec)
    cut = data.draw(st.integers(min_value=0, max_value=len(payload) - 1))
    with pytest.raises(WireError):
        decode(rec.kind, payload[:cut])


@pytest.mark.parametrize("payload", [
    b"", b"\xff\xfe\xfd", b"not json", b"{", b"[]", b"null", b"1", b'"beacon"', b"[" * 5000,
], ids=["empty", "not-utf8", "text", "open-brace", "array", "null", "number", "string",
        "deep-nesting"])
def test_malformed_payload_is_rejected(payload: bytes) -> None:
    with pytest.raises(WireError):
        decode("beacon", payload)


def test_unknown_kind_is_rejected() -> None:
    with pytest.raises(WireError, match="unknown record kind"):
        decode("gossip", raw(beacon_obj()))


@pytest.mark.parametrize("version", [0, 2, "1", None, [1]])
def test_wrong_schema_version_is_rejected(version: Any) -> None:
    with pytest.raises(WireError, match="schema version"):
        decode("beacon", raw(beacon_obj(schema=version)))


def test_missing_schema_version_is_rejected() -> None:
    obj = beacon_obj()
    del obj["schema"]
    with pytest.raises(WireError, match="schema version"):
        decode("beacon", raw(obj))


@pytest.mark.parametrize("version", [True, 1.0])
def test_schema_version_of_another_type_is_rejected(version: Any) -> None:
    with pytest.raises(WireError):
        decode("beacon", raw(beacon_obj(schema=version)))


@pytest.mark.parametrize("constant", ["NaN", "Infinity", "-Infinity"])
@pytest.mark.parametrize("field", ["eta", "position"])
def test_non_finite_constants_are_rejected(constant: str, field: str) -> None:
    payload = raw(beacon_obj()).replace(f'"{field}": ['.encode(),
                                        f'"{field}": [{constant}, '.encode())
    with pytest.raises(WireError, match="non-finite"):
        decode("beacon", payload)


def test_overflowing_float_literal_is_rejected() -> None:
    payload = raw(beacon_obj()).replace(b'"eta": [', b'"eta": [1e400, ')
    with pytest.raises(WireError, match="non-finite"):
        decode("beacon", payload)


def test_integer_too_large_for_a_float_is_rejected() -> None:
    payload = raw(beacon_obj(eta=[10**400]))
    with pytest.raises(WireError):
        decode("beacon", payload)


def test_non_finite_weight_is_rejected() -> None:
    tel = Telemetry("F1", 1, 2, (0.0,), (0.0,), (0.0,), "g", (("L1", 0.5),))
    payload = encode(tel).replace(b'"L1":0.5', b'"L1":NaN')
    with pytest.raises(WireError, match="non-finite"):
        decode("telemetry", payload)


@pytest.mark.parametrize(("kind", "rec", "dims"), [
    ("beacon", Beacon("F1", 0, 0, 0, (1.0, 2.0), (0.0,) * 3, "initial"), Dims(eta=3)),
    ("beacon", Beacon("F1", 0, 0, 0, (1.0, 2.0), (0.0,) * 3, "initial"), Dims(position=2)),
    ("leader", LeaderState("L1", 0, 0, 0, (1.0,), (0.0,) * 3), Dims(eta=2)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", ()), Dims(x=3)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", ()), Dims(u=2)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", ()), Dims(eta=1)),
], ids=["beacon-eta", "beacon-position", "leader-v", "telemetry-x", "telemetry-u",
        "telemetry-eta"])
def test_wrong_dimension_is_rejected(kind: str, rec: Record, dims: Dims) -> None:
    with pytest.raises(WireError, match=r"expected \d+ entries, found"):
        decode(kind, encode(rec), dims)


def test_oversized_payload_is_rejected_before_parsing() -> None:
    payload = raw(beacon_obj())
    padded = payload[:-1] + b" " * (MAX_PAYLOAD_BYTES - len(payload) + 1) + b"}"
    assert len(padded) == MAX_PAYLOAD_BYTES + 1
    with pytest.raises(WireError, match="exceeds"):
        decode("beacon", padded)


def test_payload_at_the_size_limit_is_accepted() -> None:
    payload = raw(beacon_obj())
    padded = payload[:-1] + b" " * (MAX_PAYLOAD_BYTES - len(payload)) + b"}"
    assert len(padded) == MAX_PAYLOAD_BYTES
    assert isinstance(decode("beacon", padded), Beacon)


@pytest.mark.parametrize(("field", "value"), [
    ("agent_id", "1F"), ("agent_id", ""), ("agent_id", "F" * 65), ("agent_id", 7),
    ("agent_id", "F/1"), ("seq", -1), ("seq", 1.5), ("seq", True), ("seq", "3"),
    ("stamp_ns", 2**63), ("tick", None), ("eta", "1,2"), ("eta", [1, "2"]),
    ("eta", [True]), ("position", {"x": 1}), ("reason", "whim"),
])
def test_wrong_field_is_rejected(field: str, value: Any) -> None:
    with pytest.raises(WireError, match=field if field != "agent_id" else "agent"):
        decode("beacon", raw(beacon_obj(**{field: value})))


def test_agent_id_with_trailing_newline_is_rejected() -> None:
    with pytest.raises(WireError):
        decode("beacon", raw(beacon_obj(agent_id="F1\n")))


@pytest.mark.parametrize("weights", [[["L1", 0.5]], {"L1": -0.5}, {"1L": 0.5}, {"L1": "0.5"}])
def test_bad_telemetry_weights_are_rejected(weights: Any) -> None:
    obj = json.loads(encode(Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", ())))
    obj["weights"] = weights
    with pytest.raises(WireError, match="weight"):
        decode("telemetry", raw(obj))


@pytest.mark.parametrize(("field", "value"), [
    ("seqs", [["F1", 1]]), ("seqs", {"F1": -1}), ("seqs", {"F1": 1.0}), ("seqs", {"1F": 1}),
    ("phase", "pause"), ("phase", None),
])
def test_bad_clock_tick_is_rejected(field: str, value: Any) -> None:
    obj = json.loads(encode(ClockTick(1, 2)))
    obj[field] = value
    with pytest.raises(WireError, match=field):
        decode("clock", raw(obj))


@pytest.mark.parametrize(("field", "value"), [
    ("phase", "bye"), ("agent_id", "-F1"), ("seq", -1), ("tick", 0.5), ("deadline_misses", -3),
])
def test_bad_ack_is_rejected(field: str, value: Any) -> None:
    obj = json.loads(encode(Ack("F1", 1, 2, "hello")))
    obj[field] = value
    with pytest.raises(WireError, match=field if field != "agent_id" else "agent"):
        decode("ack", raw(obj))


@pytest.mark.parametrize(("field", "value"), [("alive", 1), ("alive", None), ("agent_id", "")])
def test_bad_presence_is_rejected(field: str, value: Any) -> None:
    obj = json.loads(encode(Presence("F1", True, 5)))
    obj[field] = value
    with pytest.raises(WireError, match=field if field != "agent_id" else "agent"):
        decode("presence", raw(obj))


def test_graph_name_longer_than_64_is_rejected() -> None:
    obj = json.loads(encode(TopologyEvent(1, 2, "g")))
    obj["graph"] = "g" * 65
    with pytest.raises(WireError, match="graph"):
        decode("topology", raw(obj))


def test_floats_survive_at_the_extremes() -> None:
    extremes = (5e-324, -5e-324, 1.7976931348623157e308, -0.0, 0.1, 1 / 3, math.pi)
    rec = Beacon("F1", 0, 0, 0, extremes, (), "periodic")
    assert fields(decode("beacon", encode(rec))) == fields(rec)

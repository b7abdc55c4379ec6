"""Wire records: every record type round-trips exactly, and bad payloads are WireErrors."""

from __future__ import annotations

import json
import math
import re
import struct
from typing import Any

import foxglove
import msgspec
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from agent import wire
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
    LifecycleChange,
    Pose,
    Presence,
    Record,
    SafetyAction,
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
                          max_size=8)
telemetries = st.builds(Telemetry, agent_id=ids, tick=u63, stamp_ns=u63, x=vectors, u=vectors,
                        eta=vectors, graph=graph_names, weights=weights, deadline_misses=u63)
poses = st.builds(Pose, agent_id=ids, tick=u63, stamp_ns=u63, position=vectors,
                  velocity=vectors, reach=vectors, drift=vectors)
safety_actions = st.builds(SafetyAction, agent_id=ids, tick=u63, stamp_ns=u63,
                           u_nominal=vectors, braked=st.booleans())
topologies = st.builds(TopologyEvent, tick=u63, stamp_ns=u63, graph=graph_names)
clock_ticks = st.builds(ClockTick, tick=u63, stamp_ns=u63, phase=st.sampled_from(CLOCK_PHASES),
                        seqs=st.dictionaries(ids, u63, max_size=8))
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
lifecycles = st.builds(LifecycleChange, agent_id=ids, stamp_ns=u63,
                       state=st.sampled_from(LIFECYCLE_STATES),
                       previous=st.sampled_from(LIFECYCLE_STATES), reason=st.text(max_size=200))
events = st.builds(VehicleEvent, agent_id=ids, stamp_ns=u63, event=st.sampled_from(VEHICLE_EVENTS),
                   detail=st.text(max_size=200))
commands = st.builds(Command, agent_id=ids, stamp_ns=u63, action=st.sampled_from(COMMAND_ACTIONS),
                     source=st.text(max_size=64))
records = st.one_of(beacons, leaders, telemetries, topologies, clock_ticks, acks, presences,
                    vehicles, lifecycles, events, commands, poses, safety_actions)


def test_the_strategies_cover_every_record_type() -> None:
    assert set(Record.__args__) == {Beacon, LeaderState, Telemetry, TopologyEvent,  # type: ignore[attr-defined]
                                    ClockTick, Ack, Presence, VehicleState, LifecycleChange,
                                    VehicleEvent, Command, Pose, SafetyAction}


def bits(value: Any) -> Any:
    """``value`` with every float replaced by its IEEE bits, so -0.0 differs from 0.0."""
    if isinstance(value, float):
        return struct.pack("<d", value)
    if isinstance(value, tuple | list):
        return tuple(bits(v) for v in value)
    if isinstance(value, dict):  # in order
        return tuple((k, bits(v)) for k, v in value.items())
    return value


def fields(rec: Record) -> tuple[Any, ...]:
    return tuple(bits(getattr(rec, name)) for name in rec.__struct_fields__)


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
    """No whitespace, fields in order, floats in msgspec's shortest form (``1e16`` where
    json.dumps writes ``1e+16``; both are JSON and read back the same)."""
    payload = encode(rec)
    assert payload == msgspec.json.encode(json.loads(payload))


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
    with pytest.raises(WireError, match=r"eta\[0\]: number out of range"):
        decode("beacon", payload)


def test_integer_too_large_for_a_float_is_rejected() -> None:
    payload = raw(beacon_obj(eta=[10**400]))
    with pytest.raises(WireError):
        decode("beacon", payload)


def test_non_finite_weight_is_rejected() -> None:
    tel = Telemetry("F1", 1, 2, (0.0,), (0.0,), (0.0,), "g", {"L1": 0.5})
    payload = encode(tel).replace(b'"L1":0.5', b'"L1":NaN')
    with pytest.raises(WireError, match="non-finite"):
        decode("telemetry", payload)


@pytest.mark.parametrize(("kind", "rec", "dims"), [
    ("beacon", Beacon("F1", 0, 0, 0, (1.0, 2.0), (0.0,) * 3, "initial"), Dims(eta=3)),
    ("beacon", Beacon("F1", 0, 0, 0, (1.0, 2.0), (0.0,) * 3, "initial"), Dims(position=2)),
    ("leader", LeaderState("L1", 0, 0, 0, (1.0,), (0.0,) * 3), Dims(eta=2)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", {}), Dims(x=3)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", {}), Dims(u=2)),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,) * 4, (0.0,), (0.0,) * 2, "g", {}), Dims(eta=1)),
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
    obj = json.loads(encode(Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {})))
    obj["weights"] = weights
    with pytest.raises(WireError, match="weight"):
        decode("telemetry", raw(obj))


@pytest.mark.parametrize(("field", "value"), [
    ("seqs", [["F1", 1]]), ("seqs", {"F1": -1}), ("seqs", {"F1": 1.0}), ("seqs", {"1F": 1}),
    ("phase", "pause"), ("phase", None),
])
def test_bad_clock_tick_is_rejected(field: str, value: Any) -> None:
    obj = json.loads(encode(ClockTick(1, 2, "update")))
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


# ------------------------------------------------------------------ what a type cannot say


@pytest.mark.parametrize(("rec", "field"), [
    (Beacon("F1", 0, 0, 0, (1.0, math.inf), (), "event"), "eta"),
    (Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {"L1": math.nan}), "weights"),
    (VehicleState("F1", 0, 1, "px4", "", "ready", "", False, (0.0,) * 3, (0.0,) * 3,
                  (0.0,) * 3, battery_v=-math.inf), "battery_v"),
], ids=["vector", "mapping", "scalar"])
def test_non_finite_values_are_not_encoded(rec: Record, field: str) -> None:
    with pytest.raises(WireError, match=f"{field}: a NaN or infinity"):
        encode(rec)


def test_null_in_text_is_not_taken_for_a_non_finite_value() -> None:
    rec = VehicleEvent("F1", 0, "statustext", 'null: "null",null')
    assert decode("event", encode(rec)) == rec


@pytest.mark.parametrize(("kind", "rec", "field", "value", "path"), [
    ("telemetry", Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {}), "weights",
     {"F2": 1.0, "L1": -0.5}, "weights.L1"),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {}), "weights",
     {"F2": 1.0, "L1": 1e999}, "weights.L1"),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {}), "weights",
     {"F2": 1.0, "1L": 0.5}, "weights key '1L'"),
    ("clock", ClockTick(1, 2, "update"), "seqs", {"F1": 1, "F2": -1}, "seqs.F2"),
    ("beacon", Beacon("F1", 0, 0, 0, (), (), "event"), "eta", [0.5, "x"], r"eta\[1\]"),
], ids=["negative-weight", "overflowing-weight", "bad-sender", "negative-seq", "vector-entry"])
def test_error_names_the_entry(kind: str, rec: Record, field: str, value: Any, path: str) -> None:
    obj = json.loads(encode(rec))
    obj[field] = value
    with pytest.raises(WireError, match=f"^{path}: "):
        decode(kind, raw(obj).replace(b"Infinity", b"1e999"))


@pytest.mark.parametrize(("kind", "rec", "field", "value", "message"), [
    ("beacon", Beacon("F1", 0, 0, 0, (), (), "event"), "seq", -1, "seq: expected >= 0, found -1"),
    ("beacon", Beacon("F1", 0, 0, 0, (), (), "event"), "agent_id", "1F",
     "agent_id: expected an id (a letter, then letters, digits, _ or -), found '1F'"),
    ("telemetry", Telemetry("F1", 0, 0, (0.0,), (0.0,), (0.0,), "g", {}), "weights",
     {"F2": 1.0, "L1": -0.5}, "weights.L1: expected >= 0, found -0.5"),
    ("ack", Ack("F1", 1, 2, "hello"), "tick", 0.5, "tick: expected an integer, found 0.5"),
], ids=["bound", "id", "entry", "type"])
def test_error_says_what_was_expected_and_found(kind: str, rec: Record, field: str, value: Any,
                                                message: str) -> None:
    obj = json.loads(encode(rec))
    obj[field] = value
    with pytest.raises(WireError) as err:
        decode(kind, raw(obj))
    assert str(err.value) == message


@given(st.text(max_size=70))
def test_an_id_is_what_the_pattern_matches_seen_before_or_not(text: str) -> None:
    """The decoder matches ids through a set of those already matched: the same verdict
    as the pattern's, the first time and the next."""
    obj = json.loads(encode(Telemetry("F1", 0, 0, (), (), (), "g", {"F1": 1.0})))
    matches = re.match(wire.ID_PATTERN, text) is not None
    for _ in range(2):
        for field, value in (("agent_id", text), ("weights", {"L1": 1.0, text: 0.5})):
            try:
                decode("telemetry", raw({**obj, field: value}))
            except WireError as exc:
                assert not matches
                where = "agent_id" if field == "agent_id" else f"weights key {text!r}"
                assert str(exc).startswith(f"{where}: expected an id (a letter, then")
            else:
                assert matches


def test_json_schema_gives_the_id_pattern() -> None:
    """Ids are matched by the decoder, not by msgspec: the schema says the pattern still."""
    for kind in KINDS:
        props = wire.json_schema(kind)["properties"]
        if "agent_id" in props:
            assert props["agent_id"] == {"type": "string", "pattern": wire.ID_PATTERN}, kind
    for kind, field in (("telemetry", "weights"), ("clock", "seqs")):
        keys = wire.json_schema(kind)["properties"][field]["propertyNames"]
        assert keys == {"pattern": wire.ID_PATTERN}


@pytest.mark.parametrize(("field", "value"), [
    ("sysid", 256), ("sysid", -1), ("battery_pct", 101), ("battery_pct", -2),
    ("link_quality", 1.5), ("link_quality", -0.1), ("telemetry_age_s", -1.0),
    ("lifecycle", "flying"), ("position_ned_m", [0.0, 0.0]), ("attitude_rad", [0.0] * 4),
    ("autopilot", "a" * 33), ("uid", "0" * 65), ("armed", 1),
])
def test_bad_vehicle_state_is_rejected(field: str, value: Any) -> None:
    obj = json.loads(encode(VehicleState("F1", 0, 1, "px4", "", "ready", "", False, (0.0,) * 3,
                                         (0.0,) * 3, (0.0,) * 3)))
    obj[field] = value
    with pytest.raises(WireError, match=f"^{field}: "):
        decode("vehicle", raw(obj))


def test_decoding_takes_the_stdlib_json_of_earlier_corral_versions() -> None:
    """Recorded before msgspec: spaces, ``schema`` last, non-ASCII escaped, exponents
    with a sign (tests/integration/test_recorded_sessions.py reads whole sessions)."""
    obj = {"agent_id": "F1", "stamp_ns": 5, "event": "statustext", "detail": "caf\u00e9 1e+16",
           "schema": 1}
    assert decode("event", json.dumps(obj).encode()) == VehicleEvent("F1", 5, "statustext",
                                                                     "caf\u00e9 1e+16")
    assert decode("beacon", raw(beacon_obj(eta=[1e16, 1e-07]))).eta == (1e16, 1e-7)


# ------------------------------------------------------------------ JSON Schemas

KINDS = {t.kind: t for t in Record.__args__}  # type: ignore[attr-defined]


def _foxglove_reads(schema: dict[str, Any], where: str) -> None:
    """The rules of Foxglove's JSON Schema reader (foxglove/studio,
    packages/mcap-support/src/parseJsonSchema.ts): an object with properties, each
    field of a type it maps to a datatype, each array's items of one too."""
    assert schema["type"] == "object" and isinstance(schema["properties"], dict), where
    for name, field in schema["properties"].items():
        t = field.get("type")
        assert t in ("boolean", "string", "number", "integer", "object", "array"), f"{where}.{name}"
        assert "contentEncoding" not in field, f"{where}.{name}"
        if t == "object":
            _foxglove_reads(field, f"{where}.{name}")
        elif t == "array":
            assert field["items"].get("type") in ("boolean", "string", "number", "integer"), name


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_json_schema_is_self_contained_and_named_as_before(kind: str) -> None:
    schema = wire.json_schema(kind)
    assert schema["$schema"] == "https://json-schema.org/draft/2020-12/schema"
    title = "corral.Lifecycle" if kind == "lifecycle" else f"corral.{KINDS[kind].__name__}"
    assert schema["title"] == title and wire.KIND_OF_SCHEMA[title] == kind
    assert "$ref" not in json.dumps(schema) and "$defs" not in schema
    assert list(schema["properties"]) == ["schema", *KINDS[kind].__struct_fields__]
    assert schema["properties"]["schema"] == {"enum": [SCHEMA_VERSION], "type": "integer"}
    _foxglove_reads(schema, schema["title"])


def test_json_schema_enums_are_the_vocabulary() -> None:
    props = {k: wire.json_schema(k)["properties"] for k in KINDS}
    assert set(props["beacon"]["reason"]["enum"]) == set(TRIGGER_REASONS)
    assert set(props["clock"]["phase"]["enum"]) == set(CLOCK_PHASES)
    assert set(props["ack"]["phase"]["enum"]) == set(ACK_PHASES)
    assert set(props["vehicle"]["lifecycle"]["enum"]) == set(LIFECYCLE_STATES)
    assert set(props["lifecycle"]["previous"]["enum"]) == set(LIFECYCLE_STATES)
    assert set(props["event"]["event"]["enum"]) == set(VEHICLE_EVENTS)
    assert set(props["cmd"]["action"]["enum"]) == set(COMMAND_ACTIONS)
    assert props["telemetry"]["weights"]["additionalProperties"]["minimum"] == 0
    assert props["vehicle"]["sysid"]["maximum"] == 255


def test_foxglove_sdk_takes_every_json_schema() -> None:
    for kind in sorted(KINDS):
        schema = wire.json_schema(kind)
        channel = foxglove.Channel(f"/test_wire/{kind}", schema=schema)
        try:
            assert channel.schema_name() == schema["title"]
            assert channel.message_encoding == "json"
        finally:
            channel.close()


@given(records)
def test_every_record_fits_its_schema(rec: Record) -> None:
    schema, obj = wire.json_schema(rec.kind), json.loads(encode(rec))
    assert list(obj) == list(schema["properties"])
    assert set(schema["required"]) <= set(obj)


def test_numpy_floats_encode_as_floats() -> None:
    rec = Beacon("F1", 0, 0, 0, (np.float64(1.5), np.float64(-0.0)), (), "event")
    assert fields(decode("beacon", encode(rec))) == fields(Beacon("F1", 0, 0, 0, (1.5, -0.0), (),
                                                                  "event"))

"""Foxglove: the scene channels' schemas against the ones the foxglove-sdk package ships,
the scene added to a session file, and the live view over Foxglove's WebSocket protocol
(a real WebSocket client on loopback subscribes and receives)."""

from __future__ import annotations

import json
import struct
import threading
from pathlib import Path
from typing import Any

import foxglove.messages as fm
import pytest
from websockets.sync.client import connect

from agent.errors import CorralError
from corral.foxglove import FOXGLOVE_ENUMS, FOXGLOVE_TYPES, LINE_LOOP, add_scene, schema, serve_live
from corral.replay import replay
from corral.scan import RawMessage, RawScan
from corral.session import read_session
from tests.integration.sessiontools import client, hub, run, sim_session

TIMEOUT_S = 15.0

# ------------------------------------------- the SDK's definitions (protobuf descriptors)


def _fields(buf: bytes) -> list[tuple[int, int, Any]]:
    """Protobuf wire format: (field number, wire type, value) in order."""
    out, i = [], 0

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            b = buf[i]
            i += 1
            value |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                return value

    while i < len(buf):
        key = varint()
        num, wt = key >> 3, key & 7
        if wt == 0:
            out.append((num, wt, varint()))
        elif wt == 2:
            n = varint()
            out.append((num, wt, buf[i:i + n]))
            i += n
        elif wt in (1, 5):
            size = 8 if wt == 1 else 4
            out.append((num, wt, buf[i:i + size]))
            i += size
        else:
            raise ValueError(f"wire type {wt}")
    return out


_SCALARS = {1: "number", 2: "number", 3: "integer", 4: "integer", 5: "integer", 6: "integer",
            7: "uint32", 8: "boolean", 9: "string", 12: "bytes", 13: "uint32", 15: "integer",
            16: "integer", 17: "integer", 18: "integer"}


def _descriptors(data: bytes) -> tuple[dict[str, list[tuple[str, int, int, str]]],
                                        dict[str, dict[str, int]]]:
    """Messages (full name -> [(field, number, label, type)]) and enums of a
    FileDescriptorSet; a type is a scalar kind, ``msg:<full name>`` or ``enum:<full name>``."""
    messages: dict[str, list[tuple[str, int, int, str]]] = {}
    enums: dict[str, dict[str, int]] = {}

    def enum(prefix: str, raw: bytes) -> None:
        f = _fields(raw)
        name = next(v.decode() for n, _w, v in f if n == 1)
        values = {}
        for n, _w, v in f:
            if n == 2:
                vf = {k: val for k, _w2, val in _fields(v)}
                values[vf[1].decode()] = vf.get(2, 0)
        enums[f"{prefix}.{name}"] = values

    def message(prefix: str, raw: bytes) -> None:
        f = _fields(raw)
        name = f"{prefix}.{next(v.decode() for n, _w, v in f if n == 1)}"
        fields = []
        for n, _w, v in f:
            if n == 2:
                ff = {k: val for k, _w2, val in _fields(v)}
                t = ff[5]
                kind = ("msg:" + ff[6].decode().lstrip(".") if t == 11 else
                        "enum:" + ff[6].decode().lstrip(".") if t == 14 else _SCALARS[t])
                fields.append((ff[1].decode(), ff[3], ff.get(4, 1), kind))
            elif n == 3:
                message(name, v)
            elif n == 4:
                enum(name, v)
        messages[name] = sorted(fields, key=lambda x: x[1])

    for n, _w, file in _fields(data):
        if n != 1:
            continue
        ff = _fields(file)
        package = next((v.decode() for k, _w2, v in ff if k == 2), "")
        for k, _w2, v in ff:
            if k == 4:
                message(package, v)
            elif k == 5:
                enum(package, v)
    return messages, enums


@pytest.mark.parametrize("name", ["SceneUpdate", "FrameTransforms", "PosesInFrame"])
def test_scene_schemas_are_foxgloves(name: str) -> None:
    """Every type reachable from the channel's schema has the SDK's fields, in its
    order, with matching kinds; enums have its values; time and duration are Foxglove's
    ``{sec, nsec}``."""
    sdk = getattr(fm, name).get_schema()
    assert sdk.name == f"foxglove.{name}" == schema(name)["title"]
    messages, enums = _descriptors(bytes(sdk.data))
    checked: set[str] = set()

    def check(ours: str) -> None:
        if ours in checked:
            return
        checked.add(ours)
        theirs = messages[f"foxglove.{ours}"]
        mine = FOXGLOVE_TYPES[ours]
        assert [f for f, _k in mine] == [f for f, *_ in theirs], ours
        for (field, kind), (_f, _num, label, t) in zip(mine, theirs, strict=True):
            where = f"{ours}.{field}"
            assert kind.startswith("[]") == (label == 3), where
            kind = kind.removeprefix("[]")
            if t == "msg:google.protobuf.Timestamp":
                assert kind == "time", where
            elif t == "msg:google.protobuf.Duration":
                assert kind == "duration", where
            elif t.startswith("msg:foxglove."):
                assert kind == t.removeprefix("msg:foxglove."), where
                check(kind)
            elif t.startswith("enum:"):
                assert kind.startswith("enum:"), where
                assert FOXGLOVE_ENUMS[kind[5:]] == enums[t[5:]], where
            else:
                assert kind == t or (kind, t) == ("uint32", "integer"), where

    check(name)
    assert checked >= {name}


# ------------------------------------------------------------- a small validator


def _validate(value: Any, sch: dict[str, Any], where: str = "$") -> None:
    """JSON Schema as these schemas use it; stricter in refusing undeclared properties."""
    if "oneOf" in sch:
        assert value in [alt["const"] for alt in sch["oneOf"]], where
        return
    t = sch["type"]
    ok = {"object": isinstance(value, dict), "array": isinstance(value, list),
          "string": isinstance(value, str), "boolean": isinstance(value, bool),
          "integer": isinstance(value, int) and not isinstance(value, bool),
          "number": isinstance(value, int | float) and not isinstance(value, bool)}[t]
    assert ok, f"{where}: expected {t}, found {value!r}"
    if "minimum" in sch:
        assert value >= sch["minimum"], where
    if "maximum" in sch:
        assert value <= sch["maximum"], where
    if t == "object":
        assert set(value) <= set(sch["properties"]), f"{where}: {set(value) - set(sch['properties'])}"
        assert set(sch.get("required", [])) <= set(value), f"{where}: missing fields"
        for k, v in value.items():
            _validate(v, sch["properties"][k], f"{where}.{k}")
    elif t == "array":
        for i, v in enumerate(value):
            _validate(v, sch["items"], f"{where}[{i}]")


def test_scene_is_added_to_a_session_and_validates(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    src = sim_session(tmp_path_factory)
    out = tmp_path / "viz.mcap"
    code, text, err = run(["foxglove", str(src), "-o", str(out)])
    assert code == 0, err
    assert "scenes added" in text
    viz: dict[str, list[Any]] = {}
    for item in RawScan(out):
        if isinstance(item, RawMessage) and "/viz/" in item.channel.topic:
            ch = item.channel
            assert ch.message_encoding == "json" and ch.schema is not None
            assert ch.schema.encoding == "jsonschema"
            obj = json.loads(item.data)
            _validate(obj, json.loads(ch.schema.data))
            viz.setdefault(ch.topic, []).append((ch.schema.name, obj))
    assert set(viz) == {"corral/paper/viz/scene", "corral/paper/viz/tf", "corral/paper/viz/poses"}
    scenes = viz["corral/paper/viz/scene"]
    assert {n for n, _ in scenes} == {"foxglove.SceneUpdate"}
    assert 35 <= len(scenes) <= 45  # 2 s of session at 20 Hz
    last = {e["id"]: e for e in scenes[-1][1]["entities"]}
    assert {"F1", "F4", "L5", "L7", "F1/eta", "F1/trail", "leader-hull"} <= set(last)
    hull = last["leader-hull"]["lines"][0]
    assert hull["type"] == LINE_LOOP and len(hull["points"]) == 3
    # the Corral records are untouched, and readers skip the scene without complaint
    a, b = read_session(src), read_session(out)
    assert [m.record for m in a.messages] == [m.record for m in b.messages]
    assert b.n_undecodable == 0 and b.n_foxglove == sum(map(len, viz.values()))
    # again, in place: the scene is replaced, not doubled
    add_scene(out)
    assert read_session(out).n_foxglove == b.n_foxglove


def _advertised(ws: Any, want: set[str]) -> dict[str, int]:
    chans: dict[str, int] = {}
    while not want <= set(chans):
        msg = ws.recv(timeout=TIMEOUT_S)
        if isinstance(msg, str):
            obj = json.loads(msg)
            if obj["op"] == "advertise":
                chans.update({c["topic"]: c["id"] for c in obj["channels"]})
    return chans


def test_live_view_serves_a_replay_to_a_websocket_client(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    session = sim_session(tmp_path_factory)
    scene, tele = "corral/live/viz/scene", "corral/live/telemetry/F1"
    with hub(tmp_path) as (router, client_cfg), client(client_cfg) as play_bus, \
            serve_live(router, "live", 0) as view:
        assert view.url.startswith("ws://127.0.0.1:")
        # close_timeout: the server may still be sending what this client never reads
        with connect(view.url, subprotocols=["foxglove.sdk.v1"], open_timeout=TIMEOUT_S,
                     close_timeout=0.5) as ws:
            ids = _advertised(ws, {scene})
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 1, "channelId": ids[scene]}]}))
            assert view.wait_subscribed(scene, TIMEOUT_S)
            # the replay pauses after F1's first telemetry until the client subscribed to it
            ready = threading.Event()

            def pause(_i: int, msg: RawMessage) -> None:
                if msg.channel.topic.endswith("telemetry/F1"):
                    ready.wait(TIMEOUT_S)

            player = threading.Thread(target=replay, args=(session, play_bus), kwargs={
                "speed": None, "swarm": "live", "on_publish": pause}, daemon=True)
            player.start()
            ids = _advertised(ws, {tele})  # a Corral channel appears with its first message
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 2, "channelId": ids[tele]}]}))
            assert view.wait_subscribed(tele, TIMEOUT_S)
            ready.set()
            got: dict[int, list[bytes]] = {1: [], 2: []}
            while not (got[1] and got[2]):
                msg = ws.recv(timeout=TIMEOUT_S)
                if isinstance(msg, bytes):
                    op, sub, _t = struct.unpack_from("<BIQ", msg)
                    assert op == 1  # messageData
                    got[sub].append(msg[13:])
            player.join(TIMEOUT_S)
    assert json.loads(got[1][0])["entities"]
    assert json.loads(got[2][0])["agent_id"] == "F1"


def test_a_taken_port_is_an_error(tmp_path: Path) -> None:
    from agent.bus import MemoryBus

    with serve_live(MemoryBus(), "a", 0) as first, pytest.raises(CorralError, match="foxglove"), \
            serve_live(MemoryBus(), "b", first.port):
        pass

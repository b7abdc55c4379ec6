"""Sessions recorded before the records moved to msgspec (df04115) still read the same.

tests/data/make_sessions.py says how each file was made. Every message decodes, encodes
back to the same JSON, and the summary, and where the scenario can be re-run the
verification, come out as they did then.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from mcap.reader import make_reader

from agent import wire
from corral.session import read_session
from corral.summary import summarize, summary_json
from corral.verify import verify

DATA = Path(__file__).resolve().parents[1] / "data"
SESSIONS = ("paper-sim.mcap", "paper-lockstep.mcap", "quad-realtime.mcap", "every-kind.mcap")
KINDS = ("beacon", "leader", "telemetry", "topology", "clock", "ack", "presence", "vehicle",
         "lifecycle", "event", "cmd")
#: fields added since these were recorded (optional, with a default that means "not
#: given"): a record read from them encodes back with the default added
ADDED_SINCE = {"telemetry": {"seq": 0}}


def _raw(name: str) -> list[tuple[str, str, bytes]]:
    """(schema name, topic, payload) of every message, in file order."""
    with open(DATA / name, "rb") as f:
        return [(s.name, c.topic, m.data)
                for s, c, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.parametrize("name", SESSIONS)
def test_every_message_decodes(name: str) -> None:
    session = read_session(DATA / name)
    assert not session.truncated and session.n_undecodable == 0
    assert session.n_read == len(_raw(name)) > 0


@pytest.mark.parametrize("name", SESSIONS)
def test_every_record_encodes_back_to_the_recorded_json(name: str) -> None:
    session = read_session(DATA / name)
    for msg, (_schema, topic, payload) in zip(session.messages, _raw(name), strict=True):
        assert msg.topic == topic
        recorded = json.loads(payload)
        added = {k: v for k, v in ADDED_SINCE.get(msg.kind, {}).items() if k not in recorded}
        assert json.loads(wire.encode(msg.record)) == recorded | added, topic


def test_every_kind_is_in_the_recorded_sessions() -> None:
    kinds = {m.kind for name in SESSIONS for m in read_session(DATA / name).messages}
    assert kinds == set(KINDS)
    assert {m.kind for m in read_session(DATA / "every-kind.mcap").messages} == set(KINDS)


@pytest.mark.parametrize("name", SESSIONS)
def test_summary_is_what_it_was(name: str) -> None:
    """Every figure the summary gave then, unchanged (later versions add figures)."""
    expected = json.loads((DATA / "summaries.json").read_text())[name]
    got = json.loads(summary_json(summarize(DATA / name)))
    assert {k: got.get(k) for k in expected} == expected


@pytest.mark.parametrize("name", ("paper-sim.mcap", "paper-lockstep.mcap", "quad-realtime.mcap"))
def test_verify_reproduces_the_recording(name: str) -> None:
    report = verify(DATA / name)
    assert report.identical, report.describe()
    assert set(report.followers) == {"F1", "F2", "F3", "F4"}
    assert all(c.periods > 0 for c in report.followers.values())

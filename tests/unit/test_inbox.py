"""The runtime's inbox: nothing malformed gets past it, nothing raises."""

from __future__ import annotations

import json

from hypothesis import given, settings
from hypothesis import strategies as st

from agent.inbox import Inbox
from agent.wire import Beacon, Dims, encode
from tests.foreign import bad_payloads


def _inbox() -> Inbox:
    return Inbox(Dims(eta=2, position=2))


def test_generated_bad_payloads_are_all_rejected() -> None:
    inbox = _inbox()
    payloads = list(bad_payloads(3000))
    for suffix, payload in payloads:
        inbox.on_message(f"corral/s/{suffix}", payload)
    assert inbox.rejected == len(payloads)
    assert not inbox.beacons and not inbox.leaders and not inbox.clock


@settings(max_examples=2000, deadline=None)
@given(st.sampled_from(["beacon/F1", "leader/L5", "clock", "ack/F2", "telemetry/F1"]),
       st.binary(max_size=200))
def test_arbitrary_bytes_never_raise(suffix: str, payload: bytes) -> None:
    inbox = _inbox()
    inbox.on_message(f"corral/s/{suffix}", payload)
    assert inbox.rejected == 1 or inbox.beacons or inbox.leaders or inbox.clock or inbox.acks


json_values = st.recursive(st.none() | st.booleans() | st.integers() | st.floats() | st.text(),
                           lambda c: st.lists(c) | st.dictionaries(st.text(), c), max_leaves=8)


@settings(max_examples=1000, deadline=None)
@given(st.dictionaries(st.sampled_from(["schema", "agent_id", "seq", "tick", "stamp_ns", "eta",
                                        "position", "reason"]), json_values))
def test_beacon_shaped_junk_is_valid_or_rejected(obj: dict) -> None:  # type: ignore[type-arg]
    inbox = _inbox()
    try:
        payload = json.dumps(obj).encode()
    except ValueError:
        return
    inbox.on_message("corral/s/beacon/F1", payload)
    for per in inbox.beacons.values():
        for b in per.values():
            assert len(b.eta) == 2 and all(abs(v) < float("inf") for v in b.eta)


def test_valid_beacon_is_kept() -> None:
    inbox = _inbox()
    inbox.on_message("corral/s/beacon/F1", encode(Beacon("F1", 1, 0, 0, (1.0, 2.0), (1.0, 2.0),
                                                         "initial")))
    assert inbox.rejected == 0 and inbox.beacons["F1"][1].eta == (1.0, 2.0)

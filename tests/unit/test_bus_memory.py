"""The in-memory bus, key expressions and the Mailbox (pure, no sockets).

The behaviours MemoryBus shares with ZenohBus are tested on both, in
tests/integration/test_bus_zenoh.py; here are the ones only the double has
(synchronous delivery, one order for all) and the pure helpers.
"""

from __future__ import annotations

import logging
import threading

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.bus import (
    BusError,
    Mailbox,
    MailboxStats,
    MemoryBus,
    MemoryNetwork,
    key_expr_matches,
    validate_key_expr,
)
from agent.wire import Beacon, ClockTick, Dims, LeaderState, encode

# ------------------------------------------------------------ key expressions

pieces = st.sampled_from(["a", "b", "ab", "@", "@a", "*", "**", "$*", "$", "/", "//", "#",
                          "?", "-", " "])
key_exprs = st.lists(pieces, min_size=1, max_size=8).map("".join)
keys = st.lists(st.sampled_from(["a", "b", "ab", "ba", "aab", "@a"]), min_size=1,
                max_size=5).map("/".join)


def zenoh_accepts(key_expr: str) -> bool:
    try:
        zenoh.KeyExpr(key_expr)
    except zenoh.ZError:
        return False
    return True


def we_accept(key_expr: str) -> bool:
    try:
        validate_key_expr(key_expr)
    except BusError:
        return False
    return True


@settings(max_examples=500)
@given(key_exprs)
def test_key_expr_validity_agrees_with_zenoh(key_expr: str) -> None:
    assert we_accept(key_expr) == zenoh_accepts(key_expr)


@settings(max_examples=1000)
@given(key_exprs, keys)
def test_key_expr_matching_agrees_with_zenoh(key_expr: str, key: str) -> None:
    if zenoh_accepts(key_expr):
        assert key_expr_matches(key_expr, key) == zenoh.KeyExpr(key_expr).intersects(key)


@pytest.mark.parametrize(("key_expr", "key", "expected"), [
    ("corral/s/beacon/*", "corral/s/beacon/F1", True),
    ("corral/s/beacon/*", "corral/s/beacon/F1/x", False),
    ("corral/s/**", "corral/s", True),
    ("corral/s/**", "corral/s/beacon/F1", True),
    ("corral/**/F1", "corral/s/beacon/F1", True),
    ("corral/s/be$*/F1", "corral/s/beacon/F1", True),
    ("corral/s/b$*n/*", "corral/s/beacon/F1", True),
    ("corral/s/b$*x/*", "corral/s/beacon/F1", False),
    ("corral/*/**", "corral/@admin/x", False),
])
def test_key_expr_examples(key_expr: str, key: str, expected: bool) -> None:
    assert key_expr_matches(key_expr, key) is expected


@pytest.mark.parametrize("key", ["a/*", "a/**", "a/b$*"])
def test_concrete_key_refuses_wildcards(key: str) -> None:
    with pytest.raises(BusError, match="concrete"):
        validate_key_expr(key, concrete=True)


def test_key_expr_error_names_the_rule() -> None:
    with pytest.raises(BusError, match=r"'a//b'.*empty chunk"):
        validate_key_expr("a//b")


# ------------------------------------------------------------------ MemoryBus


def test_delivery_is_synchronous_in_the_publishing_thread() -> None:
    net = MemoryNetwork()
    threads: list[str] = []
    with net.bus() as rx, net.bus() as tx:
        rx.subscribe("k/*", lambda key, payload: threads.append(threading.current_thread().name))
        tx.publish("k/1", b"x")
        assert threads == [threading.current_thread().name]


def test_every_bus_sees_the_same_order() -> None:
    net = MemoryNetwork()
    seen: dict[int, list[str]] = {0: [], 1: []}
    with net.bus() as a, net.bus() as b, net.bus() as c:
        a.subscribe("k/*", lambda key, payload: seen[0].append(key))
        b.subscribe("k/*", lambda key, payload: seen[1].append(key))
        for i in range(20):
            (a if i % 2 else c).publish(f"k/{i}", b"")
    assert seen[0] == seen[1] == [f"k/{i}" for i in range(20)]


def test_separate_networks_do_not_see_each_other() -> None:
    got: list[str] = []
    with MemoryBus() as a, MemoryBus() as b:
        a.subscribe("k/*", lambda key, payload: got.append(key))
        b.publish("k/1", b"")
    assert got == []


def test_tokens_on_one_key_count_once() -> None:
    net = MemoryNetwork()
    changes: list[tuple[str, bool]] = []
    with net.bus() as watcher, net.bus() as a, net.bus() as b:
        watcher.watch_alive("alive/*", lambda key, alive: changes.append((key, alive)))
        ta = a.declare_alive("alive/F1")
        tb = b.declare_alive("alive/F1")
        ta.close()
        assert changes == [("alive/F1", True)]
        tb.close()
        assert changes == [("alive/F1", True), ("alive/F1", False)]
        assert net.alive_keys() == frozenset()


def test_a_callback_may_publish_without_deadlock() -> None:
    net = MemoryNetwork()
    got: list[str] = []
    with net.bus() as a, net.bus() as b:
        a.subscribe("ping", lambda key, payload: a.publish("pong", payload))
        b.subscribe("pong", lambda key, payload: got.append(key))
        b.publish("ping", b"")
    assert got == ["pong"]


def test_callback_error_is_logged(caplog: pytest.LogCaptureFixture) -> None:
    def boom(key: str, payload: bytes) -> None:
        raise RuntimeError("boom")

    with MemoryBus() as bus, caplog.at_level(logging.ERROR, logger="agent.bus"):
        bus.subscribe("k", boom)
        bus.publish("k", b"")
    assert "message callback raised on 'k'" in caplog.text
    assert "boom" in caplog.text


# -------------------------------------------------------------------- Mailbox


def beacon(agent_id: str, seq: int, eta: tuple[float, ...] = (0.0, 1.0)) -> Beacon:
    return Beacon(agent_id, seq, seq, seq * 1000, eta, (0.0, 0.0, 0.0), "event")


def test_mailbox_keeps_the_newest_record_per_sender() -> None:
    box = Mailbox(Beacon)
    for rec in (beacon("F1", 1), beacon("F2", 1), beacon("F1", 2)):
        box.on_message(f"corral/s/beacon/{rec.agent_id}", encode(rec))
    assert box.latest() == {"F1": beacon("F1", 2), "F2": beacon("F2", 1)}
    assert box.stats() == MailboxStats(received=3, accepted=3, rejected=0, last_rejection=None)


def test_mailbox_keeps_arrival_order_not_sequence_order() -> None:
    box = Mailbox(Beacon)
    box.on_message("corral/s/beacon/F1", encode(beacon("F1", 9)))
    box.on_message("corral/s/beacon/F1", encode(beacon("F1", 0)))  # the sender restarted
    assert box.latest()["F1"].seq == 0


def test_take_returns_only_what_came_since_the_last_take() -> None:
    box = Mailbox(Beacon)
    box.on_message("corral/s/beacon/F1", encode(beacon("F1", 1)))
    assert box.take() == {"F1": beacon("F1", 1)}
    assert box.take() == {}
    box.on_message("corral/s/beacon/F2", encode(beacon("F2", 1)))
    assert box.take() == {"F2": beacon("F2", 1)}
    assert set(box.latest()) == {"F1", "F2"}


def test_discard_forgets_a_sender() -> None:
    box = Mailbox(Beacon)
    box.on_message("corral/s/beacon/F1", encode(beacon("F1", 1)))
    box.discard("F1")
    box.discard("F9")
    assert box.latest() == {}
    assert box.take() == {}


@pytest.mark.parametrize(("key", "payload", "reason"), [
    ("corral/s/beacon/F1", b"\x00garbage", "not valid JSON"),
    ("corral/s/beacon/F1", b"{}", "schema version"),
    ("corral/s/beacon/F1", encode(beacon("F1", 1, eta=(1.0,))), "eta: expected 2"),
    ("corral/s/beacon/F2", encode(beacon("F1", 1)), "differs from the key"),
    ("corral/s/leader/F1", encode(beacon("F1", 1)), "expected a beacon key"),
    ("elsewhere/F1", encode(beacon("F1", 1)), "not a corral key"),
], ids=["garbage", "empty-object", "wrong-dims", "spoofed-id", "wrong-kind", "foreign-key"])
def test_mailbox_counts_rejections_without_raising(key: str, payload: bytes,
                                                   reason: str) -> None:
    box = Mailbox(Beacon, Dims(eta=2, position=3))
    box.on_message(key, payload)
    stats = box.stats()
    assert (stats.received, stats.accepted, stats.rejected) == (1, 0, 1)
    assert stats.last_rejection is not None and reason in stats.last_rejection
    assert box.latest() == {}


def test_mailbox_counts_a_decoder_bug_as_a_rejection() -> None:
    box = Mailbox(Beacon)
    box.on_message("corral/s/beacon/F1", b'{"schema":1,"eta":[' + b"1" * 400 + b"]}")
    assert box.stats().rejected == 1


def test_mailbox_of_kind_without_id_keys_by_topic() -> None:
    box = Mailbox(ClockTick)
    box.on_message("corral/s/clock", encode(ClockTick(3, 30, "update")))
    assert box.latest() == {"corral/s/clock": ClockTick(3, 30, "update")}


def test_mailbox_on_a_bus_subscription() -> None:
    net = MemoryNetwork()
    box = Mailbox(LeaderState)
    with net.bus() as rx, net.bus() as tx:
        rx.subscribe("corral/s/leader/*", box.on_message)
        tx.publish("corral/s/leader/L1", encode(LeaderState("L1", 0, 0, 0, (1.0,), ())))
        tx.publish("corral/s/leader/L1", b"junk")
    assert box.latest() == {"L1": LeaderState("L1", 0, 0, 0, (1.0,), ())}
    assert box.stats().rejected == 1


def test_wait_received_times_out_and_then_succeeds() -> None:
    box = Mailbox(Beacon)
    assert box.wait_received(1, timeout_s=0.01) is False
    feeder = threading.Thread(target=box.on_message,
                              args=("corral/s/beacon/F1", encode(beacon("F1", 1))))
    feeder.start()
    assert box.wait_received(1, timeout_s=5.0) is True
    feeder.join(timeout=5.0)


def test_mailbox_is_consistent_under_concurrent_senders() -> None:
    box = Mailbox(Beacon)
    senders, per_sender = 4, 200

    def send(agent_id: str) -> None:
        for seq in range(per_sender):
            box.on_message(f"corral/s/beacon/{agent_id}", encode(beacon(agent_id, seq)))
            box.on_message(f"corral/s/beacon/{agent_id}", b"bad")

    threads = [threading.Thread(target=send, args=(f"F{i}",)) for i in range(senders)]
    for t in threads:
        t.start()
    taken: dict[str, Beacon] = {}
    while any(t.is_alive() for t in threads):
        taken.update(box.take())
    for t in threads:
        t.join(timeout=10.0)
    taken.update(box.take())
    stats = box.stats()
    assert stats.received == 2 * senders * per_sender
    assert stats.accepted == stats.rejected == senders * per_sender
    assert {k: v.seq for k, v in taken.items()} == {f"F{i}": per_sender - 1
                                                     for i in range(senders)}

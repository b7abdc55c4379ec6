"""The Bus contract on MemoryBus and on ZenohBus, and ZenohBus across OS processes.

Zenoh runs on 127.0.0.1 only: in-process pairs and most child processes use explicit
endpoints with scouting off (a config file), one test uses the loopback default
(multicast scouting pinned to ``lo``). Every wait is on an event with a timeout; a
publication is repeated until it arrives only because Zenoh propagates a new
subscription asynchronously.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest

from agent.bus import (
    Bus,
    BusError,
    Mailbox,
    MemoryNetwork,
    ZenohBus,
    ZenohOptions,
    add_zenoh_arguments,
    zenoh_options_from_args,
)
from agent.wire import Beacon, Dims, encode
from corral.swarm import free_port

TIMEOUT_S = 10.0
ROOT = Path(__file__).resolve().parents[2]

# -------------------------------------------------------------------- helpers


class Recorder:
    """A callback that keeps what it is given, and lets the test wait for it."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._items: list[tuple[str, Any]] = []

    def __call__(self, key: str, value: Any) -> None:
        with self._cond:
            self._items.append((key, value))
            self._cond.notify_all()

    @property
    def items(self) -> list[tuple[str, Any]]:
        with self._cond:
            return list(self._items)

    def wait_for(self, item: tuple[str, Any], timeout_s: float = TIMEOUT_S) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: item in self._items, timeout=timeout_s)


def wait_until(condition: Callable[[], bool], timeout_s: float = TIMEOUT_S) -> bool:
    """For conditions no callback signals (counters); checks every 10 ms."""
    deadline = time.monotonic() + timeout_s
    tick = threading.Event()
    while not condition():
        if time.monotonic() > deadline:
            return False
        tick.wait(0.01)
    return True


def publish_until_heard(tx: Bus, key: str, payload: bytes, rec: Recorder,
                        timeout_s: float = TIMEOUT_S) -> bool:
    """Publish until ``rec`` has it: a new subscription reaches a Zenoh peer
    asynchronously, and until it has, publications to it go nowhere."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        tx.publish(key, payload)
        if rec.wait_for((key, payload), timeout_s=0.05):
            return True
    return False


@pytest.fixture
def quiet_config(tmp_path: Path) -> Path:
    """Zenoh peers that find each other only through explicit endpoints."""
    path = tmp_path / "quiet.json5"
    path.write_text('{\n  // tests: no scouting, endpoints given on the side\n'
                    '  mode: "peer",\n'
                    '  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },\n'
                    '}\n')
    return path


def listening(config: Path, port: int) -> ZenohOptions:
    return ZenohOptions(config_file=config, listen=(f"tcp/127.0.0.1:{port}",))


def connecting(config: Path, port: int) -> ZenohOptions:
    return ZenohOptions(config_file=config, listen=("tcp/127.0.0.1:0",),
                        connect=(f"tcp/127.0.0.1:{port}",))


@pytest.fixture
def prefix() -> str:
    """A key prefix of this test alone, in case another Zenoh runs on the machine."""
    return f"test/{uuid.uuid4().hex[:12]}"


@pytest.fixture(params=["memory", "zenoh"])
def pair(request: pytest.FixtureRequest, quiet_config: Path) -> Iterator[tuple[Bus, Bus]]:
    """Two connected buses (receiver, sender) of one implementation."""
    if request.param == "memory":
        net = MemoryNetwork()
        with net.bus() as rx, net.bus() as tx:
            yield rx, tx
    else:
        port = free_port()
        with ZenohBus(listening(quiet_config, port)) as rx, \
                ZenohBus(connecting(quiet_config, port)) as tx:
            yield rx, tx


# ------------------------------------------------------------ the contract


def test_publication_reaches_a_wildcard_subscription(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.subscribe(f"{prefix}/beacon/*", rec)
    assert publish_until_heard(tx, f"{prefix}/beacon/F1", b"eta", rec)


def test_double_wildcard_reaches_deeper_keys(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.subscribe(f"{prefix}/**", rec)
    assert publish_until_heard(tx, f"{prefix}/a/b/c", b"1", rec)
    assert publish_until_heard(tx, f"{prefix}", b"2", rec)


def test_non_matching_keys_are_not_delivered(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.subscribe(f"{prefix}/beacon/*", rec)
    assert publish_until_heard(tx, f"{prefix}/beacon/ready", b"", rec)
    tx.publish(f"{prefix}/beacon/F1/deeper", b"no")
    tx.publish(f"{prefix}/leader/F1", b"no")
    tx.publish(f"{prefix}/beacon/F1", b"yes")  # same link, same order: arrives last
    assert rec.wait_for((f"{prefix}/beacon/F1", b"yes"))
    assert {key for key, _ in rec.items} == {f"{prefix}/beacon/ready", f"{prefix}/beacon/F1"}


def test_payload_bytes_arrive_unchanged(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.subscribe(f"{prefix}/raw", rec)
    payload = bytes(range(256)) * 240  # 60 KiB, zeros included
    assert publish_until_heard(tx, f"{prefix}/raw", payload, rec)
    assert publish_until_heard(tx, f"{prefix}/raw", b"", rec)


def test_a_bus_hears_its_own_publications(pair: tuple[Bus, Bus], prefix: str) -> None:
    _, tx = pair
    rec = Recorder()
    tx.subscribe(f"{prefix}/self", rec)
    assert publish_until_heard(tx, f"{prefix}/self", b"me", rec)


def test_closed_subscription_gets_nothing_more(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    closed, still = Recorder(), Recorder()
    sub = rx.subscribe(f"{prefix}/k", closed)
    rx.subscribe(f"{prefix}/k", still)
    assert publish_until_heard(tx, f"{prefix}/k", b"before", closed)
    sub.close()
    assert sub.closed
    assert publish_until_heard(tx, f"{prefix}/k", b"after", still)
    assert (f"{prefix}/k", b"after") not in closed.items


def test_watch_reports_tokens_declared_before_it(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    tx.declare_alive(f"{prefix}/alive/F1")
    rec = Recorder()
    rx.watch_alive(f"{prefix}/alive/*", rec)
    assert rec.wait_for((f"{prefix}/alive/F1", True))


def test_watch_reports_join_and_leave(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.watch_alive(f"{prefix}/alive/*", rec)
    token = tx.declare_alive(f"{prefix}/alive/F2")
    assert rec.wait_for((f"{prefix}/alive/F2", True))
    token.close()
    token.close()
    assert token.closed
    assert rec.wait_for((f"{prefix}/alive/F2", False))
    assert rec.items == [(f"{prefix}/alive/F2", True), (f"{prefix}/alive/F2", False)]


def test_closing_a_bus_withdraws_its_tokens(pair: tuple[Bus, Bus], prefix: str) -> None:
    rx, tx = pair
    rec = Recorder()
    rx.watch_alive(f"{prefix}/alive/**", rec)
    token = tx.declare_alive(f"{prefix}/alive/F3")
    assert rec.wait_for((f"{prefix}/alive/F3", True))
    tx.close()
    assert token.closed
    assert rec.wait_for((f"{prefix}/alive/F3", False))


def test_close_is_idempotent_and_use_after_close_raises(pair: tuple[Bus, Bus],
                                                        prefix: str) -> None:
    _, bus = pair
    sub = bus.subscribe(f"{prefix}/k", Recorder())
    bus.close()
    bus.close()
    assert sub.closed
    sub.close()
    for use in (lambda: bus.publish(f"{prefix}/k", b""),
                lambda: bus.subscribe(f"{prefix}/k", Recorder()),
                lambda: bus.declare_alive(f"{prefix}/alive/F1"),
                lambda: bus.watch_alive(f"{prefix}/alive/*", Recorder())):
        with pytest.raises(BusError, match="closed"):
            use()


@pytest.mark.parametrize("call", ["publish-wildcard", "subscribe-empty-chunk",
                                  "alive-wildcard", "watch-forbidden-char"])
def test_invalid_key_expressions_raise_bus_error(pair: tuple[Bus, Bus], call: str) -> None:
    bus, _ = pair
    uses: dict[str, Callable[[], object]] = {
        "publish-wildcard": lambda: bus.publish("corral/s/beacon/*", b""),
        "subscribe-empty-chunk": lambda: bus.subscribe("corral//beacon", Recorder()),
        "alive-wildcard": lambda: bus.declare_alive("corral/s/alive/**"),
        "watch-forbidden-char": lambda: bus.watch_alive("corral/s/alive/#", Recorder()),
    }
    with pytest.raises(BusError):
        uses[call]()


def test_a_raising_callback_is_counted_and_delivery_goes_on(pair: tuple[Bus, Bus],
                                                            prefix: str) -> None:
    rx, tx = pair
    heard = Recorder()

    def faulty(key: str, payload: bytes) -> None:
        heard(key, payload)
        raise ValueError("a bug in a callback")

    rx.subscribe(f"{prefix}/k", faulty)
    assert publish_until_heard(tx, f"{prefix}/k", b"1", heard)
    assert publish_until_heard(tx, f"{prefix}/k", b"2", heard)
    assert wait_until(lambda: rx.callback_errors >= 2)


def test_a_bus_closes_when_its_block_raises(quiet_config: Path, prefix: str) -> None:
    with pytest.raises(KeyError), ZenohBus(listening(quiet_config, free_port())) as bus:
        raise KeyError("boom")
    assert bus.closed
    with pytest.raises(BusError, match="closed"):
        bus.publish(f"{prefix}/k", b"")


# --------------------------------------------------------- configuration


def test_default_options_stay_on_loopback() -> None:
    from agent._zenoh_bus import _zenoh_config

    config = _zenoh_config(ZenohOptions())
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]
    assert json.loads(config.get_json("connect/endpoints")) == []
    assert json.loads(config.get_json("scouting/multicast/enabled")) is True
    assert json.loads(config.get_json("scouting/multicast/interface")) == "lo"


@pytest.mark.parametrize(("mode", "listen"), [
    ("router", ["tcp/127.0.0.1:7447"]), ("client", []), ("peer", ["tcp/127.0.0.1:0"])])
def test_default_listen_endpoints_follow_the_mode(mode: Any, listen: list[str]) -> None:
    from agent._zenoh_bus import _zenoh_config

    config = _zenoh_config(ZenohOptions(mode=mode))
    assert json.loads(config.get_json("mode")) == mode
    assert json.loads(config.get_json("listen/endpoints")) == listen


def test_config_file_passes_through_and_flags_override(tmp_path: Path) -> None:
    from agent._zenoh_bus import _zenoh_config

    path = tmp_path / "z.json5"
    path.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:1"] },\n'
                    '  transport: { link: { tx: { lease: 2500 } } } }')
    as_is = _zenoh_config(ZenohOptions(config_file=path))
    assert json.loads(as_is.get_json("mode")) == "client"
    assert json.loads(as_is.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]
    assert json.loads(as_is.get_json("transport/link/tx/lease")) == 2500
    flagged = _zenoh_config(ZenohOptions(mode="peer", connect=("tcp/127.0.0.1:2",),
                                         config_file=path))
    assert json.loads(flagged.get_json("mode")) == "peer"
    assert json.loads(flagged.get_json("connect/endpoints")) == ["tcp/127.0.0.1:2"]
    assert json.loads(flagged.get_json("transport/link/tx/lease")) == 2500


def test_missing_config_file_is_a_one_line_bus_error(tmp_path: Path) -> None:
    with pytest.raises(BusError, match="no such file") as info:
        ZenohBus(ZenohOptions(config_file=tmp_path / "absent.json5"))
    assert "\n" not in str(info.value)


def test_unknown_key_in_config_file_is_named(tmp_path: Path) -> None:
    path = tmp_path / "typo.json5"
    path.write_text('{ mdoe: "peer" }')
    with pytest.raises(BusError, match=r"typo\.json5.*mdoe") as info:
        ZenohBus(ZenohOptions(config_file=path))
    assert ".rs:" not in str(info.value)


def test_failing_open_is_a_bus_error(quiet_config: Path) -> None:
    options = ZenohOptions(mode="client", connect=(f"tcp/127.0.0.1:{free_port()}",),
                           config_file=quiet_config)
    with pytest.raises(BusError, match="cannot open a Zenoh session") as info:
        ZenohBus(options)
    assert ".rs:" not in str(info.value)


@pytest.mark.parametrize("bad", [{"mode": "banana"}, {"connect": ["tcp/127.0.0.1:1"]},
                                 {"listen": ("",)}, {"config_file": "z.json5"}])
def test_invalid_options_are_refused(bad: dict[str, Any]) -> None:
    with pytest.raises(BusError, match="zenoh"):
        ZenohOptions(**bad)


def test_cli_flags_give_options() -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    ns = parser.parse_args(["--mode", "client", "--connect", "tcp/127.0.0.1:7447",
                            "--connect", "tcp/127.0.0.1:7448", "--listen", "tcp/127.0.0.1:0",
                            "--config", "deploy/zenoh/client.json5"])
    assert zenoh_options_from_args(ns) == ZenohOptions(
        mode="client", connect=("tcp/127.0.0.1:7447", "tcp/127.0.0.1:7448"),
        listen=("tcp/127.0.0.1:0",), config_file=Path("deploy/zenoh/client.json5"))


def test_no_cli_flags_give_the_default_options() -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    assert zenoh_options_from_args(parser.parse_args([])) == ZenohOptions()


def test_cli_refuses_an_unknown_mode(capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    add_zenoh_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args(["--mode", "banana"])
    assert "invalid choice: 'banana'" in capsys.readouterr().err


# ----------------------------------------------------- other OS processes

CHILD = r"""
import json, sys, threading
from pathlib import Path
from agent.bus import ZenohBus, ZenohOptions

spec = json.loads(Path(sys.argv[1]).read_text())
options = ZenohOptions(
    connect=tuple(spec.get("connect", ())), listen=tuple(spec.get("listen", ())),
    config_file=Path(spec["config"]) if spec.get("config") else None)
with ZenohBus(options) as bus:
    for step, key, *payload in spec["steps"]:
        if step == "alive":
            bus.declare_alive(key)
        elif step == "publish":
            bus.publish(key, bytes.fromhex(payload[0]))
        elif step == "wait-alive":
            seen = threading.Event()
            bus.watch_alive(key, lambda k, alive: alive and seen.set())
            if not seen.wait(10):
                sys.exit(f"{key} never showed up")
    sys.stdin.read()  # until the parent closes stdin, or kills us
"""


@contextmanager
def child(spec: dict[str, Any], tmp_path: Path) -> Iterator[subprocess.Popen[bytes]]:
    """A Python process running CHILD; ended (stdin closed, then killed) on exit."""
    name = f"child-{uuid.uuid4().hex[:6]}"
    spec_file, stderr = tmp_path / f"{name}.json", tmp_path / f"{name}.err"
    spec_file.write_text(json.dumps(spec))
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(
        p for p in (str(ROOT), os.environ.get("PYTHONPATH", "")) if p)}
    with stderr.open("wb") as err:
        proc = subprocess.Popen([sys.executable, "-c", CHILD, str(spec_file)], cwd=ROOT,
                                env=env, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                stderr=err)
    try:
        yield proc
    finally:
        if proc.stdin is not None:
            proc.stdin.close()
        try:
            proc.wait(timeout=5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
        if proc.returncode not in (0, -signal.SIGKILL):
            print(stderr.read_text(), file=sys.stderr)


def test_liveliness_sees_a_killed_process_leave(quiet_config: Path, prefix: str,
                                                tmp_path: Path) -> None:
    port = free_port()
    token = f"{prefix}/alive/F1"
    rec = Recorder()
    with ZenohBus(listening(quiet_config, port)) as bus:
        bus.watch_alive(f"{prefix}/alive/*", rec)
        spec = {"config": str(quiet_config), "listen": ["tcp/127.0.0.1:0"],
                "connect": [f"tcp/127.0.0.1:{port}"], "steps": [["alive", token]]}
        with child(spec, tmp_path) as proc:
            assert rec.wait_for((token, True)), "the child's token never showed up"
            killed = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            assert rec.wait_for((token, False)), "the killed child still looks alive"
            assert time.monotonic() - killed < 5.0
            assert proc.wait(timeout=5) == -signal.SIGKILL


def test_garbage_from_another_process_is_counted_as_rejected(quiet_config: Path, prefix: str,
                                                             tmp_path: Path) -> None:
    port = free_port()
    key = f"corral/{prefix.replace('/', '-')}/beacon/F1"
    good = Beacon("F1", 1, 1, 1_000_000, (0.5, -0.5), (0.0, 0.0, 1.0), "initial")
    oversized = b"x" * 70_000
    garbage = [b"", b"\xff\xfe", b"{", b"[1,2]", b'{"schema":1}',
               encode(Beacon("F1", 1, 1, 1, (0.5,), (0.0, 0.0, 1.0), "initial"))]  # wrong dims
    box = Mailbox(Beacon, Dims(eta=2, position=3))
    with ZenohBus(listening(quiet_config, port)) as bus:
        bus.subscribe(key, box.on_message)
        bus.declare_alive(f"{prefix}/alive/ready")  # declared after the subscription
        # The big one goes alone, and the rest after it has arrived, so that the test
        # does not depend on the congestion control chosen for publishers.
        steps = [["wait-alive", f"{prefix}/alive/ready"], ["publish", key, oversized.hex()],
                 ["wait-alive", f"{prefix}/alive/got-big"],
                 *(["publish", key, p.hex()] for p in [*garbage, encode(good)])]
        spec = {"config": str(quiet_config), "listen": ["tcp/127.0.0.1:0"],
                "connect": [f"tcp/127.0.0.1:{port}"], "steps": steps}
        with child(spec, tmp_path):
            assert box.wait_received(1, timeout_s=TIMEOUT_S), box.stats()
            bus.declare_alive(f"{prefix}/alive/got-big")
            assert box.wait_received(len(garbage) + 2, timeout_s=TIMEOUT_S), box.stats()
        stats = box.stats()
    assert (stats.received, stats.accepted, stats.rejected) == (len(garbage) + 2, 1,
                                                                len(garbage) + 1)
    assert box.latest() == {"F1": good}
    assert bus.callback_errors == 0


def test_default_options_find_a_peer_process_on_loopback(prefix: str, tmp_path: Path) -> None:
    rec = Recorder()
    with ZenohBus() as bus:
        bus.watch_alive(f"{prefix}/alive/*", rec)
        with child({"steps": [["alive", f"{prefix}/alive/F9"]]}, tmp_path):
            assert rec.wait_for((f"{prefix}/alive/F9", True)), \
                "no peer found by multicast scouting on lo"
        assert rec.wait_for((f"{prefix}/alive/F9", False))

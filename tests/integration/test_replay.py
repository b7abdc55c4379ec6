"""``corral replay``: a recorded session published back on Zenoh with its timing.

Replayed at 10x into a second recorder (the real one, over a Zenoh hub on loopback),
the copy holds the same messages as the original; as fast as possible it reports its
rate; a cut-off file replays what survived; liveliness is replayed as liveliness.
"""

from __future__ import annotations

import json
import threading
from collections import Counter, defaultdict
from pathlib import Path

import pytest

from agent.bus import MemoryBus
from corral.cli import main as corral_main
from corral.recorder import run_recorder
from corral.replay import read_meta, replay
from corral.scan import RawMessage, RawScan
from corral.session import SessionMeta, read_session
from tests.integration.sessiontools import client, hub, lockstep_session, run

TIMEOUT_S = 30.0


def _by_topic(path: Path) -> tuple[dict[str, list[bytes]], Counter[tuple[str, bool]]]:
    """The recorded bytes per topic (swarm name dropped) in file order, and the
    liveliness changes seen."""
    topics: dict[str, list[bytes]] = defaultdict(list)
    alive: Counter[tuple[str, bool]] = Counter()
    for item in RawScan(path):
        if not isinstance(item, RawMessage):
            continue
        rest = item.channel.topic.split("/", 2)[2]
        if rest.startswith("alive/"):
            alive[(rest.split("/")[1], bool(json.loads(item.data)["alive"]))] += 1
        else:
            topics[rest].append(item.data)
    return topics, alive


def test_replay_at_10x_into_a_second_recorder_gives_the_same_file(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    original = lockstep_session(tmp_path_factory)
    meta = read_meta(original)
    copy_meta = SessionMeta(swarm="again", clock=meta.clock, scenario=meta.scenario,
                            followers=meta.followers, leaders=meta.leaders,
                            position=meta.position, dt_s=meta.dt_s)
    copy = tmp_path / "again.mcap"
    with hub(tmp_path) as (_router, client_cfg), client(client_cfg) as rec_bus, \
            client(client_cfg) as play_bus:
        done = threading.Event()
        result: list[object] = []

        def record() -> None:
            try:
                result.append(run_recorder(rec_bus, copy, copy_meta, last_tick=299))
            finally:
                done.set()

        threading.Thread(target=record, daemon=True).start()
        stats = replay(original, play_bus, speed=10.0, swarm="again", expect=("recorder",))
        assert done.wait(TIMEOUT_S), "the second recorder did not stop after the replayed stop"
    # 3 s of session at 10x: paced, never ahead of the clock (how far behind it falls
    # on a loaded machine is a benchmark's business, not a test's)
    assert stats.span_s == pytest.approx(3.0, abs=0.02)
    assert stats.speedup <= 10.05, stats.describe()
    a_topics, a_alive = _by_topic(original)
    b_topics, b_alive = _by_topic(copy)
    assert a_topics.keys() == b_topics.keys()
    for topic, payloads in a_topics.items():
        assert b_topics[topic] == payloads, f"{topic}: the copy differs"
    assert sum(map(len, b_topics.values())) == stats.published
    # liveliness is replayed as tokens: every agent appeared in the copy too
    assert {a for a, up in a_alive if up} - {"recorder"} <= {a for a, up in b_alive if up}
    # corral report works on the replayed recording
    assert corral_main(["report", str(copy), "--out", str(tmp_path / "report")]) == 0


def test_as_fast_as_possible_over_zenoh_reports_its_rate(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    original = lockstep_session(tmp_path_factory)
    with hub(tmp_path) as (router, client_cfg), client(client_cfg) as play_bus:
        got = threading.Condition()
        count = [0]

        def on_msg(_k: str, _p: bytes) -> None:
            with got:
                count[0] += 1
                got.notify_all()

        router.subscribe("corral/fast/**", on_msg)
        stats = replay(original, play_bus, speed=None, swarm="fast")
        with got:
            assert got.wait_for(lambda: count[0] >= stats.published, timeout=TIMEOUT_S)
    assert stats.published == read_session(original).n_read - stats.liveliness
    assert stats.speedup > 1.0
    print(f"\nreplay over Zenoh: {stats.describe()}")


def test_a_cut_off_file_replays_what_survived(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    data = lockstep_session(tmp_path_factory).read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    bus = MemoryBus()
    seen: list[str] = []
    bus.subscribe("corral/paper/**", lambda k, _p: seen.append(k))
    stats = replay(cut, bus, speed=None)
    assert stats.status.truncated
    assert 0 < stats.published == len(seen) < read_session(lockstep_session(
        tmp_path_factory)).n_read
    assert "file ends without" in stats.describe() or "unreadable record" in stats.describe()


def test_liveliness_is_replayed_and_withdrawn_at_the_end(
        tmp_path_factory: pytest.TempPathFactory) -> None:
    bus = MemoryBus()
    changes: list[tuple[str, bool]] = []
    bus.watch_alive("corral/x/alive/*", lambda k, up: changes.append((k.rsplit("/", 1)[1], up)))
    stats = replay(lockstep_session(tmp_path_factory), bus, speed=None, swarm="x")
    ups = {a for a, up in changes if up}
    assert {"F1", "F2", "F3", "F4", "L5", "L6", "L7", "clock"} <= ups
    assert {a for a, up in changes if not up} == ups  # the session is over: all gone
    assert stats.liveliness >= len(ups)


@pytest.mark.parametrize(("argv", "message"), [
    (["--speed", "0"], "expected a positive number"),
    (["--speed", "2", "--as-fast-as-possible"], "not allowed with argument"),
    (["--verify", "--set", "trigger.sigma"], "expected KEY=VALUE"),
    (["--set", "trigger.sigma=1"], "--set: a what-if needs --verify"),
    (["--verify", "--foxglove"], "--verify runs offline"),
    (["--swarm", "bad name"], "swarm"),
])
def test_bad_replay_input_is_an_error_line(tmp_path_factory: pytest.TempPathFactory,
                                           argv: list[str], message: str) -> None:
    code, out, err = run(["replay", str(lockstep_session(tmp_path_factory)), *argv])
    assert code == 2 and out == "", (out, err)
    last = err.strip().splitlines()[-1]
    assert "error: " in last and message in last, err


def test_missing_or_foreign_file_is_one_line(tmp_path: Path) -> None:
    code, _out, err = run(["replay", str(tmp_path / "none.mcap")])
    assert code == 2 and err == f"error: {tmp_path / 'none.mcap'}: no such session file\n"
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all")
    code, _out, err = run(["replay", str(junk), "--as-fast-as-possible"])
    assert code == 2 and "not an MCAP file" in err and err.count("\n") == 1

"""Crash safety: a recorder killed with SIGKILL loses at most the last second, and
``corral recover`` rebuilds a readable file from what survived.

The recorder is the real ``corral record`` process on a Zenoh hub on loopback; the
traffic is a lockstep session replayed in real time, so every message has a known
send time to check the loss against.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import pytest
from mcap.exceptions import McapError
from mcap.reader import make_reader

from agent.wire import Ack, decode
from corral.recover import recover
from corral.replay import replay
from corral.report import write_report
from corral.scan import RawMessage, RawScan
from corral.session import read_session
from corral.summary import summarize
from tests.conftest import PAPER, ROOT
from tests.integration.sessiontools import LOCKSTEP_S, client, hub, lockstep_session, run

TIMEOUT_S = 30.0


def _payloads(path: Path) -> Counter[tuple[str, bytes]]:
    return Counter((m.channel.topic, m.data) for m in RawScan(path) if isinstance(m, RawMessage))


def test_sigkill_loses_at_most_the_last_second_and_recover_rebuilds(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    source = lockstep_session(tmp_path_factory)
    broken = tmp_path / "broken.mcap"
    with hub(tmp_path) as (router, client_cfg), client(client_cfg) as play_bus:
        hello = threading.Event()

        def on_ack(_k: str, payload: bytes) -> None:
            rec = decode("ack", payload)
            if isinstance(rec, Ack) and rec.phase == "hello":
                hello.set()

        router.subscribe("corral/paper/ack/recorder", on_ack)
        proc = subprocess.Popen(
            [sys.executable, "-m", "corral", "record", str(PAPER), "--set",
             f"duration_s={LOCKSTEP_S:g}", "--config", str(client_cfg), "--out", str(broken)],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT,
            env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            assert hello.wait(TIMEOUT_S), "the recorder never said hello"
            sent: list[tuple[float, str, bytes]] = []
            total = sum(1 for m in RawScan(source) if isinstance(m, RawMessage))
            halfway, stop = threading.Event(), threading.Event()

            def on_publish(i: int, msg: RawMessage) -> None:
                sent.append((time.monotonic(), msg.channel.topic, msg.data))
                if i >= 0.6 * total:
                    halfway.set()

            player = threading.Thread(target=replay, args=(source, play_bus), kwargs={
                "speed": 1.0, "stop": stop, "on_publish": on_publish}, daemon=True)
            player.start()
            assert halfway.wait(TIMEOUT_S)
            proc.kill()
            killed_at = time.monotonic()
            proc.wait(TIMEOUT_S)
            stop.set()
            player.join(TIMEOUT_S)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    # the default reader refuses the cut-off file; every Corral reader takes it
    with open(broken, "rb") as f, pytest.raises(McapError):
        sum(1 for _ in make_reader(f).iter_messages())
    assert read_session(broken).truncated and summarize(broken)["truncated"] is True
    fixed = tmp_path / "fixed.mcap"
    code, out, err = run(["recover", str(broken), "-o", str(fixed)])
    assert code == 0, err
    assert out.startswith("recovered ")
    with open(fixed, "rb") as f:
        n_fixed = sum(1 for _ in make_reader(f).iter_messages())
    got = _payloads(fixed)
    before_kill = [(t, k, p) for t, k, p in sent if t <= killed_at]
    old = Counter((k, p) for t, k, p in before_kill if t <= killed_at - 1.0)
    assert not old - got, f"{sum((old - got).values())} messages older than 1 s were lost"
    fraction = sum((Counter((k, p) for _t, k, p in before_kill) & got).values()) / len(before_kill)
    left = got.copy()
    lost_since = killed_at
    for t, k, p in before_kill:  # the oldest message that did not survive
        if left[(k, p)] > 0:
            left[(k, p)] -= 1
        else:
            lost_since = min(lost_since, t)
    print(f"\nSIGKILL after {len(before_kill)} messages: {n_fixed} recovered "
          f"({fraction:.1%} of those sent before the kill); lost: the last "
          f"{killed_at - lost_since:.3f} s")
    assert killed_at - lost_since <= 1.0
    assert fraction > 0.5
    s = read_session(fixed)
    assert not s.truncated and s.n_undecodable == 0 and s.meta.swarm == "paper"
    write_report(fixed, tmp_path / "report")  # corral report works on a recovered session
    assert (tmp_path / "report" / "report.html").is_file()


def test_a_damaged_chunk_is_skipped_and_the_rest_kept(
        tmp_path: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    source = lockstep_session(tmp_path_factory)
    data = bytearray(source.read_bytes())
    with open(source, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    middle = summary.chunk_indexes[len(summary.chunk_indexes) // 2]
    # a byte of the middle chunk's compressed records: its CRC no longer checks
    data[middle.chunk_start_offset + middle.chunk_length - 100] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    report = recover(damaged, tmp_path / "fixed.mcap")
    assert report.status.chunks_damaged == 1
    assert "damaged chunk skipped" in report.describe()
    total = sum(_payloads(source).values())
    assert total * 0.8 < report.messages < total


def test_recover_refuses_what_it_cannot_read(tmp_path: Path) -> None:
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"\x00" * 100)
    code, out, err = run(["recover", str(junk), "-o", str(tmp_path / "out.mcap")])
    assert (code, out) == (2, "") and "not an MCAP file" in err and err.count("\n") == 1
    assert not (tmp_path / "out.mcap").exists()
    code, _out, err = run(["recover", str(tmp_path / "none"), "-o", str(tmp_path / "o.mcap")])
    assert code == 2 and err == f"error: {tmp_path / 'none'}: no such file\n"
    code, _out, err = run(["recover", str(junk), "-o", str(junk)])
    assert code == 2 and "would overwrite" in err

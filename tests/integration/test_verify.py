"""``corral replay --verify``: the controllers re-run against a recorded session.

A lockstep swarm (processes over Zenoh) reproduces exactly; a changed parameter is a
what-if that reports how events and inputs change; a tampered record is found and
named; a realtime swarm is explained by an inferred arrival pattern.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from corral.cli import main as corral_main
from corral.scan import RawMessage, RawScan
from corral.session import RawWriter
from corral.verify import verify
from tests.conftest import PAPER
from tests.integration.sessiontools import lockstep_session, run, sim_session


def test_lockstep_swarm_reproduces_exactly(tmp_path_factory: pytest.TempPathFactory) -> None:
    path = lockstep_session(tmp_path_factory)
    code, out, err = run(["replay", str(path), "--verify"])
    assert code == 0, out + err
    assert "identical to the recording" in out
    report = verify(path)
    assert report.clock == "lockstep" and report.identical
    for check in report.followers.values():
        assert check.periods == 300
        assert check.events_recomputed == check.events_recorded > 0
        # the same code on the same inputs: not merely close, equal
        assert (check.max_du, check.max_deta, check.max_dw, check.max_dbeacon) == (0, 0, 0, 0)


def test_sim_session_reproduces_to_the_tolerance(tmp_path_factory: pytest.TempPathFactory) -> None:
    report = verify(sim_session(tmp_path_factory))
    assert report.identical, report.describe()
    assert all(c.max_du < 1e-12 for c in report.followers.values())  # batched vs per-agent sums


def test_changed_sigma_is_a_what_if(tmp_path_factory: pytest.TempPathFactory) -> None:
    path = lockstep_session(tmp_path_factory)
    code, out, _err = run(["replay", str(path), "--verify", "--set", "trigger.sigma=0.2"])
    assert code == 0
    assert out.startswith("what-if trigger.sigma=0.2")
    assert "first change: F" in out
    report = verify(path, ["trigger.sigma=0.2"])
    for check in report.followers.values():
        # a larger threshold fires less often, and the inputs follow
        assert check.events_recomputed < check.events_recorded
        assert check.events_changed > 0 and check.max_du > 1e-3


def _tamper(src: Path, dst: Path, topic: str, tick: int) -> None:
    """Copy ``src`` with the recorded ``u`` of one telemetry record changed."""
    with RawWriter(dst) as writer:
        for item in RawScan(src):
            if isinstance(item, RawMessage) and item.channel.topic == topic:
                obj = json.loads(item.data)
                if obj["tick"] == tick:
                    obj["u"] = [obj["u"][0] + 1e-6]
                    item = RawMessage(item.channel, item.log_time, item.publish_time,
                                      item.sequence, json.dumps(obj).encode())
            writer.write(item)


def test_a_changed_record_is_named_and_fails(tmp_path: Path,
                                             tmp_path_factory: pytest.TempPathFactory) -> None:
    bad = tmp_path / "tampered.mcap"
    _tamper(lockstep_session(tmp_path_factory), bad, "corral/paper/telemetry/F2", 57)
    code, out, _err = run(["replay", str(bad), "--verify"])
    assert code == 1
    assert "first divergence: F2 at tick 57 (t = 0.570 s): telemetry.u: recorded" in out


def test_realtime_swarm_is_explained_by_its_arrivals(tmp_path: Path) -> None:
    out = tmp_path / "rt"
    # the paper as printed: which poses a realtime period used is not recorded either,
    # and its filter's discs are unbounded on the wall clock (docs/safety.md)
    assert corral_main(["swarm", str(PAPER), "--clock", "realtime", "--speed", "2", "--set",
                        "duration_s=2", "--set", "safety.enabled=false", "--out", str(out),
                        "--quiet"]) == 0
    report = verify(out / "session.mcap")
    assert report.clock == "realtime"
    assert "not recorded as received" in report.inputs
    assert report.identical, report.describe()
    assert all(c.unexplained == 0 and c.periods >= 190 for c in report.followers.values())


@pytest.mark.parametrize(("override", "message"), [
    ("dt_s=0.02", "cannot change what the recording is indexed by"),
    ("trigger.sigmaa=1", "unknown key 'trigger.sigmaa'"),
    ("followers.F9.K1=[[1, 1]]", "expected followers.<id>.<field> with a follower"),
])
def test_bad_what_if_is_one_line(tmp_path_factory: pytest.TempPathFactory, override: str,
                                 message: str) -> None:
    code, out, err = run(["replay", str(sim_session(tmp_path_factory)), "--verify",
                          "--set", override])
    assert code == 2 and out == ""
    assert err.startswith("error: ") and message in err and err.count("\n") == 1

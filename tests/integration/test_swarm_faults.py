"""Faults of a running swarm: an agent killed, restarted; Ctrl-C; a second swarm."""

from __future__ import annotations

import itertools
import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from agent.errors import CorralError
from agent.scenario import load_scenario
from agent.wire import Presence, Telemetry
from corral.cli import main
from corral.session import read_session
from corral.summary import summarize
from corral.swarm import SwarmProcesses
from tests.conftest import PAPER, ROOT
from tests.integration.swarmtools import TickWatch, attach, processes

pytestmark = pytest.mark.slow
FIXED = ["topology.switching=fixed", "duration_s=8"]  # G1: F4 -> F1


def _telemetry(path: Path, fid: str) -> list[Telemetry]:
    return [r for _t, kind, _s, r in read_session(path).messages
            if kind == "telemetry" and isinstance(r, Telemetry) and r.agent_id == fid]


def _left_at_ns(log: Path, who: str) -> int:
    m = re.search(rf"{who} left \(liveliness\) at (\d+) ns", log.read_text())
    assert m, f"{log} does not say that {who} left"
    return int(m.group(1))


def test_killed_agent_is_noticed_and_dropped(tmp_path: Path) -> None:
    sw, watch = processes(tmp_path, FIXED, speed=2.0)
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(200)
        killed_ns = time.time_ns()
        sw.kill("F4")
        sw.supervise(ignore=["F4"])
        codes = sw.exit_codes()
    assert all(codes[n] == 0 for n in codes if n != "F4"), codes
    # F1 hears F4 in G1: it noticed through liveliness within 100 ms
    assert _left_at_ns(sw.logs / "F1.log", "F4") - killed_ns < 100_000_000
    f1 = _telemetry(sw.session, "F1")
    assert f1[-1].tick == 799  # F1 ran to the end
    last_f4 = _telemetry(sw.session, "F4")[-1].tick
    assert 199 <= last_f4 < 799  # killed while period 200 was released
    assert "F4" in dict(f1[0].weights)
    assert all("F4" not in dict(t.weights) for t in f1 if t.tick > last_f4 + 1)
    presence = [r for _t, k, _s, r in read_session(sw.session).messages if k == "presence"]
    assert any(isinstance(p, Presence) and p.agent_id == "F4" and not p.alive for p in presence)


def test_restarted_agent_rejoins(tmp_path: Path) -> None:
    sw, watch = processes(tmp_path, FIXED, speed=2.0)
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(150)
        sw.kill("F4")
        assert watch.wait_tick(250)
        sw.restart("F4")
        sw.supervise()
        codes = sw.exit_codes()
    assert all(c == 0 for c in codes.values()), codes
    assert "joining at period" in (sw.logs / "F4.restarted.log").read_text()
    ticks = [t.tick for t in _telemetry(sw.session, "F4")]
    gap = [b for a, b in itertools.pairwise(ticks) if b != a + 1]
    assert len(gap) == 1 and ticks[-1] == 799  # one hole, then to the end
    f1 = _telemetry(sw.session, "F1")
    assert "F4" in dict(f1[-1].weights)  # F1 hears F4 again


def test_ctrl_c_leaves_readable_session_and_no_child(tmp_path: Path) -> None:
    out = tmp_path / "cc"
    proc = subprocess.Popen([sys.executable, "-m", "corral", "swarm", str(PAPER), "--out",
                             str(out), "--speed", "1", "--quiet"], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    log = out / "logs" / "clock.log"
    deadline = time.monotonic() + 60
    session = out / "session.mcap"
    while time.monotonic() < deadline and not (session.exists() and session.stat().st_size > 20000):
        time.sleep(0.1)  # polling a file another process writes; bounded
    proc.send_signal(signal.SIGINT)
    _out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert b"Traceback" not in err
    s = read_session(session)
    assert not s.truncated and s.n_read > 100
    left = subprocess.run(["pgrep", "-f", str(out)], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"children left running: {left.stdout}"
    assert log.exists()


def test_two_swarms_do_not_interfere(tmp_path: Path) -> None:
    def run(name: str) -> subprocess.Popen[bytes]:
        return subprocess.Popen([sys.executable, "-m", "corral", "swarm", str(PAPER),
                                 "--set", f"swarm={name}", "--set", "duration_s=2",
                                 "--out", str(tmp_path / name), "--quiet"], cwd=ROOT)

    a, b = run("alpha"), run("beta")
    assert a.wait(timeout=300) == 0 and b.wait(timeout=300) == 0
    assert main(["sim", str(PAPER), "--set", "duration_s=2", "--out", str(tmp_path / "sim"),
                 "--quiet"]) == 0
    ref = json.loads((tmp_path / "sim" / "summary.json").read_text())
    for name in ("alpha", "beta"):
        s = json.loads((tmp_path / name / "summary.json").read_text())
        assert s["swarm"] == name
        assert s["broadcasts"] == ref["broadcasts"]
        assert s["containment_error_final"] == pytest.approx(ref["containment_error_final"],
                                                             abs=1e-9)


def test_killed_agent_is_a_departure_in_the_session_and_the_summary(tmp_path: Path) -> None:
    sw, watch = processes(tmp_path, FIXED, speed=2.0)
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(200)
        sw.kill("F4")
        departed = sw.supervise()  # the others go on to the end
        codes = sw.exit_codes()
    assert [(d.name, d.code, d.reason) for d in departed] == [("F4", -9, "killed by SIGKILL")]
    assert all(codes[n] == 0 for n in codes if n != "F4"), codes
    s = summarize(sw.session)
    assert [(d["agent"], d["reason"]) for d in s["left"]] == [("F4", "killed by SIGKILL")]
    assert 2.0 <= s["left"][0]["t_s"] < 8.0 and s["ticks"] == 800
    assert "F4 left the run" in s["verdict"]["line"] and not s["verdict"]["ok"]


def test_on_agent_exit_stop_stops_everyone(tmp_path: Path) -> None:
    sc = load_scenario(PAPER, FIXED)
    sw = SwarmProcesses(sc, str(PAPER), FIXED, tmp_path, "lockstep", 2.0, on_agent_exit="stop")
    watch = TickWatch()
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(200)
        sw.kill("F4")
        with pytest.raises(CorralError, match="F4 exited with code -9"):
            sw.supervise()
        codes = sw.exit_codes()
    assert all(c is not None for c in codes.values()), codes  # nobody left running
    assert _telemetry(sw.session, "F1")[-1].tick < 799  # stopped before the end

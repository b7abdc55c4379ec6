"""Faults of a running swarm, in the default layout of its agents on hosts: a host killed
(all its agents leave), one hosted agent failing (it alone leaves), an agent restarted on
a process of its own (it rejoins), Ctrl-C, a second swarm."""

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


def _left(path: Path, before_tick: int = 799) -> set[str]:
    """Who left before period ``before_tick`` (at the end, everyone does)."""
    return {r.agent_id for _t, kind, _s, r in read_session(path).messages
            if kind == "presence" and isinstance(r, Presence) and not r.alive
            and r.stamp_ns < before_tick * 10_000_000}


def _left_at_ns(log: Path, who: str) -> int:
    m = re.search(rf"{who} left \(liveliness\) at (\d+) ns", log.read_text())
    assert m, f"{log} does not say that {who} left"
    return int(m.group(1))


def test_killed_host_is_noticed_and_its_agents_dropped(tmp_path: Path) -> None:
    sw, watch = processes(tmp_path, FIXED, speed=2.0)
    host = sw.host_of("F4")
    killed = set(sw.hosts[host])
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(200)
        killed_ns = time.time_ns()
        sw.kill(host)
        sw.supervise(ignore=[host])
        codes = sw.exit_codes()
    assert all(codes[n] == 0 for n in codes if n != host), codes
    # the clock noticed through liveliness within 100 ms, and ended the run without them
    assert _left_at_ns(sw.logs / "clock.log", "F4") - killed_ns < 100_000_000
    assert killed <= _left(sw.session)  # every agent of the host left, as recorded
    last_f4 = _telemetry(sw.session, "F4")[-1].tick
    assert 199 <= last_f4 < 799  # killed while period 200 ran
    if "F1" not in killed:  # a host elsewhere: it goes on without F4
        f1 = _telemetry(sw.session, "F1")
        assert f1[-1].tick == 799
        assert "F4" in dict(f1[0].weights)
        assert all("F4" not in dict(t.weights) for t in f1 if t.tick > last_f4 + 1)


def test_failing_agent_leaves_its_host_alone(tmp_path: Path) -> None:
    """F4's plant raises at period 200: F4 leaves, as a killed agent does; its host and
    every other agent go on to the end."""
    sw, watch = processes(tmp_path, FIXED, speed=2.0, plants={"F4": "faulty:?fail_at=200"})
    host = sw.host_of("F4")
    with sw:
        attach(sw, watch)
        sw.start()
        sw.supervise(ignore=[host])
        assert sw.children[host].proc is not None
        code = sw.children[host].proc.wait(timeout=30)
        codes = sw.exit_codes()
    assert code == 1  # the host says one of its agents failed
    assert all(codes[n] == 0 for n in codes if n != host), codes
    log = (sw.logs / f"{host}.log").read_text()
    assert "F4: taken out of the run: PlantError: faulty plant: failing at period 200" in log
    assert _left(sw.session) == {"F4"}
    assert _telemetry(sw.session, "F4")[-1].tick == 199
    for fid in ("F1", "F2", "F3"):
        assert _telemetry(sw.session, fid)[-1].tick == 799
    f1 = _telemetry(sw.session, "F1")
    assert "F4" in dict(f1[150].weights)
    assert all("F4" not in dict(t.weights) for t in f1 if t.tick > 200)


@pytest.mark.parametrize("hosts", ["auto", "per-agent"])
def test_failing_agent_stops_everyone_with_on_agent_exit_stop(tmp_path: Path,
                                                              hosts: str) -> None:
    """With --on-agent-exit stop, F4's plant raising at period 200 stops the swarm at once,
    whether F4 shares its host with others or runs alone: its host exits 2 with F4's
    error, and every child is stopped before the end."""
    sw, watch = processes(tmp_path, FIXED, speed=2.0, hosts=hosts,
                          plants={"F4": "faulty:?fail_at=200"}, on_agent_exit="stop")
    host = sw.host_of("F4")
    with sw:
        attach(sw, watch)
        sw.start()
        with pytest.raises(CorralError, match=rf"(?s){host} exited with code 2.*"
                           r"F4: taken out of the run: PlantError: faulty plant"):
            sw.supervise()
        codes = sw.exit_codes()
    assert all(c is not None for c in codes.values()), codes  # nobody left running
    assert _telemetry(sw.session, "F4")[-1].tick == 199
    assert _telemetry(sw.session, "F1")[-1].tick < 799  # stopped before the end


def test_restarted_agent_rejoins(tmp_path: Path) -> None:
    """F4 fails in its host at period 150, and is started again on a process of its own:
    it says at which period it rejoins, and is heard again."""
    sw, watch = processes(tmp_path, FIXED, speed=2.0, plants={"F4": "faulty:?fail_at=150"})
    host = sw.host_of("F4")
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(250)
        sw.spawn("F4-again", ["F4"])
        sw.supervise(ignore=[host])
        codes = sw.exit_codes()
    assert all(c == 0 for n, c in codes.items() if n != host), codes
    assert "joining at period" in (sw.logs / "F4-again.log").read_text()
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


@pytest.mark.parametrize("hosts", ["per-agent", "3"])
def test_killed_agent_is_a_departure_in_the_session_and_the_summary(tmp_path: Path,
                                                                    hosts: str) -> None:
    """Per agent: F4 alone; three hosts: F4's host, with F2 and F3 (L1 L2 | L3 F1 | F2 F3
    F4). Every agent of the killed process is a departure; the others run to the end."""
    sw, watch = processes(tmp_path, FIXED, speed=2.0, hosts=hosts)
    host = sw.host_of("F4")
    killed = sorted(sw.hosts[host])
    assert killed == (["F4"] if hosts == "per-agent" else ["F2", "F3", "F4"])
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(200)
        sw.kill(host)
        departed = sw.supervise()  # the others go on to the end
        codes = sw.exit_codes()
    assert [(d.name, d.code, d.reason) for d in departed] == [(host, -9, "killed by SIGKILL")]
    assert all(codes[n] == 0 for n in codes if n != host), codes
    s = summarize(sw.session)
    assert sorted((d["agent"], d["reason"]) for d in s["left"]) == [
        (a, "killed by SIGKILL") for a in killed]
    assert all(2.0 <= d["t_s"] < 8.0 for d in s["left"]) and s["ticks"] == 800
    assert all(f"{a} left the run" in s["verdict"]["line"] for a in killed)
    assert not s["verdict"]["ok"]


def test_on_agent_exit_stop_stops_everyone(tmp_path: Path) -> None:
    sc = load_scenario(PAPER, FIXED)
    sw = SwarmProcesses(sc, str(PAPER), FIXED, tmp_path, "lockstep", 2.0, on_agent_exit="stop",
                        hosts="per-agent")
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

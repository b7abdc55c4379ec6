"""Flight operations against a running ``corral swarm`` of vehicles, end to end, as an
operator would type them: ``corral fleet status|land SCENARIO`` with no Zenoh flag finds
the swarm by its name, and a vehicle lost mid-flight loses one follower, not the swarm.

Each test runs ``corral swarm scenarios/quad-swarm.toml`` as its own process at 10x with
``XDG_RUNTIME_DIR`` of its own (the hub file of another swarm named "quads" on this
machine is not ours to find). Every wait has a wall-clock bound.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from agent.bus import ZenohBus, ZenohOptions
from agent.errors import WireError
from agent.scenario import load_scenario
from agent.wire import LifecycleChange, Telemetry, decode_keyed
from bridge._mavlink_sims import sim_config
from corral.cli import main
from corral.hubs import HubRecord, find_hub
from corral.session import read_session
from corral.swarm import free_port
from tests.conftest import ROOT
from tests.integration.bridgetools import QUAD

pytestmark = pytest.mark.slow
SPEED = 10.0
IDS = ("F1", "F2", "F3", "F4")


class Heard:
    """Lifecycle states and telemetry periods of the followers, as the hub relays them."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.states: dict[str, list[str]] = {}
        self.tick: dict[str, int] = {}

    def on_message(self, k: str, payload: bytes) -> None:
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return
        with self.cond:
            if isinstance(rec, LifecycleChange):
                self.states.setdefault(rec.agent_id, []).append(rec.state)
            elif isinstance(rec, Telemetry):
                self.tick[rec.agent_id] = rec.tick
            self.cond.notify_all()

    def state(self, fid: str) -> str | None:
        got = self.states.get(fid)
        return got[-1] if got else None

    def wait(self, predicate: Callable[[], bool], timeout_s: float = 90.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout=timeout_s)


@pytest.fixture
def runtime(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A runtime dir of this test's own, for the swarm process and for in-process fleet."""
    rt = tmp_path / "xdg"
    rt.mkdir(mode=0o700)
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(rt))
    return rt


def _swarm(out: Path, *plant: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen([sys.executable, "-m", "corral", "swarm", str(QUAD), *plant,
                             "--speed", repr(SPEED), "--out", str(out), "--quiet"], cwd=ROOT,
                            env=dict(os.environ), stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def _hub(proc: subprocess.Popen[bytes], timeout_s: float = 60.0) -> HubRecord:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        hub = find_hub("quads")
        if hub is not None:
            return hub
        time.sleep(0.05)  # polling for a file another process writes; bounded
    raise AssertionError(f"no hub file from corral swarm (exit {proc.poll()})")


@pytest.fixture
def listen() -> Iterator[Callable[[HubRecord], Heard]]:
    buses: list[ZenohBus] = []

    def attach(hub: HubRecord) -> Heard:
        bus = ZenohBus(ZenohOptions(config_file=Path(hub.client_config)))
        buses.append(bus)
        heard = Heard()
        bus.subscribe("corral/quads/lifecycle/*", heard.on_message)
        bus.subscribe("corral/quads/telemetry/*", heard.on_message)
        return heard

    yield attach
    for b in buses:
        b.close()


def _finish(proc: subprocess.Popen[bytes], timeout_s: float = 120.0) -> tuple[int, str]:
    try:
        _out, err = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
        raise
    return proc.returncode, err.decode(errors="replace")


def test_fleet_finds_the_swarm_by_name_status_then_land(
        tmp_path: Path, runtime: Path, listen: Callable[[HubRecord], Heard],
        capsys: pytest.CaptureFixture[str]) -> None:
    proc = _swarm(tmp_path / "quads", "--plant", "mavlink-sim")
    try:
        hub = _hub(proc)
        assert (runtime / "corral" / "quads.json").exists()
        assert (runtime / "corral").stat().st_mode & 0o777 == 0o700
        heard = listen(hub)
        assert heard.wait(lambda: all(heard.state(f) == "engaged" for f in IDS)), heard.states
        capsys.readouterr()
        assert main(["fleet", "status", str(QUAD)]) == 0
        table = capsys.readouterr().out.splitlines()
        print("\n".join(table))
        assert table[0].split()[:3] == ["follower", "lifecycle", "vehicle"]
        for i, fid in enumerate(IDS, start=1):
            row = next(r for r in table if r.startswith(fid))
            assert "engaged" in row and f"ardupilot sysid {i}, GUIDED, armed" in row
            assert " s ago" in row
        assert main(["fleet", "land", str(QUAD)]) == 0  # no flag: found by the name
        said = capsys.readouterr().out
        assert all(f"{fid}: land acknowledged" in said for fid in IDS), said
        assert heard.wait(lambda: all(heard.state(f) in ("landing", "done") for f in IDS))
    finally:
        code, err = _finish(proc)
    assert code == 0, err
    assert not (runtime / "corral" / "quads.json").exists()  # removed when the swarm ended
    for _t, _k, _s, rec in read_session(tmp_path / "quads" / "session.mcap").messages:
        if isinstance(rec, LifecycleChange) and rec.state == "landing":
            assert "operator land" in rec.reason


def test_fleet_without_a_running_swarm_says_so(runtime: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    (runtime / "corral").mkdir(mode=0o700)
    stale = HubRecord("quads", "tcp/127.0.0.1:1", "/nonexistent", 2**22 + 12345, "/tmp")
    (runtime / "corral" / "quads.json").write_text(json.dumps(stale.__dict__))
    assert main(["fleet", "land", str(QUAD)]) == 2
    err = capsys.readouterr().err
    assert "removed the stale hub file" in err
    assert "error: no swarm named 'quads' is running on this machine" in err
    assert not (runtime / "corral" / "quads.json").exists()


def test_a_vehicle_lost_mid_flight_loses_one_follower_not_the_swarm(
        tmp_path: Path, runtime: Path, listen: Callable[[HubRecord], Heard]) -> None:
    sc = load_scenario(QUAD)
    sims: dict[str, subprocess.Popen[bytes]] = {}
    plants: list[str] = []
    try:
        for sysid, f in enumerate(sc.followers, start=1):  # one corral vehicle-sim each
            home = sim_config(f, sysid, 0, SPEED, 1.0, "arducopter").home
            port = free_port()
            sims[f.id] = subprocess.Popen(
                [sys.executable, "-m", "corral", "vehicle-sim", "--listen",
                 f"tcp:127.0.0.1:{port}", "--sysid", str(sysid), "--speedup", repr(SPEED),
                 "--ekf-delay", "2", f"--home={home.lat_deg},{home.lon_deg},{home.alt_m}"],
                cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
            line = sims[f.id].stdout.readline().decode()  # type: ignore[union-attr]
            assert "listening on" in line, line
            plants += ["--plant", f"{f.id}=mavlink+tcp://127.0.0.1:{port}?sysid={sysid}"]
        proc = _swarm(tmp_path / "lost", *plants)
        try:
            heard = listen(_hub(proc))
            assert heard.wait(lambda: all(heard.state(f) == "engaged" for f in IDS))
            assert heard.wait(lambda: heard.tick.get("F3", 0) >= 150)  # 15 s into the flight
            killed_at = heard.tick["F3"]
            sims["F3"].kill()  # the vehicle goes silent for good
            sims["F3"].wait()
        finally:
            code, err = _finish(proc)
    finally:
        for p in sims.values():
            if p.poll() is None:
                p.send_signal(signal.SIGINT)
                p.communicate(timeout=30)
    print(err)
    assert code == 1, err
    assert "F3 left the run" in err and "error: F3 failed" in err
    summary = json.loads((tmp_path / "lost" / "summary.json").read_text())
    left = {d["agent"]: d for d in summary["left"]}
    assert set(left) == {"F3"}, left
    assert "exited with code 2" in left["F3"]["reason"]
    assert "telemetry silent" in left["F3"]["reason"] or "link" in left["F3"]["reason"]
    # it ran on for the telemetry timeout (1 s of wall time here, 10 s of the run's), and
    # left mid-flight
    assert killed_at * sc.dt_s < left["F3"]["t_s"] < sc.duration_s
    assert summary["verdict"]["ok"] is False and "F3 left the run" in summary["verdict"]["line"]
    # the other three flew to the end, then landed
    session = read_session(tmp_path / "lost" / "session.mcap")
    last: dict[str, int] = {}
    states: dict[str, list[str]] = {}
    for _t, _k, _s, rec in session.messages:
        if isinstance(rec, Telemetry):
            last[rec.agent_id] = max(last.get(rec.agent_id, -1), rec.tick)
        elif isinstance(rec, LifecycleChange):
            states.setdefault(rec.agent_id, []).append(rec.state)
    for fid in ("F1", "F2", "F4"):
        assert last[fid] == sc.ticks - 1, (fid, last[fid])
        assert states[fid][-2:] == ["landing", "done"], (fid, states[fid])
        assert summary["hull_distance_x"][fid]["final"] is not None
    assert last["F3"] < sc.ticks - 1
    assert summary["ticks"] == sc.ticks  # every period counted, without F3 after it left

"""Vehicle followers as processes on Zenoh, flying corral vehicle-sim faster than real time
(the quad-swarm run at 10x, the drill at 5x).

``test_quad_swarm_*`` runs ``corral swarm scenarios/quad-swarm.toml --plant mavlink-sim``
end to end. The drill (one swarm run shared by the tests below it) scripts the failsafes
against a running swarm: operator hold / land / kill, a vehicle whose telemetry goes
silent, and a follower whose neighbours all vanish. Every wait has a wall-clock bound.
"""

from __future__ import annotations

import contextlib
import io
import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import pytest

from agent.errors import WireError
from agent.scenario import load_scenario
from agent.wire import (
    ClockTick,
    LifecycleChange,
    Presence,
    VehicleEvent,
    VehicleState,
    decode_keyed,
)
from bridge._mavlink_sims import sim_config
from bridge.fleet import send_commands
from corral.cli import main
from corral.session import read_session
from corral.swarm import MAVLINK_SIM, SwarmProcesses
from sim_plant.vehicle_sim import VehicleSim
from tests.integration.bridgetools import QUAD, SPEED, Tap

pytestmark = pytest.mark.slow
HULL_TOLERANCE_M = 0.5
DRILL_SPEED = 5.0  # the drill's many processes get more room on a busy machine


def test_quad_swarm_with_simulators_ends_inside_the_hull(tmp_path: Path) -> None:
    out = tmp_path / "quad"
    # the bridge as before the safety filter: the vehicles at their own altitudes, 10x (the
    # filter's run through the bridge, every vehicle at 5 m, is test_safety_runs': at 10x on
    # this machine the filter, blind to altitude, held F1 0.88 outside the hull)
    assert main(["swarm", str(QUAD), "--plant", "mavlink-sim", "--speed", repr(SPEED),
                 "--set", "safety.enabled=false", "--out", str(out), "--quiet"]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["clock"] == "realtime"
    final = {f: v["final"] for f, v in s["hull_distance_x"].items()}
    print(f"quad-swarm hull distance final (m): {final}; containment error "
          f"{s['containment_error_final']:.3g} m; settle {s['settle_time_s']}")
    assert all(d < HULL_TOLERANCE_M for d in final.values()), final
    session = read_session(out / "session.mcap")
    states: dict[str, list[str]] = {}
    vehicles: dict[str, int] = {}
    for _t, _kind, _s, rec in session.messages:
        if isinstance(rec, LifecycleChange):
            states.setdefault(rec.agent_id, []).append(rec.state)
        elif isinstance(rec, VehicleState):
            vehicles[rec.agent_id] = vehicles.get(rec.agent_id, 0) + 1
    full = ["ready", "armed", "airborne", "engaged", "landing", "done"]
    assert states == dict.fromkeys(("F1", "F2", "F3", "F4"), full)
    assert set(vehicles) == {"F1", "F2", "F3", "F4"} and min(vehicles.values()) > 50


# ---------------------------------------------------------------------------- the drill

DRILL = '''
name = "drill"
swarm = "drill"
dt_s = 0.1
duration_s = 40.0
position = [0, 1]

[exosystem]
S = [[0, 0, 1, 0], [0, 0, 0, 1], [-0.01, 0, 0, 0], [0, -0.01, 0, 0]]

[leaders.LA]
v0 = [15.0, 0.0, 0.0, 1.5]

[leaders.LB]
v0 = [4.5, 6.062178, -0.6062178, 0.45]
{followers}
[vehicle]
state = ["north", "east", "v_north", "v_east"]
input = ["v_north", "v_east"]
origin = [-35.363261, 149.165230]
bus_timeout_s = 2.0

[trigger]
rule = "mixed"
max_silence_s = 1.0

[topology.graphs]
G = [{edges}]
'''
FOLLOWER = '''
[followers.{fid}]
A = [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, -3.333333, 0], [0, 0, 0, -3.333333]]
B = [[0, 0], [0, 0], [3.333333, 0], [0, 3.333333]]
x0 = [{n}, {e}, 0, 0]
altitude_m = {alt}
'''
IDS = ("F1", "F2", "F3", "F4", "F5")


class Watch:
    """Lifecycle and vehicle records from the hub, with their arrival times."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.lifecycle: list[LifecycleChange] = []
        self.vehicle: list[VehicleState] = []

    def on_message(self, k: str, payload: bytes) -> None:
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return
        with self.cond:
            if isinstance(rec, LifecycleChange):
                self.lifecycle.append(rec)
            elif isinstance(rec, VehicleState):
                self.vehicle.append(rec)
            self.cond.notify_all()

    def state_of(self, fid: str) -> str | None:
        got = [r.state for r in self.lifecycle if r.agent_id == fid]
        return got[-1] if got else None

    def entered(self, fid: str, state: str) -> LifecycleChange | None:
        return next((r for r in self.lifecycle if r.agent_id == fid and r.state == state), None)

    def wait(self, predicate: Callable[[], bool], timeout_s: float = 60.0) -> bool:
        with self.cond:
            return self.cond.wait_for(predicate, timeout=timeout_s)


@dataclass
class Drill:
    out: Path
    dt_wall_s: float
    watch: Watch
    codes: dict[str, int | None]
    cmd_ns: dict[str, int] = field(default_factory=dict)
    muted_ns: int = 0
    f5_exit_ns: int = 0
    leaders_killed_ns: int = 0
    session: Any = None
    resume_rc: int = -1
    resume_out: str = ""
    refused_rc: int = -1
    refused_out: str = ""


def _cli(argv: list[str]) -> tuple[int, str]:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = main(argv)
    return rc, out.getvalue()


@pytest.fixture(scope="module")
def drill(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Drill]:
    out = tmp_path_factory.mktemp("drill")
    starts = [(-8, -8), (-8, 8), (20, -10), (20, 10), (0, 20)]
    followers = "".join(FOLLOWER.format(fid=f, n=n, e=e, alt=3 + i)
                        for i, (f, (n, e)) in enumerate(zip(IDS, starts, strict=True)))
    edges = ", ".join(f'"{ld}->{f}"' for f in IDS for ld in ("LA", "LB"))
    path = out / "drill.toml"
    path.write_text(DRILL.format(followers=followers, edges=edges))
    sc = load_scenario(path)
    f5 = next(f for f in sc.followers if f.id == "F5")
    with VehicleSim(sim_config(f5, 5, 0, DRILL_SPEED, 1.0, "arducopter")) as sim, \
            Tap(sim.tcp_port) as tap:
        plants = dict.fromkeys(IDS[:4], MAVLINK_SIM)
        plants["F5"] = f"mavlink+tcp://127.0.0.1:{tap.port}?sysid=5"
        sw = SwarmProcesses(sc, str(path), [], out, "realtime", DRILL_SPEED, plants)
        watch = Watch()
        with sw:
            assert sw.hub is not None
            sw.hub.subscribe("corral/drill/lifecycle/*", watch.on_message)
            sw.hub.subscribe("corral/drill/vehicle/*", watch.on_message)
            sw.start()
            assert watch.wait(lambda: all(watch.state_of(f) == "engaged" for f in IDS)), \
                [watch.state_of(f) for f in IDS]
            d = Drill(out, sc.dt_s / DRILL_SPEED, watch, {})
            for fid, action in (("F1", "hold"), ("F4", "kill")):
                d.cmd_ns[fid] = send_commands(sw.hub, "drill", [fid], action)[0].stamp_ns
            d.cmd_ns["F2"] = time.time_ns()
            assert main(["fleet", "land", str(path), "--id", "F2", "--config",
                         str(sw.client_cfg)]) == 0
            assert watch.wait(lambda: watch.state_of("F1") == "holding"
                              and watch.state_of("F4") == "done"
                              and watch.state_of("F2") in ("landing", "done"))
            # F1 back to its controller once its vehicle is seen braking (the hold confirmed)
            assert watch.wait(lambda: any(v.agent_id == "F1" and v.mode == "BRAKE"
                                          for v in watch.vehicle))
            fleet = ["--config", str(sw.client_cfg)]
            d.resume_rc, d.resume_out = _cli(["fleet", "resume", str(path), "--id", "F1", *fleet])
            assert watch.wait(lambda: watch.state_of("F1") == "engaged")
            d.refused_rc, d.refused_out = _cli(["fleet", "resume", str(path), "--id", "F2", *fleet])
            d.muted_ns = time.time_ns()
            tap.mute.set()
            proc = sw.children["F5"].proc
            assert proc is not None
            proc.wait(timeout=30)
            d.f5_exit_ns = time.time_ns()
            d.leaders_killed_ns = time.time_ns()
            leaders = sorted({sw.host_of("LA"), sw.host_of("LB")})  # vehicles are hosted alone
            for host in leaders:
                sw.kill(host)
            assert watch.wait(lambda: watch.state_of("F3") == "holding")
            sw.supervise(ignore=[*leaders, "F5"])
            d.codes = sw.exit_codes()
        d.session = read_session(sw.session)
        yield d


def _ms(ns: int) -> float:
    return ns / 1e6


def test_operator_hold_acts_within_one_control_period(drill: Drill) -> None:
    held = drill.watch.entered("F1", "holding")
    assert held is not None and "operator hold" in held.reason
    latency = held.stamp_ns - drill.cmd_ns["F1"]
    print(f"hold: {_ms(latency):.1f} ms from command to HOLDING (period {drill.dt_wall_s * 1e3:.0f} ms)")
    assert latency < (drill.dt_wall_s + 0.1) * 1e9  # a period, plus scheduling on a busy box
    after = [v for v in drill.watch.vehicle if v.agent_id == "F1" and v.stamp_ns > held.stamp_ns]
    assert any(v.mode == "BRAKE" for v in after)


def test_operator_resume_engages_a_held_follower(drill: Drill) -> None:
    """corral fleet resume: F1, held by the operator, is engaged again (its vehicle back in
    GUIDED) and flies its controller to the end."""
    assert (drill.resume_rc, drill.resume_out) == (0, "F1: resume acknowledged\n")
    states = [r for r in drill.watch.lifecycle if r.agent_id == "F1"]
    held = next(i for i, r in enumerate(states) if r.state == "holding")
    resumed = states[held + 1]
    assert (resumed.state, resumed.previous) == ("engaged", "holding")
    assert "operator resume" in resumed.reason
    after = [v for v in drill.watch.vehicle if v.agent_id == "F1" and v.stamp_ns > resumed.stamp_ns]
    assert any(v.mode == "GUIDED" for v in after)


def test_resume_of_a_follower_not_held_is_refused(drill: Drill) -> None:
    """corral fleet resume of F2, landing (not held): refused, said so, exit 1."""
    assert drill.refused_rc == 1
    assert drill.refused_out.startswith("F2: resume refused: not holding (lifecycle ")


def test_operator_land_from_the_cli(drill: Drill) -> None:
    landing = drill.watch.entered("F2", "landing")
    assert landing is not None and "operator land" in landing.reason
    print(f"land: {_ms(landing.stamp_ns - drill.cmd_ns['F2']):.0f} ms from the CLI to LANDING")
    assert drill.watch.entered("F2", "done") is not None
    assert drill.codes["F2"] == 0


def test_operator_kill_disarms(drill: Drill) -> None:
    done = drill.watch.entered("F4", "done")
    assert done is not None and "killed" in done.reason
    assert done.stamp_ns - drill.cmd_ns["F4"] < (drill.dt_wall_s + 0.1) * 1e9
    after = [v for v in drill.watch.vehicle if v.agent_id == "F4" and v.stamp_ns > done.stamp_ns]
    assert any(not v.armed for v in after)


def test_silent_vehicle_makes_its_follower_leave(drill: Drill) -> None:
    assert drill.codes["F5"] == 2
    log = (drill.out / "logs" / "F5.log").read_text()
    assert "error: F5: vehicle telemetry silent for" in log
    reaction = drill.f5_exit_ns - drill.muted_ns
    print(f"telemetry silent: follower F5 out after {_ms(reaction):.0f} ms (limit 1000 ms)")
    assert reaction < 5e9
    gone = [r for _t, k, _s, r in drill.session.messages
            if isinstance(r, Presence) and r.agent_id == "F5" and not r.alive]
    assert gone, "F5's liveliness went"


def test_all_neighbours_gone_holds(drill: Drill) -> None:
    held = drill.watch.entered("F3", "holding")
    assert held is not None and "nothing heard from any neighbour" in held.reason
    reaction = held.stamp_ns - drill.leaders_killed_ns
    print(f"neighbours gone: F3 holding after {_ms(reaction):.0f} ms (limit 1000 ms)")
    assert 0.9e9 < reaction < 3.0e9


def test_every_flying_vehicle_lands_at_the_end(drill: Drill) -> None:
    for fid in ("F1", "F2", "F3"):
        assert drill.watch.state_of(fid) == "done", fid
        assert drill.codes[fid] == 0, fid
    states = [r.state for _t, k, _s, r in drill.session.messages
              if isinstance(r, LifecycleChange) and r.agent_id == "F1"]
    # held by the operator, resumed, held again when its neighbours went, landed at the end
    assert states == ["ready", "armed", "airborne", "engaged", "holding", "engaged", "holding",
                      "landing", "done"]


# ------------------------------------------------------- a follower that cannot start

CANNOT_START = ["--set", "vehicle.connect_timeout_s=60.0"]  # 6 s of wall time at 10x


@contextlib.contextmanager
def _wrong_sysid() -> Iterator[str]:
    """A vehicle for F4 that answers as sysid 4, and F4's plant asking for sysid 9."""
    f4 = next(f for f in load_scenario(QUAD).followers if f.id == "F4")
    with VehicleSim(sim_config(f4, 4, 0, SPEED, 1.0, "arducopter")) as sim:
        yield f"F4=mavlink+tcp://127.0.0.1:{sim.tcp_port}?sysid=9"


def test_a_follower_that_cannot_start_is_left_out_at_once(tmp_path: Path) -> None:
    """F4's vehicle never answers as the sysid it asks for: once F4 gives up and exits, the
    swarm records its departure and the clock starts without it within 5 s (it does not
    wait out its 120 s for F4's hello); F1-F3 fly the whole run; exit 1, F4 listed as
    left, with why."""
    out = tmp_path / "without-f4"
    plants = ["--plant", "F1=mavlink-sim", "--plant", "F2=mavlink-sim", "--plant", "F3=mavlink-sim"]
    with _wrong_sysid() as f4:
        rc = main(["swarm", str(QUAD), *plants, "--plant", f4, *CANNOT_START,
                   "--speed", repr(SPEED), "--out", str(out), "--quiet"])
    assert rc == 1
    session = read_session(out / "session.mcap")
    exit_ev = next(r for _t, _k, _s, r in session.messages
                   if isinstance(r, VehicleEvent) and r.event == "exit" and r.agent_id == "F4")
    assert "no vehicle HEARTBEAT" in exit_ev.detail and "sysid 9" in exit_ev.detail
    start = next(r for _t, _k, _s, r in session.messages
                 if isinstance(r, ClockTick) and r.phase == "start")
    gone = next(r for _t, _k, _s, r in session.messages
                if isinstance(r, Presence) and r.agent_id == "F4" and not r.alive)
    waited = (start.stamp_ns - gone.stamp_ns) / 1e9 - 0.5  # the start is 0.5 s ahead
    print(f"cannot start: the run started {waited:.2f} s after F4 left (limit 5 s)")
    assert waited < 5.0
    states: dict[str, list[str]] = {}
    for _t, _k, _s, rec in session.messages:
        if isinstance(rec, LifecycleChange):
            states.setdefault(rec.agent_id, []).append(rec.state)
    full = ["ready", "armed", "airborne", "engaged", "landing", "done"]
    assert {f: states.get(f) for f in ("F1", "F2", "F3")} == dict.fromkeys(("F1", "F2", "F3"), full)
    summary = json.loads((out / "summary.json").read_text())
    (left,) = summary["left"]
    assert (left["agent"], left["last_tick"]) == ("F4", -1)
    assert left["reason"].startswith("before the run: exited with code 2: F4: no vehicle HEARTBEAT")


def test_a_follower_that_cannot_start_stops_everyone_with_on_agent_exit_stop(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The same with --on-agent-exit stop: every child is stopped (the others land) within
    5 s of F4 giving up, before the run starts."""
    out = tmp_path / "stopped"
    plants = ["--plant", "F1=mavlink-sim", "--plant", "F2=mavlink-sim", "--plant", "F3=mavlink-sim"]
    with _wrong_sysid() as f4:
        rc = main(["swarm", str(QUAD), *plants, "--plant", f4, *CANNOT_START,
                   "--on-agent-exit", "stop", "--speed", repr(SPEED), "--out", str(out),
                   "--quiet"])
        stopped = time.time()
    assert rc == 2
    err = capsys.readouterr().err
    assert err.startswith("error: F4 exited with code 2") and "sysid 9" in err
    # when F4 gave up: its last log line ("connecting -> done") is stamped
    line = next(ln for ln in reversed((out / "logs" / "F4.log").read_text().splitlines())
                if " corral.mavlink: F4: " in ln)
    gave_up = datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f").timestamp()
    print(f"cannot start, --on-agent-exit stop: everyone stopped {stopped - gave_up:.1f} s "
          f"after F4 gave up (limit 5 s)")
    assert stopped - gave_up < 5.0
    states = {r.agent_id: r.state for _t, _k, _s, r in read_session(out / "session.mcap").messages
              if isinstance(r, LifecycleChange)}
    assert "engaged" not in states.values()

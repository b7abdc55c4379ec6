"""Agent hosts on the in-memory bus: the lockstep protocol between hosts in threads equals
the engine however the agents are shared out; a failing agent leaves its host alone; the
window watches the right followers. (tests/integration runs the same over Zenoh, in
processes.)"""

from __future__ import annotations

import json
import threading
from collections.abc import Sequence
from pathlib import Path
from types import TracebackType
from typing import Self

import numpy as np
import pytest

from agent.bus import MemoryBus, MemoryNetwork
from agent.engine import Engine
from agent.errors import PlantError
from agent.host import LOOKAHEAD, Host, RunStats
from agent.inbox import Inbox, Needs
from agent.lockstep import host_lockstep
from agent.plant import LinearBackend
from agent.runtime import run_clock
from agent.scenario import Scenario, load_scenario
from agent.synthesis import synthesise
from agent.wire import Beacon, Dims, LeaderState, Pose, Telemetry, decode, encode, key, parse_key
from tests.conftest import PAPER


class _Failing:
    """A follower's linear plant that raises when its state at period ``at`` is read."""

    wall_clock = False

    def __init__(self, inner: LinearBackend, at: int) -> None:
        self.inner, self.at, self.period = inner, at, 0

    def state(self) -> np.ndarray:
        if self.period >= self.at:
            raise PlantError("failing as asked")
        return self.inner.state()

    def apply(self, u: np.ndarray) -> None:
        self.inner.apply(u)
        self.period += 1

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        pass


def _run(sc: Scenario, groups: Sequence[Sequence[str]], fail: dict[str, int] | None = None
         ) -> tuple[dict[str, list[object]], dict[str, RunStats]]:
    """The scenario as hosts ``groups`` (threads) and a clock on one in-memory network;
    every record published, by topic, and every agent's counts."""
    net = MemoryNetwork()
    seen: dict[str, list[object]] = {}
    lock = threading.Lock()

    def record(k: str, payload: bytes) -> None:
        kind = parse_key(k)[1]
        if kind in ("beacon", "telemetry", "leader", "pose", "safety"):
            with lock:
                seen.setdefault(k, []).append(decode(kind, payload))

    net.bus().subscribe(f"corral/{sc.swarm}/**", record)
    order: list[object] = []  # every record, in the order published (delivery is synchronous)
    net.bus().subscribe(f"corral/{sc.swarm}/**", lambda k, p: order.append(
        decode(parse_key(k)[1], p)) if parse_key(k)[1] in ("telemetry", "leader") else None)
    hosts = [Host(sc, g, net.bus()) for g in groups]
    stats: dict[str, RunStats] = {}
    errors: list[BaseException] = []

    def run(h: Host) -> None:
        try:
            h.subscribe()
            plants = h.open_plants()
            for f, at in (fail or {}).items():
                if f in plants:
                    inner = plants[f]
                    assert isinstance(inner, LinearBackend)
                    plants[f] = _Failing(inner, at)  # type: ignore[assignment]
            start = h.join()
            assert start == 0
            host_lockstep(h, plants, start)
            stats.update(h.stats)
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=run, args=(h,)) for h in hosts]
    clock = threading.Thread(target=run_clock, args=(sc, net.bus()), daemon=True)
    clock.start()
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert not errors, errors
    assert not any(t.is_alive() for t in threads)
    seen["@order"] = order
    return seen, stats


def _engine(sc: Scenario) -> dict[str, list[object]]:
    out: dict[str, list[object]] = {}
    Engine(sc, synthesise(sc)).run(sink=lambda k, kind, _ts, payload: out.setdefault(
        k, []).append(decode(kind, payload)) if kind in ("beacon", "telemetry", "leader", "pose",
                                                         "safety") else None)
    return out


def _obj(rec: object) -> dict[str, object]:
    return json.loads(encode(rec))  # type: ignore[arg-type,no-any-return]


@pytest.mark.parametrize(("groups", "hold"), [
    ([["L5", "L6", "L7", "F1", "F2", "F3", "F4"]], "zoh"),
    ([["L5", "L6"], ["L7", "F1"], ["F2", "F3", "F4"]], "zoh"),
    ([["L5"], ["L6"], ["L7"], ["F1"], ["F2"], ["F3"], ["F4"]], "zoh"),
    ([["L5"], ["L6"], ["L7"], ["F1"], ["F2"], ["F3"], ["F4"]], "model"),
])
def test_hosts_equal_the_engine(groups: list[list[str]], hold: str) -> None:
    """With the graphs switching every 0.5 s: a sender's word is used when its edge is on;
    the safety filter on, its poses crossing between hosts."""
    sc = load_scenario(PAPER, ["duration_s=1.6", "topology.dwell_s=0.5", f"trigger.hold={hold}"])
    got, stats = _run(sc, groups)
    want = _engine(sc)
    got.pop("@order")
    assert got.keys() == want.keys()
    for topic, recs in want.items():
        mine = sorted(got[topic], key=lambda r: (r.tick, getattr(r, "seq", 0)))  # type: ignore[attr-defined]
        assert len(mine) == len(recs), topic
        for a, b in zip(recs, mine, strict=True):
            oa, ob = _obj(a), _obj(b)
            assert oa.keys() == ob.keys()
            for f, va in oa.items():
                if isinstance(va, list):
                    np.testing.assert_allclose(va, ob[f], rtol=0, atol=1e-9)
                elif isinstance(va, dict):
                    assert va.keys() == ob[f].keys()  # type: ignore[union-attr]
                    np.testing.assert_allclose(list(va.values()), list(ob[f].values()),  # type: ignore[union-attr]
                                               rtol=0, atol=1e-9)
                else:
                    assert va == ob[f], (topic, f)
    assert all(s.ticks == sc.ticks and not s.failed for s in stats.values())


@pytest.mark.parametrize("groups", [[["L5", "L6", "L7", "F1", "F2", "F3", "F4"]],
                                    [["L5", "L6", "L7", "F1", "F2"], ["F3", "F4"]]])
def test_a_failing_agent_leaves_and_the_rest_goes_on(groups: list[list[str]]) -> None:
    """On one host, or on a host apart (whose poses the others no longer wait for)."""
    sc = load_scenario(PAPER, ["duration_s=1.5", "topology.switching=fixed"])  # G1: F4 -> F1
    got, stats = _run(sc, groups, fail={"F4": 60})
    assert "PlantError: failing as asked" in stats["F4"].failed
    tele = {f: [r for r in got[key(sc.swarm, "telemetry", f)] if isinstance(r, Telemetry)]
            for f in sc.follower_ids}
    assert tele["F4"][-1].tick == 59  # it says how its last period went, then leaves
    for f in ("F1", "F2", "F3"):
        assert tele[f][-1].tick == sc.ticks - 1 and not stats[f].failed
    assert "F4" in dict(tele["F1"][59].weights)
    assert all("F4" not in dict(t.weights) for t in tele["F1"][60:])


def test_a_leader_watches_another_follower_once_its_own_leaves() -> None:
    """L5 alone watches F1 (of the four that hear it); F1 fails at period 30, and L5 then
    keeps within the window of F2, the next one (not running to the end at once)."""
    sc = load_scenario(PAPER, ["duration_s=1.5", "topology.switching=fixed"])
    got, stats = _run(sc, [["L5"], ["L6", "L7", "F1"], ["F2", "F3", "F4"]], fail={"F1": 30})
    assert stats["F1"].failed and stats["L5"].ticks == sc.ticks
    ahead, led = 0, -1
    for rec in got["@order"]:
        if isinstance(rec, LeaderState) and rec.agent_id == "L5":
            led = rec.tick
        elif isinstance(rec, Telemetry) and rec.agent_id == "F2" and rec.tick > 40:
            ahead = max(ahead, led - rec.tick)
    assert 0 < ahead <= LOOKAHEAD + 4  # F1 -> F2 ... : a path's length more at most


@pytest.mark.parametrize(("ids", "watched"), [
    (["L5"], {"F1"}),  # four followers hear it, all depend on each other: one is enough
    (["L5", "L6"], {"F1"}),
    (["F1"], set()),  # those that hear F1 are those it hears: never ahead of them by more
    (["L7", "F1"], set()),
    (["F2", "F3", "F4"], set()),
])
def test_the_window_watches_one_of_each_group(ids: list[str], watched: set[str]) -> None:
    sc = load_scenario(PAPER)
    h = Host(sc, ids, MemoryBus())
    assert h.flow_watch(h.remote_receivers) == watched


def test_a_chain_is_watched_at_its_end(tmp_path: Path) -> None:
    """Leaders -> F1 -> F2 -> F3 -> F4: whoever hears the hosted agents, the window is on
    the first follower downstream that no hosted one depends on."""
    raw = (Path(PAPER).read_text().split("[topology]")[0] + '''
[topology]
switching = "fixed"
graph = "C"

[topology.graphs]
C = ["L5->F1", "L6->F1", "L7->F1", "F1->F2", "F2->F3", "F3->F4"]
''')
    path = tmp_path / "chain.toml"
    path.write_text(raw)
    sc = load_scenario(path)
    h = Host(sc, ["L5"], MemoryBus())
    assert h.flow_watch({"F1", "F2", "F3", "F4"}) == {"F1"}  # L5 is heard by F1 alone
    h = Host(sc, ["L5", "L6", "L7"], MemoryBus())
    assert h.flow_watch({"F1", "F2", "F3", "F4"}) == {"F1"}
    h = Host(sc, ["F1"], MemoryBus())
    assert h.flow_watch({"F2", "F3", "F4"}) == {"F2"}  # F2 depends on F1 alone: F2 heard
    h = Host(sc, ["F1", "F3"], MemoryBus())
    assert h.flow_watch({"F2", "F4"}) == {"F4"}  # F2 feeds hosted F3; F4 does not


def _waiting(inbox: Inbox, needs: Needs) -> tuple[threading.Thread, threading.Event]:
    """A loop waiting on ``inbox`` for ``needs`` (started), and the event it sets once woken."""
    woken = threading.Event()

    def loop() -> None:
        with inbox.cond:
            inbox.wait_needs(needs, 10.0)
        woken.set()

    t = threading.Thread(target=loop)
    t.start()
    return t, woken


def test_the_loop_is_woken_once_what_it_needs_is_in() -> None:
    inbox = Inbox(Dims(eta=2, position=2), keep=None)
    needs = Needs(beacons={("F1", 2)}, progress={"F2": 5})
    t, woken = _waiting(inbox, needs)
    b = Beacon("F1", 2, 3, 30, (1.0, 2.0), (1.0, 2.0), "event")
    inbox.on_message("corral/s/beacon/F1", encode(b))
    assert not woken.wait(0.05)  # F2's progress still missing
    tele = Telemetry("F2", 5, 50, (0.0, 0.0), (0.0,), (0.0, 0.0), "G", {}, 0, 1)
    inbox.on_message("corral/s/telemetry/F2", encode(tele))
    assert woken.wait(5.0)
    t.join()
    assert not needs and inbox.named["F2"] == {5: 1} and inbox.progress["F2"] == 5


def test_a_pose_strikes_its_need_off_and_goes_once_used() -> None:
    inbox = Inbox(Dims(eta=2, position=2), keep=None)
    needs = Needs(poses={("F2", 4)})
    assert needs.describe() == "pose 4 of F2"
    t, woken = _waiting(inbox, needs)
    for tick in (6, 4):  # one ahead comes first
        pose = Pose("F2", tick, 10 * tick, (1.0, 2.0), (0.0, 0.5), (1.0, 0.0, 0.0, 1.0))
        inbox.on_message("corral/s/pose/F2", encode(pose))
    assert woken.wait(5.0)
    t.join()
    assert not needs and sorted(inbox.poses["F2"]) == [4, 6] and inbox.first_pose["F2"] == 6
    with inbox.cond:
        inbox.prune("F2", poses_below=5)
    assert sorted(inbox.poses["F2"]) == [6]
    inbox.on_alive("corral/s/alive/F2", True)
    inbox.on_alive("corral/s/alive/F2", False)  # left: a restarted one starts again
    assert "F2" not in inbox.poses and "F2" not in inbox.first_pose

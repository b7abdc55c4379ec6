"""Per-agent cores, and hosts' vectorised batches of them, fed every record in-process in
the lockstep order, equal the engine; a batch equals the cores it vectorises bit for bit."""

from __future__ import annotations

import json
from collections.abc import Sequence

import msgspec
import numpy as np
import pytest

from agent.batch import FollowerBatch, HostPlants
from agent.core import FollowerCore, LeaderCore
from agent.engine import Engine
from agent.plant import LinearBackend
from agent.scenario import Scenario, load_scenario
from agent.synthesis import Gains, synthesise
from agent.wire import Beacon, Pose, SafetyAction, Telemetry, decode, encode
from sim_plant.linear import LinearPlant
from tests.conftest import PAPER, PLANAR

Records = list[tuple[str, dict]]  # type: ignore[type-arg]


def _engine_records(sc: Scenario, gains: dict[str, Gains]) -> Records:
    recs: Records = []
    Engine(sc, gains).run(sink=lambda topic, kind, ts, payload: recs.append(
        (topic, json.loads(payload))))
    return recs


def _add(recs: Records, sc: Scenario, rec: Beacon | Telemetry | Pose | SafetyAction) -> None:
    recs.append((f"corral/{sc.swarm}/{rec.kind}/{rec.agent_id}", json.loads(encode(rec))))


def _core_records(sc: Scenario, gains: dict[str, Gains]) -> Records:
    """One core per follower; each period: leaders' states, the beacons of the triggers
    checked at the end of the last period, updates, then the next period's triggers and
    each telemetry naming its follower's newest beacon (the lockstep order)."""
    leaders = [LeaderCore(sc, ld.id) for ld in sc.leaders]
    cores = [FollowerCore(sc, gains[f.id], f.id) for f in sc.followers]
    plants = [LinearPlant(f.A, f.B, sc.dt_s, f.x0) for f in sc.followers]
    recs: Records = []
    pending = [b for c, pl in zip(cores, plants, strict=True) if (b := c.trigger(0, pl.x))]
    for k in range(sc.ticks):
        for ld in leaders:
            s = ld.state(k)
            for c in cores:
                c.hear_leader(s)
        for b in pending:
            _add(recs, sc, b)
            for c in cores:
                if c.id != b.agent_id:
                    c.hear(b)
        for c, pl in zip(cores, plants, strict=True):  # the safety filter's poses
            if (pose := c.pose(k, pl.x)) is not None:
                _add(recs, sc, pose)
                for other in cores:
                    other.hear_pose(pose)
        teles = []
        for c, pl in zip(cores, plants, strict=True):
            u, tele = c.update(k, pl.x)
            pl.step(u)
            teles.append(tele)
            if c.safety is not None:
                _add(recs, sc, c.safety)
        pending = [b for c, pl in zip(cores, plants, strict=True)
                   if k + 1 < sc.ticks and (b := c.trigger(k + 1, pl.x))]
        for c, tele in zip(cores, teles, strict=True):
            _add(recs, sc, msgspec.structs.replace(tele, seq=c.seq))
        for ld in leaders:
            ld.advance()
    return recs


def _batch_records(sc: Scenario, gains: dict[str, Gains],
                   groups: Sequence[Sequence[str]]) -> Records:
    """The followers in batches ``groups`` (hosts), each hearing the others' beacons and
    poses, in the lockstep order (a pose of period k + 1 as period k ends)."""
    specs = {f.id: f for f in sc.followers}
    leaders = [LeaderCore(sc, ld.id) for ld in sc.leaders]
    batches = [FollowerBatch(sc, gains, g) for g in groups]
    plants = [HostPlants(g, {f: LinearBackend(specs[f], sc.dt_s) for f in g}, sc.n)
              for g in groups]
    recs: Records = []
    pending = [b.trigger(0, pl.state()[0]) for b, pl in zip(batches, plants, strict=True)]
    poses = [b.poses(0, pl.state()[0]) for b, pl in zip(batches, plants, strict=True)]
    for k in range(sc.ticks):
        for i, mine in enumerate(poses):
            for p in mine:
                _add(recs, sc, p)
                for b in (b for j, b in enumerate(batches) if j != i):
                    b.hear_pose(decode("pose", encode(p)))  # type: ignore[arg-type]
        for ld in leaders:
            s = ld.state(k)
            for b in batches:
                b.hear_leader(s)
        for i, beacons in enumerate(pending):
            for bc in beacons:
                _add(recs, sc, bc)
                for j, b in enumerate(batches):
                    if j != i:
                        b.hear(bc, k)
        teles: list[Telemetry] = []
        pending, poses = [], []
        for b, pl in zip(batches, plants, strict=True):
            assert not pl.apply(b.update(k, pl.state()[0]), b.m)
            x, failed = pl.state()
            assert not failed
            pending.append(b.trigger(k + 1, x) if k + 1 < sc.ticks else [])
            poses.append(b.poses(k + 1, x) if k + 1 < sc.ticks else [])
            teles += b.telemetry()
            for rec in b.safety_records():
                _add(recs, sc, rec)  # type: ignore[arg-type]
        for tele in teles:
            _add(recs, sc, tele)
        for ld in leaders:
            ld.advance()
    return recs


def _by_topic(recs: Records) -> dict[str, list[dict]]:  # type: ignore[type-arg]
    out: dict[str, list[dict]] = {}  # type: ignore[type-arg]
    for topic, obj in recs:
        if any(f"/{kind}/" in topic for kind in ("beacon", "telemetry", "pose", "safety")):
            out.setdefault(topic, []).append(obj)
    return out


def _compare(a: Records, b: Records, atol: float = 1e-9) -> None:
    ta, tb = _by_topic(a), _by_topic(b)
    assert ta.keys() == tb.keys()
    for topic in ta:
        assert len(ta[topic]) == len(tb[topic]), topic
        for ra, rb in zip(ta[topic], tb[topic], strict=True):
            assert ra.keys() == rb.keys()
            for field, va in ra.items():
                vb = rb[field]
                if isinstance(va, list):
                    np.testing.assert_allclose(va, vb, rtol=0, atol=atol, err_msg=f"{topic} {field}")
                elif isinstance(va, dict):
                    assert va.keys() == vb.keys()
                    np.testing.assert_allclose(list(va.values()), list(vb.values()), rtol=0,
                                               atol=atol)
                else:
                    assert va == vb, (topic, field)


PAPER_CASES = [[], ["trigger.hold=model"], ["coupling.law=fixed", "trigger.rule=relative"]]
ONE, TWO, EACH = [["F1", "F2", "F3", "F4"]], [["F1", "F3"], ["F4", "F2"]], [["F1"], ["F2"],
                                                                             ["F3"], ["F4"]]


@pytest.mark.parametrize("overrides", PAPER_CASES)
def test_cores_reproduce_engine_paper(overrides: list[str]) -> None:
    sc = load_scenario(PAPER, ["duration_s=4", *overrides])
    gains = synthesise(sc)
    _compare(_engine_records(sc, gains), _core_records(sc, gains))


@pytest.mark.parametrize("overrides", [[], ["safety.rate_hz=50", "safety.speed_max_m_s=20"]],
                         ids=["poses-every-period", "poses-every-2nd"])
def test_cores_reproduce_engine_with_the_safety_filter_at_work(overrides: list[str]) -> None:
    """The filter changes u in some periods (the paper without switching, 8 s), and the
    cores, fed each other's poses, still equal the engine -- with stale poses too; hosts,
    however the followers are shared out among them, are the cores bit for bit."""
    sc = load_scenario(PAPER, ["duration_s=8", "topology.switching=fixed", *overrides])
    gains = synthesise(sc)
    engine, cores = _engine_records(sc, gains), _core_records(sc, gains)
    assert any("/safety/" in topic for topic, _ in engine)
    _compare(engine, cores)
    for groups in (ONE, TWO, EACH):
        _compare(cores, _batch_records(sc, gains, groups), atol=0.0)


def test_cores_reproduce_engine_range_topology() -> None:
    sc = load_scenario(PLANAR, ["duration_s=6"])
    gains = synthesise(sc)
    _compare(_engine_records(sc, gains), _core_records(sc, gains))


@pytest.mark.parametrize(("overrides", "groups"), [
    ([], ONE), ([], TWO), ([], EACH), (PAPER_CASES[1], TWO), (PAPER_CASES[2], ONE)])
def test_batches_are_the_cores_bit_for_bit(overrides: list[str], groups: list[list[str]]) -> None:
    """However the followers are shared out among hosts (hearing each other's poses); and
    so they reproduce the engine."""
    sc = load_scenario(PAPER, ["duration_s=2.5", *overrides])
    gains = synthesise(sc)
    cores = _core_records(sc, gains)
    _compare(cores, _batch_records(sc, gains, groups), atol=0.0)


def test_batch_reproduces_engine_range_topology() -> None:
    sc = load_scenario(PLANAR, ["duration_s=6"])
    gains = synthesise(sc)
    batch = _batch_records(sc, gains, [list(sc.follower_ids)])
    _compare(_core_records(sc, gains), batch, atol=0.0)
    _compare(_engine_records(sc, gains), batch)

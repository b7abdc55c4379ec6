"""A swarm of per-agent cores, fed every message in-process, equals the engine."""

from __future__ import annotations

import json

import numpy as np
import pytest

from agent.core import FollowerCore, LeaderCore
from agent.engine import Engine
from agent.scenario import load_scenario
from agent.synthesis import synthesise
from agent.wire import Beacon, encode
from sim_plant.linear import LinearPlant
from tests.conftest import PAPER, PLANAR


def _engine_records(sc, gains):  # type: ignore[no-untyped-def]
    recs: list[tuple[str, dict]] = []
    Engine(sc, gains).run(sink=lambda topic, kind, ts, payload: recs.append(
        (topic, json.loads(payload))))
    return recs


def _core_records(sc, gains):  # type: ignore[no-untyped-def]
    leaders = [LeaderCore(sc, ld.id) for ld in sc.leaders]
    cores = [FollowerCore(sc, gains[f.id], f.id) for f in sc.followers]
    plants = [LinearPlant(f.A, f.B, sc.dt_s, f.x0) for f in sc.followers]
    recs: list[tuple[str, dict]] = []
    for k in range(sc.ticks):
        for ld in leaders:
            s = ld.state(k)
            for c in cores:
                c.hear_leader(s)
        beacons: list[Beacon] = []
        for c, pl in zip(cores, plants, strict=True):
            b = c.trigger(k, pl.x)
            if b is not None:
                beacons.append(b)
        for b in beacons:
            recs.append((f"corral/{sc.swarm}/beacon/{b.agent_id}", json.loads(encode(b))))
            for c in cores:
                if c.id != b.agent_id:
                    c.hear(b)
        for c, pl in zip(cores, plants, strict=True):
            u, tele = c.update(k, pl.x)
            pl.step(u)
            recs.append((f"corral/{sc.swarm}/telemetry/{tele.agent_id}", json.loads(encode(tele))))
        for ld in leaders:
            ld.advance()
    return recs


def _by_topic(recs):  # type: ignore[no-untyped-def]
    out: dict[str, list[dict]] = {}
    for topic, obj in recs:
        if "/beacon/" in topic or "/telemetry/" in topic:
            out.setdefault(topic, []).append(obj)
    return out


@pytest.mark.parametrize("overrides", [
    [], ["trigger.hold=model"], ["coupling.law=fixed", "trigger.rule=relative"],
])
def test_cores_reproduce_engine_paper(overrides: list[str]) -> None:
    sc = load_scenario(PAPER, ["duration_s=4", *overrides])
    _compare(sc)


def test_cores_reproduce_engine_range_topology() -> None:
    _compare(load_scenario(PLANAR, ["duration_s=6"]))


def _compare(sc) -> None:  # type: ignore[no-untyped-def]
    gains = synthesise(sc)
    a, b = _by_topic(_engine_records(sc, gains)), _by_topic(_core_records(sc, gains))
    assert a.keys() == b.keys()
    for topic in a:
        assert len(a[topic]) == len(b[topic]), topic
        for ra, rb in zip(a[topic], b[topic], strict=True):
            assert ra.keys() == rb.keys()
            for field, va in ra.items():
                vb = rb[field]
                if isinstance(va, list):
                    np.testing.assert_allclose(va, vb, rtol=0, atol=1e-9, err_msg=f"{topic} {field}")
                elif isinstance(va, dict):
                    assert va.keys() == vb.keys()
                    np.testing.assert_allclose(list(va.values()), list(vb.values()), atol=1e-9)
                else:
                    assert va == vb, (topic, field)

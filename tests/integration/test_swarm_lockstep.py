"""The whole runtime: a lockstep swarm of OS processes over Zenoh equals ``corral sim``."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from agent.wire import encode
from corral.cli import main
from corral.session import read_session
from tests.conftest import PAPER


def _records(path: Path) -> dict[str, list[dict]]:
    out: dict[str, list[dict]] = {}
    for topic, kind, _t, rec in read_session(path).messages:
        if kind in ("beacon", "telemetry", "leader", "topology"):
            obj = json.loads(encode(rec))
            out.setdefault(topic, []).append(obj)
    return out


def _assert_same(a: dict[str, list[dict]], b: dict[str, list[dict]]) -> None:
    assert a.keys() == b.keys()
    for topic in a:
        ra = sorted(a[topic], key=lambda r: (r["tick"], r.get("seq", 0)))
        rb = sorted(b[topic], key=lambda r: (r["tick"], r.get("seq", 0)))
        assert len(ra) == len(rb), f"{topic}: {len(ra)} vs {len(rb)} records"
        for x, y in zip(ra, rb, strict=True):
            assert x.keys() == y.keys()
            for field, vx in x.items():
                vy = y[field]
                if isinstance(vx, list):
                    np.testing.assert_allclose(vx, vy, rtol=0, atol=1e-9, err_msg=f"{topic} {field}")
                elif isinstance(vx, dict):
                    assert vx.keys() == vy.keys(), topic
                    np.testing.assert_allclose(list(vx.values()), list(vy.values()), atol=1e-9)
                else:
                    assert vx == vy, (topic, field, vx, vy)


@pytest.mark.slow
@pytest.mark.parametrize("overrides", [["duration_s=4"], ["duration_s=3", "trigger.hold=model"]])
def test_lockstep_swarm_equals_sim(tmp_path: Path, overrides: list[str]) -> None:
    sets = [a for o in overrides for a in ("--set", o)]
    assert main(["sim", str(PAPER), *sets, "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    assert main(["swarm", str(PAPER), *sets, "--out", str(tmp_path / "swarm"), "--quiet"]) == 0
    sim, swarm = _records(tmp_path / "sim" / "session.mcap"), _records(tmp_path / "swarm" / "session.mcap")
    _assert_same(sim, swarm)
    s1 = json.loads((tmp_path / "sim" / "summary.json").read_text())
    s2 = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    assert s1["broadcasts"] == s2["broadcasts"]
    assert s1["topology_switches"] == s2["topology_switches"] > 1  # G1, G2, ... from the clock
    assert s1["containment_error_final"] == pytest.approx(s2["containment_error_final"], abs=1e-9)

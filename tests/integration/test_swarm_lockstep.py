"""The whole runtime: a lockstep swarm of OS processes over Zenoh equals ``corral sim``, in
every layout of its agents on processes."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from agent.generate import generated_scenario, to_toml
from agent.wire import encode
from corral.cli import main
from corral.session import read_session
from tests.conftest import PAPER, ROOT


def _records(path: Path) -> dict[str, list[dict]]:  # type: ignore[type-arg]
    out: dict[str, list[dict]] = {}  # type: ignore[type-arg]
    for topic, kind, _t, rec in read_session(path).messages:
        if kind in ("beacon", "telemetry", "leader", "topology", "pose", "safety"):
            obj = json.loads(encode(rec))
            out.setdefault(topic, []).append(obj)
    return out


def _assert_same(a: dict[str, list[dict]], b: dict[str, list[dict]]) -> None:  # type: ignore[type-arg]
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
                    # a pose's velocity, drift, reach: C A x products, as large as A makes them
                    rtol = 1e-9 if "/pose/" in topic and field != "position" else 0.0
                    np.testing.assert_allclose(vx, vy, rtol=rtol, atol=1e-9,
                                               err_msg=f"{topic} tick {x['tick']} {field}")
                elif isinstance(vx, dict):
                    assert vx.keys() == vy.keys(), topic
                    np.testing.assert_allclose(list(vx.values()), list(vy.values()), atol=1e-9,
                                               err_msg=f"{topic} tick {x['tick']} {field} {vx} "
                                                       f"against {vy}")
                else:
                    assert vx == vy, (topic, field, vx, vy)


def _sim_and_swarm(tmp_path: Path, scenario: Path, sets: list[str], hosts: str) -> None:
    assert main(["sim", str(scenario), *sets, "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    assert main(["swarm", str(scenario), *sets, "--hosts", hosts,
                 "--out", str(tmp_path / "swarm"), "--quiet"]) == 0
    sim = _records(tmp_path / "sim" / "session.mcap")
    _assert_same(sim, _records(tmp_path / "swarm" / "session.mcap"))
    s1 = json.loads((tmp_path / "sim" / "summary.json").read_text())
    s2 = json.loads((tmp_path / "swarm" / "summary.json").read_text())
    assert s1["broadcasts"] == s2["broadcasts"]
    assert s1["topology_switches"] == s2["topology_switches"] >= 1  # from the clock
    assert s1["containment_error_final"] == pytest.approx(s2["containment_error_final"], abs=1e-9)


#: per-agent (the deployment layout), the default, one host for everything, two hosts (the
#: followers split), three (leaders and followers on different ones, records crossing both
#: ways); the safety filter on, its poses crossing between hosts
LAYOUTS = ["per-agent", "auto", "1", "2", "3"]


@pytest.mark.slow
@pytest.mark.parametrize("hosts", LAYOUTS)
@pytest.mark.parametrize("overrides", [["duration_s=4"], ["duration_s=3", "trigger.hold=model"]])
def test_lockstep_swarm_equals_sim(tmp_path: Path, overrides: list[str], hosts: str) -> None:
    _sim_and_swarm(tmp_path, PAPER, [a for o in overrides for a in ("--set", o)], hosts)


@pytest.mark.slow
@pytest.mark.parametrize("hosts", ["per-agent", "2"])
def test_lockstep_swarm_with_a_pose_every_other_period_equals_sim(tmp_path: Path,
                                                                  hosts: str) -> None:
    """Poses every second period (the others' aged by one period in between, their discs
    grown at a speed limit): each host waits for every other follower's pose of the pose
    period, as the engine uses them."""
    sets = ["duration_s=3", "topology.switching=fixed", "safety.rate_hz=50",
            "safety.speed_max_m_s=20"]
    _sim_and_swarm(tmp_path, PAPER, [a for o in sets for a in ("--set", o)], hosts)


@pytest.mark.slow
def test_generated_64_agents_equal_sim(tmp_path: Path) -> None:
    """README's bigger swarm, as documented: ``python -m agent.generate 61 g.toml``, then
    ``corral swarm g.toml`` in the default layout (2 simulated seconds here)."""
    path = tmp_path / "g.toml"
    subprocess.run([sys.executable, "-m", "agent.generate", "61", str(path)], cwd=ROOT,
                   check=True, timeout=120)
    _sim_and_swarm(tmp_path, path, ["--set", "duration_s=2"], "auto")


@pytest.mark.slow
def test_generated_swarm_on_two_hosts_equals_sim(tmp_path: Path) -> None:
    """A generated swarm on two hosts: records cross between them both ways."""
    path = tmp_path / "g.toml"
    path.write_text(to_toml(dict(generated_scenario(21, overrides={"duration_s": 1.5}).resolved)))
    _sim_and_swarm(tmp_path, path, [], "2")

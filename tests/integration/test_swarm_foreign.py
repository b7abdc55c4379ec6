"""A foreign session floods a running swarm's keys with malformed payloads: every one is
counted as rejected, none reaches a controller (the run still equals corral sim), no
process dies -- in the default layout and with a process per agent (whose followers hear
each other's poses)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import pytest

from agent.bus import ZenohBus, ZenohOptions
from corral.cli import main
from corral.summary import summarize
from tests.conftest import PAPER
from tests.foreign import bad_payloads
from tests.integration.swarmtools import attach, processes

pytestmark = pytest.mark.slow
OVERRIDES = ["duration_s=6"]
KEYS = ["beacon/F1", "beacon/F3", "leader/L5", "leader/L7", "clock", "ack/F2", "telemetry/F4",
        "pose/F2"]
FOLLOWERS, LEADERS = ("F1", "F2", "F3", "F4"), ("L5", "L6", "L7")


def _rejected(log: Path, agent: str | None = None) -> int:
    line = rf"^{agent}: .*" if agent else r".*"
    m = re.search(line + r" (\d+) (?:payloads )?rejected$", log.read_text(), re.MULTILINE)
    assert m, log.read_text()
    return int(m.group(1))


def _listens_to(agent: str) -> set[str]:
    """The keys an agent's own process subscribes to, lockstep, in the paper's graphs
    (every follower hears every leader and every other follower in one of them): the
    clock; a follower its senders' beacons and leader states and the telemetry of the
    followers it hears (the beacon each period uses); the acks (joins) of those it hears
    and of those that hear it; a leader, the telemetry of F1 (of the four followers that
    hear it, all depending on each other, it needs one's progress: agent.host.flow_watch);
    a follower, every other follower's poses (its safety filter's)."""
    others = set(FOLLOWERS) - {agent}
    if agent in LEADERS:
        return {"clock", "telemetry/F1", *(f"ack/{f}" for f in FOLLOWERS)}
    return {"clock", *(f"beacon/{f}" for f in others), *(f"leader/{ld}" for ld in LEADERS),
            *(f"telemetry/{f}" for f in others), *(f"ack/{a}" for a in others | set(LEADERS)),
            *(f"pose/{f}" for f in others)}


@pytest.mark.parametrize("hosts", ["auto", "per-agent"])
def test_foreign_payloads_are_rejected_and_harmless(tmp_path: Path, hosts: str) -> None:
    sw, watch = processes(tmp_path / "swarm", OVERRIDES, speed=2.0, hosts=hosts)
    sent: dict[str, int] = {}
    with sw:
        attach(sw, watch)
        sw.start()
        assert watch.wait_tick(60)
        with ZenohBus(ZenohOptions(config_file=sw.client_cfg)) as foreign:
            for i, (suffix, payload) in enumerate(bad_payloads(3000, n=2, seed=11)):
                # the generator's own key, or another of the swarm's keys
                k = suffix if i % 2 else KEYS[i % len(KEYS)]
                foreign.publish(f"corral/{sw.sc.swarm}/{k}", payload)
                sent[k] = sent.get(k, 0) + 1
            sw.supervise()  # the foreign session stays open until its payloads are out
        codes = sw.exit_codes()
    assert all(c == 0 for c in codes.values()), codes

    def heard_by(agent: str) -> int:
        """What ``agent`` counts: the payloads on its keys, but those of the agents on its
        own host, whose records it takes in-process (the host does not subscribe to them)."""
        mates = set(sw.hosts[sw.host_of(agent)])
        return sum(n for k, n in sent.items()
                   if k in _listens_to(agent) and k.rsplit("/", 1)[-1] not in mates)

    for agent in (*FOLLOWERS, *LEADERS):
        assert _rejected(sw.logs / f"{sw.host_of(agent)}.log", agent) == heard_by(agent), agent
    assert _rejected(sw.logs / "clock.log") == sum(n for k, n in sent.items() if k.startswith("ack/"))
    assert _rejected(sw.logs / "recorder.log") == sum(sent.values())
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    assert main(["sim", str(PAPER), *sets, "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    ref = json.loads((tmp_path / "sim" / "summary.json").read_text())
    got = summarize(sw.session)
    assert got["broadcasts"] == ref["broadcasts"]
    assert got["containment_error_final"] == pytest.approx(ref["containment_error_final"], abs=1e-9)

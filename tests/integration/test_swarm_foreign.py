"""A foreign session floods a running swarm's keys with malformed payloads: every one is
counted as rejected, none reaches a controller (the run still equals corral sim), no
process dies."""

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
KEYS = ["beacon/F1", "beacon/F3", "leader/L5", "leader/L7", "clock", "ack/F2", "telemetry/F4"]


def _rejected(log: Path) -> int:
    m = re.search(r"(\d+) (?:payloads )?rejected$", log.read_text(), re.MULTILINE)
    assert m, log.read_text()
    return int(m.group(1))


def test_foreign_payloads_are_rejected_and_harmless(tmp_path: Path) -> None:
    sw, watch = processes(tmp_path / "swarm", OVERRIDES, speed=2.0)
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
    def heard_by(fid: str) -> int:
        """A follower subscribes to the clock and to the agents it may hear (here every
        leader and every other follower), not to its own beacons."""
        return sum(n for k, n in sent.items()
                   if k == "clock" or k.startswith("leader/")
                   or (k.startswith("beacon/") and k != f"beacon/{fid}"))

    for fid in ("F1", "F2", "F3", "F4"):
        assert _rejected(sw.logs / f"{fid}.log") == heard_by(fid)
    for lid in ("L5", "L6", "L7"):
        assert _rejected(sw.logs / f"{lid}.log") == sent["clock"]
    assert _rejected(sw.logs / "clock.log") == sum(n for k, n in sent.items() if k.startswith("ack/"))
    assert _rejected(sw.logs / "recorder.log") == sum(sent.values())
    sets = [a for o in OVERRIDES for a in ("--set", o)]
    assert main(["sim", str(PAPER), *sets, "--out", str(tmp_path / "sim"), "--quiet"]) == 0
    ref = json.loads((tmp_path / "sim" / "summary.json").read_text())
    got = summarize(sw.session)
    assert got["broadcasts"] == ref["broadcasts"]
    assert got["containment_error_final"] == pytest.approx(ref["containment_error_final"], abs=1e-9)

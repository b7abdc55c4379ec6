"""Helpers for tests that run swarms of real processes."""

from __future__ import annotations

import os
import threading
from collections.abc import Sequence
from pathlib import Path

from agent.errors import WireError
from agent.scenario import load_scenario
from agent.wire import Telemetry, decode_keyed, key
from corral.swarm import HOSTS_AUTO, SwarmProcesses
from tests.conftest import PAPER, ROOT

#: put on PYTHONPATH, it registers the test plant backend ``faulty:`` (tests/plugins)
PLUGINS = ROOT / "tests" / "plugins"


class TickWatch:
    """Sets events as a follower's periods go by (the hub hears its telemetry)."""

    def __init__(self, fid: str = "F1") -> None:
        self.fid = fid
        self.tick = -1
        self.cond = threading.Condition()

    def on_telemetry(self, k: str, payload: bytes) -> None:
        try:
            _kind, _sender, rec = decode_keyed(k, payload)
        except WireError:
            return  # a foreign test payload
        if isinstance(rec, Telemetry):
            with self.cond:
                self.tick = max(self.tick, rec.tick)
                self.cond.notify_all()

    def wait_tick(self, k: int, timeout_s: float = 60.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.tick >= k, timeout=timeout_s)


def processes(out: Path, overrides: Sequence[str], clock: str = "lockstep",
              speed: float | None = None, hosts: str | int = HOSTS_AUTO,
              plants: dict[str, str] | None = None,
              on_agent_exit: str = "continue") -> tuple[SwarmProcesses, TickWatch]:
    """The paper swarm's processes (not started), children able to load the test plants."""
    sc = load_scenario(PAPER, list(overrides))
    sw = SwarmProcesses(sc, str(PAPER), overrides, out, clock, speed, plants,
                        on_agent_exit=on_agent_exit, hosts=hosts)
    sw.env["PYTHONPATH"] = os.pathsep.join(
        p for p in (str(PLUGINS), str(ROOT), os.environ.get("PYTHONPATH", "")) if p)
    return sw, TickWatch()


def attach(sw: SwarmProcesses, watch: TickWatch) -> None:
    assert sw.hub is not None
    sw.hub.subscribe(key(sw.sc.swarm, "telemetry", watch.fid), watch.on_telemetry)

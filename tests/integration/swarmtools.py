"""Helpers for tests that run swarms of real processes."""

from __future__ import annotations

import threading
from collections.abc import Sequence
from pathlib import Path

from agent.errors import WireError
from agent.scenario import load_scenario
from agent.wire import ClockTick, decode, key
from corral.swarm import SwarmProcesses
from tests.conftest import PAPER


class TickWatch:
    """Sets events as the clock releases periods (the hub hears every clock message)."""

    def __init__(self) -> None:
        self.tick = -1
        self.cond = threading.Condition()

    def on_clock(self, _k: str, payload: bytes) -> None:
        try:
            msg = decode("clock", payload)
        except WireError:
            return  # a foreign test payload
        if isinstance(msg, ClockTick) and msg.phase == "update":
            with self.cond:
                self.tick = msg.tick
                self.cond.notify_all()

    def wait_tick(self, k: int, timeout_s: float = 60.0) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: self.tick >= k, timeout=timeout_s)


def processes(out: Path, overrides: Sequence[str], clock: str = "lockstep",
              speed: float | None = None) -> tuple[SwarmProcesses, TickWatch]:
    sc = load_scenario(PAPER, list(overrides))
    sw = SwarmProcesses(sc, str(PAPER), overrides, out, clock, speed)
    return sw, TickWatch()


def attach(sw: SwarmProcesses, watch: TickWatch) -> None:
    assert sw.hub is not None
    sw.hub.subscribe(key(sw.sc.swarm, "clock"), watch.on_clock)

"""Trigger rules and their invariants on the paper scenario."""

from __future__ import annotations

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from agent import trigger as trig
from agent.engine import Engine
from agent.scenario import TriggerSpec, load_scenario
from agent.synthesis import synthesise
from tests.conftest import PAPER


def _count(overrides: list[str]) -> int:
    sc = load_scenario(PAPER, ["duration_s=6", *overrides])
    return int(Engine(sc, synthesise(sc)).run().broadcasts.sum())


def test_decide_rules() -> None:
    err = np.array([0.0, 0.02, 0.2, 0.0])
    zn = np.array([1.0, 1.0, 1.0, 1.0])
    since = np.array([1, 1, 1, 100])
    mixed = TriggerSpec("mixed", 0.05, 0.01, "zoh", 1.0)
    got = trig.decide(5, err, zn, since, mixed, trig.silence_ticks(mixed, 0.01))
    assert got.tolist() == [trig.NONE, trig.NONE, trig.EVENT, trig.HEARTBEAT]
    rel = TriggerSpec("relative", 0.01, 0.0, "zoh", None)
    assert trig.decide(5, err, zn, since, rel, None).tolist() == [0, 2, 2, 0]
    assert (trig.decide(0, err, zn, since, rel, None) == trig.INITIAL).all()


@settings(max_examples=12, deadline=None)
@given(st.sampled_from(["relative", "mixed"]), st.floats(0.0, 0.5), st.floats(0.0, 0.1),
       st.sampled_from(["zoh", "model"]))
def test_periodic_bounds_every_rule(rule: str, sigma: float, eps0: float, hold: str) -> None:
    periodic = _count(["trigger.rule=periodic"])
    assert periodic == 4 * 600
    assert _count([f"trigger.rule={rule}", f"trigger.sigma={sigma}", f"trigger.eps0={eps0}",
                   f"trigger.hold={hold}"]) <= periodic


@settings(max_examples=12, deadline=None, derandomize=True)
@given(st.floats(0.0, 0.3), st.floats(1e-3, 0.1))
def test_model_hold_never_needs_more_events_than_zoh(sigma: float, eps0: float) -> None:
    """With a fixed graph and fixed weights the model prediction is exact once the
    observers agree, so it never needs more events. Found by hypothesis, and why the
    property is stated this narrowly: with variable coupling the weights move with the
    agents and the prediction is no longer exact (relative, sigma 0.44: 52 vs 47); and the
    relative rule without a floor fires on rounding noise once z -> 0 (sigma 0.008:
    every period under model hold), which is what mixed's eps0 is for; and where sigma is
    so large that heartbeats do most of the broadcasting (sigma 0.65: 40 vs 39), one
    event more or less shifts the heartbeats. Derandomized, so CI runs the same cases."""
    common = ["topology.switching=fixed", "trigger.rule=mixed", f"trigger.sigma={sigma}",
              f"trigger.eps0={eps0}", "coupling.law=fixed"]
    assert _count([*common, "trigger.hold=model"]) <= _count([*common, "trigger.hold=zoh"])


def test_heartbeat_bounds_silence() -> None:
    sc = load_scenario(PAPER, ["duration_s=6", "trigger.sigma=1000", "trigger.max_silence_s=0.5"])
    res = Engine(sc, synthesise(sc)).run()
    # initial broadcast at t=0 then one heartbeat every 0.5 s: 1 + floor(5.99/0.5)
    assert res.broadcasts.tolist() == [12] * 4

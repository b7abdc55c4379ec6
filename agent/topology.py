"""Switching sources: which graph (or which edges) is active in a control period.

* ``fixed``: ``topology.graph`` always.
* ``schedule``: ``topology.sequence`` in turn, ``dwell_s`` each (G1 -> G2 -> G3 -> G1 ...).
  The period starting at tick k uses the graph at time ``k dt`` (a switch that falls
  inside a period takes effect at the next period start).
* ``range``: an edge of the candidate graph ``topology.graph`` is on while the receiver's
  own position and the sender's position as last heard are closer than ``radius``; once
  on, it stays on until they are farther than ``radius + hysteresis``.

The in-process engine and the distributed runtime call these same functions.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from agent.scenario import Scenario

__all__ = [
    "active_graph_name",
    "distances",
    "graph_switches",
    "graphs_in_use",
    "range_graph_name",
    "range_update",
    "stamp_ns",
]


def stamp_ns(tick: int, dt_s: float) -> int:
    """Simulated time of a period start, in integer nanoseconds."""
    return tick * round(dt_s * 1e9)


def active_graph_name(sc: Scenario, tick: int) -> str:
    """The declared graph in force for the period starting at ``tick``."""
    t = sc.topology
    if t.switching != "schedule":
        return t.graph
    slot = math.floor(tick * sc.dt_s / t.dwell_s + 1e-9)
    return t.sequence[slot % len(t.sequence)]


def range_graph_name(sc: Scenario) -> str:
    """The name a range topology's graph goes by in records: ``<candidate>@range``."""
    return f"{sc.topology.graph}@range"


def graph_switches(sc: Scenario) -> list[tuple[int, str]]:
    """``(tick, graph)`` for every period whose graph differs from the previous period's,
    the first period included: what ``TopologyEvent`` records say. A range topology is
    one graph by name (its edges change, its name does not)."""
    if sc.topology.switching == "range":
        return [(0, range_graph_name(sc))]
    out: list[tuple[int, str]] = []
    for k in range(sc.ticks):
        g = active_graph_name(sc, k)
        if not out or out[-1][1] != g:
            out.append((k, g))
    return out


def graphs_in_use(sc: Scenario) -> list[str]:
    """The declared graphs a run can use: the sequence of a schedule, else
    ``topology.graph`` (a range topology's candidates)."""
    t = sc.topology
    return list(dict.fromkeys(t.sequence)) if t.switching == "schedule" else [t.graph]


def distances(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    """Row-wise Euclidean distances between (E, d) arrays."""
    diff = a - b
    out: NDArray[np.float64] = np.sqrt(np.sum(diff * diff, axis=-1))
    return out


def range_update(
    on: NDArray[np.bool_], d: NDArray[np.float64], radius: float, hysteresis: float
) -> NDArray[np.bool_]:
    """New on/off state of candidate edges at distances ``d`` (hysteresis band)."""
    out: NDArray[np.bool_] = np.where(on, d <= radius + hysteresis, d < radius)
    return out

"""Generated scenarios for benchmarks and scale tests.

``generated_scenario(p)`` is the paper's section-5 system grown to ``p`` followers:
the same exosystem and leaders, followers cycling through the paper's four plants and
gains, and a sparse random graph (seeded) in which every follower hears at most
``degree`` others and every follower has a directed path from a leader by construction
(follower i hears either a leader or some follower j < i first).
"""

from __future__ import annotations

import random
import tomllib
from pathlib import Path
from typing import Any

from agent.scenario import Scenario, scenario_from_dict

__all__ = ["generated_scenario", "to_toml"]

_PAPER = Path(__file__).resolve().parent.parent / "scenarios" / "paper.toml"


def generated_scenario(p: int, *, degree: int = 2, leader_every: int = 8, seed: int = 1,
                       overrides: dict[str, Any] | None = None) -> Scenario:
    """A validated scenario with ``p`` followers and the paper's three leaders."""
    base = tomllib.loads(_PAPER.read_text(encoding="utf-8"))
    rng = random.Random(seed)
    templates = list(base["followers"].values())
    leaders = list(base["leaders"])
    followers: dict[str, Any] = {}
    edges: list[str] = []
    for i in range(p):
        fid = f"F{i + 1}"
        t = dict(templates[i % len(templates)])
        t["x0"] = [rng.uniform(-6, 6), rng.uniform(-6, 6)]
        followers[fid] = t
        senders: set[str] = set()
        if i == 0 or i % leader_every == 0:
            senders.add(leaders[i % len(leaders)])
        else:
            senders.add(f"F{rng.randrange(i) + 1}")
        while len(senders) < min(degree, i + 1) and p > 1:
            j = rng.randrange(p)
            if j != i:
                senders.add(f"F{j + 1}")
        edges += [f"{s}->{fid}" for s in sorted(senders)]
    raw = dict(base)
    raw["name"] = f"generated-{p}"
    raw["swarm"] = f"gen{p}"
    raw["followers"] = followers
    raw["topology"] = {"switching": "fixed", "graphs": {"G": edges}, "graph": "G"}
    # fixed weights: a follower whose only in-edge is a leader would otherwise lose it
    # (variable coupling is 0 at close range) once it sits on that leader
    raw["coupling"] = {**raw["coupling"], "law": "fixed"}
    for key, value in (overrides or {}).items():
        node = raw
        *path, last = key.split(".")
        for part in path:
            node = node.setdefault(part, {})
        node[last] = value
    return scenario_from_dict(raw, f"<generated p={p}>")


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int | float):
        return repr(float(v)) if isinstance(v, float) else str(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise TypeError(f"cannot write {type(v).__name__} as a TOML value")


def to_toml(resolved: dict[str, Any]) -> str:
    """A resolved scenario (:attr:`Scenario.resolved`) as a TOML file that
    :func:`agent.scenario.load_scenario` reads back to the same scenario."""
    lines: list[str] = []

    def table(prefix: str, d: dict[str, Any]) -> None:
        scalars = [(k, v) for k, v in d.items() if not isinstance(v, dict) and v is not None]
        if prefix and scalars:
            lines.append(f"\n[{prefix}]")
        for k, v in scalars:
            lines.append(f"{k} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                table(f"{prefix}.{k}" if prefix else k, v)

    table("", resolved)
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    import sys

    if len(sys.argv) != 3:
        raise SystemExit("usage: python -m agent.generate FOLLOWERS OUT.toml")
    Path(sys.argv[2]).write_text(to_toml(dict(generated_scenario(int(sys.argv[1])).resolved)))

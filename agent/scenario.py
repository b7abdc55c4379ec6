"""Scenario files: loaded, overridden, validated once, then immutable.

Each table of a scenario file (``scenarios/paper.toml``) is a frozen ``msgspec.Struct``,
declared once (the ``[vehicle]`` table in :mod:`agent.vehicle`): a field per key, with its
type, bounds and default. :func:`load_scenario` applies the ``--set`` overrides
(:mod:`agent.overrides`), decodes with ``msgspec.convert``, then checks what a type cannot
say (``_check``: shapes in n and m, cross-field rules; ``_prepare``: edges naming agents,
non-finite numbers). :attr:`Scenario.resolved` comes from the same declarations. A problem
raises :class:`~agent.errors.ScenarioError` naming the file and the dotted key; synthesis
and graph checks come after (:mod:`agent.synthesis`, :mod:`agent.graph`)."""

from __future__ import annotations

import functools
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Final

import msgspec
import numpy as np
from msgspec import Meta
from numpy.typing import NDArray

from agent._safety_table import SafetySpec, fit_safety
from agent._validation import (
    ID_TEXT,
    Id,
    NonNegative,
    Pair,
    Positive,
    Table,
    explain,
    one_of,
    said,
    says,
)
from agent.errors import ScenarioError
from agent.overrides import apply_overrides, parse_override, read_scenario_file
from agent.vehicle import GeofenceSpec, VehicleSpec

__all__ = ["CouplingSpec", "Edge", "FollowerSpec", "LeaderSpec", "SafetySpec", "Scenario",
           "TopologySpec", "TriggerSpec", "load_scenario"]

Matrix = NDArray[np.float64]  # read-only, from a list of numbers (a vector) or of rows
_EDGE_RE: Final = re.compile(r"^\s*([A-Za-z][\w\-]*)\s*->\s*([A-Za-z][\w\-]*)\s*$")
_KEYED: Final = ("leaders", "followers")  # tables of tables keyed by agent id
_DIMS: Final = {"m": "inputs in B", "n": "states in exosystem.S"}  # see says(dims=…)


@dataclass(frozen=True)
class Edge:
    """A directed communication edge: ``receiver`` hears ``sender``."""

    sender: str
    receiver: str

    def __str__(self) -> str:
        return f"{self.sender}->{self.receiver}"


class LeaderSpec(Table, frozen=True):
    id: Id  # the table's key
    v0: Annotated[Matrix, says(dims="n")]


class FollowerSpec(Table, frozen=True):
    id: Id  # the table's key
    A: Annotated[Matrix, says(dims="nn")]
    B: Annotated[Matrix, says(dims="nm")]
    x0: Annotated[Matrix, says(dims="n")]
    eta0: Annotated[Matrix, says(dims="n")]  # default: x0
    K1: Annotated[Matrix | None, says(dims="mn")] = None  # None: computed by LQR
    plant: str = "linear:"  # plant backend URI
    altitude_m: Positive | None = None  # vehicle: flight altitude above its origin
    origin_ned_m: Pair = (0.0, 0.0)  # vehicle, frame "local": its origin
    vehicle: VehicleSpec | None = None  # the scenario's [vehicle] table (set by the loader)


class CouplingSpec(Table, frozen=True):
    law: Annotated[str, one_of("fixed", "variable")] = "fixed"
    weight: Positive = 1.0
    beta_hat: Positive = 0.3
    gamma1: Positive = 0.2
    zeta: Positive = 16.0
    gamma2: Positive = 8.0
    a_max: Annotated[float, Meta(ge=1)] = 5.0


class TriggerSpec(Table, frozen=True):
    rule: Annotated[str, one_of("periodic", "relative", "mixed")] = "periodic"
    sigma: NonNegative = 0.05
    eps0: NonNegative = 0.01
    hold: Annotated[str, one_of("zoh", "model")] = "zoh"
    max_silence_s: Positive | None = 1.0  # None (0, "none" or false in the file): no heartbeat


class TopologySpec(Table, frozen=True):
    graphs: Mapping[Id, tuple[Edge, ...]]  # NAME = ["SENDER->RECEIVER", ...]
    graph: str  # fixed: the graph; range: the candidate edges (default: the first graph)
    sequence: Annotated[tuple[str, ...], Meta(min_length=1)]  # schedule (default: all graphs)
    switching: Annotated[str, one_of("fixed", "schedule", "range")] = "fixed"
    dwell_s: Positive = 1.0
    radius: Positive = math.inf  # range: required
    hysteresis: NonNegative = 0.0


class Exosystem(Table, frozen=True):
    S: Annotated[Matrix, says(dims="nn")]


class Observer(Table, frozen=True):
    gamma: Positive = 1.0


class _File(Table, frozen=True):
    """The top level of a scenario file."""

    name: str
    duration_s: Positive
    exosystem: Exosystem
    leaders: tuple[LeaderSpec, ...]
    followers: tuple[FollowerSpec, ...]
    topology: TopologySpec
    swarm: Id  # default: name
    position: Annotated[tuple[Annotated[int, Meta(ge=0)], ...], Meta(min_length=1)]  # default: all
    dt_s: Positive = 0.01
    record_every: Annotated[int, Meta(ge=1)] = 1
    observer: Observer = Observer()
    coupling: CouplingSpec = CouplingSpec()
    trigger: TriggerSpec = TriggerSpec()
    vehicle: VehicleSpec | None = None
    safety: SafetySpec = SafetySpec()


class Scenario(_File, frozen=True, kw_only=True):
    """A validated scenario: the file's tables, defaults filled in. Arrays are read-only."""

    source: str  # file the scenario came from (for messages)
    resolved: Mapping[str, Any]  # the scenario as a plain dict, defaults filled in

    @property
    def S(self) -> Matrix:
        return self.exosystem.S

    @property
    def gamma(self) -> float:
        return self.observer.gamma

    @property
    def n(self) -> int:
        return int(self.S.shape[0])

    @property
    def ticks(self) -> int:
        """Number of control periods in the run."""
        return math.floor(self.duration_s / self.dt_s + 1e-9)

    @property
    def follower_ids(self) -> tuple[str, ...]:
        return tuple(f.id for f in self.followers)

    @property
    def leader_ids(self) -> tuple[str, ...]:
        return tuple(ld.id for ld in self.leaders)


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Load, override and validate a scenario file; raises ScenarioError."""
    src, raw = str(path), read_scenario_file(path)
    parsed = [parse_override(o) for o in overrides or []]
    return scenario_from_dict(apply_overrides(raw, parsed), src)


def scenario_from_dict(raw: dict[str, Any], src: str = "<scenario>") -> Scenario:
    """Validate a scenario given as a plain dict (parsed TOML, or a :attr:`Scenario.resolved`)."""
    doc = _prepare(raw, src)
    try:
        f = msgspec.convert(doc, _File, dec_hook=_matrix)
    except msgspec.ValidationError as exc:
        check = functools.partial(msgspec.convert, type=_File, dec_hook=_matrix)
        raise ScenarioError(f"{src}: {explain(exc, doc, check)}") from None
    _check(f, doc, src)
    followers = tuple(msgspec.structs.replace(fo, vehicle=f.vehicle) for fo in f.followers)
    return Scenario(**{**msgspec.structs.asdict(f), "followers": followers}, source=src,
                    resolved=_resolved(f))


def _err(src: str, where: str, msg: str) -> ScenarioError:
    return ScenarioError(f"{src}: {where or 'scenario'}: {msg}")


def _clean(v: Any, src: str, where: str, entry: bool = False) -> Any:
    """A copy without None (JSON's null: not given); a non-finite number is an error (a
    type's bounds let inf through)."""
    if isinstance(v, dict):
        return {k: _clean(x, src, f"{where}.{k}".lstrip(".")) for k, x in v.items()
                if x is not None}
    if isinstance(v, list | tuple):
        return [x if type(x) is int or (type(x) is float and math.isfinite(x))
                else _clean(x, src, where, True) for x in v]
    if isinstance(v, float) and not math.isfinite(v):
        raise _err(src, where, f"non-finite entry {v!r}" if entry
                   else f"expected a finite number, found {v!r}")
    return v


def _prepare(raw: Any, src: str) -> dict[str, Any]:
    """The file as ``_File`` decodes it: each agent's table with its id (the key), the
    defaults that depend on other keys, and the graphs parsed (they name the agents)."""
    doc = _clean(raw, src, "")
    if not isinstance(doc, dict):
        raise _err(src, "", f"expected a table, found {doc!r}")
    for table in _KEYED:
        if not isinstance(entries := doc.get(table), dict) or not entries:
            raise _err(src, table, f"expected at least one [{table}.<id>] table")
        for key, entry in entries.items():
            if not isinstance(entry, dict):
                raise _err(src, f"{table}.{key}", f"expected a table named by {ID_TEXT}")
            if given := sorted({"id", "vehicle"} & entry.keys()):  # set by the loader
                raise ScenarioError(f"{src}: unknown key '{table}.{key}.{given[0]}'")
            if "x0" in entry:
                entry.setdefault("eta0", entry["x0"])
        doc[table] = [{"id": key, **entry} for key, entry in entries.items()]
    if "name" in doc:
        doc.setdefault("swarm", doc["name"])
    if isinstance(exo := doc.get("exosystem"), dict) and isinstance(exo.get("S"), list):
        doc.setdefault("position", list(range(len(exo["S"]))))
    if isinstance(topo := doc.get("topology"), dict) and "graphs" in topo:
        topo["graphs"] = _graphs(topo["graphs"], {e["id"] for t in _KEYED for e in doc[t]}, src)
        topo.setdefault("graph", next(iter(topo["graphs"])))
        topo.setdefault("sequence", list(topo["graphs"]))
    if isinstance(tr := doc.get("trigger"), dict) and tr.get("max_silence_s") in (0, "none", False):
        tr["max_silence_s"] = None  # no heartbeat
    fit_safety(doc)
    return doc


def _graphs(raw: Any, agents: set[str], src: str) -> dict[str, tuple[Edge, ...]]:
    if not isinstance(raw, dict) or not raw:
        raise _err(src, "topology.graphs", "expected at least one graph, like G1 = [\"L1->F1\"]")
    graphs: dict[str, tuple[Edge, ...]] = {}
    for name, edges in raw.items():
        where, seen = f"topology.graphs.{name}", dict[Edge, None]()
        if not isinstance(edges, list) or not all(isinstance(e, str) for e in edges):
            raise _err(src, where, "expected a list of edges like \"L1->F1\" (sender->receiver)")
        for text in edges:
            if not (mt := _EDGE_RE.match(text)):
                raise _err(src, where, f"edge {text!r}: expected \"SENDER->RECEIVER\"")
            e = Edge(mt[1], mt[2])
            if unknown := [who for who in (e.sender, e.receiver) if who not in agents]:
                raise _err(src, where, f"edge {text!r}: unknown agent {unknown[0]!r}")
            if e.sender == e.receiver or e in seen:
                what = "a self-loop" if e.sender == e.receiver else "appears twice"
                raise _err(src, where, f"edge {text!r}: {what}")
            seen[e] = None
        graphs[name] = tuple(seen)
    return graphs


def _matrix(tp: Any, obj: Any) -> Matrix:
    """msgspec's hook for a :data:`Matrix` (its shape is checked in ``_check``)."""
    if tp is not Matrix:
        raise NotImplementedError
    rows = obj if isinstance(obj, list) and obj and all(isinstance(r, list) for r in obj) else [obj]
    if not all(isinstance(r, list) and r for r in rows) or len({len(r) for r in rows}) != 1:
        raise ValueError(f"expected a list of numbers or of rows of one length, found {obj!r}")
    for item in (item for row in rows for item in row if type(item) not in (int, float)):
        raise ValueError(f"non-numeric entry {item!r}")
    a = np.array(obj, dtype=np.float64)
    a.setflags(write=False)
    return a


def _check(f: _File, doc: dict[str, Any], src: str) -> None:
    """What the types cannot say: shapes in n and m, and the rules across keys and tables."""

    def need(holds: bool, key: str, msg: str) -> None:
        if not holds:
            raise _err(src, key, msg)

    sizes: dict[str, int] = {}  # n: the rows of exosystem.S; m: the columns of a follower's B
    specs: list[tuple[str, Table]] = [("exosystem", f.exosystem), *(
        (f"{t}.{s.id}", s) for t in _KEYED for s in getattr(f, t))]
    for where, spec in specs:
        sizes = {"n": sizes["n"]} if sizes else {}
        for key, dims in said(type(spec), "dims").items():
            if (a := getattr(spec, key)) is None:
                continue
            for d, got in zip(dims, a.shape, strict=False):
                sizes.setdefault(d, got)
            if a.shape != (want := tuple(sizes.get(d, d) for d in dims)):
                why = ", ".join(f"{d} = {sizes[d]} {_DIMS[d]}" for d in sorted(set(dims))
                                if d in sizes)
                kind = "vector (" if len(dims) == 1 else f"matrix ({'×'.join(dims)}, "
                text, got = ("×".join(map(str, t)) for t in (want, a.shape))
                raise _err(src, f"{where}.{key}", f"expected a {text} {kind}{why}), found {got}")
    n, c, topo, silence = sizes["n"], f.coupling, f.topology, f.trigger.max_silence_s
    need(f.duration_s >= f.dt_s, "duration_s",
         f"expected at least one control period ({f.dt_s:g} s)")
    need(max(f.position) < n and len(set(f.position)) == len(f.position), "position",
         f"expected distinct indices in 0..{n - 1}, found {list(f.position)}")
    for x in f.followers:
        need(x.id not in {ld.id for ld in f.leaders}, "followers", f"id {x.id!r} is also a leader")
    need(c.gamma1 < c.beta_hat, "coupling.gamma1",
         f"expected gamma1 < beta_hat ({c.beta_hat:g}), found {c.gamma1:g}")
    need(c.gamma2 < c.zeta, "coupling.gamma2",
         f"expected gamma2 < zeta ({c.zeta:g}), found {c.gamma2:g}")
    need(c.beta_hat <= c.zeta - c.gamma2, "coupling.beta_hat",
         f"expected beta_hat <= zeta - gamma2 ({c.zeta - c.gamma2:g}), found {c.beta_hat:g}")
    need(silence is None or silence >= f.dt_s, "trigger.max_silence_s",
         f"expected at least dt_s ({f.dt_s:g}), found {silence}")
    for key, g in [("graph", topo.graph), *(("sequence", g) for g in topo.sequence)]:
        need(g in topo.graphs, f"topology.{key}",
             f"unknown graph {g!r} (declared: {', '.join(topo.graphs)})")
    need(topo.switching != "schedule" or topo.dwell_s >= f.dt_s, "topology.dwell_s",
         f"expected a dwell time of at least dt_s ({f.dt_s:g} s), found {topo.dwell_s:g}")
    need(topo.switching != "range" or math.isfinite(topo.radius), "topology.radius",
         "expected a radius (m) with switching = \"range\"")
    v, alts = f.vehicle, {x.id: x.altitude_m for x in f.followers}
    for problem in (*f.safety.problems(f.dt_s), *(() if v is None else v.problems(
            n, f.followers[0].B.shape[1], doc["vehicle"].get("geofence", {}), silence, alts))):
        raise ScenarioError(f"{src}: {problem}")


def _plain(v: Any) -> Any:
    """``to_builtins`` output as JSON has it: tuples as lists, None left out (not given), a
    non-finite number (unbounded) as None. Lists are matrices, finite already."""
    if isinstance(v, dict):
        return {k: _plain(x) for k, x in v.items() if x is not None}
    if isinstance(v, tuple):
        return [_plain(x) for x in v]
    return None if isinstance(v, float) and not math.isfinite(v) else v


def _resolved(f: _File) -> dict[str, Any]:
    """The scenario as the file would say it, every default written out."""
    out: dict[str, Any] = _plain(msgspec.to_builtins(f, enc_hook=np.ndarray.tolist))
    for table in _KEYED:
        out[table] = {entry.pop("id"): entry for entry in out[table]}
    out["topology"]["graphs"] = {g: [str(e) for e in es] for g, es in f.topology.graphs.items()}
    out["trigger"].setdefault("max_silence_s", 0)  # no heartbeat, as the file says it
    if f.vehicle is not None:
        shape, takes = f.vehicle.geofence.shape, said(GeofenceSpec, "shapes")
        out["vehicle"]["geofence"] = {k: v for k, v in out["vehicle"]["geofence"].items()
                                      if shape in takes.get(k, [shape])}
    return out

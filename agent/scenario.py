"""Scenario files: loaded, overridden, validated once, then immutable.

A scenario is a TOML file (see ``scenarios/paper.toml``). :func:`load_scenario` reads
it, applies ``--set KEY=VALUE`` overrides by dotted path, checks every key, shape and
value, and returns a frozen :class:`Scenario`. Any problem raises
:class:`~agent.errors.ScenarioError` whose message names the file and the key.

Controller synthesis and graph checks are separate steps (:mod:`agent.synthesis`,
:mod:`agent.graph`) that take the validated scenario.
"""

from __future__ import annotations

import copy
import math
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any, Final

import numpy as np
from numpy.typing import NDArray

from agent.errors import ScenarioError
from agent.wire import ID_PATTERN

__all__ = [  # noqa: RUF022 (plain sorted(), as tests/unit/test_layout.py checks)
    "CouplingSpec",
    "Edge",
    "FollowerSpec",
    "GeofenceSpec",
    "INPUT_COMPONENTS",
    "LeaderSpec",
    "STATE_COMPONENTS",
    "Scenario",
    "TopologySpec",
    "TriggerSpec",
    "VehicleSpec",
    "apply_overrides",
    "load_scenario",
    "parse_override",
]

Matrix = NDArray[np.float64]
_ID_RE: Final = re.compile(ID_PATTERN)
_EDGE_RE: Final = re.compile(r"^\s*([A-Za-z][\w\-]*)\s*->\s*([A-Za-z][\w\-]*)\s*$")


@dataclass(frozen=True)
class Edge:
    """A directed communication edge: ``receiver`` hears ``sender``."""

    sender: str
    receiver: str

    def __str__(self) -> str:
        return f"{self.sender}->{self.receiver}"


@dataclass(frozen=True)
class LeaderSpec:
    id: str
    v0: Matrix  # (n,)


#: what an entry of ``vehicle.state`` may name: a NED position or velocity component
STATE_COMPONENTS: Final = ("north", "east", "down", "v_north", "v_east", "v_down")
#: what an entry of ``vehicle.input`` may name: all velocity or all acceleration setpoints
INPUT_COMPONENTS: Final = ("v_north", "v_east", "v_down", "a_north", "a_east", "a_down")


@dataclass(frozen=True)
class GeofenceSpec:
    """The companion-side fence, in the swarm's NED frame (altitudes above the vehicle's
    own origin). ``shape`` "none" disables it; a box uses ``north_m`` and ``east_m``, a
    cylinder ``center_m`` and ``radius_m``; both use the altitude band ``altitude_m``."""

    shape: str  # "none" | "box" | "cylinder"
    north_m: tuple[float, float] = (-math.inf, math.inf)
    east_m: tuple[float, float] = (-math.inf, math.inf)
    center_m: tuple[float, float] = (0.0, 0.0)
    radius_m: float = math.inf
    altitude_m: tuple[float, float] = (-math.inf, math.inf)
    margin_m: float = 1.0


@dataclass(frozen=True)
class VehicleSpec:
    """How a follower's controller maps onto a MAVLink vehicle (the ``[vehicle]`` table).

    ``state[i]`` names the NED component that is ``x[i]``; ``input[j]`` the setpoint
    component that is ``u[j]`` (all velocities: type mask 0x0DC7, or all accelerations:
    0x0C3F). Axes not in ``input`` are held by the bridge (altitude at the follower's
    ``altitude_m``). Times are in the vehicle's seconds (divided by ``--speed`` on a
    faster-than-real-time simulator).
    """

    state: tuple[str, ...]
    input: tuple[str, ...]
    frame: str  # "gps": vehicles placed by GLOBAL_POSITION_INT around origin; "local"
    origin: tuple[float, float] | None  # latitude, longitude (deg) of the swarm frame
    max_velocity_m_s: tuple[float, float, float]  # per axis N, E, D
    max_acceleration_m_s2: tuple[float, float, float]
    reject_factor: float  # |u| above reject_factor x its limit: a fault, hold, never sent
    hold_gain_per_s: float  # P gain of the bridge's hold of axes not in `input`
    telemetry_timeout_s: float
    bus_timeout_s: float
    connect_timeout_s: float
    arm_timeout_s: float
    takeoff_timeout_s: float
    land_timeout_s: float
    exit_action: str  # "land" | "hold": what leaving the plant leaves the vehicle doing
    telemetry_hz: float
    geofence: GeofenceSpec

    @property
    def input_kind(self) -> str:
        """``"velocity"`` or ``"acceleration"``."""
        return "acceleration" if self.input[0].startswith("a_") else "velocity"


@dataclass(frozen=True)
class FollowerSpec:
    id: str
    A: Matrix  # (n, n)
    B: Matrix  # (n, m)
    K1: Matrix | None  # (m, n), None: computed by LQR
    x0: Matrix  # (n,)
    eta0: Matrix  # (n,)
    plant: str  # plant backend URI, e.g. "linear:"
    altitude_m: float | None = None  # vehicle: flight altitude above its origin
    origin_ned_m: tuple[float, float] = (0.0, 0.0)  # vehicle, frame "local": its origin
    vehicle: VehicleSpec | None = None  # the scenario's [vehicle] table, if any


@dataclass(frozen=True)
class CouplingSpec:
    law: str  # "fixed" | "variable"
    weight: float
    beta_hat: float
    gamma1: float
    zeta: float
    gamma2: float
    a_max: float


@dataclass(frozen=True)
class TriggerSpec:
    rule: str  # "periodic" | "relative" | "mixed"
    sigma: float
    eps0: float
    hold: str  # "zoh" | "model"
    max_silence_s: float | None


@dataclass(frozen=True)
class TopologySpec:
    switching: str  # "fixed" | "schedule" | "range"
    graphs: Mapping[str, tuple[Edge, ...]]
    sequence: tuple[str, ...]
    dwell_s: float
    graph: str  # fixed: the graph; range: the candidate edges
    radius: float
    hysteresis: float


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Arrays are read-only."""

    name: str
    swarm: str
    source: str  # file the scenario came from (for messages)
    dt_s: float
    duration_s: float
    position: tuple[int, ...]
    S: Matrix  # (n, n)
    leaders: tuple[LeaderSpec, ...]
    followers: tuple[FollowerSpec, ...]
    gamma: float
    coupling: CouplingSpec
    trigger: TriggerSpec
    topology: TopologySpec
    record_every: int
    resolved: Mapping[str, Any]  # the scenario as a plain dict, defaults filled in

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


# --- overrides -------------------------------------------------------------------------


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``KEY=VALUE``; VALUE is read as a TOML value, else taken as a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE with a dotted KEY")
    try:
        parsed: Any = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value.strip()
    return key, parsed


def apply_overrides(raw: dict[str, Any], overrides: list[tuple[str, Any]]) -> dict[str, Any]:
    """A copy of ``raw`` with each dotted-path override set (tables created as needed)."""
    out = copy.deepcopy(raw)
    for key, value in overrides:
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            nxt = node.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ScenarioError(f"--set {key}: {part!r} is not a table")
            node = nxt
        node[parts[-1]] = value
    return out


# --- validation helpers ----------------------------------------------------------------


class _Reader:
    """Reads one table, remembering which keys were used, so leftovers are errors."""

    def __init__(self, src: str, table: Any, path: str) -> None:
        if not isinstance(table, dict):
            raise ScenarioError(f"{src}: {path or 'scenario'}: expected a table")
        self.src, self.table, self.path, self.used = src, table, path, set[str]()

    def _where(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def err(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.src}: {self._where(key)}: {msg}")

    def has(self, key: str) -> bool:
        return key in self.table

    def get(self, key: str, default: Any = ...) -> Any:
        self.used.add(key)
        if key not in self.table:
            if default is ...:
                raise ScenarioError(f"{self.src}: missing key {self._where(key)!r}")
            return default
        return self.table[key]

    def sub(self, key: str, required: bool = False) -> _Reader:
        value = self.get(key, ... if required else {})
        return _Reader(self.src, value, self._where(key))

    def number(self, key: str, default: Any = ..., *, lo: float | None = None,
               lo_open: bool = False, hi: float | None = None) -> float:
        value = self.get(key, default)
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.err(key, f"expected a number, found {value!r}")
        f = float(value)
        if not math.isfinite(f):
            raise self.err(key, f"expected a finite number, found {value!r}")
        if lo is not None and (f < lo or (lo_open and f == lo)):
            raise self.err(key, f"expected {'>' if lo_open else '>='} {lo:g}, found {f:g}")
        if hi is not None and f > hi:
            raise self.err(key, f"expected <= {hi:g}, found {f:g}")
        return f

    def choice(self, key: str, options: tuple[str, ...], default: Any = ...) -> str:
        value = self.get(key, default)
        if value not in options:
            raise self.err(key, f"expected one of {', '.join(options)}, found {value!r}")
        return str(value)

    def text(self, key: str, default: Any = ...) -> str:
        value = self.get(key, default)
        if not isinstance(value, str):
            raise self.err(key, f"expected a string, found {value!r}")
        return value

    def matrix(self, key: str, shape: tuple[int | None, ...], what: str = "",
               default: Any = ...) -> Matrix:
        value = self.get(key, default)
        return _as_array(self, key, value, shape, what)

    def finish(self) -> None:
        extra = sorted(set(self.table) - self.used)
        if extra:
            raise ScenarioError(f"{self.src}: unknown key {self._where(extra[0])!r}")


def _shape_text(shape: tuple[int | None, ...]) -> str:
    return "×".join("m" if s is None else str(s) for s in shape)


def _as_array(r: _Reader, key: str, value: Any, shape: tuple[int | None, ...],
              what: str) -> Matrix:
    def bad(found: str) -> ScenarioError:
        return r.err(key, f"expected a {_shape_text(shape)} {'matrix' if len(shape) == 2 else 'vector'}"
                          f"{what}, found {found}")

    if len(shape) == 1:
        if not isinstance(value, list) or any(isinstance(v, list) for v in value):
            raise bad(repr(value))
        rows: list[Any] = [value]
    else:
        if not isinstance(value, list) or not value or not all(isinstance(v, list) for v in value):
            raise bad(repr(value))
        rows = value
    widths = {len(row) for row in rows}
    if len(widths) != 1:
        raise bad("rows of different lengths")
    for row in rows:
        for item in row:
            if isinstance(item, bool) or not isinstance(item, int | float):
                raise r.err(key, f"non-numeric entry {item!r}")
            if not math.isfinite(float(item)):
                raise r.err(key, f"non-finite entry {item!r}")
    arr = np.array(rows, dtype=np.float64)
    if len(shape) == 1:
        arr = arr[0]
    for want, got in zip(shape, arr.shape, strict=True):
        if want is not None and want != got:
            raise bad(_shape_text(tuple(arr.shape)))
    arr.setflags(write=False)
    return arr


def _ident(r: _Reader, key: str, value: str) -> str:
    if not _ID_RE.fullmatch(value):
        raise r.err(key, f"{value!r} is not a valid id (a letter, then letters, digits, _ or -)")
    return value


# --- the loader ------------------------------------------------------------------------


def load_scenario(path: str | Path, overrides: list[str] | None = None) -> Scenario:
    """Load, override and validate a scenario file; raises ScenarioError."""
    p = Path(path)
    src = str(path)
    try:
        raw = tomllib.loads(p.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{src}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    parsed = [parse_override(o) for o in overrides or []]
    return scenario_from_dict(apply_overrides(raw, parsed), src)


def scenario_from_dict(raw: dict[str, Any], src: str = "<scenario>") -> Scenario:
    """Validate a scenario given as a plain dict (as parsed from TOML)."""
    top = _Reader(src, raw, "")
    name = top.text("name")
    swarm = _ident(top, "swarm", top.text("swarm", name))
    dt_s = top.number("dt_s", 0.01, lo=0.0, lo_open=True)
    duration_s = top.number("duration_s", lo=0.0, lo_open=True)
    if duration_s < dt_s:
        raise top.err("duration_s", f"expected at least one control period ({dt_s:g} s)")
    record_every = int(top.number("record_every", 1, lo=1))

    ex = top.sub("exosystem", required=True)
    S = ex.matrix("S", (None, None))
    n = S.shape[0]
    if S.shape != (n, n):
        raise ex.err("S", f"expected a square matrix, found {_shape_text(S.shape)}")
    ex.finish()

    pos_raw = top.get("position", list(range(n)))
    if (not isinstance(pos_raw, list) or not pos_raw
            or not all(isinstance(i, int) and not isinstance(i, bool) for i in pos_raw)):
        raise top.err("position", f"expected a list of state indices, found {pos_raw!r}")
    if any(i < 0 or i >= n for i in pos_raw) or len(set(pos_raw)) != len(pos_raw):
        raise top.err("position", f"expected distinct indices in 0..{n - 1}, found {pos_raw}")
    position = tuple(pos_raw)

    leaders_r = top.sub("leaders", required=True)
    leaders = []
    for lid in leaders_r.table:
        lr = leaders_r.sub(_ident(leaders_r, lid, lid))
        leaders.append(LeaderSpec(lid, lr.matrix("v0", (n,), " (the size of exosystem.S)")))
        lr.finish()
    if not leaders:
        raise top.err("leaders", "expected at least one leader")

    followers_r = top.sub("followers", required=True)
    followers = []
    for fid in followers_r.table:
        fr = followers_r.sub(_ident(followers_r, fid, fid))
        A = fr.matrix("A", (n, n), " (the size of exosystem.S)")
        B = fr.matrix("B", (n, None), f" ({n} rows, like exosystem.S)")
        m = B.shape[1]
        K1 = fr.matrix("K1", (m, n), f" ({m}×{n}: inputs × states)") if fr.has("K1") else None
        fr.used.add("K1")
        x0 = fr.matrix("x0", (n,), " (the size of exosystem.S)")
        eta0 = fr.matrix("eta0", (n,), " (the size of exosystem.S)", default=list(x0))
        plant = fr.text("plant", "linear:")
        altitude = fr.number("altitude_m", lo=0.0, lo_open=True) if fr.has("altitude_m") else None
        fr.used.add("altitude_m")
        origin_ned = tuple(fr.matrix("origin_ned_m", (2,), default=[0.0, 0.0]).tolist())
        followers.append(FollowerSpec(fid, A, B, K1, x0, eta0, plant, altitude,
                                      (origin_ned[0], origin_ned[1])))
        fr.finish()
    if not followers:
        raise top.err("followers", "expected at least one follower")
    clash = {f.id for f in followers} & {ld.id for ld in leaders}
    if clash:
        raise top.err("followers", f"id {sorted(clash)[0]!r} is also a leader")

    obs = top.sub("observer")
    gamma = obs.number("gamma", 1.0, lo=0.0, lo_open=True)
    obs.finish()

    coupling = _coupling(top.sub("coupling"))
    trigger = _trigger(top.sub("trigger"), dt_s)
    topology = _topology(top.sub("topology", required=True), dt_s,
                         {f.id for f in followers}, {ld.id for ld in leaders})
    vehicle = None
    if top.has("vehicle"):
        vehicle = _vehicle(top.sub("vehicle"), n, followers[0].B.shape[1], trigger)
        for f in followers:
            fence = vehicle.geofence
            if f.altitude_m is not None and not fence.altitude_m[0] <= f.altitude_m <= fence.altitude_m[1]:
                raise ScenarioError(f"{src}: followers.{f.id}.altitude_m: expected within "
                                    f"vehicle.geofence.altitude_m {list(fence.altitude_m)}, "
                                    f"found {f.altitude_m:g}")
        followers = [replace(f, vehicle=vehicle) for f in followers]
    top.finish()

    resolved: dict[str, Any] = {
        "name": name, "swarm": swarm, "dt_s": dt_s, "duration_s": duration_s,
        "position": list(position), "record_every": record_every,
        "exosystem": {"S": S.tolist()},
        "leaders": {ld.id: {"v0": ld.v0.tolist()} for ld in leaders},
        "followers": {f.id: {"A": f.A.tolist(), "B": f.B.tolist(),
                             **({"K1": f.K1.tolist()} if f.K1 is not None else {}),
                             "x0": f.x0.tolist(), "eta0": f.eta0.tolist(), "plant": f.plant,
                             **({"altitude_m": f.altitude_m} if f.altitude_m is not None else {}),
                             **({"origin_ned_m": list(f.origin_ned_m)}
                                if f.origin_ned_m != (0.0, 0.0) else {})}
                      for f in followers},
        "observer": {"gamma": gamma},
        "coupling": vars(coupling).copy(),
        "trigger": vars(trigger).copy(),
        "topology": {"switching": topology.switching, "sequence": list(topology.sequence),
                     "dwell_s": topology.dwell_s, "graph": topology.graph,
                     "radius": topology.radius if math.isfinite(topology.radius) else None,
                     "hysteresis": topology.hysteresis,
                     "graphs": {g: [str(e) for e in es] for g, es in topology.graphs.items()}},
    }
    if trigger.max_silence_s is None:
        resolved["trigger"]["max_silence_s"] = 0  # 0: no heartbeat (see _trigger)
    if vehicle is not None:
        resolved["vehicle"] = _vehicle_resolved(vehicle)
    return Scenario(name, swarm, src, dt_s, duration_s, position, S, tuple(leaders),
                    tuple(followers), gamma, coupling, trigger, topology, record_every, resolved)


def _coupling(r: _Reader) -> CouplingSpec:
    law = r.choice("law", ("fixed", "variable"), "fixed")
    weight = r.number("weight", 1.0, lo=0.0, lo_open=True)
    beta_hat = r.number("beta_hat", 0.3, lo=0.0, lo_open=True)
    gamma1 = r.number("gamma1", 0.2, lo=0.0, lo_open=True)
    zeta = r.number("zeta", 16.0, lo=0.0, lo_open=True)
    gamma2 = r.number("gamma2", 8.0, lo=0.0, lo_open=True)
    a_max = r.number("a_max", 5.0, lo=1.0)
    if gamma1 >= beta_hat:
        raise r.err("gamma1", f"expected gamma1 < beta_hat ({beta_hat:g}), found {gamma1:g}")
    if gamma2 >= zeta:
        raise r.err("gamma2", f"expected gamma2 < zeta ({zeta:g}), found {gamma2:g}")
    if beta_hat > zeta - gamma2:
        raise r.err("beta_hat", f"expected beta_hat <= zeta - gamma2 ({zeta - gamma2:g}), "
                                f"found {beta_hat:g}")
    r.finish()
    return CouplingSpec(law, weight, beta_hat, gamma1, zeta, gamma2, a_max)


def _trigger(r: _Reader, dt_s: float) -> TriggerSpec:
    rule = r.choice("rule", ("periodic", "relative", "mixed"), "periodic")
    sigma = r.number("sigma", 0.05, lo=0.0)
    eps0 = r.number("eps0", 0.01, lo=0.0)
    hold = r.choice("hold", ("zoh", "model"), "zoh")
    silence = r.get("max_silence_s", 1.0)
    max_silence_s = (None if silence in (0, "none", False)
                     else r.number("max_silence_s", 1.0, lo=0.0))
    if max_silence_s is not None and max_silence_s < dt_s:
        raise r.err("max_silence_s", f"expected at least dt_s ({dt_s:g}), found {max_silence_s:g}")
    r.finish()
    return TriggerSpec(rule, sigma, eps0, hold, max_silence_s)


def _topology(r: _Reader, dt_s: float, followers: set[str], leaders: set[str]) -> TopologySpec:
    switching = r.choice("switching", ("fixed", "schedule", "range"), "fixed")
    gr = r.sub("graphs", required=True)
    graphs: dict[str, tuple[Edge, ...]] = {}
    for gname, edges_raw in gr.table.items():
        gr.used.add(gname)
        _ident(gr, gname, gname)
        if not isinstance(edges_raw, list) or not all(isinstance(e, str) for e in edges_raw):
            raise gr.err(gname, "expected a list of edges like \"L1->F1\" (sender->receiver)")
        edges: list[Edge] = []
        seen: set[Edge] = set()
        for text in edges_raw:
            mt = _EDGE_RE.match(text)
            if not mt:
                raise gr.err(gname, f"edge {text!r}: expected \"SENDER->RECEIVER\"")
            e = Edge(mt.group(1), mt.group(2))
            for who in (e.sender, e.receiver):
                if who not in followers and who not in leaders:
                    raise gr.err(gname, f"edge {text!r}: unknown agent {who!r}")
            if e.sender == e.receiver:
                raise gr.err(gname, f"edge {text!r}: a self-loop")
            if e in seen:
                raise gr.err(gname, f"edge {text!r} appears twice")
            seen.add(e)
            edges.append(e)
        graphs[gname] = tuple(edges)
    if not graphs:
        raise r.err("graphs", "expected at least one graph")
    first = next(iter(graphs))
    graph = r.text("graph", first)
    if graph not in graphs:
        raise r.err("graph", f"unknown graph {graph!r} (declared: {', '.join(graphs)})")
    seq_raw = r.get("sequence", list(graphs))
    if not isinstance(seq_raw, list) or not seq_raw:
        raise r.err("sequence", f"expected a list of graph names, found {seq_raw!r}")
    for g in seq_raw:
        if g not in graphs:
            raise r.err("sequence", f"unknown graph {g!r} (declared: {', '.join(graphs)})")
    dwell_s = r.number("dwell_s", 1.0, lo=0.0, lo_open=True)
    if switching == "schedule" and dwell_s < dt_s:
        raise r.err("dwell_s", f"expected a dwell time of at least dt_s ({dt_s:g} s), "
                               f"found {dwell_s:g}")
    if switching == "range" or r.has("radius"):
        radius = r.number("radius", lo=0.0, lo_open=True)
    else:
        radius = math.inf
    hysteresis = r.number("hysteresis", 0.0, lo=0.0)
    r.finish()
    return TopologySpec(switching, graphs, tuple(seq_raw), dwell_s, graph, radius, hysteresis)


def _pair(r: _Reader, key: str, default: Any = ..., *, increasing: bool = True) -> tuple[float, float]:
    lo, hi = r.matrix(key, (2,), default=default).tolist()
    if increasing and not lo < hi:
        raise r.err(key, f"expected [low, high] with low < high, found [{lo:g}, {hi:g}]")
    return float(lo), float(hi)


def _names(r: _Reader, key: str, options: tuple[str, ...], size: int, what: str) -> tuple[str, ...]:
    value = r.get(key)
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise r.err(key, f"expected a list of {what} names, found {value!r}")
    for v in value:
        if v not in options:
            raise r.err(key, f"unknown component {v!r} (known: {', '.join(options)})")
    if len(set(value)) != len(value):
        raise r.err(key, f"expected distinct components, found {value}")
    if len(value) != size:
        raise r.err(key, f"expected {size} components (one per {what} entry), found {len(value)}")
    return tuple(value)


def _vehicle(r: _Reader, n: int, m: int, trigger: TriggerSpec) -> VehicleSpec:
    state = _names(r, "state", STATE_COMPONENTS, n, "state")
    inp = _names(r, "input", INPUT_COMPONENTS, m, "input")
    if len({c[:2] for c in inp}) != 1:
        raise r.err("input", f"expected all velocity (v_...) or all acceleration (a_...) "
                             f"setpoints, found {list(inp)}")
    frame = r.choice("frame", ("gps", "local"), "gps")
    origin = None
    if frame == "gps":
        lat, lon = r.matrix("origin", (2,), " (latitude, longitude in degrees)").tolist()
        if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0):
            raise r.err("origin", f"expected a latitude and longitude, found [{lat:g}, {lon:g}]")
        origin = (float(lat), float(lon))
    elif r.has("origin"):
        raise r.err("origin", "only with frame = \"gps\" (frame \"local\" places each "
                              "vehicle by its followers.<id>.origin_ned_m)")

    def triple(key: str, default: list[float]) -> tuple[float, float, float]:
        a = r.matrix(key, (3,), " (north, east, down)", default=default)
        if np.any(a <= 0):
            raise r.err(key, f"expected positive limits, found {a.tolist()}")
        return float(a[0]), float(a[1]), float(a[2])

    vmax = triple("max_velocity_m_s", [3.0, 3.0, 1.0])
    amax = triple("max_acceleration_m_s2", [2.0, 2.0, 1.0])
    reject = r.number("reject_factor", 20.0, lo=1.0)
    gain = r.number("hold_gain_per_s", 1.0, lo=0.0, lo_open=True)
    telemetry_timeout = r.number("telemetry_timeout_s", 1.0, lo=0.0, lo_open=True)
    bus_timeout = r.number("bus_timeout_s", 3.0, lo=0.0, lo_open=True)
    if trigger.max_silence_s is not None and bus_timeout <= trigger.max_silence_s:
        raise r.err("bus_timeout_s", f"expected more than trigger.max_silence_s "
                                     f"({trigger.max_silence_s:g} s: a quiet neighbour is not "
                                     f"a lost bus), found {bus_timeout:g}")
    connect, arm, takeoff, land = (r.number(k, d, lo=0.0, lo_open=True) for k, d in
                                   (("connect_timeout_s", 120.0), ("arm_timeout_s", 60.0),
                                    ("takeoff_timeout_s", 60.0), ("land_timeout_s", 120.0)))
    exit_action = r.choice("exit_action", ("land", "hold"), "land")
    telemetry_hz = r.number("telemetry_hz", 5.0, lo=0.0, lo_open=True, hi=50.0)
    fence = _geofence(r.sub("geofence"))
    r.finish()
    return VehicleSpec(state, inp, frame, origin, vmax, amax, reject, gain, telemetry_timeout,
                       bus_timeout, connect, arm, takeoff, land, exit_action, telemetry_hz, fence)


def _geofence(r: _Reader) -> GeofenceSpec:
    shape = r.choice("shape", ("none", "box", "cylinder"), "none")
    if shape == "none":
        r.finish()
        return GeofenceSpec("none")
    altitude = _pair(r, "altitude_m", [0.5, 120.0])
    if altitude[0] < 0:
        raise r.err("altitude_m", f"expected altitudes >= 0, found {list(altitude)}")
    margin = r.number("margin_m", 1.0, lo=0.0)
    if shape == "box":
        fence = GeofenceSpec(shape, north_m=_pair(r, "north_m"), east_m=_pair(r, "east_m"),
                             altitude_m=altitude, margin_m=margin)
    else:
        center = r.matrix("center_m", (2,), " (north, east)", default=[0.0, 0.0]).tolist()
        fence = GeofenceSpec(shape, center_m=(float(center[0]), float(center[1])),
                             radius_m=r.number("radius_m", lo=0.0, lo_open=True),
                             altitude_m=altitude, margin_m=margin)
    r.finish()
    return fence


def _vehicle_resolved(v: VehicleSpec) -> dict[str, Any]:
    g = v.geofence
    fence: dict[str, Any] = {"shape": g.shape}
    if g.shape != "none":
        fence.update({"altitude_m": list(g.altitude_m), "margin_m": g.margin_m})
        if g.shape == "box":
            fence.update({"north_m": list(g.north_m), "east_m": list(g.east_m)})
        else:
            fence.update({"center_m": list(g.center_m), "radius_m": g.radius_m})
    out: dict[str, Any] = {
        "state": list(v.state), "input": list(v.input), "frame": v.frame,
        "max_velocity_m_s": list(v.max_velocity_m_s),
        "max_acceleration_m_s2": list(v.max_acceleration_m_s2),
        "reject_factor": v.reject_factor, "hold_gain_per_s": v.hold_gain_per_s,
        "telemetry_timeout_s": v.telemetry_timeout_s, "bus_timeout_s": v.bus_timeout_s,
        "connect_timeout_s": v.connect_timeout_s, "arm_timeout_s": v.arm_timeout_s,
        "takeoff_timeout_s": v.takeoff_timeout_s, "land_timeout_s": v.land_timeout_s,
        "exit_action": v.exit_action, "telemetry_hz": v.telemetry_hz, "geofence": fence,
    }
    if v.origin is not None:
        out["origin"] = list(v.origin)
    return out

"""The axes of ``corral sweep`` and the points they make, in a fixed order.

``--grid KEY=V1,V2,...`` splits its values at the commas that are outside brackets and
quotes (``followers.F1.x0=[1,2],[3,4]`` is two values) and reads each one as ``--set``
does (:func:`agent.overrides.parse_override`: a TOML value, else a string). ``--random
KEY=uniform(a,b)|normal(mu,sd)|choice(v1,...)`` draws ``--samples`` values from a
``numpy`` generator seeded by ``--seed``; a value has the shape of the key's value in the
scenario (``followers.F1.x0`` draws two numbers), and ``a``, ``b`` may be lists of that
shape. A ``*`` in a key stands for every entry of that table (``followers.*.x0``): a grid
value is set on each, a random key is drawn for each.

The points are the grid's cartesian product (the last ``--grid`` varying fastest) crossed
with the samples, the same samples for every grid combination (common random numbers);
the same command and seed give the same points in the same order.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
import re
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from agent.errors import ScenarioError
from agent.overrides import apply_overrides, parse_override

__all__ = ["Axis", "Point", "cell", "expand_key", "parse_grid", "parse_random", "plan", "point_raw",
           "split_top"]

_DRAW_RE = re.compile(r"^(uniform|normal|choice)\((.*)\)$", re.DOTALL)


@dataclass(frozen=True)
class Axis:
    """One swept key: ``values`` for a grid axis, ``dist`` and ``args`` for a random one."""

    key: str
    values: tuple[Any, ...] = ()
    dist: str = ""
    args: tuple[Any, ...] = ()


@dataclass(frozen=True)
class Point:
    """One point of a sweep: its place, the swept keys' values (the table's columns) and
    the overrides that make its scenario from the base one."""

    index: int
    values: Mapping[str, Any]
    overrides: tuple[tuple[str, Any], ...]


def split_top(text: str) -> list[str]:
    """Split at commas outside ``[]``, ``{}``, ``()`` and quotes."""
    parts, depth, quote, start = [], 0, "", 0
    for i, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            parts.append(text[start:i])
            start = i + 1
    parts.append(text[start:])
    return [p.strip() for p in parts]


def _value(flag: str, key: str, text: str) -> Any:
    if not text:
        raise ScenarioError(f"{flag} {key}: empty value")
    return parse_override(f"{key}={text}")[1]


def _key_value(flag: str, text: str) -> tuple[str, str]:
    key, sep, rest = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"{flag} {text!r}: expected KEY=VALUES with a dotted KEY")
    return key, rest


def parse_grid(text: str) -> Axis:
    """``KEY=V1,V2,...`` (see the module docstring)."""
    key, rest = _key_value("--grid", text)
    values = tuple(_value("--grid", key, v) for v in split_top(rest))
    if len(values) < 1:
        raise ScenarioError(f"--grid {text!r}: expected at least one value")
    return Axis(key, values=values)


def parse_random(text: str) -> Axis:
    """``KEY=uniform(a,b)``, ``normal(mu,sd)`` or ``choice(v1,...)``."""
    key, rest = _key_value("--random", text)
    m = _DRAW_RE.match(rest.strip())
    if m is None:
        raise ScenarioError(f"--random {text!r}: expected KEY=uniform(a,b), normal(mu,sd) or "
                            f"choice(v1,...)")
    dist = m.group(1)
    args = tuple(_value("--random", key, a) for a in split_top(m.group(2)))
    if dist == "choice":
        if not args:
            raise ScenarioError(f"--random {text!r}: choice() needs at least one value")
        return Axis(key, dist=dist, args=args)
    if len(args) != 2:
        raise ScenarioError(f"--random {text!r}: {dist}() takes two arguments, found {len(args)}")
    try:
        lo, hi = (np.asarray(a, dtype=np.float64) for a in args)
    except (TypeError, ValueError):
        raise ScenarioError(f"--random {text!r}: {dist}() takes numbers or lists of "
                            f"numbers") from None
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
        raise ScenarioError(f"--random {text!r}: expected finite numbers")
    if dist == "uniform" and np.any(hi < lo):
        raise ScenarioError(f"--random {text!r}: uniform(a,b) needs a <= b")
    if dist == "normal" and np.any(hi < 0):
        raise ScenarioError(f"--random {text!r}: normal(mu,sd) needs sd >= 0")
    return Axis(key, dist=dist, args=args)


def expand_key(key: str, raw: Mapping[str, Any], flag: str) -> list[str]:
    """The keys a ``*`` stands for: every entry of that table of ``raw``, in order."""
    parts = key.split(".")
    if "*" not in parts:
        return [key]
    out: list[str] = []

    def walk(node: Any, done: list[str], rest: list[str]) -> None:
        if not rest:
            out.append(".".join(done))
            return
        head, tail = rest[0], rest[1:]
        if head != "*":
            walk(node.get(head, {}) if isinstance(node, dict) else {}, [*done, head], tail)
            return
        if not isinstance(node, dict) or not node:
            where = ".".join(done) or "the scenario"
            raise ScenarioError(f"{flag} {key}: {where} is not a table with entries for '*'")
        for name in node:
            walk(node[name], [*done, name], tail)

    walk(raw, [], parts)
    return out


def _lookup(tree: Mapping[str, Any], key: str) -> Any:
    node: Any = tree
    for part in key.split("."):
        if not isinstance(node, Mapping) or part not in node:
            return None
        node = node[part]
    return node


def _shape(axis: Axis, base: Any) -> tuple[int, ...]:
    """A draw's shape: that of the key's value in the scenario if it is numeric, else
    the arguments' broadcast shape (a choice takes its values as they are)."""
    if axis.dist == "choice":
        return ()
    if isinstance(base, list):
        try:
            arr = np.asarray(base, dtype=np.float64)
        except (TypeError, ValueError):
            arr = None
        if arr is not None:
            return tuple(arr.shape)
    lo, hi = (np.asarray(a, dtype=np.float64) for a in axis.args)
    return tuple(np.broadcast_shapes(lo.shape, hi.shape))


def _draw(rng: np.random.Generator, axis: Axis, shape: tuple[int, ...]) -> Any:
    if axis.dist == "choice":
        return copy.deepcopy(axis.args[int(rng.integers(len(axis.args)))])
    lo, hi = (np.asarray(a, dtype=np.float64) for a in axis.args)
    try:
        lo, hi = np.broadcast_to(lo, shape), np.broadcast_to(hi, shape)
    except ValueError:
        raise ScenarioError(f"--random {axis.key}: arguments of shape {lo.shape} and "
                            f"{hi.shape} do not fit the value's shape {shape}") from None
    if axis.dist == "uniform":
        drawn = rng.uniform(lo, hi, size=shape)
    else:
        drawn = rng.normal(lo, hi, size=shape)
    return drawn.tolist()  # Python floats (a scalar's shape () gives a float)


def plan(raw: Mapping[str, Any], resolved: Mapping[str, Any], grid: Sequence[Axis],
         random: Sequence[Axis], samples: int | None, seed: int) -> Iterator[Point]:
    """Every point of the sweep, in order (see the module docstring). ``raw`` is the
    base scenario as parsed (``*`` expands over its tables), ``resolved`` the same
    scenario validated (the shapes of drawn values)."""
    if random and samples is None:
        raise ScenarioError("--random needs --samples N")
    if samples is not None and not random:
        raise ScenarioError("--samples needs a --random axis")
    if samples is not None and samples < 1:
        raise ScenarioError(f"--samples: expected at least 1, found {samples}")
    grid_keys = [(a, expand_key(a.key, raw, "--grid")) for a in grid]
    rand_keys = [(a, expand_key(a.key, raw, "--random")) for a in random]
    seen: set[str] = set()
    for _axis, keys in (*grid_keys, *rand_keys):
        for k in keys:
            if k in seen:
                raise ScenarioError(f"{k}: swept by more than one axis")
            seen.add(k)
    rng = np.random.default_rng(seed)
    draws: list[list[tuple[str, Any]]] = []
    for _ in range(samples or 0):
        draws.append([(k, _draw(rng, a, _shape(a, _lookup(resolved, k))))
                      for a, keys in rand_keys for k in keys])
    index = 0
    for combo in itertools.product(*(a.values for a in grid)):
        fixed = [(k, v) for (_a, keys), v in zip(grid_keys, combo, strict=True) for k in keys]
        columns = {a.key: v for a, v in zip(grid, combo, strict=True)}
        for drawn in draws or [[]]:
            yield Point(index, {**columns, **dict(drawn)}, tuple(fixed + drawn))
            index += 1


def point_raw(raw: dict[str, Any], point: Point) -> dict[str, Any]:
    """The point's scenario as a plain dict (a copy of ``raw`` with its overrides)."""
    return apply_overrides(raw, list(point.overrides))


def cell(value: Any) -> str:
    """A swept value as a CSV cell: numbers by ``repr`` (exact), strings as they are,
    lists and tables as JSON."""
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else str(value)
    if isinstance(value, int | str):
        return str(value)
    return json.dumps(value, separators=(",", ":"))

"""``--set KEY=VALUE``: a TOML value set at a dotted path of a parsed document.

``corral check``, ``sim``, ``swarm``, ``verify`` and ``sweep`` (whose axes are overrides
too) change a scenario this way before it is validated (:func:`agent.scenario.load_scenario`);
errors are :class:`~agent.errors.ScenarioError`.
"""

from __future__ import annotations

import copy
import tomllib
from pathlib import Path
from typing import Any

from agent.errors import ScenarioError

__all__ = ["apply_overrides", "parse_override", "read_scenario_file"]


def parse_override(text: str) -> tuple[str, Any]:
    """Parse ``KEY=VALUE``; VALUE is read as a TOML value, else taken as a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE with a dotted KEY")
    try:
        return key, tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        return key, value.strip()


def apply_overrides(raw: dict[str, Any], overrides: list[tuple[str, Any]]) -> dict[str, Any]:
    """A copy of ``raw`` with each dotted-path override set (tables created as needed)."""
    out = copy.deepcopy(raw)
    for key, value in overrides:
        node, (*parts, last) = out, key.split(".")
        for part in parts:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ScenarioError(f"--set {key}: {part!r} is not a table")
        node[last] = value
    return out


def read_scenario_file(path: str | Path) -> dict[str, Any]:
    """A scenario file's TOML as a dict; raises ScenarioError (one line)."""
    src = str(path)
    try:
        raw = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ScenarioError(f"{src}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: cannot read: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    return raw

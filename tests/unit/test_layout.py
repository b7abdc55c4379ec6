"""House rules a test can check: dependency direction and declared public names."""

from __future__ import annotations

import ast
import importlib
import pkgutil
from pathlib import Path

import pytest

from tests.conftest import ROOT

PACKAGES = ("agent", "bridge", "sim_plant")


def _module_level_imports(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: set[str] = set()
    for node in tree.body:  # module level only: imports inside functions are allowed
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found


def _all_imports(path: Path) -> set[str]:
    found: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
    return found


def test_sim_plant_imports_neither_agent_nor_bridge() -> None:
    for path in (ROOT / "sim_plant").glob("*.py"):
        assert not _all_imports(path) & {"agent", "bridge"}, path


def test_agent_never_imports_bridge_at_module_level() -> None:
    for path in (ROOT / "agent").glob("*.py"):
        assert "bridge" not in _module_level_imports(path), path


@pytest.mark.parametrize("package", PACKAGES)
def test_public_names_are_declared(package: str) -> None:
    """Every module says what is public (the order is ruff's RUF022)."""
    pkg = importlib.import_module(package)
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("_"):
            continue
        mod = importlib.import_module(f"{package}.{info.name}")
        names = getattr(mod, "__all__", None)
        assert names is not None, f"{mod.__name__} has no __all__"
        assert len(set(names)) == len(names), f"{mod.__name__}.__all__ repeats a name"
        for name in names:
            assert hasattr(mod, name), f"{mod.__name__}.__all__ names missing {name}"

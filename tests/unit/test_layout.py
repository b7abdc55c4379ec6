"""House rules a test can check: the four floors and declared public names.

``sim_plant`` <- ``agent`` <- ``bridge`` <- ``corral``: a package may import only the
floors below it, in any form -- an ``import`` at module level or inside a function, an
``importlib.import_module("...")`` or ``__import__`` string, a ``-m module`` in a
command line, a ``"module:function"`` entry-point string. Any string literal of a
module's that names one of our packages as a dotted module path counts.
"""

from __future__ import annotations

import ast
import importlib
import itertools
import pkgutil
import re
from pathlib import Path

import pytest

from tests.conftest import ROOT

#: each package and the packages of ours it may import (besides itself)
FLOORS: dict[str, frozenset[str]] = {
    "sim_plant": frozenset(),
    "agent": frozenset({"sim_plant"}),
    "bridge": frozenset({"agent", "sim_plant"}),
    "corral": frozenset({"agent", "bridge", "sim_plant"}),
}
PACKAGES = tuple(FLOORS)
OURS = frozenset(FLOORS)
#: a string that names a module of ours: "bridge.mavlink", "corral", "agent.plant:open_x"
_MODULE_STRING = re.compile(r"^({})(\.[A-Za-z_][\w.]*)?(:[\w.]+)?$".format("|".join(PACKAGES)))


def _names(path: Path) -> set[str]:
    """Every package of ours the module refers to as a module, in any form."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            found.add(node.module.split(".")[0])
        elif isinstance(node, ast.ImportFrom) and node.level > 0:
            found.add(path.parent.name)  # relative: its own package
        elif isinstance(node, ast.Constant) and isinstance(node.value, str):
            m = _MODULE_STRING.match(node.value.strip())
            if m and (_is_module(m.group(1) + (m.group(2) or "")) if m.group(2)
                      else (m.group(3) or _used_as_module(tree, node))):
                found.add(m.group(1))
    return found & OURS


def _is_module(dotted: str, root: Path = ROOT) -> bool:
    """Whether ``a.b.c`` is a module or package of ours (not a logger's name, say
    ``corral.runtime``, or a schema's title, ``corral.Beacon``)."""
    base = root.joinpath(*dotted.split("."))
    return base.with_suffix(".py").is_file() or (base / "__init__.py").is_file()


def _used_as_module(tree: ast.AST, const: ast.Constant) -> bool:
    """A bare package name ("corral") counts where it is what ``-m`` runs or what
    ``import_module``/``__import__`` is given."""
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            if name in ("import_module", "__import__") and const in node.args:
                return True
        if isinstance(node, ast.List | ast.Tuple):
            elts = node.elts
            for a, b in itertools.pairwise(elts):
                if b is const and isinstance(a, ast.Constant) and a.value == "-m":
                    return True
    return False


def _modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


@pytest.mark.parametrize("package", PACKAGES)
def test_imports_only_the_floors_below(package: str) -> None:
    allowed = FLOORS[package] | {package}
    bad = {str(p.relative_to(ROOT)): sorted(_names(p) - allowed) for p in _modules(package)}
    assert {p: n for p, n in bad.items() if n} == {}


def test_the_checker_sees_every_form(tmp_path: Path) -> None:
    """Each form of reaching a package, written into a module of agent/, is caught."""
    forms = {
        "import bridge.mavlink": "bridge",
        "def f():\n    from corral import cli": "corral",
        "import importlib\nm = importlib.import_module('bridge.mavlink')": "bridge",
        "argv = ['python', '-m', 'corral', 'sim']": "corral",
        "argv = ['python', '-m', 'bridge._mavlink_sims']": "bridge",
        "OPENER = 'bridge.mavlink:open_mavlink_plant'": "bridge",
        "m = __import__('corral')": "corral",
    }
    for i, (src, pkg) in enumerate(forms.items()):
        path = tmp_path / "agent" / f"m{i}.py"
        path.parent.mkdir(exist_ok=True)
        path.write_text(src + "\n")
        assert pkg in _names(path), src
    harmless = tmp_path / "agent" / "ok.py"
    harmless.write_text('"""A vehicle follower\'s bridge, as corral flies it."""\nx = "corral"\n')
    assert _names(harmless) == set()


def test_agent_names_no_backend() -> None:
    """Plant backends are found through entry points: agent/ names no bridge module, and
    the entry points of pyproject.toml are the plants agent.plant finds."""
    from agent.plant import plant_schemes

    schemes = plant_schemes()
    assert {"linear", "mavlink+tcp", "mavlink+udp", "mavlink+serial"} <= set(schemes)
    assert schemes["mavlink+tcp"] == "bridge.mavlink:open_mavlink_plant"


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

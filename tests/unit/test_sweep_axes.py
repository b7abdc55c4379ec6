"""The axes of ``corral sweep`` and the points they make (no Dask here)."""

from __future__ import annotations

import tomllib
from typing import Any

import pytest

from agent.errors import ScenarioError
from agent.scenario import scenario_from_dict
from corral._sweep_axes import (
    cell,
    expand_key,
    parse_grid,
    parse_random,
    plan,
    point_raw,
    split_top,
)
from corral._sweep_report import pareto_front
from corral.cli import main
from corral.sweep import point_id
from tests.conftest import PAPER

RAW: dict[str, Any] = tomllib.loads(PAPER.read_text())
RESOLVED = scenario_from_dict(RAW, str(PAPER)).resolved


def _plan(grid: list[str] = [], random: list[str] = [],  # noqa: B006 (never mutated)
          samples: int | None = None, seed: int = 0) -> list[Any]:
    return list(plan(RAW, RESOLVED, [parse_grid(g) for g in grid],
                     [parse_random(r) for r in random], samples, seed))


def test_values_split_at_commas_outside_brackets_and_quotes() -> None:
    assert split_top('[1,2],[3,4], "a,b" ,{x=1,y=2}') == ["[1,2]", "[3,4]", '"a,b"', "{x=1,y=2}"]
    axis = parse_grid("followers.F1.x0=[1,2],[3.5,-4]")
    assert axis.values == ([1, 2], [3.5, -4])
    assert parse_grid("trigger.hold=zoh,model").values == ("zoh", "model")
    assert parse_grid("trigger.sigma=0.05,1e-3,2").values == (0.05, 0.001, 2)


def test_grid_is_the_cartesian_product_last_axis_fastest() -> None:
    pts = _plan(["trigger.sigma=0.02,0.05,0.1", "coupling.law=fixed,variable"])
    assert [tuple(p.values.values()) for p in pts] == [
        (0.02, "fixed"), (0.02, "variable"), (0.05, "fixed"), (0.05, "variable"),
        (0.1, "fixed"), (0.1, "variable")]
    assert [p.index for p in pts] == list(range(6))


def test_star_stands_for_every_follower() -> None:
    assert expand_key("followers.*.x0", RAW, "--grid") == [f"followers.F{i}.x0" for i in (1, 2, 3, 4)]
    (p,) = _plan(["followers.*.x0=[1,2]"])
    assert p.values == {"followers.*.x0": [1, 2]}
    sc = scenario_from_dict(point_raw(RAW, p), "p")
    assert [f.x0.tolist() for f in sc.followers] == [[1, 2]] * 4
    with pytest.raises(ScenarioError, match=r"trigger\.sigma is not a table"):
        expand_key("trigger.sigma.*", RAW, "--grid")


def test_random_draws_take_the_keys_shape_and_each_follower_its_own() -> None:
    pts = _plan(random=["followers.*.x0=uniform(-10,10)", "trigger.sigma=normal(0.05,0.01)",
                        "trigger.hold=choice(zoh,model)"], samples=50, seed=3)
    assert len(pts) == 50
    for p in pts:
        xs = [p.values[f"followers.F{i}.x0"] for i in (1, 2, 3, 4)]
        assert all(len(x) == 2 and all(-10 <= c <= 10 for c in x) for x in xs)
        assert len({tuple(x) for x in xs}) == 4
        assert isinstance(p.values["trigger.sigma"], float)
        assert p.values["trigger.hold"] in ("zoh", "model")
    assert {p.values["trigger.hold"] for p in pts} == {"zoh", "model"}


def test_per_component_bounds() -> None:
    (p,) = _plan(random=["followers.F1.x0=uniform([0,100],[1,101])"], samples=1)
    x, y = p.values["followers.F1.x0"]
    assert 0 <= x <= 1 and 100 <= y <= 101
    with pytest.raises(ScenarioError, match="do not fit"):
        _plan(random=["followers.F1.x0=uniform([0,0,0],[1,1,1])"], samples=1)


def test_same_seed_same_points_other_seed_others() -> None:
    args: dict[str, Any] = {"grid": ["coupling.law=fixed,variable"],
                            "random": ["followers.*.x0=uniform(-10,10)"], "samples": 4}
    a, b, c = _plan(**args, seed=1), _plan(**args, seed=1), _plan(**args, seed=2)
    assert a == b and a != c
    # the same samples under every grid value (common random numbers)
    assert [p.overrides[1:] for p in a[:4]] == [p.overrides[1:] for p in a[4:]]


def test_point_id_is_the_resolved_scenarios_hash() -> None:
    """Two spellings of the same scenario share an id; any change makes another."""
    same = [point_id(scenario_from_dict(point_raw(RAW, p), "x").resolved)
            for p in _plan(["trigger.sigma=0.05,5e-2"])]
    assert same[0] == same[1] and len(same[0]) == 16
    assert point_id(RESOLVED) == same[0]  # 0.05 is the file's own value
    other = _plan(["trigger.sigma=0.0500001"])[0]
    assert point_id(scenario_from_dict(point_raw(RAW, other), "x").resolved) != same[0]


@pytest.mark.parametrize(("argv", "message"), [
    (["--random", "trigger.sigma=uniform(0,1)"], "--random needs --samples N"),
    (["--grid", "trigger.sigma=1,2", "--samples", "3"], "--samples needs a --random axis"),
    (["--grid", "trigger.sigma=1", "--grid", "trigger.sigma=2"], "swept by more than one axis"),
    (["--grid", "followers.*.x0=[1,2]", "--grid", "followers.F2.x0=[3,4]"],
     "followers.F2.x0: swept by more than one axis"),
    (["--random", "trigger.sigma=beta(1,2)", "--samples", "2"], "expected KEY=uniform(a,b)"),
    (["--random", "trigger.sigma=uniform(2,1)", "--samples", "2"], "needs a <= b"),
    (["--random", "trigger.sigma=normal(0)", "--samples", "2"], "takes two arguments"),
    (["--grid", "trigger.sigma="], "empty value"),
    (["--grid", "sigma"], "expected KEY=VALUES"),
    (["--set", "trigger.rule=sometimes", "--grid", "trigger.sigma=1"], "trigger.rule"),
    (["--grid", "trigger.sigma=1", "--runtime", "fast"], "invalid choice"),
    (["--grid", "trigger.sigma=1", "--workers", "2", "--scheduler", "tcp://127.0.0.1:1"],
     "the cluster at --scheduler has its own workers"),
    (["--grid", "trigger.sigma=1", "--workers", "0"], "--workers: expected at least 1"),
])
def test_bad_input_is_one_line_and_status_2(argv: list[str], message: str, tmp_path: Any,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sweep", str(PAPER), "--out", str(tmp_path / "d"), *argv])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and "Traceback" not in err
    assert not (tmp_path / "d").exists()
    if "invalid choice" not in message:  # argparse's own errors come after its usage line
        assert err.startswith("error: ") and err.count("\n") == 1


def test_cells_are_exact_and_plain() -> None:
    assert cell(0.1) == "0.1" and cell(1 / 3) == repr(1 / 3) and cell(5) == "5"
    assert cell("zoh") == "zoh" and cell(True) == "true" and cell(None) == ""
    assert cell([1.5, -2.0]) == "[1.5,-2.0]"


def test_pareto_front() -> None:
    pts = [(1.0, 5.0), (2.0, 3.0), (2.5, 4.0), (3.0, 1.0), (0.5, 9.0), (3.0, 1.0)]
    assert pareto_front(pts) == [4, 0, 1, 3]

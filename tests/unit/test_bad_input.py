"""Bad scenarios: one clear line on stderr, exit 2, never a traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from corral.cli import main
from tests.conftest import PAPER, ROOT

CASES = {
    "wrong matrix shape": (["followers.F1.A=[[1,2,3],[4,5,6]]"],
                           r"followers\.F1\.A: expected a 2×2 matrix .* found 2×3"),
    "non-numeric entry": (['followers.F1.B=[["a"],[1]]'], r"followers\.F1\.B: non-numeric entry 'a'"),
    "non-finite entry": (["followers.F2.x0=[nan, 1]"], r"followers\.F2\.x0: non-finite entry nan"),
    "unknown key": (["trigger.sigmaa=0.1"], r"paper\.toml: unknown key 'trigger\.sigmaa'"),
    "no path from a leader": (['topology.graphs.G2=["L5->F1","F1->F2","F2->F3"]'],
                              r"graph G2: follower F4 has no directed path from any leader"),
    "leader in-edge": (['topology.graphs.G3=["L5->F1","F1->F2","F2->F3","F3->F4","F1->L6"]'],
                       r"graph G3: leader L6 has an in-edge from F1"),
    "unsolvable regulator": (["followers.F1.B=[[0],[1]]"],
                             r"follower F1: regulator equation S = A \+ B U has no solution"),
    "non-stabilising K1": (["followers.F1.K1=[[0,0]]"], r"follower F1: K1 does not stabilise"),
    "dwell shorter than dt": (["topology.dwell_s=0.001"],
                              r"topology\.dwell_s: expected a dwell time of at least dt_s"),
    "negative sigma": (["trigger.sigma=-1"], r"trigger\.sigma: expected >= 0, found -1"),
    "bad override": (["=3"], r"--set '=3': expected KEY=VALUE"),
    "unknown trigger rule": (["trigger.rule=sometimes"], r"trigger\.rule: expected one of"),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_bad_scenario_is_one_line_exit_2(case: str, capsys: pytest.CaptureFixture[str]) -> None:
    overrides, pattern = CASES[case]
    argv = ["check", str(PAPER)]
    for o in overrides:
        argv += ["--set", o]
    assert main(argv) == 2
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: ")
    assert "Traceback" not in err
    import re

    assert re.search(pattern, lines[0]), lines[0]


def test_malformed_toml(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = \n[[[")
    assert main(["check", str(bad)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {bad}: not valid TOML")


def test_missing_file(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", "/nonexistent/x.toml"]) == 2
    assert "no such file" in capsys.readouterr().err


def test_valid_scenario_check_prints_gains(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["check", str(PAPER)]) == 0
    out = capsys.readouterr().out
    assert "F2: U = [[1., 3.]]" in out and "K2 = [[ 1.5, -6. ]]" in out
    assert "graph G3" in out and "observer margin" in out


def test_subprocess_bad_input_has_no_traceback() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "corral", "check", str(PAPER), "--set", "trigger.sigma=-1"],
        capture_output=True, text=True, cwd=ROOT, timeout=60,
    )
    assert proc.returncode == 2
    assert proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr


def test_minimal_scenario_takes_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    """Only what has no default: exosystem, one leader, one follower, one graph."""
    assert main(["check", str(ROOT / "tests" / "minimal.toml")]) == 0
    assert "coupling fixed, trigger periodic" in capsys.readouterr().out


@pytest.mark.parametrize(("argv", "pattern"), [
    (["agent", str(PAPER), "--id", "F9"], r"--id F9: not an agent of .*paper\.toml"),
    (["agent", str(PAPER), "--ids", "F1,F2,F1"], r"--id F1: given twice"),
    (["agent", str(PAPER)], r"expected --id ID \(repeatable\) or --ids ID,ID"),
    (["agent", str(PAPER), "--ids", "F1,F2", "--plant", "linear:"],
     r"--plant 'linear:': expected FOLLOWER=URI when hosting 2 followers"),
    (["agent", str(PAPER), "--id", "F1", "--id", "F2", "--clock", "realtime", "--plant",
      "F2=mavlink+tcp://127.0.0.1:1?sysid=2"], r"F2: a follower flying a vehicle runs in a "
                                               r"process of its own; host it alone"),
    (["swarm", str(PAPER), "--hosts", "many"],
     r"--hosts 'many': expected a number of hosts, auto or per-agent"),
    (["swarm", str(PAPER), "--hosts", "0"], r"--hosts 0: expected at least one"),
])
def test_bad_agents_or_layout_is_one_line_exit_2(argv: list[str], pattern: str, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """Nothing starts (no bus opens, no child, no output directory) on a bad ``--id``,
    ``--plant`` or ``--hosts``."""
    import re

    out = tmp_path / "out"
    assert main([*argv, "--out", str(out)] if argv[0] == "swarm" else argv) == 2
    assert not out.exists()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert re.search(pattern, lines[0]), lines[0]

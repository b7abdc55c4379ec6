"""Every ``corral …`` command line that README.md, docs/*.md and the Makefile show works
as written: it parses against the real CLI parser, its scenario (where the file exists)
loads with its ``--set`` overrides, its ``--id`` and ``--plant`` are the scenario's, and
the cheap ones (``corral check``, ``corral --version``, ``corral`` alone) run for real.
A documented command can no longer drift from the CLI.

Lines are taken from fenced code blocks (not python or toml ones), continuation lines
joined, comments and a trailing ``&`` dropped; a line may carry a ``label:`` before the
command (docs/deploy.md's layout). Usage synopses (``[--flag X]``) are checked up to their
first optional part.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass
from pathlib import Path

import pytest

from agent.scenario import load_scenario
from corral.cli import _parser, _swarm_plants, main
from sim_plant._config import build_parser
from tests.conftest import ROOT

DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_COMMAND = re.compile(r"^(?:[\w .-]+:\s+)?((?:\.venv/bin/)?corral(?:\s.*)?)$")


@dataclass(frozen=True)
class Doc:
    where: str
    argv: tuple[str, ...]

    def __str__(self) -> str:
        return f"{self.where}: corral {shlex.join(self.argv)}"


def _blocks(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines in fenced shell-ish code blocks, joined."""
    out: list[tuple[int, str]] = []
    lang: str | None = None
    pending: tuple[int, str] | None = None
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        if line.startswith("```"):
            lang = line[3:].strip() if lang is None else None
            continue
        if lang is None or lang in ("python", "toml", "json", "json5"):
            continue
        if pending is not None:
            line = pending[1] + " " + line.strip()
            n = pending[0]
            pending = None
        if line.rstrip().endswith("\\"):
            pending = (n, line.rstrip()[:-1])
            continue
        out.append((n, line.strip()))
    return out


def _argv(text: str) -> tuple[str, ...] | None:
    m = _COMMAND.match(text)
    if m is None:
        return None
    cmd = m.group(1)
    if " [" in cmd:  # a usage synopsis: what comes before its optional parts
        cmd = cmd[: cmd.index(" [")]
    words = shlex.split(cmd, comments=True)
    if words and words[-1] == "&":
        words = words[:-1]
    return tuple(words[1:])


def documented() -> list[Doc]:
    docs: list[Doc] = []
    for path in DOCS:
        for n, text in _blocks(path):
            argv = _argv(text)
            if argv is not None:
                docs.append(Doc(f"{path.relative_to(ROOT)}:{n}", argv))
    make = ROOT / "Makefile"
    for n, line in enumerate(make.read_text().splitlines(), start=1):
        for cmd in re.findall(r"\$\(VENV\)/bin/(corral [^\"]*)", line):
            words = shlex.split(cmd.replace("$(DEMO_OUT)", "out/demo"))
            docs.append(Doc(f"Makefile:{n}", tuple(words[1:])))
    return docs


DOCUMENTED = documented()


def test_the_docs_show_commands() -> None:
    """The extraction finds what the docs hold (a regression guard on the parser above)."""
    names = {d.argv[0] for d in DOCUMENTED if d.argv}
    assert {"check", "sim", "swarm", "fleet", "report", "replay", "vehicle-sim", "agent",
            "clock", "record", "router", "certs"} <= names
    assert any(d.where.startswith("Makefile") for d in DOCUMENTED)
    assert len(DOCUMENTED) > 40


@pytest.mark.parametrize("doc", DOCUMENTED, ids=str)
def test_documented_command_parses_and_its_scenario_fits(doc: Doc) -> None:
    argv = list(doc.argv)
    if argv[:1] == ["vehicle-sim"]:
        build_parser("corral vehicle-sim").parse_args(argv[1:])
        return
    if not argv:
        return  # `corral` alone: run below
    try:
        args = _parser().parse_args(argv)
    except SystemExit as exc:
        pytest.fail(f"{doc}: the CLI refuses it (exit {exc.code})")
    scenario = getattr(args, "scenario", None)
    if scenario is None or not (ROOT / scenario).is_file():
        return  # a placeholder file name (scen.toml, broken.mcap): parsing is the check
    overrides = list(args.set or [])
    if getattr(args, "duration", None) is not None:
        overrides.append(f"duration_s={args.duration}")
    sc = load_scenario(ROOT / scenario, overrides)
    ids = getattr(args, "id", None)
    for agent in [ids] if isinstance(ids, str) else ids or []:
        assert agent in sc.follower_ids + sc.leader_ids, f"{doc}: no agent {agent}"
    if args.command == "swarm":
        _swarm_plants(sc, args.plant or [], args.clock)  # URIs and clock, nothing opened


CHEAP = [d for d in DOCUMENTED if d.argv[:1] == ("check",) or d.argv in ((), ("--version",))]


@pytest.mark.parametrize("doc", CHEAP, ids=str)
def test_cheap_documented_command_runs(doc: Doc, monkeypatch: pytest.MonkeyPatch,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.chdir(ROOT)
    assert main(list(doc.argv)) == 0, capsys.readouterr().err
    assert capsys.readouterr().out


def test_corral_alone_lists_the_commands_and_the_two_make_lines(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main([]) == 0
    out = capsys.readouterr().out
    assert "make demo" in out and "make test" in out
    for command in ("check", "sim", "swarm", "fleet", "report", "vehicle-sim"):
        assert re.search(rf"^\s+{re.escape(command)}\b", out, re.M), command


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["--version"]) == 0
    assert re.fullmatch(r"corral \d+\.\d+\.\d+\S*\n", capsys.readouterr().out)


def test_documented_make_targets_exist() -> None:
    targets = set(re.findall(r"^([\w./-]+):", (ROOT / "Makefile").read_text(), re.M))
    shown = {(f"{p.name}:{n}", m.group(1)) for p in DOCS for n, text in _blocks(p)
             if (m := re.match(r"^make\s+([\w.-]+)", text))}
    assert {t for _w, t in shown} >= {"demo", "test"}
    for where, target in shown:
        assert target in targets, f"{where}: make {target}: no such target"

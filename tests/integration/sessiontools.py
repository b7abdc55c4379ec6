"""Helpers for the recorded-session tests: one lockstep swarm recording shared by the
modules that need one, a Zenoh hub on loopback, and the session CLI run in-process."""

from __future__ import annotations

import argparse
import contextlib
import io
from collections.abc import Iterator
from pathlib import Path

import pytest

from agent.bus import ZenohBus, ZenohOptions
from agent.errors import CorralError
from corral.cli import main as corral_main
from corral.cli_sessions import add_parsers
from corral.swarm import free_port, hub_configs
from tests.conftest import PAPER

LOCKSTEP_S = 3.0  # simulated seconds of the shared lockstep recording
_cache: dict[str, Path] = {}


def lockstep_session(factory: pytest.TempPathFactory) -> Path:
    """A lockstep ``corral swarm`` of the paper scenario (processes over Zenoh), recorded
    once per test run."""
    if "lockstep" not in _cache:
        out = factory.mktemp("lockstep")
        assert corral_main(["swarm", str(PAPER), "--set", f"duration_s={LOCKSTEP_S:g}",
                            "--out", str(out), "--quiet"]) == 0
        _cache["lockstep"] = out / "session.mcap"
    return _cache["lockstep"]


def sim_session(factory: pytest.TempPathFactory, duration_s: float = 2.0) -> Path:
    """A ``corral sim`` session of the paper scenario, once per test run and duration."""
    name = f"sim-{duration_s:g}"
    if name not in _cache:
        out = factory.mktemp(name)
        assert corral_main(["sim", str(PAPER), "--set", f"duration_s={duration_s:g}",
                            "--out", str(out), "--quiet"]) == 0
        _cache[name] = out / "session.mcap"
    return _cache[name]


def run(argv: list[str]) -> tuple[int, str, str]:
    """A session subcommand in-process, as ``corral`` runs it: (status, stdout, stderr)."""
    parser = argparse.ArgumentParser(prog="corral")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            args = parser.parse_args(argv)
            code = int(args.func(args))
        except SystemExit as exc:  # argparse's usage error
            code = int(exc.code or 0)
        except CorralError as exc:
            print(f"error: {exc}", file=err)
            code = 2
    return code, out.getvalue(), err.getvalue()


@contextlib.contextmanager
def hub(out: Path) -> Iterator[tuple[ZenohBus, Path]]:
    """A Zenoh router on a free loopback port, scouting off, as ``corral swarm`` opens
    one: the router's bus and the client config file for everyone else."""
    hub_cfg, client_cfg = hub_configs(out, free_port())
    with ZenohBus(ZenohOptions(config_file=hub_cfg)) as bus:
        yield bus, client_cfg


def client(client_cfg: Path) -> ZenohBus:
    return ZenohBus(ZenohOptions(config_file=client_cfg))

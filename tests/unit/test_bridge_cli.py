"""Bad input to the vehicle commands: one line ``error: ...``, exit 2, nothing started
and nothing sent to any vehicle (no socket is opened before the input is checked)."""

from __future__ import annotations

import socket

import pytest

from corral.cli import main
from tests.conftest import ROOT

QUAD = str(ROOT / "scenarios" / "quad-swarm.toml")
PLANAR = str(ROOT / "scenarios" / "planar-quads.toml")


@pytest.fixture
def no_sockets(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*_a: object, **_k: object) -> None:
        raise AssertionError("a socket was opened on bad input")

    monkeypatch.setattr(socket, "create_connection", refuse)


@pytest.mark.parametrize(("argv", "message"), [
    (["swarm", QUAD, "--plant", "F1=mavlink+tcp://127.0.0.1", "--out", "{out}"],
     "expected HOST:PORT"),
    (["swarm", QUAD, "--plant", "mavlink-sim", "--clock", "lockstep", "--out", "{out}"],
     "--clock lockstep: F1, F2, F3, F4 fly vehicles"),
    (["swarm", QUAD, "--plant", "F9=mavlink-sim", "--out", "{out}"], "expected FOLLOWER=URI"),
    (["swarm", PLANAR, "--plant", "mavlink-sim", "--out", "{out}"],
     "a vehicle needs the scenario's [vehicle] table"),
    (["agent", QUAD, "--id", "F1"], "runs on the wall clock; use --clock realtime"),
    (["agent", QUAD, "--id", "F1", "--clock", "realtime", "--plant",
      "mavlink+udp://127.0.0.1:14540?mode=sideways"], "mode: expected udpin or udpout"),
    (["fleet", "land", QUAD, "--id", "F7"], "--id F7: not a follower"),
])
def test_bad_input_is_one_line_and_exit_2(argv: list[str], message: str, tmp_path: object,
                                          capsys: pytest.CaptureFixture[str],
                                          no_sockets: None) -> None:
    argv = [a.replace("{out}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and message in err

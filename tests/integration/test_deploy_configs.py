"""``deploy/``: every Zenoh config loads in Zenoh and says what docs/deploy.md says;
``corral certs`` issues certificates openssl verifies; ``corral router`` routes (on
127.0.0.1); the systemd units run what they should."""

from __future__ import annotations

import argparse
import configparser
import json
import shutil
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest
import zenoh

from agent._zenoh_bus import _loopback_json5
from agent.bus import ZenohBus, ZenohOptions
from agent.errors import CorralError
from corral.router import LEASE_MS, acl_router_config, add_parsers, issue_certs
from corral.swarm import free_port
from tests.conftest import ROOT

ZENOH = ROOT / "deploy" / "zenoh"
CONFIGS = sorted(ZENOH.glob("*.json5"))
REMOTE = [p for p in CONFIGS if p.name != "peer-loopback.json5"]
PAPER_AGENTS = ["F1", "F2", "F3", "F4", "L5", "L6", "L7"]


def _get(config: zenoh.Config, path: str) -> object:
    return json.loads(config.get_json(path))


def test_the_expected_configs_are_there() -> None:
    assert {p.name for p in CONFIGS} == {
        "peer-loopback.json5", "client.json5", "router.json5", "client-tls.json5",
        "router-tls.json5", "router-acl.json5"}


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_zenoh_loads_the_config(path: Path) -> None:
    zenoh.Config.from_file(path)


@pytest.mark.parametrize("path", REMOTE, ids=lambda p: p.name)
def test_leases_notice_a_stalled_peer_within_three_seconds(path: Path) -> None:
    c = zenoh.Config.from_file(path)
    lease, keep_alive = _get(c, "transport/link/tx/lease"), _get(c, "transport/link/tx/keep_alive")
    assert lease == LEASE_MS and 1000 <= LEASE_MS <= 3000
    assert keep_alive == 4  # a keep-alive every 0.5 s: three may be late or lost


@pytest.mark.parametrize("path", REMOTE, ids=lambda p: p.name)
def test_remote_configs_stamp_with_the_hlc_and_do_not_scout(path: Path) -> None:
    c = zenoh.Config.from_file(path)
    assert _get(c, "timestamping/enabled") == {"router": True, "peer": True, "client": True}
    assert _get(c, "scouting/multicast/enabled") is False
    assert _get(c, "scouting/gossip/enabled") is False


def test_peer_loopback_is_the_embedded_default() -> None:
    written = zenoh.Config.from_file(ZENOH / "peer-loopback.json5")
    embedded = zenoh.Config.from_json5(_loopback_json5("peer"))
    assert str(written) == str(embedded)


@pytest.mark.parametrize("name", ["router-tls.json5", "client-tls.json5", "router-acl.json5"])
def test_tls_configs_refuse_plain_tcp_and_want_mutual_tls(name: str) -> None:
    c = zenoh.Config.from_file(ZENOH / name)
    assert _get(c, "transport/link/protocols") == ["tls"]
    assert _get(c, "transport/link/tls/enable_mtls") is True
    assert _get(c, "transport/link/tls/root_ca_certificate") == "/etc/corral/tls/ca.crt"


def test_router_acl_example_is_what_corral_certs_writes_for_the_paper() -> None:
    written = zenoh.Config.from_file(ZENOH / "router-acl.json5")
    generated = zenoh.Config.from_json5(json.dumps(acl_router_config("paper", PAPER_AGENTS)))
    assert str(written) == str(generated)
    acl = _get(written, "access_control")
    assert isinstance(acl, dict) and acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["publish-F2"]["key_exprs"] == ["corral/paper/beacon/F2", "corral/paper/leader/F2",
                                                "corral/paper/telemetry/F2", "corral/paper/ack/F2",
                                                "corral/paper/pose/F2", "corral/paper/safety/F2"]
    assert "corral/paper/cmd/*" in rules["publish-operator"]["key_exprs"]
    assert "corral/paper/clock" in rules["publish-clock"]["key_exprs"]
    assert not any("cmd" in k for i, r in rules.items() if i != "publish-operator"
                   and r["messages"] == ["put"] and r["flows"] == ["ingress"]
                   for k in r["key_exprs"])


# ------------------------------------------------------------------ certs


def _cli(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="corral")
    add_parsers(ap.add_subparsers(dest="command", required=True))
    return ap.parse_args(argv)


needs_openssl = pytest.mark.skipif(shutil.which("openssl") is None,
                                   reason="corral certs needs the openssl command")


def _openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], capture_output=True, text=True,
                          check=True).stdout


@needs_openssl
def test_certs_issue_a_ca_and_one_verified_certificate_per_agent(tmp_path: Path) -> None:
    args = _cli(["certs", "--out", str(tmp_path), "--agents", "F1,F2", "--router-host",
                 "10.231.1.1", "--router-host", "gs.example", "--swarm", "paper"])
    assert args.func(args) == 0
    for name in ("router", "F1", "F2", "clock", "recorder", "operator"):
        crt = str(tmp_path / f"{name}.crt")
        assert _openssl("verify", "-CAfile", str(tmp_path / "ca.crt"), crt).strip().endswith("OK")
        assert f"CN = {name}" in _openssl("x509", "-in", crt, "-noout", "-subject")
        assert (tmp_path / f"{name}.key").stat().st_mode & 0o077 == 0
    text = _openssl("x509", "-in", str(tmp_path / "router.crt"), "-noout", "-ext",
                    "subjectAltName")
    assert "IP Address:10.231.1.1" in text and "DNS:gs.example" in text
    acl = zenoh.Config.from_file(tmp_path / "router-acl.json5")
    assert _get(acl, "transport/link/tls/listen_certificate") == str(tmp_path / "router.crt")


@needs_openssl
def test_certs_reuse_an_existing_ca(tmp_path: Path) -> None:
    first = issue_certs(tmp_path, ["F1"])
    ca = first.ca_cert.read_bytes()
    second = issue_certs(tmp_path, ["F1", "F9"])
    assert second.ca_cert.read_bytes() == ca
    out = _openssl("verify", "-CAfile", str(second.ca_cert), str(second.cert("F9")))
    assert out.strip().endswith("OK")


@pytest.mark.parametrize("agents", ["", "F1,bad id", "router"])
def test_certs_refuse_bad_agent_ids(tmp_path: Path, agents: str) -> None:
    args = _cli(["certs", "--out", str(tmp_path), "--agents", agents])
    with pytest.raises(CorralError, match="--agents"):
        args.func(args)


def test_certs_bad_input_is_one_line_and_exit_2(tmp_path: Path) -> None:
    proc = subprocess.run([sys.executable, "-m", "corral.router", "certs", "--out",
                           str(tmp_path), "--agents", "9x"], capture_output=True, text=True,
                          cwd=ROOT, timeout=60, check=False)
    assert proc.returncode == 2
    assert proc.stderr.startswith("error: --agents:") and proc.stderr.count("\n") == 1


# ----------------------------------------------------------------- router


def test_router_routes_between_two_clients_and_stops_on_sigint(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    with open(log, "wb") as out:
        proc = subprocess.Popen([sys.executable, "-u", "-m", "corral.router", "router",
                                 "--config", str(ZENOH / "router.json5"), "--listen", endpoint],
                                stdout=out, stderr=subprocess.STDOUT, cwd=ROOT)
    try:
        client = ZenohOptions(config_file=ZENOH / "client.json5", connect=(endpoint,))
        got = threading.Event()
        # the router may still be starting: client.json5 waits up to 5 s for it
        with ZenohBus(client) as sub, ZenohBus(client) as pub:
            sub.subscribe("corral/t/beacon/*", lambda _k, _p: got.set())
            for _ in range(100):  # a new subscription propagates asynchronously
                pub.publish("corral/t/beacon/F1", b"{}")
                if got.wait(0.1):
                    break
            assert got.is_set()
            sub.declare_alive("corral/t/alive/F1")
            deadline = threading.Event()
            for _ in range(100):
                if "corral/t/alive/F1 joined" in log.read_text():
                    break
                deadline.wait(0.05)  # polling the router's log file
            assert "corral/t/alive/F1 joined" in log.read_text()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=15) == 0
        assert "router: stopped" in log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


# ---------------------------------------------------------------- systemd


@pytest.mark.parametrize("unit", ["corral-agent.service", "corral-router.service"])
def test_systemd_units_restart_and_stop_with_sigint(unit: str) -> None:
    cp = configparser.ConfigParser(strict=False, interpolation=None)
    cp.read_string((ROOT / "deploy" / "systemd" / unit).read_text())
    svc = cp["Service"]
    assert svc["Restart"] == "on-failure"
    assert svc["KillSignal"] == "SIGINT"  # the agent leaves its plant safe on SIGINT
    cmd = svc["ExecStart"]
    assert ("corral agent" in cmd) if "agent" in unit else ("corral router" in cmd)
    assert "--config /etc/corral/zenoh/" in cmd

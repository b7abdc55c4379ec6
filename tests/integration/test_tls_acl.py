"""Mutual TLS and access control across hosts: the router (``corral router`` with the
config ``corral certs --swarm paper`` writes, as ``deploy/zenoh/router-acl.json5``)
in the ground station's namespace, agents and a forger on the vehicles' namespaces,
each with a client config derived from ``deploy/zenoh/client-tls.json5``.

* A client with a certificate of another CA, or with none, cannot connect.
* The paper swarm runs in realtime under the ACL while a session holding F1's
  certificate publishes F2's beacons, commands and a clock ``stop``, and a session
  holding the operator's certificate publishes commands and F3's beacons: receivers
  (the recorder, the agents, a probe) get none of the forgeries and the operator's
  commands.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from agent.wire import Beacon, Telemetry
from corral.router import CertSet, issue_certs, write_acl_config
from corral.session import read_session
from tests.conftest import PAPER, ROOT
from tests.integration.netns import (
    CLI,
    HELPER,
    PLACEMENT,
    ROUTER,
    Hosts,
    Procs,
    derive_config,
    finish_swarm,
    start_swarm,
    unavailable,
)

pytestmark = pytest.mark.slow

AGENTS = sorted(PLACEMENT)
CLIENT_TLS = ROOT / "deploy" / "zenoh" / "client-tls.json5"
PORT = 7448
DURATION = ["topology.switching=fixed", "duration_s=4"]


@pytest.fixture(scope="module", autouse=True)
def _can_run() -> None:
    reason = unavailable()
    if reason:
        pytest.skip(reason)


@dataclass
class Site:
    hosts: Hosts
    procs: Procs
    certs: CertSet
    rogue: CertSet
    out: Path

    def endpoint(self, host: str) -> str:
        hub = self.hosts.hub_address(self.hosts.hosts[0] if host == self.hosts.hub else host)
        return f"tls/{hub}:{PORT}"

    def client_config(self, name: str, certs: CertSet | None = None,
                      with_cert: bool = True) -> Path:
        """``client-tls.json5`` with ``name``'s certificate of ``certs`` (default: the
        swarm's CA), or presenting none."""
        certs = certs or self.certs
        tls = "transport/link/tls"
        values: dict[str, Any] = {f"{tls}/root_ca_certificate": str(self.certs.ca_cert)}
        if with_cert:
            values |= {f"{tls}/connect_certificate": str(certs.cert(name)),
                       f"{tls}/connect_private_key": str(certs.key(name))}
        else:
            values[f"{tls}/enable_mtls"] = False
        tag = "" if with_cert and certs is self.certs else ("-rogue" if with_cert else "-none")
        return derive_config(CLIENT_TLS, self.out / f"client-{name}{tag}.json5", values)


@pytest.fixture(scope="module")
def site(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Site]:
    out = tmp_path_factory.mktemp("tls")
    with Hosts("gs", ("v1", "v2")) as hosts, Procs(hosts, out / "logs") as procs:
        routers = [hosts.hub_address(h) for h in hosts.hosts]
        certs = issue_certs(out / "tls", AGENTS, routers)
        rogue = issue_certs(out / "rogue", ["F1"], routers)  # another CA, same names
        acl = out / "tls" / "router-acl.json5"
        write_acl_config(acl, "paper", AGENTS, certs.out)
        listen = [a for r in routers for a in ("--listen", f"tls/{r}:{PORT}")]
        procs.start("router", hosts.hub, [*ROUTER, "--config", str(acl), *listen])
        procs.wait_line("router", "router: ready", 30)
        yield Site(hosts, procs, certs, rogue, out)


@pytest.mark.parametrize("credential", ["another CA", "no certificate"])
def test_agent_without_the_swarms_certificate_cannot_connect(site: Site,
                                                             credential: str) -> None:
    config = (site.client_config("F1", site.rogue) if credential == "another CA"
              else site.client_config("F1", with_cert=False))
    name = f"F1-{credential.replace(' ', '-')}"
    site.procs.start(name, "v1", [*CLI, "agent", str(PAPER), "--id", "F1", "--clock",
                                  "realtime", "--config", str(config),
                                  "--connect", site.endpoint("v1")])
    proc = site.procs.procs[name]
    code = proc.popen.wait(timeout=30)  # connect/timeout_ms is 5 s
    assert code == 2, proc.tail()
    assert "error: cannot open a Zenoh session" in proc.text()
    assert "alive/F1 joined" not in site.procs.procs["router"].text()
    site.procs.forget(name)


def test_agent_with_its_certificate_connects(site: Site) -> None:
    site.procs.start("F1-own", "v1", [*CLI, "agent", str(PAPER), "--id", "F1", "--clock",
                                      "realtime", "--config", str(site.client_config("F1")),
                                      "--connect", site.endpoint("v1")])
    site.procs.wait_line("router", r"corral/paper/alive/F1 joined", 30)
    proc = site.procs.procs["F1-own"].popen
    proc.terminate()
    proc.wait(timeout=15)
    site.procs.wait_line("router", r"corral/paper/alive/F1 left", 10)
    site.procs.forget("F1-own")


@dataclass
class AclRun:
    probe: dict[str, Any]
    session: Path
    forger_log: str


@pytest.fixture(scope="module")
def acl_run(site: Site) -> AclRun:
    procs, out = site.procs, site.out
    probe_cfg = site.client_config("recorder")
    procs.start("probe", "v2", [*HELPER, "probe", "--config", str(probe_cfg), "--connect",
                                site.endpoint("v2"), "--out", str(out / "probe.json")])
    procs.wait_line("probe", "probe: ready", 30)
    # F1's certificate forging F2; the operator's forging F3 (and commanding it)
    procs.start("forger", "v1", [*HELPER, "forge", "--config", str(site.client_config("F1")),
                                 "--connect", site.endpoint("v1"), "--victim", "F2",
                                 "--stop-clock", "--count", "200"])
    procs.start("operator", "v2", [*HELPER, "forge", "--config",
                                   str(site.client_config("operator")), "--connect",
                                   site.endpoint("v2"), "--victim", "F3", "--count", "200"])
    procs.wait_line("forger", "forge: ready", 30)
    procs.wait_line("operator", "forge: ready", 30)
    config = {n: site.client_config(n) for n in [*AGENTS, "clock", "recorder"]}
    connect = {h: site.endpoint(h) for h in (site.hosts.hub, *site.hosts.hosts)}
    session = out / "session.mcap"
    start_swarm(procs, PAPER, DURATION, session, config, connect)
    codes = finish_swarm(procs, 90)
    assert all(c == 0 for c in codes.values()), codes
    procs.wait_exit(["probe", "forger", "operator"], 30)
    return AclRun(json.loads((out / "probe.json").read_text()), session,
                  procs.procs["forger"].text())


def test_swarm_runs_to_the_end_under_acl(acl_run: AclRun) -> None:
    """Every follower ran every period: the forged clock stop was not heard."""
    ticks = {f: max(r.tick for _t, k, _s, r in read_session(acl_run.session).messages
                    if k == "telemetry" and isinstance(r, Telemetry) and r.agent_id == f)
             for f in ("F1", "F2", "F3", "F4")}
    assert ticks == dict.fromkeys(ticks, 399), ticks


def test_only_f2_publishes_f2_beacons(acl_run: AclRun) -> None:
    assert "forge: sent 400" in acl_run.forger_log  # 200 beacons, 200 commands
    recorded = [r for _t, k, _s, r in read_session(acl_run.session).messages
                if k == "beacon" and isinstance(r, Beacon)]
    f2 = [b for b in recorded if b.agent_id == "F2"]
    assert f2, "F2's own beacons were not recorded"
    assert all(b.seq < 10_000 and b.eta != (99.0, 99.0) for b in recorded)
    heard = acl_run.probe["beacons"]
    assert heard["F2"]["count"] > 0 and max(heard["F2"]["seqs"]) < 10_000
    assert max(heard["F3"]["seqs"]) < 10_000  # the operator is not F3 either


def test_only_the_operator_publishes_commands(acl_run: AclRun) -> None:
    per_key = acl_run.probe["per_key"]
    assert per_key.get("corral/paper/cmd/F2", 0) == 0  # F1's certificate
    # the operator's, while the probe listened (it stops with the run)
    assert per_key.get("corral/paper/cmd/F3", 0) >= 50

"""``corral router`` and ``corral certs``: what a swarm needs beyond one machine.

* :func:`run_router` -- a Zenoh router in pure Python (one session in router mode), for
  sites without ``zenohd``. It routes; it runs no agent code. It prints who comes and
  goes (liveliness tokens under ``corral/*/alive/*``).
* :func:`issue_certs` -- a certificate authority and one certificate per agent, per
  service (clock, recorder, operator) and for the router, with ``openssl``; the common
  name of a certificate is the agent's id, which is what Zenoh's access control matches
  (``subjects[].cert_common_names``).
* :func:`acl_router_config` -- a router configuration with mutual TLS and access
  control: each certificate may publish only on its own keys
  (``corral/<swarm>/beacon/<its id>``, ``leader``, ``telemetry``, ``ack``, its
  liveliness token ``alive/<its id>``), only ``clock`` may publish the clock, and only
  ``operator`` may publish ``corral/<swarm>/cmd/*``. ``deploy/zenoh/router-acl.json5``
  is this function's output for the paper scenario.

Zenoh's own configuration is passed through, never re-modelled (docs/deploy.md says
what each file in ``deploy/zenoh/`` is for).

One module, though just over 400 lines: the three are what a multi-host deployment is set
up with, and the certificates' names, the ACL's subjects and the router's config go
together.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Final

from agent.errors import CorralError
from agent.wire import key

if TYPE_CHECKING:
    from agent.bus import ZenohOptions

__all__ = [
    "CertSet",
    "RouterError",
    "acl_router_config",
    "add_parsers",
    "cmd_certs",
    "cmd_router",
    "issue_certs",
    "run_router",
    "write_acl_config",
]

#: Link lease (``transport/link/tx/lease``) of every config in ``deploy/zenoh/``: a
#: stalled or cut peer is declared gone, and its liveliness tokens withdrawn, 1.5-2 s
#: after the last byte heard from it (keep-alives every lease/4 = 0.5 s). Shorter leases
#: turn a Wi-Fi fade or a TCP retransmission back-off (0.2 + 0.4 + 0.8 s) into a
#: spurious leave and rejoin; Zenoh's default of 10 s leaves a dead vehicle in the graph
#: for ten seconds (docs/deploy.md, "Leases").
LEASE_MS: Final = 2000
#: Certificates issued besides the agents': who may drive the run, record it, command.
SERVICES: Final = ("clock", "recorder", "operator")
#: Zenoh ``qos/network`` rule of the deploy configs: on a congested link, the realtime
#: streams (beacons, leader states, telemetry) are dropped instead of blocking every
#: route through the router; control messages keep blocking. Not for lockstep runs.
REALTIME_STREAMS_DROP: Final = {
    "id": "realtime-streams", "messages": ["put"], "flows": ["egress"],
    "key_exprs": ["corral/*/beacon/*", "corral/*/leader/*", "corral/*/telemetry/*"],
    "overwrite": {"congestion_control": "drop"},
}
_ROUTER_CN: Final = "router"
_DEFAULT_TLS_DIR: Final = Path("/etc/corral/tls")
_DAYS: Final = 825


class RouterError(CorralError, RuntimeError):
    """The router cannot start, or certificates cannot be issued."""


# ------------------------------------------------------------------- router


def run_router(options: ZenohOptions, stop: threading.Event,
               say: Callable[[str], None] = print) -> None:
    """Run a Zenoh router until ``stop`` is set. Blocks.

    The mode of ``options`` is forced to router.
    ``say`` gets one line when the router is up (``router: ready ...``) and one per
    liveliness token that appears or goes under ``corral/*/alive/*``; it is called from
    this thread and from Zenoh's callback threads.
    """
    from dataclasses import replace

    from agent.bus import ZenohBus

    options = replace(options, mode="router")
    with ZenohBus(options) as bus:
        def on_alive(k: str, alive: bool) -> None:
            say(f"router: {k} {'joined' if alive else 'left'}")

        bus.watch_alive("corral/*/alive/*", on_alive)
        say(f"router: ready ({bus!r})")
        stop.wait()


def cmd_router(args: argparse.Namespace) -> int:
    from agent.bus import ZenohOptions

    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    options = ZenohOptions(mode="router", listen=tuple(args.listen or ()),
                           connect=tuple(args.connect or ()), config_file=args.config)
    run_router(options, stop, lambda line: print(line, flush=True))
    print("router: stopped", flush=True)
    return 0


# -------------------------------------------------------------- certificates


@dataclass(frozen=True, slots=True)
class CertSet:
    """The files :func:`issue_certs` wrote (PEM; keys are PKCS#8, mode 0600)."""

    out: Path
    names: tuple[str, ...]  # every common name issued, the router's first

    @property
    def ca_cert(self) -> Path:
        return self.out / "ca.crt"

    @property
    def ca_key(self) -> Path:
        return self.out / "ca.key"

    def cert(self, name: str) -> Path:
        return self.out / f"{name}.crt"

    def key(self, name: str) -> Path:
        return self.out / f"{name}.key"


_CA_CNF: Final = """\
[req]
distinguished_name = dn
prompt = no
x509_extensions = ca
[dn]
CN = {cn}
[ca]
basicConstraints = critical, CA:TRUE, pathlen:0
keyUsage = critical, keyCertSign, cRLSign
subjectKeyIdentifier = hash
"""

_LEAF_CNF: Final = """\
[leaf]
basicConstraints = critical, CA:FALSE
keyUsage = critical, digitalSignature
extendedKeyUsage = {eku}
subjectKeyIdentifier = hash
authorityKeyIdentifier = keyid
subjectAltName = {san}
"""


def _openssl(args: Sequence[str]) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise RouterError("corral certs needs the openssl command (Debian: apt-get install "
                          "openssl); none found on PATH")
    proc = subprocess.run([exe, *args], capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        last = (proc.stderr.strip().splitlines() or ["(no output)"])[-1]
        raise RouterError(f"openssl {args[0]} failed with code {proc.returncode}: {last}")


def _san(hosts: Sequence[str]) -> str:
    import ipaddress

    entries = []
    for h in hosts:
        try:
            ipaddress.ip_address(h)
            entries.append(f"IP:{h}")
        except ValueError:
            entries.append(f"DNS:{h}")
    return ", ".join(entries)


def _check_names(agents: Sequence[str]) -> tuple[str, ...]:
    seen: list[str] = []
    for a in agents:
        try:
            key("s", "alive", a)
        except ValueError:
            raise RouterError(f"--agents: expected agent ids (a letter, then letters, digits, "
                              f"'_' or '-'), found {a!r}") from None
        if a in (_ROUTER_CN, "ca"):
            raise RouterError(f"--agents: {a!r} is reserved for the router's or the CA's "
                              "certificate")
        if a not in seen:
            seen.append(a)
    if not seen:
        raise RouterError("--agents: expected at least one agent id, found none")
    return tuple(seen)


def issue_certs(out: Path, agents: Sequence[str], router_hosts: Sequence[str] = (),
                services: Sequence[str] = SERVICES, days: int = _DAYS) -> CertSet:
    """Write a CA (reused if ``out/ca.crt`` and ``out/ca.key`` exist), a router
    certificate (common name ``router``, subject alternative names ``localhost``,
    ``127.0.0.1`` and ``router_hosts``, for server and client use) and one client
    certificate per agent and service, common name = id, into ``out``. Existing leaf
    certificates are replaced. Keys are ECDSA P-256. Blocks (runs ``openssl``)."""
    names = _check_names([*_check_names(agents), *services])
    if days < 1:
        raise RouterError(f"--days: expected a positive number of days, found {days}")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RouterError(f"--out {out}: cannot create directory: {exc.strerror}") from None
    certs = CertSet(out, (_ROUTER_CN, *names))
    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    old_umask = os.umask(0o077)
    try:
        with tempfile.TemporaryDirectory(prefix="corral-certs-") as tmp_s:
            tmp = Path(tmp_s)
            if not (certs.ca_cert.is_file() and certs.ca_key.is_file()):
                cnf = tmp / "ca.cnf"
                cnf.write_text(_CA_CNF.format(cn=f"Corral CA {secrets.token_hex(4)}"))
                _openssl(["req", "-x509", "-new", *ec, "-config", str(cnf), "-days",
                          str(days + 365), "-keyout", str(certs.ca_key),
                          "-out", str(certs.ca_cert)])
            hosts = ["localhost", "127.0.0.1", *router_hosts]
            for name in certs.names:
                router = name == _ROUTER_CN
                cnf = tmp / f"{name}.cnf"
                cnf.write_text(_LEAF_CNF.format(
                    eku="serverAuth, clientAuth" if router else "clientAuth",
                    san=_san(hosts if router else [name])))
                csr = tmp / f"{name}.csr"
                _openssl(["req", "-new", *ec, "-subj", f"/CN={name}", "-keyout",
                          str(certs.key(name)), "-out", str(csr)])
                _openssl(["x509", "-req", "-in", str(csr), "-CA", str(certs.ca_cert),
                          "-CAkey", str(certs.ca_key), "-set_serial",
                          f"0x{secrets.token_hex(16)}", "-days", str(days), "-extfile",
                          str(cnf), "-extensions", "leaf", "-out", str(certs.cert(name))])
    finally:
        os.umask(old_umask)
    for name in certs.names:
        certs.cert(name).chmod(0o644)
    certs.ca_cert.chmod(0o644)
    return certs


# ------------------------------------------------------------- access control


def _rule(rule_id: str, messages: Sequence[str], flows: Sequence[str],
          key_exprs: Sequence[str]) -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": list(flows),
            "messages": list(messages), "key_exprs": list(key_exprs)}


def acl_router_config(swarm: str, agents: Sequence[str], tls_dir: Path = _DEFAULT_TLS_DIR,
                      listen: Sequence[str] = ("tls/0.0.0.0:7448",),
                      services: Sequence[str] = SERVICES) -> dict[str, Any]:
    """A router config (a dict to dump as JSON5/JSON) with mutual TLS on ``listen``,
    certificates from ``tls_dir`` (as :func:`issue_certs` names them), and access control
    for the swarm ``swarm``: everything is denied but

    * for every certificate: subscribing to and being sent ``corral/<swarm>/**``,
      watching and being told of liveliness tokens there;
    * for each id: publishing on ``beacon``, ``leader``, ``telemetry``, ``ack`` under
      its own id, and declaring its own ``alive/<id>`` token;
    * ``clock``: publishing ``corral/<swarm>/clock``; ``operator``: ``cmd/*``.
    """
    ids = _check_names([*agents, *services])
    everyone = [*ids, _ROUTER_CN]
    key(swarm, "clock")  # validates the swarm name
    root = f"corral/{swarm}"
    rules = [
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber",
                       "liveliness_query"], ["ingress", "egress"], [f"{root}/**"]),
        _rule("deliver", ["put", "liveliness_token"], ["egress"], [f"{root}/**"]),
    ]
    subjects: list[dict[str, Any]] = [{"id": "any-certificate",
                                       "cert_common_names": everyone}]
    policies: list[dict[str, Any]] = [{"rules": ["read", "deliver"],
                                       "subjects": ["any-certificate"]}]
    for i in ids:
        own = [key(swarm, kind, i) for kind in ("beacon", "leader", "telemetry", "ack", "pose",
                                                "safety")]
        if i == "clock":
            own.append(key(swarm, "clock"))
        if i == "operator":
            own.append(f"{root}/cmd/*")
        rules.append(_rule(f"publish-{i}", ["put"], ["ingress"], own))
        rules.append(_rule(f"alive-{i}", ["liveliness_token"], ["ingress"],
                           [key(swarm, "alive", i)]))
        subjects.append({"id": f"cert-{i}", "cert_common_names": [i]})
        policies.append({"rules": [f"publish-{i}", f"alive-{i}"], "subjects": [f"cert-{i}"]})
    tls = {
        "root_ca_certificate": str(tls_dir / "ca.crt"),
        "listen_private_key": str(tls_dir / f"{_ROUTER_CN}.key"),
        "listen_certificate": str(tls_dir / f"{_ROUTER_CN}.crt"),
        "enable_mtls": True,
        # a router that connects to another site's router presents its own certificate
        "connect_private_key": str(tls_dir / f"{_ROUTER_CN}.key"),
        "connect_certificate": str(tls_dir / f"{_ROUTER_CN}.crt"),
        "verify_name_on_connect": True,
        "close_link_on_expiration": True,
        "so_sndbuf": 4 << 20,
    }
    return {
        "mode": "router",
        "listen": {"endpoints": list(listen)},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "qos": {"network": [REALTIME_STREAMS_DROP]},
        "timestamping": {"enabled": {"router": True, "peer": True, "client": True},
                         "drop_future_timestamp": False},
        "transport": {
            "link": {"protocols": ["tls"], "tls": tls, "tx": {
                "lease": LEASE_MS, "keep_alive": 4,
                # room for about a lease of traffic per link (deploy/zenoh/router.json5)
                "queue": {"size": {"data_high": 16, "data": 16, "data_low": 16},
                          # deploy/zenoh/router.json5: close a link stuck for 0.5 s
                          "congestion_control": {"block": {"wait_before_close": 500_000}}}}},
        },
        "access_control": {"enabled": True, "default_permission": "deny",
                           "rules": rules, "subjects": subjects, "policies": policies},
    }


def _header(what: str) -> str:
    return (f"// {what}\n// Written by `corral certs`; Zenoh loads it as is "
            "(docs/deploy.md, \"Access control\").\n")


def write_acl_config(path: Path, swarm: str, agents: Sequence[str], tls_dir: Path) -> None:
    """Write :func:`acl_router_config` as a JSON5 file Zenoh loads."""
    config = acl_router_config(swarm, agents, tls_dir)
    path.write_text(_header(f"Router with mutual TLS and access control for swarm "
                            f"{swarm!r}") + json.dumps(config, indent=2) + "\n")


def cmd_certs(args: argparse.Namespace) -> int:
    agents = [a.strip() for a in args.agents.split(",") if a.strip()]
    certs = issue_certs(Path(args.out), agents, tuple(args.router_host or ()),
                        days=args.days)
    written = [certs.ca_cert, *(certs.cert(n) for n in certs.names)]
    if args.swarm:
        acl = certs.out / "router-acl.json5"
        write_acl_config(acl, args.swarm, agents, certs.out.resolve())
        written.append(acl)
    print(f"certs: CA {certs.ca_cert}; {len(certs.names)} certificates "
          f"({', '.join(certs.names)}) in {certs.out}")
    if args.swarm:
        print(f"certs: router config with access control for swarm {args.swarm!r}: "
              f"{certs.out / 'router-acl.json5'}")
    print("certs: keep ca.key off the vehicles; give each host only its own .key")
    return 0


# ---------------------------------------------------------------------- CLI


def add_parsers(sub: Any) -> None:
    """Add the ``router`` and ``certs`` subcommands to ``sub`` (the result of
    ``ArgumentParser.add_subparsers``); each sets ``func(args) -> int``."""
    p = sub.add_parser("router", help="a Zenoh router in pure Python (for sites without "
                       "zenohd)")
    p.add_argument("--config", type=Path, default=None, metavar="FILE",
                   help="Zenoh configuration file (JSON5), passed to Zenoh as is; its mode "
                        "is forced to router (e.g. deploy/zenoh/router.json5)")
    p.add_argument("--listen", action="append", default=None, metavar="ENDPOINT",
                   help="endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; "
                        "replaces the config's)")
    p.add_argument("--connect", action="append", default=None, metavar="ENDPOINT",
                   help="another site's router to connect to (repeatable)")
    p.set_defaults(func=cmd_router)

    p = sub.add_parser("certs", help="a CA and one certificate per agent for TLS and "
                       "access control (needs openssl)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (an "
                   "existing ca.crt + ca.key there is reused)")
    p.add_argument("--agents", required=True, metavar="F1,F2,...",
                   help="agent ids, comma-separated (clock, recorder, operator are added)")
    p.add_argument("--router-host", action="append", metavar="NAME",
                   help="a DNS name or IP address the agents use to reach the router "
                        "(repeatable; localhost and 127.0.0.1 are always included)")
    p.add_argument("--swarm", metavar="NAME", help="also write DIR/router-acl.json5, the "
                   "router config with mutual TLS and access control for this swarm")
    p.add_argument("--days", type=int, default=_DAYS, help=f"validity (default {_DAYS})")
    p.set_defaults(func=cmd_certs)


if __name__ == "__main__":  # pragma: no cover - `corral router` once hooked into the CLI
    _ap = argparse.ArgumentParser(prog="corral")
    add_parsers(_ap.add_subparsers(dest="command", required=True))
    _args = _ap.parse_args()
    try:
        sys.exit(_args.func(_args))
    except CorralError as _exc:
        print(f"error: {_exc}", file=sys.stderr)
        sys.exit(2)

"""Hosts in network namespaces on one machine, for multi-host swarm tests.

:class:`Hosts` makes one namespace per host: a hub (the ground station, where the
router runs) and every other host joined to it by its own veth pair, host ``i`` on
``10.231.i.0/24`` (hub ``.1``, host ``.2``). These addresses exist only inside the
namespaces, which are removed on exit, with every nftables rule in them (a rule lives in
its namespace). :meth:`Hosts.loss` drops a share of one host's packets (nftables
``numgen random``), both ways; 100 % cuts the link.

:class:`Procs` starts processes inside the namespaces (``ip netns exec``), each with its
own log, and leaves none running on exit.

Run as a module, this file is also the test probe (``python -m tests.integration.netns
probe ...``): a Zenoh client that listens to a swarm and writes what it heard as JSON
(beacons with their age on arrival, liveliness changes, messages per key), and the
forger (``forge``) that publishes what its certificate should not allow.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import IO, Any

ROOT = Path(__file__).resolve().parents[2]
SUBNET = "10.231"
_NFT_TABLE = "corral_fault"


def unavailable(need_nft: bool = False) -> str | None:
    """Why namespace tests cannot run here (None: they can)."""
    if not sys.platform.startswith("linux"):
        return "network namespaces need Linux"
    if os.geteuid() != 0:
        return "creating network namespaces needs root (CI runs as root)"
    if shutil.which("ip") is None:
        return "needs iproute2's ip command (apt-get install iproute2)"
    if need_nft and shutil.which("nft") is None:
        return "needs nftables' nft command to drop packets (apt-get install nftables)"
    probe = f"corral-probe-{secrets.token_hex(3)}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True,
                          check=False)
    if made.returncode != 0:
        return f"cannot create a network namespace: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True, check=False)
    return None


def _run(*argv: str) -> None:
    proc = subprocess.run(argv, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(argv)} failed: {proc.stderr.strip()}")


class Hosts:
    """Namespaces ``hub`` + ``hosts``, each host linked to the hub. A context manager."""

    def __init__(self, hub: str = "gs", hosts: Sequence[str] = ("v1", "v2")) -> None:
        self.tag = secrets.token_hex(3)
        self.hub, self.hosts = hub, tuple(hosts)
        self._index = {h: i + 1 for i, h in enumerate(self.hosts)}
        self._made: list[str] = []

    def ns(self, host: str) -> str:
        return f"corral-{self.tag}-{host}"

    def veth(self, host: str, side: str) -> str:
        """The veth of ``host``'s link, on the hub's side ("g") or the host's ("h")."""
        return f"cr{self.tag}{side}{self._index[host]}"

    def address(self, host: str) -> str:
        """The host's address on its link to the hub."""
        return f"{SUBNET}.{self._index[host]}.2"

    def hub_address(self, host: str) -> str:
        """The hub's address on ``host``'s link: where ``host`` reaches the router."""
        return f"{SUBNET}.{self._index[host]}.1"

    def __enter__(self) -> Hosts:
        try:
            for h in (self.hub, *self.hosts):
                _run("ip", "netns", "add", self.ns(h))
                self._made.append(self.ns(h))
                _run("ip", "-n", self.ns(h), "link", "set", "lo", "up")
            for h in self.hosts:
                g, v = self.veth(h, "g"), self.veth(h, "h")
                _run("ip", "link", "add", g, "type", "veth", "peer", "name", v)
                _run("ip", "link", "set", g, "netns", self.ns(self.hub))
                _run("ip", "link", "set", v, "netns", self.ns(h))
                _run("ip", "-n", self.ns(self.hub), "addr", "add", f"{self.hub_address(h)}/24",
                     "dev", g)
                _run("ip", "-n", self.ns(h), "addr", "add", f"{self.address(h)}/24", "dev", v)
                _run("ip", "-n", self.ns(self.hub), "link", "set", g, "up")
                _run("ip", "-n", self.ns(h), "link", "set", v, "up")
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def close(self) -> None:
        """Delete every namespace made (their veths and nftables rules go with them)."""
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, check=False)
        self._made.clear()

    def argv(self, host: str, argv: Sequence[str]) -> list[str]:
        return ["ip", "netns", "exec", self.ns(host), *argv]

    def loss(self, host: str, percent: int) -> None:
        """Drop ``percent`` % of the packets in and out of ``host``'s link (0: none,
        100: the link is cut). Replaces what was set before."""
        ns, dev = self.ns(host), self.veth(host, "h")
        subprocess.run(["ip", "netns", "exec", ns, "nft", "delete", "table", "inet", _NFT_TABLE],
                       capture_output=True, check=False)
        if percent <= 0:
            return
        match = "" if percent >= 100 else f"numgen random mod 100 < {int(percent)} "
        rules = (f"table inet {_NFT_TABLE} {{\n"
                 f"  chain in {{ type filter hook input priority 0; policy accept;\n"
                 f"    iifname \"{dev}\" {match}drop\n  }}\n"
                 f"  chain out {{ type filter hook output priority 0; policy accept;\n"
                 f"    oifname \"{dev}\" {match}drop\n  }}\n}}\n")
        proc = subprocess.run(["ip", "netns", "exec", ns, "nft", "-f", "-"], input=rules,
                              capture_output=True, text=True, check=False)
        if proc.returncode != 0:
            raise RuntimeError(f"nft in {ns} failed: {proc.stderr.strip()}")

    def ruleset(self, host: str) -> str:
        return subprocess.run(["ip", "netns", "exec", self.ns(host), "nft", "list", "ruleset"],
                              capture_output=True, text=True, check=False).stdout


@dataclass
class Proc:
    name: str
    host: str
    log_path: Path
    popen: subprocess.Popen[bytes]
    log: IO[bytes]

    def text(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except OSError:
            return ""

    def tail(self, lines: int = 12) -> str:
        return "\n".join(f"    {line}" for line in self.text().splitlines()[-lines:])


@dataclass
class Procs:
    """Processes started in namespaces; on exit SIGINT, then SIGKILL after a while."""

    hosts: Hosts
    logs: Path
    procs: dict[str, Proc] = field(default_factory=dict)

    def __enter__(self) -> Procs:
        self.logs.mkdir(parents=True, exist_ok=True)
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop_all()

    def start(self, name: str, host: str, argv: Sequence[str]) -> Proc:
        log_path = self.logs / f"{name}.log"
        log = open(log_path, "wb")  # noqa: SIM115 (closed in stop_all)
        env = dict(os.environ, PYTHONUNBUFFERED="1",
                   PYTHONPATH=os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]))
        popen = subprocess.Popen(self.hosts.argv(host, argv), stdout=log,
                                 stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                 env=env, cwd=ROOT)
        self.procs[name] = Proc(name, host, log_path, popen, log)
        return self.procs[name]

    def wait_line(self, name: str, pattern: str, timeout_s: float) -> re.Match[str]:
        """Wait until ``name``'s log has a line matching ``pattern``; fail if the
        process exits first or the time runs out."""
        proc, rx = self.procs[name], re.compile(pattern, re.MULTILINE)
        deadline = time.monotonic() + timeout_s
        while True:
            m = rx.search(proc.text())
            if m:
                return m
            if proc.popen.poll() is not None:
                raise AssertionError(f"{name} exited ({proc.popen.returncode}) before "
                                     f"{pattern!r}:\n{proc.tail()}")
            if time.monotonic() > deadline:
                raise AssertionError(f"{name}: no {pattern!r} in {timeout_s:g} s:\n{proc.tail()}")
            time.sleep(0.05)  # polling a log file written by another process

    def wait_exit(self, names: Sequence[str], timeout_s: float) -> dict[str, int]:
        """Wait for ``names`` to exit; fail fast (naming it) if any other process dies."""
        deadline = time.monotonic() + timeout_s
        while True:
            for p in self.procs.values():
                code = p.popen.poll()
                if code is not None and code != 0:
                    raise AssertionError(f"{p.name} on {p.host} exited with {code}:\n{p.tail()}")
            if all(self.procs[n].popen.poll() is not None for n in names):
                return {n: int(self.procs[n].popen.returncode) for n in names}
            if time.monotonic() > deadline:
                late = [n for n in names if self.procs[n].popen.poll() is None]
                raise AssertionError(f"still running after {timeout_s:g} s: {late}")
            time.sleep(0.1)  # polling child processes; there is no portable wait-for-any

    def forget(self, name: str) -> None:
        """Stop watching ``name`` (it exited as the test expected), closing its log."""
        p = self.procs.pop(name)
        if p.popen.poll() is None:
            p.popen.kill()
            p.popen.wait()
        p.log.close()

    def stop_all(self, timeout_s: float = 10.0) -> None:
        running = [p for p in self.procs.values() if p.popen.poll() is None]
        for p in running:
            p.popen.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout_s
        for p in running:
            try:
                p.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.popen.kill()
                p.popen.wait()
        for p in self.procs.values():
            p.log.close()


# ------------------------------------------------------------- swarm on hosts

CLI = [sys.executable, "-m", "corral"]
ROUTER = [sys.executable, "-m", "corral.router", "router"]
HELPER = [sys.executable, "-m", "tests.integration.netns"]
#: where the paper scenario's agents run: two vehicles' companion computers
PLACEMENT = {"L5": "v1", "L6": "v1", "F1": "v1", "F2": "v1",
             "L7": "v2", "F3": "v2", "F4": "v2"}


def start_swarm(procs: Procs, scenario: Path, overrides: Sequence[str], session: Path,
                config: dict[str, Path], connect: dict[str, str],
                placement: dict[str, str] = PLACEMENT, speed: float = 1.0) -> None:
    """Start the recorder (on the hub), every agent on its host, then the clock (on the
    hub), all in realtime as Zenoh clients. ``config[name]`` is the Zenoh config file of
    a process (agents by id; ``clock``, ``recorder``); ``connect[host]`` the router's
    endpoint as seen from ``host``."""
    hub = procs.hosts.hub
    sets = [a for o in overrides for a in ("--set", o)]

    def common(name: str, host: str) -> list[str]:
        return [str(scenario), *sets, "--clock", "realtime", "--speed", repr(speed),
                "--config", str(config[name]), "--connect", connect[host]]

    procs.start("recorder", hub, [*CLI, "record", *common("recorder", hub),
                                  "--out", str(session)])
    for agent, host in placement.items():
        procs.start(agent, host, [*CLI, "agent", *common(agent, host), "--id", agent])
    procs.start("clock", hub, [*CLI, "clock", *common("clock", hub), "--expect", "recorder"])


def finish_swarm(procs: Procs, timeout_s: float) -> dict[str, int]:
    """Wait for the clock and the recorder, then for every agent; every code is 0."""
    codes = procs.wait_exit(["clock", "recorder"], timeout_s)
    codes |= procs.wait_exit([n for n in procs.procs if n in PLACEMENT], 15.0)
    return codes


def left_at_ns(log: str, who: str) -> list[int]:
    """When ``who`` was seen leaving (the runtime's liveliness warning), in ns."""
    return [int(m) for m in re.findall(rf"{re.escape(who)} left \(liveliness\) at (\d+) ns", log)]


def derive_config(base: Path, out: Path, values: dict[str, Any]) -> Path:
    """Write ``base`` (a Zenoh config file) with ``values`` (``path/in/config`` ->
    value) inserted, as Zenoh itself reads and writes it, to ``out``."""
    import zenoh

    config = zenoh.Config.from_file(base)
    for path, value in values.items():
        config.insert_json5(path, json.dumps(value))
    out.write_text(str(config))
    return out


# ------------------------------------------------------------- probe, forger


def _stats_ms(ages_ns: list[int]) -> dict[str, float]:
    if not ages_ns:
        return {}
    s = sorted(ages_ns)

    def q(p: float) -> float:
        return s[min(len(s) - 1, int(p * len(s)))] / 1e6

    return {"n": float(len(s)), "median": q(0.5), "p99": q(0.99), "max": s[-1] / 1e6}


def _probe(ns: argparse.Namespace) -> int:
    from agent.bus import ZenohBus, ZenohOptions
    from agent.errors import WireError
    from agent.wire import decode_keyed

    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    lock = threading.Lock()
    beacons: dict[str, list[tuple[int, int, int]]] = {}  # sender -> (seq, stamp, recv)
    leaders: dict[str, list[int]] = {}  # leader -> age on arrival, ns
    per_key: dict[str, int] = {}
    alive: list[tuple[str, bool, int]] = []
    rejected: dict[str, int] = {}
    ticks = {"n": -1}

    def on_message(k: str, payload: bytes) -> None:
        now = time.time_ns()
        with lock:
            per_key[k] = per_key.get(k, 0) + 1
        try:
            kind, sender, rec = decode_keyed(k, payload)
        except WireError:
            with lock:
                rejected[k] = rejected.get(k, 0) + 1
            return
        if kind == "beacon" and sender is not None:
            with lock:
                beacons.setdefault(sender, []).append(
                    (rec.seq, rec.stamp_ns, now))  # type: ignore[union-attr]
        elif kind == "leader" and sender is not None:
            with lock:
                leaders.setdefault(sender, []).append(now - rec.stamp_ns)
        elif kind == "telemetry" and sender == ns.watch:
            tick = rec.tick  # type: ignore[union-attr]
            if tick // 100 > ticks["n"] // 100:
                print(f"probe: {sender} tick {tick} at {now} ns", flush=True)
            ticks["n"] = tick
        elif kind == "clock" and getattr(rec, "phase", "") == "stop":
            stop.set()

    def on_alive(k: str, up: bool) -> None:
        with lock:
            alive.append((k.rsplit("/", 1)[-1], up, time.time_ns()))

    options = ZenohOptions(config_file=Path(ns.config), connect=tuple(ns.connect or ()))
    with ZenohBus(options) as bus:
        # what an agent hears, and no more: on a lossy link every subscription costs
        for kind in ("beacon/*", "leader/*", f"telemetry/{ns.watch}", "clock", "cmd/*"):
            bus.subscribe(f"corral/{ns.swarm}/{kind}", on_message)
        bus.watch_alive(f"corral/{ns.swarm}/alive/*", on_alive)
        print("probe: ready", flush=True)
        stop.wait(ns.seconds)
    with lock:
        out = {
            "beacons": {s: {"count": len(v), "seqs": [q for q, _, _ in v],
                            "age_ms": _stats_ms([r - st for _, st, r in v]),
                            "arrivals": [[st, r] for _, st, r in v]}
                        for s, v in beacons.items()},
            "leaders": {s: _stats_ms(v) for s, v in leaders.items()},
            "per_key": per_key, "alive": alive, "rejected": rejected,
        }
    Path(ns.out).write_text(json.dumps(out))
    print(f"probe: wrote {ns.out}", flush=True)
    return 0


def _forge(ns: argparse.Namespace) -> int:
    """Publish forged records under other ids' keys, ``count`` times each."""
    from agent.bus import BusError, ZenohBus, ZenohOptions
    from agent.wire import Beacon, ClockTick, encode, key

    options = ZenohOptions(config_file=Path(ns.config), connect=tuple(ns.connect or ()))
    with ZenohBus(options) as bus:
        tokens = [bus.declare_alive(key(ns.swarm, "alive", victim)) for victim in ns.victim]
        print("forge: ready", flush=True)
        sent = 0
        for i in range(ns.count):
            for victim in ns.victim:
                b = Beacon(victim, 10_000 + i, 0, time.time_ns(), (99.0, 99.0), (99.0, 99.0),
                           "event")
                try:
                    bus.publish(key(ns.swarm, "beacon", victim), encode(b))
                    bus.publish(f"corral/{ns.swarm}/cmd/{victim}", b'{"cmd": "land"}')
                    sent += 2
                except BusError as exc:
                    print(f"forge: refused locally: {exc}", flush=True)
            if ns.stop_clock:
                bus.publish(key(ns.swarm, "clock"),
                            encode(ClockTick(0, time.time_ns(), "stop")))
            time.sleep(ns.interval)  # a paced stream of forgeries, not synchronisation
        for t in tokens:
            t.close()
    print(f"forge: sent {sent}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tests.integration.netns")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("probe")
    p.add_argument("--config", required=True)
    p.add_argument("--connect", action="append")
    p.add_argument("--swarm", default="paper")
    p.add_argument("--watch", default="F1")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--out", required=True)
    p.set_defaults(func=_probe)
    p = sub.add_parser("forge")
    p.add_argument("--config", required=True)
    p.add_argument("--connect", action="append")
    p.add_argument("--swarm", default="paper")
    p.add_argument("--victim", action="append", required=True)
    p.add_argument("--count", type=int, default=50)
    p.add_argument("--interval", type=float, default=0.05)
    p.add_argument("--stop-clock", action="store_true")
    p.set_defaults(func=_forge)
    args = ap.parse_args(argv)
    code: int = args.func(args)
    return code


if __name__ == "__main__":
    raise SystemExit(main())

"""Beacon one-way latency between two processes: Corral's bus against raw zenoh-python.

An echo process answers every message on ``corral/<swarm>/beacon/F1`` with the same bytes
on ``.../F2`` (a swarm name per path); the measuring process times round trips and reports half of each (one way),
p50 and p99. *raw*: zenoh sessions and callbacks, nothing else. *corral*: ``ZenohBus`` on
both sides, with a real ``Beacon`` encoded by the sender and decoded and validated by the
receiver (the echo decodes too, as a neighbour would). Both open their sessions from the
same Zenoh configuration (explicit endpoints on loopback, scouting off, as ``corral swarm``
configures its processes); *corral, loopback default* is the bus on Corral's default
configuration instead (multicast scouting on ``lo``, gossip: what ``corral agent`` without
``--config`` uses), which also meets every other Zenoh peer on the machine.

The paths are measured **interleaved**: both processes hold a session pair per path, and
each round of the loop sends one ping on every path in turn (the order reversed every
other round), so a busy machine weighs on all of them alike and their ratio means
something even when the absolute figures do not (the machine is shared: each row notes the
1-minute load average). Peer to peer, and through a ``corral router`` (every session a
client of it).

``--baseline DIR`` (a checkout of earlier code, :mod:`bench._baseline`) runs the same
measurement again with that code's bus and records, right after this code's.

    python -m bench.bench_latency [--count N] [--repeats R] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any, Final

from bench._baseline import call_in, check
from bench._baseline import env as _env
from bench._procs import pct
from corral.swarm import free_port

ROOT: Final = Path(__file__).resolve().parent.parent
PATHS: Final = ("raw", "corral", "corral, loopback default")
WARMUP: Final = 200

ECHO = r'''
import json, sys
from pathlib import Path
import zenoh
from agent.bus import ZenohBus, ZenohOptions
from agent.wire import Dims, decode_keyed
dims = Dims(eta=2, position=2)
keep = []
for spec in json.loads(sys.argv[1]):
    path, conf, swarm = spec["path"], spec["conf"], spec["swarm"]
    if path == "raw":
        s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
        pub = s.declare_publisher(f"corral/{swarm}/beacon/F2", express=True,
                                  congestion_control=zenoh.CongestionControl.BLOCK)
        keep.append((s, pub, s.declare_subscriber(
            f"corral/{swarm}/beacon/F1", lambda smp, pub=pub: pub.put(smp.payload.to_bytes()))))
        continue
    if conf is None:  # Corral's loopback default, on the path's endpoint
        ep = (spec["endpoint"],)
        bus = ZenohBus(ZenohOptions(mode="peer", listen=ep) if spec["via"] == "peer"
                       else ZenohOptions(mode="client", connect=ep))
    else:
        cfg = Path(spec["file"]); cfg.write_text(json.dumps(conf))
        bus = ZenohBus(ZenohOptions(config_file=cfg))
    def on(k, p, bus=bus, swarm=swarm):
        decode_keyed(k, p, dims)
        bus.publish(f"corral/{swarm}/beacon/F2", p.replace(b'"F1"', b'"F2"'))
    bus.subscribe(f"corral/{swarm}/beacon/F1", on)
    keep.append(bus)
print("ready", flush=True)
sys.stdin.readline()
for k in keep:
    k.close() if isinstance(k, ZenohBus) else k[0].close()
'''


def _router(port: int, code: Path) -> subprocess.Popen[str]:
    """A ``corral router`` on ``port`` of 127.0.0.1, once it accepts connections."""
    import socket

    proc = subprocess.Popen([sys.executable, "-m", "corral", "router", "--listen",
                             f"tcp/127.0.0.1:{port}"], cwd=code, env=_env(code),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return proc
        except OSError:
            time.sleep(0.05)  # polling for the router's port to open, bounded
    proc.kill()
    raise SystemExit("corral router did not listen within 20 s")


def _confs(via: str, port: int) -> tuple[dict[str, Any], dict[str, Any]]:
    """The echo's and the measurer's Zenoh configuration for one path."""
    ep = f"tcp/127.0.0.1:{port}"
    off = {"multicast": {"enabled": False}}
    if via == "router":
        client = {"mode": "client", "connect": {"endpoints": [ep]}, "scouting": off}
        return client, client
    return ({"mode": "peer", "listen": {"endpoints": [ep]}, "scouting": off},
            {"mode": "peer", "connect": {"endpoints": [ep]}, "scouting": off})


def measure(via: str, count: int, tmp: str) -> dict[str, list[float]]:
    """One interleaved run (see the module docstring): one-way µs per path."""
    import zenoh

    import agent
    from agent.bus import ZenohBus, ZenohOptions
    from agent.wire import Beacon, Dims, decode_keyed, encode

    code = Path(agent.__file__).resolve().parent.parent  # this checkout or a baseline's
    ports = {p: free_port() for p in PATHS}
    router_port = free_port()
    router = _router(router_port, code) if via == "router" else None
    specs, mine = [], {}
    for p in PATHS:
        port = router_port if via == "router" else ports[p]
        echo_conf, my_conf = _confs(via, port)
        default = p == "corral, loopback default"
        specs.append({"path": p, "via": via, "swarm": f"bench{len(specs)}",
                      "endpoint": f"tcp/127.0.0.1:{port}",
                      "conf": None if default else echo_conf,
                      "file": f"{tmp}/echo-{via}-{len(specs)}.json5"})
        mine[p] = (None if default else my_conf, port, f"bench{len(mine)}")
    echo = subprocess.Popen([sys.executable, "-c", ECHO, json.dumps(specs)], cwd=code,
                            env=_env(code), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                            text=True)
    got = threading.Event()
    dims = Dims(eta=2, position=2)
    senders: dict[str, Any] = {}
    closers: list[Any] = []
    try:
        assert echo.stdout is not None and echo.stdout.readline().strip() == "ready"
        for p, (conf, port, swarm) in mine.items():
            if p == "raw":
                assert conf is not None
                s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
                closers.append(s.close)
                pub = s.declare_publisher(f"corral/{swarm}/beacon/F1", express=True,
                                          congestion_control=zenoh.CongestionControl.BLOCK)
                s.declare_subscriber(f"corral/{swarm}/beacon/F2", lambda _smp: got.set())
                payload = encode(Beacon("F1", 1, 0, 0, (0.1234567, -2.5), (0.1234567, -2.5),
                                        "event"))
                senders[p] = lambda pub=pub, payload=payload: pub.put(payload)
                continue
            if conf is None:
                bus = ZenohBus(ZenohOptions(mode="peer" if via == "peer" else "client",
                                            connect=(f"tcp/127.0.0.1:{port}",)))
            else:
                cfg = Path(tmp) / f"me-{via}-{len(closers)}.json5"
                cfg.write_text(json.dumps(conf))
                bus = ZenohBus(ZenohOptions(config_file=cfg))
            closers.append(bus.close)

            def on(k: str, p: bytes) -> None:
                decode_keyed(k, p, dims)
                got.set()

            bus.subscribe(f"corral/{swarm}/beacon/F2", on)

            def send(bus: Any = bus, key: str = f"corral/{swarm}/beacon/F1") -> None:
                b = Beacon("F1", 1, 0, time.time_ns(), (0.1234567, -2.5), (0.1234567, -2.5),
                           "event")
                bus.publish(key, encode(b))

            senders[p] = send
        samples: dict[str, list[float]] = {p: [] for p in PATHS}
        for i in range(count + WARMUP):  # the first rounds warm the links up
            for p in PATHS if i % 2 else PATHS[::-1]:
                got.clear()
                t0 = time.perf_counter_ns()
                senders[p]()
                if not got.wait(2.0):
                    raise SystemExit(f"echo did not answer on {p} ({via}) within 2 s")
                if i >= WARMUP:
                    samples[p].append((time.perf_counter_ns() - t0) / 2e3)  # one way, µs
        return samples
    finally:
        for close in closers:
            close()
        if echo.stdin:
            echo.stdin.write("\n")
            echo.stdin.flush()
        echo.wait(timeout=20)
        if router is not None:
            router.terminate()
            router.wait(timeout=10)


def run(count: int = 3000, repeats: int = 3, code: str = "this") -> list[dict[str, Any]]:
    """p50 and p99 of the one-way latency per path, peer to peer and through a ``corral
    router``: each the median over ``repeats`` interleaved runs, with the min and max of
    the p50s; the ratio is to raw over the same path, in the same runs."""
    import tempfile

    runs: dict[tuple[str, str], list[tuple[float, float]]] = {}
    loads: dict[str, list[float]] = {}
    with tempfile.TemporaryDirectory(prefix="corral-bench-latency-") as tmp:
        for _ in range(repeats):
            for via in ("peer", "router"):
                loads.setdefault(via, []).append(os.getloadavg()[0])
                for p, xs in measure(via, count, tmp).items():
                    xs.sort()
                    runs.setdefault((via, p), []).append((statistics.median(xs), pct(xs, 0.99)))
    rows = []
    for (via, p), rs in runs.items():
        p50s = [r[0] for r in rs]
        rows.append({"path": p, "via": via, "code": code, "samples": count, "repeats": len(rs),
                     "p50_us": statistics.median(p50s), "p50_min_us": min(p50s),
                     "p50_max_us": max(p50s), "p99_us": statistics.median(r[1] for r in rs),
                     "load1": statistics.median(loads[via])})
    for r in rows:
        raw = next(x for x in rows if x["via"] == r["via"] and x["path"] == "raw")
        r["ratio_p50"] = r["p50_us"] / raw["p50_us"]
    return rows


def run_with_baseline(count: int, repeats: int, baseline: Path | None) -> list[dict[str, Any]]:
    """:func:`run` with this code, then (``baseline``) the same with that checkout's."""
    rows = run(count, repeats)
    if baseline is not None:
        rows += call_in(baseline, Path(__file__), "run", count, repeats, "baseline")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_latency")
    ap.add_argument("--count", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline", type=Path, metavar="DIR", help="a checkout of earlier code "
                    "to measure after this one (git archive COMMIT | tar -x -C DIR)")
    args = ap.parse_args(argv)
    baseline = check(args.baseline) if args.baseline is not None else None
    for r in run_with_baseline(args.count, args.repeats, baseline):
        print({k: round(v, 2) if isinstance(v, float) else v for k, v in r.items()})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

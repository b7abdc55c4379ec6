"""Beacon one-way latency between two processes: Corral's bus against raw zenoh-python.

An echo process answers every message on ``ping`` with the same bytes on ``pong``; the
measuring process times round trips and reports half of each (one way), p50 and p99.
*raw*: zenoh sessions and callbacks, nothing else. *corral*: ``ZenohBus`` on both sides,
with a real ``Beacon`` encoded by the sender and decoded and validated by the receiver
(the echo decodes too, as a neighbour would). Both use the same payload, peer sessions on
loopback with explicit endpoints, in the same run.

    python -m bench.bench_latency [--count N]
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from bench._procs import pct
from corral.swarm import free_port

ROOT = Path(__file__).resolve().parent.parent

ECHO = r'''
import sys, threading, zenoh, json
mode, port, via = sys.argv[1], int(sys.argv[2]), sys.argv[3]
ep = [f"tcp/127.0.0.1:{port}"]
if mode == "raw":
    conf = zenoh.Config.from_json5(json.dumps({"mode": "client", "connect": {"endpoints": ep},
        "scouting": {"multicast": {"enabled": False}}} if via == "router" else {"mode": "peer",
        "listen": {"endpoints": ep}, "scouting": {"multicast": {"enabled": False}}}))
    s = zenoh.open(conf)
    pub = s.declare_publisher("bench/pong", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
    print("ready", flush=True); sys.stdin.readline(); s.close()
else:
    from agent.bus import ZenohBus, ZenohOptions
    from agent.wire import decode_keyed, Dims
    dims = Dims(eta=2, position=2)
    opts = (ZenohOptions(mode="client", connect=tuple(ep)) if via == "router"
            else ZenohOptions(mode="peer", listen=tuple(ep)))
    with ZenohBus(opts) as bus:
        def on(k, p):
            decode_keyed(k, p, dims)
            bus.publish("corral/bench/beacon/F2", p.replace(b'"F1"', b'"F2"'))
        bus.subscribe("corral/bench/beacon/F1", on)
        print("ready", flush=True); sys.stdin.readline()
'''


def _router(port: int) -> subprocess.Popen[str]:
    """A ``corral router`` on ``port`` of 127.0.0.1, once it accepts connections."""
    import socket

    proc = subprocess.Popen([sys.executable, "-m", "corral", "router", "--listen",
                             f"tcp/127.0.0.1:{port}"], cwd=ROOT, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, text=True)
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.2).close()
            return proc
        except OSError:
            time.sleep(0.05)  # polling for the router's port to open, bounded
    proc.kill()
    raise SystemExit("corral router did not listen within 20 s")


def _measure(mode: str, count: int, via: str = "peer") -> list[float]:
    port = free_port()
    router = _router(port) if via == "router" else None
    echo = subprocess.Popen([sys.executable, "-c", ECHO, mode, str(port), via], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert echo.stdout is not None and echo.stdout.readline().strip() == "ready"
        got = threading.Event()
        samples: list[float] = []
        if mode == "raw":
            import json

            import zenoh

            conf = zenoh.Config.from_json5(json.dumps({
                "mode": "client" if via == "router" else "peer",
                "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                "scouting": {"multicast": {"enabled": False}}}))
            s = zenoh.open(conf)
            try:
                pub = s.declare_publisher("bench/ping", express=True,
                                          congestion_control=zenoh.CongestionControl.BLOCK)
                s.declare_subscriber("bench/pong", lambda _smp: got.set())
                payload = _beacon_payload()
                _loop(lambda: pub.put(payload), got, samples, count)
            finally:
                s.close()
        else:
            from agent.bus import ZenohBus, ZenohOptions
            from agent.wire import Dims, decode_keyed

            dims = Dims(eta=2, position=2)
            mode_: Any = "client" if via == "router" else "peer"
            with ZenohBus(ZenohOptions(mode=mode_, connect=(f"tcp/127.0.0.1:{port}",))) as bus:
                def on(k: str, p: bytes) -> None:
                    decode_keyed(k, p, dims)
                    got.set()

                bus.subscribe("corral/bench/beacon/F2", on)
                from agent.wire import Beacon, encode

                def send() -> None:
                    b = Beacon("F1", 1, 0, time.time_ns(), (0.1234567, -2.5), (0.1234567, -2.5),
                               "event")
                    bus.publish("corral/bench/beacon/F1", encode(b))

                _loop(send, got, samples, count)
        return samples
    finally:
        if echo.stdin:
            echo.stdin.write("\n")
            echo.stdin.flush()
        echo.wait(timeout=10)
        if router is not None:
            router.terminate()
            router.wait(timeout=10)


def _beacon_payload() -> bytes:
    from agent.wire import Beacon, encode

    return encode(Beacon("F1", 1, 0, 0, (0.1234567, -2.5), (0.1234567, -2.5), "event"))


def _loop(send: Any, got: threading.Event, samples: list[float], count: int) -> None:
    for i in range(count + 200):  # the first 200 warm the links up
        got.clear()
        t0 = time.perf_counter_ns()
        send()
        if not got.wait(2.0):
            raise SystemExit("echo did not answer within 2 s")
        if i >= 200:
            samples.append((time.perf_counter_ns() - t0) / 2e3)  # one way, µs


def run(count: int = 3000, repeats: int = 3) -> list[dict[str, Any]]:
    """p50 and p99 of the one-way latency, raw and Corral, peer to peer and through a
    ``corral router``: each the median over ``repeats`` runs (the kinds interleaved),
    with the min and max of the p50s; the ratio is to raw over the same path."""
    runs: dict[tuple[str, str], list[tuple[float, float]]] = {}
    for _ in range(repeats):
        for via in ("peer", "router"):
            for mode in ("raw", "corral"):
                xs = sorted(_measure(mode, count, via))
                runs.setdefault((via, mode), []).append(
                    (statistics.median(xs), pct(xs, 0.99)))
    rows = []
    for (via, mode), rs in runs.items():
        p50s = [r[0] for r in rs]
        rows.append({"path": mode, "via": via, "samples": count, "repeats": len(rs),
                     "p50_us": statistics.median(p50s), "p50_min_us": min(p50s),
                     "p50_max_us": max(p50s), "p99_us": statistics.median(r[1] for r in rs)})
    for r in rows:
        raw = next(x for x in rows if x["via"] == r["via"] and x["path"] == "raw")
        r["ratio_p50"] = r["p50_us"] / raw["p50_us"]
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_latency")
    ap.add_argument("--count", type=int, default=3000)
    args = ap.parse_args(argv)
    for r in run(args.count):
        print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

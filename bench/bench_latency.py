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

ROOT = Path(__file__).resolve().parent.parent

ECHO = r'''
import sys, threading, zenoh, json
mode, port = sys.argv[1], int(sys.argv[2])
if mode == "raw":
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}}}))
    s = zenoh.open(conf)
    pub = s.declare_publisher("bench/pong", express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    sub = s.declare_subscriber("bench/ping", lambda smp: pub.put(smp.payload.to_bytes()))
    print("ready", flush=True); sys.stdin.readline(); s.close()
else:
    from agent.bus import ZenohBus, ZenohOptions
    from agent.wire import decode_keyed, Dims
    dims = Dims(eta=2, position=2)
    with ZenohBus(ZenohOptions(mode="peer", listen=(f"tcp/127.0.0.1:{port}",), config_file=None)) as bus:
        def on(k, p):
            decode_keyed(k, p, dims)
            bus.publish("corral/bench/beacon/F2", p.replace(b'"F1"', b'"F2"'))
        bus.subscribe("corral/bench/beacon/F1", on)
        print("ready", flush=True); sys.stdin.readline()
'''


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _measure(mode: str, count: int) -> list[float]:
    port = _free_port()
    echo = subprocess.Popen([sys.executable, "-c", ECHO, mode, str(port)], cwd=ROOT,
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        assert echo.stdout is not None and echo.stdout.readline().strip() == "ready"
        got = threading.Event()
        samples: list[float] = []
        if mode == "raw":
            import json

            import zenoh

            conf = zenoh.Config.from_json5(json.dumps({
                "mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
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
            with ZenohBus(ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",))) as bus:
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


def run(count: int = 3000) -> list[dict[str, Any]]:
    rows = []
    for mode in ("raw", "corral"):
        xs = sorted(_measure(mode, count))
        rows.append({"path": mode, "samples": len(xs), "p50_us": statistics.median(xs),
                     "p99_us": xs[int(0.99 * (len(xs) - 1))]})
    rows[1]["ratio_p50"] = rows[1]["p50_us"] / rows[0]["p50_us"]
    rows[0]["ratio_p50"] = 1.0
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

"""What one message and one wake-up cost on this machine: the floor under every figure.

Rows (CPU is process CPU, all threads, from ``getrusage``):

* ``wake-up``: one process sleeping 0.1 ms at a time: CPU per sleep and wake.
* ``zenoh put paced`` / ``zenoh put burst``: a raw zenoh-python publisher sending 200-byte
  messages to a subscriber in another process, one every ``PACE_S`` (each message alone,
  as an agent's beacons are) or back to back (Zenoh batches what queues up); CPU per
  message on the publishing side (less one wake-up when paced: its own sleep) and on the
  receiving side (a Python callback that only takes the bytes), for express and
  non-express publishers.

    python -m bench.bench_costs [--quick]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
PACE_S = 0.0005

_SUBSCRIBER = r'''
import json, resource, sys, threading, zenoh
port, n = int(sys.argv[1]), int(sys.argv[2])
conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
    "scouting": {"multicast": {"enabled": False}}}))
s = zenoh.open(conf)
got, done, first = [0], threading.Event(), [None]
def cpu():
    r = resource.getrusage(resource.RUSAGE_SELF); return r.ru_utime + r.ru_stime
def on(sample):
    sample.payload.to_bytes()
    if got[0] == 0:
        first[0] = cpu()
    got[0] += 1
    if got[0] == n:
        done.set()
sub = s.declare_subscriber("costs/x", on)
print("ready", flush=True)
ok = done.wait(60)
print(json.dumps({"got": got[0], "cpu_us": (cpu() - first[0]) / max(1, got[0] - 1) * 1e6 if ok else None}), flush=True)
s.close()
'''


def _cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def wake_up(n: int) -> dict[str, Any]:
    c0 = _cpu()
    for _ in range(n):
        time.sleep(0.0001)
    return {"what": "wake-up (sleep 0.1 ms)", "count": n, "cpu_us_each": (_cpu() - c0) / n * 1e6}


def zenoh_put(n: int, paced: bool, express: bool) -> dict[str, Any]:
    import zenoh

    from corral.swarm import free_port

    port = free_port()
    sub = subprocess.Popen([sys.executable, "-c", _SUBSCRIBER, str(port), str(n)], cwd=ROOT,
                           stdout=subprocess.PIPE, text=True)
    try:
        assert sub.stdout is not None and sub.stdout.readline().strip() == "ready"
        conf = zenoh.Config.from_json5(json.dumps({
            "mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
            "scouting": {"multicast": {"enabled": False}}}))
        s = zenoh.open(conf)
        try:
            pub = s.declare_publisher("costs/x", express=express,
                                      congestion_control=zenoh.CongestionControl.BLOCK)
            time.sleep(0.5)  # the subscription reaching the publisher (no matching API)
            payload = b"x" * 200
            c0 = _cpu()
            for _ in range(n):
                pub.put(payload)
                if paced:
                    time.sleep(PACE_S)
            pub_cpu = (_cpu() - c0) / n * 1e6
            line = sub.stdout.readline()
        finally:
            s.close()  # type: ignore[no-untyped-call]
        got = json.loads(line)
    finally:
        sub.kill()
        sub.wait(timeout=10)
    pace = f"paced {PACE_S * 1e3:g} ms" if paced else "burst"
    return {"what": f"zenoh put {pace}, {'express' if express else 'batched'}", "count": n,
            "received": got["got"], "cpu_us_each": pub_cpu, "receiver_cpu_us_each": got["cpu_us"],
            }


def run(quick: bool) -> list[dict[str, Any]]:
    n = 2000 if quick else 10000
    rows = [wake_up(n)]
    for paced in (True, False):
        for express in (True, False):
            row = zenoh_put(n, paced, express)
            if paced:  # the publisher's own sleeps between messages are not the put's
                row["cpu_us_each"] -= rows[0]["cpu_us_each"]
            rows.append(row)
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_costs")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    for r in run(args.quick):
        print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmark #7: vehicles one bridge host sustains at 50 Hz, and telemetry-to-setpoint latency.

Per row, ``corral vehicle-sim --count N`` runs as one OS process (N ArduCopter-like
vehicles, each on its own TCP port on 127.0.0.1, at real time), and the bridge host runs
the bridge's own :class:`~bridge.mavlink.MavlinkPlant`, opened by plant URI
(``mavlink+tcp://127.0.0.1:PORT?sysid=K``) through :func:`agent.plant.open_plant` exactly
as a follower does. ``host="processes"`` (the default) gives every vehicle its own worker
process, as a swarm deploys (one ``corral agent`` per vehicle); ``host="threads"`` flies all
N plants from one process, one loop thread each. Each plant connects, arms, takes off
(quad-swarm's F1 with ``dt_s = 0.02``, so the bridge asks for LOCAL_POSITION_NED at 50 Hz)
and is engaged; then every worker measures the same window of wall time.

A worker is a follower loop without Zenoh: each period it reads the newest telemetry with
``plant.state()``, computes a velocity setpoint (a proportional law towards a point on a
small circle) and sends it with ``plant.apply(u)``. ``loop="telemetry"`` runs a period per
fresh LOCAL_POSITION_NED (it waits on the link's condition variable): the bridge's own
latency. ``loop="runtime"`` runs as ``agent.realtime`` runs a vehicle follower: on a 50 Hz
wall clock, each period opening half a period before it is due and running on the first
LOCAL_POSITION_NED newer than the last one used (at most half a period after it is due;
``agent.realtime.VehiclePeriods``, which centres the window on where positions arrive). Sleeping until the period is due and reading
whatever is newest -- how the runtime ran before -- puts the phase between the vehicle's
clock and the follower's, up to a whole period, into the latency.

Latency is measured in the worker, from the outside (wrappers installed in the worker,
bridge code unchanged except that the TCP read uses ``recvmsg`` to get its timestamp):
``arrival`` is the kernel's receive timestamp (SO_TIMESTAMPNS, CLOCK_REALTIME) of the TCP
segment that completed the read holding the LOCAL_POSITION_NED the setpoint is based on;
``written`` is when ``sendall`` of that setpoint's SET_POSITION_TARGET_LOCAL_NED returned.
The latency splits into ``rx`` (arrival to ``recv`` returning on the link's I/O thread),
``handoff`` (to the loop reading it in ``state()``) and ``compute`` (read to written).
Rates are per vehicle over the window: LOCAL_POSITION_NED received, setpoints sent by the
loop. ``missed_periods`` counts, over all vehicles, the 50 Hz periods of the window without
a setpoint based on fresh telemetry; ``coalesced_pct`` is the share of LOCAL_POSITION_NED
that came in one read with a newer one (no setpoint can be based on those: the simulator
sent a burst, or the I/O thread read late), and ``telemetry_gap_max_ms`` the longest time
between reads carrying one. CPU is % of one core over the window (``/proc``): the
bridge host's processes together, and the simulator. A row is ``sustained`` when every
vehicle gets and sends >= 95 % of 50 Hz and the pooled p99 latency is <= 5 ms.

    python -m bench.bench_mavlink [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from bench._procs import cpu_s, pct

if TYPE_CHECKING:
    from bridge.mavlink import MavlinkPlant

ROOT = Path(__file__).resolve().parent.parent
QUAD = ROOT / "scenarios" / "quad-swarm.toml"
RATE_HZ = 50.0
PERIOD_NS = round(1e9 / RATE_HZ)
TARGET_P99_MS = 5.0
SUSTAINED_FRACTION = 0.95
WARMUP_S = 1.0  # engaged, not yet measured
START_TIMEOUT_S = 20.0  # the simulator printing its ports
READY_TIMEOUT_S = 90.0  # every worker connected, armed and airborne
EXIT_TIMEOUT_S = 10.0  # workers landing their vehicles and closing
_SO_TIMESTAMPNS = 35  # Linux SO_TIMESTAMPNS_OLD == SCM_TIMESTAMPNS (not in Python's socket)
_CMSG_SPACE = socket.CMSG_SPACE(16)  # struct timespec


# --------------------------------------------------------------------- the bridge host


@dataclass
class _Probe:
    """Stamps for one MavLink (ns, CLOCK_REALTIME): written by its I/O thread under the
    link's ``cond`` and by its plant's loop thread."""

    local_n: int = 0  # view.locals of the newest LOCAL_POSITION_NED
    local_rx: tuple[int, int] = (0, 0)  # its (kernel arrival, recv returned)
    arrivals: list[int] = field(default_factory=list)  # kernel arrival of each one
    loop_thread: int = 0
    basis: tuple[int, int, int, int] = (0, 0, 0, 0)  # (n, arrival, recv, read) of state()
    setpoints: int = 0  # sent by the loop thread
    written_ns: int = 0  # when the newest of them was written


_PROBES: dict[int, _Probe] = {}  # id(MavLink) -> its probe
_RX: dict[int, tuple[int, int]] = {}  # id(Tcp) -> stamps of its newest read


def _probe(link: object) -> _Probe:
    return _PROBES.setdefault(id(link), _Probe())


def _instrument() -> None:
    """Wrap the bridge's TCP read, decode, setpoint send and position read (this process)."""
    from bridge import _mavlink_link as ml
    from bridge import _mavlink_transports as mt
    from bridge import mavlink as mp

    setup = mt.Tcp._setup

    def _setup(self: mt.Tcp) -> None:
        setup(self)
        self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)

    def read(self: mt.Tcp) -> bytes:  # as Tcp.read, with recvmsg for the timestamp
        try:
            data, anc, _flags, _addr = self.sock.recvmsg(65536, _CMSG_SPACE)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise mt.LinkDown(str(exc)) from None
        if not data:
            raise mt.LinkDown("closed by the vehicle")
        user = time.time_ns()
        kernel = user
        for level, kind, raw in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(raw) >= 16:
                sec, nsec = struct.unpack("qq", raw[:16])
                kernel = sec * 1_000_000_000 + nsec
        _RX[id(self)] = (kernel, user)
        return bytes(data)

    decode = ml.MavLink._decode

    def _decode(self: ml.MavLink, msg: Any, now: float) -> None:
        before = self.view.locals
        decode(self, msg, now)
        if self.view.locals != before:
            p = _probe(self)
            p.local_n = self.view.locals
            p.local_rx = _RX.get(id(self._transport), (0, 0))
            p.arrivals.append(p.local_rx[0])

    send_target = ml.MavLink.set_position_target

    def set_position_target(self: ml.MavLink, type_mask: int, position: tuple[float, float, float],
                            velocity: tuple[float, float, float],
                            acceleration: tuple[float, float, float]) -> None:
        send_target(self, type_mask, position, velocity, acceleration)
        p = _probe(self)
        if threading.get_ident() == p.loop_thread:  # not the I/O thread's hold stream
            p.written_ns = time.time_ns()
            p.setpoints += 1

    position = mp.MavlinkPlant._position

    def _position(self: mp.MavlinkPlant) -> tuple[Any, Any]:
        link = self.link
        with link.cond:  # the order the original takes it in; reentrant
            out = position(self)
            p = _probe(link)
            if threading.get_ident() == p.loop_thread:
                p.basis = (p.local_n, *p.local_rx, time.time_ns())
        return out

    for cls, name, fn in ((mt.Tcp, "_setup", _setup), (mt.Tcp, "read", read),
                          (ml.MavLink, "_decode", _decode),
                          (ml.MavLink, "set_position_target", set_position_target),
                          (mp.MavlinkPlant, "_position", _position)):
        setattr(cls, name, fn)


def _fly(plant: MavlinkPlant, loop: str, t0_ns: int, end_ns: int) -> dict[str, Any]:
    """One plant's follower loop from now (engaged) to ``end_ns``; its figures for the
    window ``[t0_ns, end_ns)``. Runs on the calling thread; bounded by ``end_ns``."""
    import numpy as np

    from agent.realtime import VehiclePeriods, sleep_until

    link = plant.link
    probe = _probe(link)
    probe.loop_thread = threading.get_ident()
    plant.engage()
    x = plant.state()
    centre, radius, omega, gain = x[:2].copy(), 1.5, 0.5, 0.8
    start_ns = time.time_ns()
    lat: list[tuple[int, int, int, int, int]] = []  # (rx, handoff, compute, total) ns, fresh
    last_n = fresh = 0
    sent0: int | None = None
    k = 0
    periods = VehiclePeriods(PERIOD_NS)
    while (now := time.time_ns()) < end_ns:
        if loop == "telemetry":
            def newer(v: Any, after: int = last_n) -> bool:
                return bool(v.locals > after)

            if not link.wait(newer, min(0.1, (end_ns - now) / 1e9)):
                continue
        else:  # as agent.realtime.follower_realtime runs a vehicle follower's period
            k += 1
            due = start_ns + k * PERIOD_NS
            sleep_until(periods.opens(due))
            periods.wait(plant, due)
        if sent0 is None and time.time_ns() >= t0_ns:
            sent0 = probe.setpoints
        x = plant.state()
        n, arrival, recv, read = probe.basis
        t = (time.time_ns() - start_ns) / 1e9
        ang = omega * t
        target = centre + radius * np.array([np.cos(ang) - 1.0, np.sin(ang)])
        ff = radius * omega * np.array([-np.sin(ang), np.cos(ang)])
        u = np.clip(ff + gain * (target - x[:2]), -2.0, 2.0)
        before = probe.setpoints
        plant.apply(u)
        if probe.setpoints == before:
            continue  # not engaged any more (held): nothing sent
        written = probe.written_ns
        if arrival >= t0_ns and written < end_ns:
            lat.append((recv - arrival, read - recv, written - read, written - arrival,
                        int(n != last_n)))
            fresh += n != last_n
        last_n = n
    with link.cond:
        arrivals = [a for a in probe.arrivals if t0_ns <= a < end_ns]
    gaps = [b - a for a, b in itertools.pairwise(arrivals)]
    return {"sysid": link.view.sysid, "lifecycle": plant.lifecycle.value,
            "telemetry": len(arrivals), "coalesced": sum(g == 0 for g in gaps),
            "setpoints": probe.setpoints - sent0 if sent0 is not None else 0,
            "fresh": fresh, "gap_max_ns": max(gaps, default=0), "latency_ns": lat}


def _worker(cfg: dict[str, Any]) -> int:
    """One bridge host process: fly ``cfg["vehicles"]`` ([port, sysid] each). Prints a
    ``ready`` line once all are airborne, reads ``go T0_NS END_NS`` from stdin, prints the
    results as one JSON line, then lands them (leaving the plants) and exits."""
    import msgspec

    from agent.plant import PlantPort, open_plant
    from agent.scenario import load_scenario
    from bridge.mavlink import MavlinkPlant

    _instrument()

    def say(obj: dict[str, Any]) -> None:
        sys.stdout.write(json.dumps(obj) + "\n")
        sys.stdout.flush()

    try:
        sc = load_scenario(QUAD, [f"dt_s={1 / RATE_HZ}"])
        base = next(f for f in sc.followers if f.id == "F1")
        with contextlib.ExitStack() as stack:
            plants: list[MavlinkPlant] = []
            for port, sysid in cfg["vehicles"]:
                spec = msgspec.structs.replace(base, id=f"V{sysid}")
                p = open_plant(f"mavlink+tcp://127.0.0.1:{port}?sysid={sysid}", spec, sc.dt_s,
                               PlantPort(spec.id))
                assert isinstance(p, MavlinkPlant)
                plants.append(stack.enter_context(p))
            _each(plants, lambda p: p.prepare())
            say({"ready": len(plants)})
            ready, _, _ = select.select([sys.stdin], [], [], READY_TIMEOUT_S + 60.0)
            words = sys.stdin.readline().split() if ready else []
            if len(words) != 3 or words[0] != "go":
                say({"error": f"expected 'go T0 END' on stdin, found {words}"})
                return 1
            t0_ns, end_ns = int(words[1]), int(words[2])
            results = _each(plants, lambda p: _fly(p, cfg["loop"], t0_ns, end_ns))
            say({"vehicles": results})
        return 0
    except Exception as exc:
        say({"error": f"{type(exc).__name__}: {exc}"})
        return 1


def _each(plants: Sequence[MavlinkPlant], fn: Callable[[MavlinkPlant], Any]) -> list[Any]:
    """``fn`` on every plant at once: the first on this thread, the others on their own.
    Re-raises the first failure."""
    out: list[Any] = [None] * len(plants)
    errors: list[BaseException] = []

    def one(i: int) -> None:
        try:
            out[i] = fn(plants[i])
        except BaseException as exc:
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(i,), name=f"fly-{i}", daemon=True)
               for i in range(1, len(plants))]
    for t in threads:
        t.start()
    one(0)
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return out


# --------------------------------------------------------------------- the measuring side


class _Child:
    """A child process in its own process group, its stdout read line by line with a
    deadline, its stderr kept in a temporary file (for error messages)."""

    def __init__(self, argv: list[str]) -> None:
        self.err: IO[bytes] = tempfile.TemporaryFile()  # noqa: SIM115 (closed by stop())
        self.proc = subprocess.Popen(argv, cwd=ROOT, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, stderr=self.err,
                                     start_new_session=True)
        self._buf = b""

    def line(self, deadline: float, what: str) -> str:
        assert self.proc.stdout is not None
        fd = self.proc.stdout.fileno()
        while b"\n" not in self._buf:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise RuntimeError(f"{what}: nothing within the time limit{self._stderr()}")
            chunk = os.read(fd, 65536)
            if not chunk:
                raise RuntimeError(f"{what}: exited ({self.proc.wait(5)}){self._stderr()}")
            self._buf += chunk
        text, _, self._buf = self._buf.partition(b"\n")
        return text.decode()

    def send(self, text: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(text.encode())
        self.proc.stdin.flush()

    def _stderr(self) -> str:
        self.err.seek(0)
        tail = self.err.read()[-600:].decode(errors="replace").strip()
        return f"; stderr: {tail}" if tail else ""

    def stop(self, deadline: float) -> None:
        """Close its stdin (a worker waiting for ``go`` then exits), wait for it to exit
        until ``deadline`` (monotonic), then SIGTERM and SIGKILL its process group."""
        with contextlib.suppress(OSError):
            if self.proc.stdin is not None:
                self.proc.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(max(0.0, deadline - time.monotonic()))
        for sig in (signal.SIGTERM, signal.SIGKILL):
            if self.proc.poll() is not None:
                break
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.proc.pid, sig)
            with contextlib.suppress(subprocess.TimeoutExpired):
                self.proc.wait(5.0)
        with contextlib.suppress(ProcessLookupError):  # anything it left in its group
            os.killpg(self.proc.pid, signal.SIGKILL)
        for stream in (self.proc.stdout, self.err):
            if stream is not None:
                with contextlib.suppress(OSError):
                    stream.close()


@contextlib.contextmanager
def _children() -> Iterator[list[_Child]]:
    """Children started into the list are stopped on leaving: all but the first (the
    workers, given EXIT_TIMEOUT_S together to land and close), then the first (the
    simulator, at once)."""
    kids: list[_Child] = []
    try:
        yield kids
    finally:
        for kid in kids[1:]:
            with contextlib.suppress(OSError):
                if kid.proc.stdin is not None:
                    kid.proc.stdin.close()
        deadline = time.monotonic() + EXIT_TIMEOUT_S
        for kid in reversed(kids[1:]):
            kid.stop(deadline)
        if kids:
            kids[0].stop(0.0)


def _corral() -> list[str]:
    script = Path(sys.executable).with_name("corral")
    return [str(script)] if script.exists() else [sys.executable, "-m", "corral"]


def measure(vehicles: int, window_s: float, host: str = "processes",
            loop: str = "telemetry") -> dict[str, Any]:
    """One row: ``vehicles`` simulated vehicles through the bridge for ``window_s`` wall
    seconds. Blocks for about ``window_s`` + 15 s; every child is gone on return."""
    from agent.realtime import sleep_until

    load1 = os.getloadavg()[0]
    started = time.monotonic()
    with _children() as kids:
        sim = _Child([*_corral(), "vehicle-sim", "--listen", "tcp:127.0.0.1:0",
                      "--count", str(vehicles), "--ekf-delay", "0.5"])
        kids.append(sim)
        deadline = time.monotonic() + START_TIMEOUT_S
        ports = []
        for _ in range(vehicles):  # "vehicle-sim: sysid K (arducopter) listening on tcp:H:P"
            text = sim.line(deadline, "corral vehicle-sim")
            ports.append((int(text.rsplit(":", 1)[1]), int(text.split("sysid ")[1].split()[0])))
        groups = [[v] for v in ports] if host == "processes" else [ports]
        workers = []
        for group in groups:
            cfg = json.dumps({"vehicles": group, "loop": loop})
            workers.append(_Child([sys.executable, "-m", "bench.bench_mavlink", "--worker", cfg]))
            kids.append(workers[-1])
        deadline = time.monotonic() + READY_TIMEOUT_S
        for w in workers:
            reply = json.loads(w.line(deadline, "bridge worker"))
            if "error" in reply:
                raise RuntimeError(f"bridge worker: {reply['error']}")
        setup_s = time.monotonic() - started
        t0_ns = time.time_ns() + round(WARMUP_S * 1e9)
        end_ns = t0_ns + round(window_s * 1e9)
        for w in workers:
            w.send(f"go {t0_ns} {end_ns}\n")
        pids = [sim.proc.pid] + [w.proc.pid for w in workers]
        sleep_until(t0_ns)
        cpu0 = [cpu_s(pid) for pid in pids]
        sleep_until(end_ns)
        cpu1 = [cpu_s(pid) for pid in pids]
        deadline = time.monotonic() + EXIT_TIMEOUT_S
        results: list[dict[str, Any]] = []
        for w in workers:
            reply = json.loads(w.line(deadline, "bridge worker"))
            if "error" in reply:
                raise RuntimeError(f"bridge worker: {reply['error']}")
            results += reply["vehicles"]
    cpu = [(b - a) / window_s * 100.0 for a, b in zip(cpu0, cpu1, strict=True)]
    return _row(vehicles, host, loop, window_s, results, cpu[0], sum(cpu[1:]), setup_s, load1)


def _row(vehicles: int, host: str, loop: str, window_s: float, results: list[dict[str, Any]],
         sim_cpu: float, bridge_cpu: float, setup_s: float, load1: float) -> dict[str, Any]:
    periods = round(window_s * RATE_HZ)
    tele = [r["telemetry"] / window_s for r in results]
    sent = [r["setpoints"] / window_s for r in results]
    lat = [s for r in results for s in r["latency_ns"]]

    def ms(i: int, q: float) -> float:
        return pct(sorted(s[i] for s in lat), q) / 1e6

    p99 = ms(3, 0.99)
    on_fresh = sorted(s[3] for s in lat if s[4])
    sustained = (min(tele) >= SUSTAINED_FRACTION * RATE_HZ
                 and min(sent) >= SUSTAINED_FRACTION * RATE_HZ and p99 <= TARGET_P99_MS)
    missed = sum(max(0, periods - r["fresh"]) for r in results)
    states = sorted({r["lifecycle"] for r in results})
    return {
        "vehicles": vehicles, "host": host, "loop": loop, "window_s": window_s,
        "telemetry_hz": sum(tele) / len(tele), "telemetry_hz_min": min(tele),
        "setpoint_hz": sum(sent) / len(sent), "setpoint_hz_min": min(sent),
        "missed_periods": missed, "miss_rate": missed / (periods * vehicles),
        "latency_p50_ms": ms(3, 0.5), "latency_p99_ms": p99, "latency_max_ms": ms(3, 1.0),
        "fresh_p99_ms": pct(on_fresh, 0.99) / 1e6 if on_fresh else None,
        "stale_pct": 100.0 * (1 - len(on_fresh) / max(1, len(lat))),
        "rx_p99_ms": ms(0, 0.99), "handoff_p99_ms": ms(1, 0.99), "compute_p99_ms": ms(2, 0.99),
        "telemetry_gap_max_ms": max(r["gap_max_ns"] for r in results) / 1e6,
        "coalesced_pct": 100.0 * sum(r["coalesced"] for r in results)
        / max(1, sum(r["telemetry"] for r in results)),
        "bridge_cpu_pct": bridge_cpu, "sim_cpu_pct": sim_cpu, "samples": len(lat),
        "setup_s": setup_s, "load1": load1, "sustained": sustained,
        "lifecycle": "/".join(states),
    }


def run(quick: bool) -> list[dict[str, Any]]:
    """Rows for 1, 4, 8 and 16 vehicles, one process each, telemetry-driven loops; in full
    mode also 16 on the runtime's wall-clock loop and 16 as threads of one process.
    Quick: 4 vehicles, 4 s (about 15 s); full: 8 s windows, 5 s for the last two (about
    2 minutes)."""
    if quick:
        return [measure(4, 4.0)]
    rows = [measure(n, 8.0) for n in (1, 4, 8, 16)]
    rows.append(measure(16, 5.0, loop="runtime"))
    rows.append(measure(16, 5.0, host="threads"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_mavlink")
    ap.add_argument("--quick", action="store_true", help="4 vehicles for 4 s")
    ap.add_argument("--vehicles", type=int, help="one row with this many vehicles")
    ap.add_argument("--window", type=float, default=10.0, help="measured seconds (--vehicles)")
    ap.add_argument("--host", choices=("processes", "threads"), default="processes")
    ap.add_argument("--loop", choices=("telemetry", "runtime"), default="telemetry")
    ap.add_argument("--worker", metavar="JSON", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        return _worker(json.loads(args.worker))
    rows = ([measure(args.vehicles, args.window, args.host, args.loop)] if args.vehicles
            else run(args.quick))
    for r in rows:
        print(r)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

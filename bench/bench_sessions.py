"""Recording and replay: recorder messages per second without loss; replay and
``--verify`` speed over real time (targets: recorder >= 200k msg/s, replay of a lockstep
session >= 200x).

*recorder*: a real ``corral record`` process (a Zenoh client on loopback) records what a
publisher process says under ``corral/paper/**``. The publisher is the Zenoh router the
recorder connects to (one hop, as the swarm's hub is) and impersonates the clock and the
agents: per step it waits for the recorder's hello, says the clock's ``trigger``, offers
valid wire records (telemetry, leader states and beacons in a paper swarm's mix,
pre-encoded by :func:`agent.wire.encode`, put through zenoh-python publishers declared
beforehand) at a paced rate or as fast as it can, then every
follower's last telemetry and the clock's ``stop``, and watches the file until its footer
is written. The file is read back: ``lost`` = sent - recorded, and ``intact`` says every
topic holds exactly the bytes sent on it, in order. Publishers block rather than drop
(reliable, ``CongestionControl.BLOCK``) and what the recorder has not taken yet waits in
Zenoh's buffers (bounded), so a recorder that cannot keep up shows as back-pressure
(``send_msg_s`` below the offered rate) or as ``lag_s`` (the file was finished that long
after the last message was sent), not as loss. ``msg_s`` = recorded / (footer written - first message sent);
``cpu_us_msg`` = the recorder process's CPU (all threads) per message recorded.
*recorder loop, no bus* times :func:`corral.recorder.run_recorder` in this process with
no bus at all, the whole run handed to its subscription's callback at its hello: its own
ceiling.

*replay*: ``corral replay --as-fast-as-possible`` over Zenoh (a client of a router in this
process that counts every message) and :func:`corral.replay.replay` on the in-memory bus
(a subscriber counting), for a ``corral sim`` session of the paper scenario (and, in full
mode, a lockstep swarm's). ``x_realtime`` = session span (first to last timed record) /
the replay's own wall time (reading the file and publishing; without process start-up or
opening the Zenoh session, which ``wall_incl_startup_s`` includes).

*verify*: :func:`corral.verify.verify`, what ``corral replay --verify`` runs (reading the
session, then re-running every follower), in this process; ``x_realtime`` = session span
/ its wall time.
For the rows run in this process (replay on the in-memory bus, verify, read_session)
``cpu_us_msg`` is the CPU time of the thread (where the in-memory subscriber runs too)
per message: less disturbed than wall time by a busy machine.

*read_session*: :func:`corral.session.read_session`, what the summary, the report and
verify read a session with (the scan, and every message decoded and validated).

With ``--baseline DIR`` (a checkout of earlier code, :mod:`bench._baseline`) its
``corral record`` runs right after this code's at each offered rate, fed by the same
publisher, and its replay (over Zenoh and on the in-memory bus) beside this code's, of
the same session files: rows say ``code`` this or baseline. Each row notes the 1-minute
load average (``load1``) when it was measured: the machine is shared.

    python -m bench.bench_sessions [--quick] [--baseline DIR]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import queue
import random
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import IO, Any, Final

from bench._baseline import call_in, check
from bench._baseline import env as _env
from bench._procs import cpu_s
from corral.swarm import free_port

ROOT: Final = Path(__file__).resolve().parent.parent
PAPER: Final = ROOT / "scenarios" / "paper.toml"
SWARM: Final = "paper"
_MAGIC: Final = b"\x89MCAP0\r\n"
_POOL_TICKS: Final = 512  # ticks of distinct pre-encoded payloads, cycled
HELLO_TIMEOUT_S: Final = 30.0
DONE_TIMEOUT_S: Final = 60.0  # from the stop message to the footer
#: every row has these columns (None where one does not apply), in this order
COLUMNS: Final = ("what", "code", "offered_msg_s", "messages", "lost", "intact", "msg_s", "send_msg_s",
                  "lag_s", "cpu_us_msg", "x_realtime", "wall_s", "wall_min_s", "wall_max_s",
                  "wall_incl_startup_s", "load1")

Traffic = list[tuple[str, bytes]]


def _row(**values: Any) -> dict[str, Any]:
    unknown = set(values) - set(COLUMNS)
    if unknown:
        raise KeyError(f"bench row: unknown columns {sorted(unknown)}")
    return {c: values.get(c) for c in COLUMNS}


# ------------------------------------------------------------------ the publisher


def _pool(last_tick: int) -> tuple[Traffic, Traffic]:
    """Pre-encoded ``(key, payload)`` of a paper swarm's traffic, per tick 4 telemetry,
    3 leader states and one beacon (about the mix of a ``corral sim`` session); and every
    follower's telemetry of ``last_tick``, which the recorder waits for after the stop."""
    from agent.wire import Beacon, LeaderState, Telemetry, encode, key

    rng = random.Random(8)
    followers, leaders = ("F1", "F2", "F3", "F4"), ("L5", "L6", "L7")

    def vec() -> tuple[float, float]:
        return rng.uniform(-8, 8), rng.uniform(-8, 8)

    def telemetry(fid: str, tick: int) -> tuple[str, bytes]:
        rec = Telemetry(fid, tick, tick * 10_000_000, vec(), (rng.uniform(-20, 20),), vec(),
                        "G1", {"L5": 1.0, "F4": rng.uniform(0, 2)})
        return key(SWARM, "telemetry", fid), encode(rec)

    pool = []
    for tick in range(_POOL_TICKS):
        stamp = tick * 10_000_000
        pool += [telemetry(fid, tick) for fid in followers]
        pool += [(key(SWARM, "leader", lid), encode(LeaderState(lid, tick, tick, stamp, vec(),
                                                                 vec())))
                 for lid in leaders]
        fid = followers[tick % len(followers)]
        pool.append((key(SWARM, "beacon", fid),
                     encode(Beacon(fid, tick, tick, stamp, vec(), vec(), "event"))))
    return pool, [telemetry(fid, last_tick) for fid in followers]


def _clock(phase: str, tick: int) -> tuple[str, bytes]:
    from agent.wire import ClockTick, encode, key

    return key(SWARM, "clock"), encode(ClockTick(tick, tick * 10_000_000, phase))


def _footer_written(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            size = f.seek(0, os.SEEK_END)
            if size < 2 * len(_MAGIC):
                return False
            f.seek(size - len(_MAGIC))
            return f.read(len(_MAGIC)) == _MAGIC
    except OSError:
        return False


def _publish_step(publish: Any, hello: threading.Event, step: dict[str, Any], pool: Traffic,
                  last: Traffic, last_tick: int) -> dict[str, Any]:
    """One recorder's run: its hello (answered with a line; the run starts at the next
    line of stdin), trigger, the paced traffic, the last telemetry, stop, the footer."""
    if not hello.wait(HELLO_TIMEOUT_S):
        return {"error": f"no hello from the recorder in {HELLO_TIMEOUT_S:g} s"}
    print(json.dumps({"hello": True}), flush=True)
    if not sys.stdin.readline():
        return {"error": "stdin closed before the run"}
    publish(*_clock("trigger", 0))
    rate: float | None = step["rate"]
    count, max_s = int(step["count"]), float(step["max_s"])
    n_pool = len(pool)
    i = 0
    t0 = time.monotonic()
    while i < count:
        elapsed = time.monotonic() - t0
        if elapsed > max_s:
            break
        # at most 1000 between two looks at the clock: a blocked publish may hold us up
        upto = min(i + 1000, count)
        if rate is not None:
            upto = min(upto, int(elapsed * rate) + 1)  # behind (back-pressure): catch up
            if upto <= i:  # ahead of the offered rate
                time.sleep(min((i + 1) / rate - elapsed, 0.001))
                continue
        while i < upto:
            publish(*pool[i % n_pool])
            i += 1
    for k, payload in last:
        publish(k, payload)
    t_last = time.monotonic()
    publish(*_clock("stop", last_tick))
    out = Path(step["out"])
    while not _footer_written(out):
        if time.monotonic() > t_last + DONE_TIMEOUT_S:
            return {"error": f"no footer in {out} {DONE_TIMEOUT_S:g} s after the stop"}
        time.sleep(0.002)
    return {"sent": i + len(last), "pooled": i, "t_first": t0, "t_last": t_last,
            "t_done": time.monotonic()}


def _publisher(hub_cfg: str, last_tick: int) -> None:
    """The publisher process: a Zenoh router that runs one step per line of stdin (a
    JSON object: ``rate`` msg/s or null, ``count``, ``max_s``, ``out``; then, once it
    answered ``hello``, any line to start) and answers each with a JSON line of
    monotonic times (CLOCK_MONOTONIC: comparable across processes); exits at the end of
    stdin. It publishes through zenoh-python's own publishers (reliable, blocking, as
    the bus's), one declared per key beforehand: about 3 µs a message, so that it can
    offer more than a recorder takes."""
    import zenoh

    from agent.wire import key

    pool, last = _pool(last_tick)
    hello = threading.Event()

    def on_ack(sample: Any) -> None:
        if b'"hello"' in sample.payload.to_bytes():
            hello.set()

    session = zenoh.open(zenoh.Config.from_file(hub_cfg))
    try:
        keys = {k for k, _ in (*pool, *last, _clock("stop", 0))}
        pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE)
                for k in keys}

        def publish(k: str, payload: bytes) -> None:
            pubs[k].put(payload)

        session.declare_subscriber(key(SWARM, "ack", "recorder"), on_ack)
        print(json.dumps({"ready": True}), flush=True)
        while line := sys.stdin.readline():
            hello.clear()
            answer = _publish_step(publish, hello, json.loads(line), pool, last, last_tick)
            print(json.dumps(answer), flush=True)
    finally:
        session.close()  # type: ignore[no-untyped-call]


# ------------------------------------------------------------------ processes


class _Lines:
    """The JSON lines a child prints, read by a thread so that waiting can time out."""

    def __init__(self, stream: IO[str]) -> None:
        self._q: queue.SimpleQueue[str | None] = queue.SimpleQueue()

        def pump() -> None:
            for line in stream:
                self._q.put(line)
            self._q.put(None)

        threading.Thread(target=pump, daemon=True).start()

    def next(self, timeout_s: float, what: str) -> dict[str, Any]:
        try:
            line = self._q.get(timeout=timeout_s)
        except queue.Empty:
            raise RuntimeError(f"{what}: no answer in {timeout_s:g} s") from None
        if line is None:
            raise RuntimeError(f"{what}: the process ended")
        obj: dict[str, Any] = json.loads(line)
        if "error" in obj:
            raise RuntimeError(f"{what}: {obj['error']}")
        return obj


@contextlib.contextmanager
def _child(argv: Sequence[str], log: Path | None = None, stdin: bool = False,
           code: Path = ROOT) -> Iterator[subprocess.Popen[str]]:
    """A child process in ROOT, its output in ``log`` (else piped). On the way out its
    stdin is closed and it gets 5 s to end; one still running then is killed."""
    out: Any = subprocess.PIPE if log is None else open(log, "w")  # noqa: SIM115
    try:
        proc = subprocess.Popen(list(argv), cwd=code, text=True, stdout=out,
                                stderr=subprocess.STDOUT if log else None,
                                stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                env=_env(code))
        try:
            yield proc
        finally:
            if proc.stdin is not None:
                with contextlib.suppress(OSError):
                    proc.stdin.close()
            try:
                proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
    finally:
        if log is not None:
            out.close()


def _corral(*args: str) -> list[str]:
    return [sys.executable, "-m", "corral", *args]


# ------------------------------------------------------------------ recorder


def _read_back(path: Path, pool: Traffic, last: Traffic, pooled: int) -> tuple[int, bool]:
    """Messages of the traffic recorded, and whether the file is complete and each topic
    holds exactly the bytes sent on it, in order."""
    from corral.scan import RawMessage, RawScan

    sent: dict[str, list[bytes]] = {}
    for i in range(pooled):
        k, payload = pool[i % len(pool)]
        sent.setdefault(k, []).append(payload)
    for k, payload in last:
        sent.setdefault(k, []).append(payload)
    got: dict[str, list[bytes]] = {k: [] for k in sent}
    scan = RawScan(path)
    for item in scan:
        if isinstance(item, RawMessage) and item.channel.topic in got:
            got[item.channel.topic].append(item.data)
    return sum(map(len, got.values())), scan.status.complete and got == sent


def bench_recorder(quick: bool, tmp: Path, baseline: Path | None = None) -> list[dict[str, Any]]:
    """One ``corral record`` per offered rate (see the module docstring) -- with
    ``baseline``, that checkout's right after this one's at each rate, fed by the same
    publisher -- then per code a row with the highest rate it kept up with: nothing
    lost, the bytes intact, the publisher not held back (>= 95 % of the rate) and the
    file finished < 0.5 s after the last message; and the best ``msg_s`` of a lossless
    step."""
    from agent.scenario import load_scenario
    from corral.swarm import hub_configs

    last_tick = load_scenario(PAPER).ticks - 1
    pool, last = _pool(last_tick)
    hub_cfg, client_cfg = hub_configs(tmp, free_port())
    steps: list[int | None] = [10_000, 30_000, 100_000, None]
    if not quick:
        steps[3:3] = [200_000, 300_000]
    count, max_s = (100_000, 1.0) if quick else (300_000, 3.0)
    codes = [("this", ROOT)] + ([("baseline", baseline)] if baseline is not None else [])
    rows = []
    pub_argv = [sys.executable, "-c", "import sys; from bench.bench_sessions import "
                "_publisher; _publisher(sys.argv[1], int(sys.argv[2]))", str(hub_cfg),
                str(last_tick)]
    with _child(pub_argv, stdin=True) as pub:
        assert pub.stdin is not None and pub.stdout is not None
        lines = _Lines(pub.stdout)
        lines.next(30.0, "publisher start")
        for rate in steps:
            for label, code in codes:
                name = f"rec-{label}-{rate or 'afap'}"
                out, log = tmp / f"{name}.mcap", tmp / f"{name}.log"
                t_start = time.monotonic()
                with _child(_corral("record", str(PAPER), "--out", str(out), "--config",
                                    str(client_cfg)), log=log, code=code) as rec:
                    pub.stdin.write(json.dumps({"rate": rate, "count": count, "max_s": max_s,
                                                "out": str(out)}) + "\n")
                    pub.stdin.flush()
                    lines.next(HELLO_TIMEOUT_S + 10, name)
                    cpu0 = cpu_s(rec.pid)  # up and idle (saying hello): start-up left out
                    load1 = os.getloadavg()[0]
                    pub.stdin.write("go\n")
                    pub.stdin.flush()
                    res = lines.next(max_s + DONE_TIMEOUT_S + 10, name)
                    cpu = cpu_s(rec.pid) - cpu0
                    status = rec.wait(timeout=30)
                text = log.read_text()
                m = re.search(r"recorder: (\d+) messages written, (\d+) rejected", text)
                if status != 0 or m is None or int(m.group(2)):
                    raise RuntimeError(f"corral record exited with {status}: {text[-500:]}")
                recorded, intact = _read_back(out, pool, last, int(res["pooled"]))
                out.unlink()
                sent, span = int(res["sent"]), res["t_done"] - res["t_first"]
                rows.append(_row(
                    what="recorder" if rate else "recorder afap", code=label,
                    offered_msg_s=rate, messages=sent, lost=sent - recorded, intact=intact,
                    msg_s=recorded / span, send_msg_s=sent / (res["t_last"] - res["t_first"]),
                    lag_s=res["t_done"] - res["t_last"], cpu_us_msg=1e6 * cpu / max(recorded, 1),
                    wall_s=span, wall_incl_startup_s=res["t_done"] - t_start, load1=load1))
    for label, _code in codes:
        mine = [r for r in rows if r["code"] == label]
        kept = [r["offered_msg_s"] for r in mine if r["offered_msg_s"] and r["lost"] == 0
                and r["intact"] and r["send_msg_s"] >= 0.95 * r["offered_msg_s"]
                and r["lag_s"] < 0.5]
        lossless = [r["msg_s"] for r in mine if r["lost"] == 0 and r["intact"]]
        rows.append(_row(what="recorder max lossless", code=label,
                         offered_msg_s=max(kept, default=None),
                         msg_s=max(lossless, default=None)))
    return rows


class _DirectBus:
    """The recorder's bus with no bus in it, for :func:`bench_recorder_loop`: its hello
    hands the whole run to its subscription's callback at once, in its own thread (as a
    bus thread would, one message after another)."""

    def __init__(self, script: Traffic) -> None:
        self.script = script
        self.callbacks: dict[str, Any] = {}
        self.started: list[float] = []

    def subscribe(self, key_expr: str, on_message: Any) -> Any:
        self.callbacks[key_expr] = on_message
        return _Closed()

    def watch_alive(self, key_expr: str, on_change: Any) -> Any:
        return _Closed()

    def declare_alive(self, key: str) -> Any:
        return _Closed()

    def publish(self, key: str, payload: bytes) -> None:
        if self.started or b'"hello"' not in payload:
            return
        (deliver,) = (cb for k, cb in self.callbacks.items() if k.endswith("/**"))
        self.started[:] = [time.perf_counter(), time.thread_time()]
        for k, p in self.script:
            deliver(k, p)


class _Closed:
    def close(self) -> None:
        pass


def bench_recorder_loop(quick: bool, tmp: Path) -> dict[str, Any]:
    """:func:`corral.recorder.run_recorder` in this process with no bus: the whole run
    handed to its subscription's callback at its first hello, in its own thread (see
    :class:`_DirectBus`). What it does per second and per message of CPU from the first
    message to the finished file (validate every payload, write, finish the file)."""
    from agent.scenario import load_scenario
    from corral.recorder import run_recorder
    from corral.session import SessionMeta

    sc = load_scenario(PAPER)
    meta = SessionMeta(swarm=sc.swarm, clock="lockstep", scenario=dict(sc.resolved),
                       followers=sc.follower_ids, leaders=sc.leader_ids, position=sc.position,
                       dt_s=sc.dt_s)
    pool, last = _pool(sc.ticks - 1)
    count = 30_000 if quick else 100_000
    script = [_clock("trigger", 0), *(pool[i % len(pool)] for i in range(count)), *last,
              _clock("stop", sc.ticks - 1)]
    walls, cpus = [], []
    for _ in range(1 if quick else 3):
        bus = _DirectBus(script)
        out = tmp / "loop.mcap"
        stats = run_recorder(bus, out, meta, sc.ticks - 1)  # type: ignore[arg-type]
        end, end_cpu = time.perf_counter(), time.thread_time()
        if len(bus.started) != 2 or stats.written != len(script) or stats.rejected:
            raise RuntimeError(f"recorder loop: {stats} of {len(script)} messages")
        walls.append(end - bus.started[0])
        cpus.append(end_cpu - bus.started[1])
        out.unlink()
    med = statistics.median(walls)
    return _row(what="recorder loop, no bus", code="this", messages=len(script), lost=0,
                msg_s=len(script) / med, cpu_us_msg=1e6 * statistics.median(cpus) / len(script),
                wall_s=med, wall_min_s=min(walls), wall_max_s=max(walls),
                load1=os.getloadavg()[0])


def _loop_row(quick: bool) -> dict[str, Any]:
    """:func:`bench_recorder_loop` in a directory of its own (for :func:`call_in`)."""
    with tempfile.TemporaryDirectory(prefix="corral-bench-loop-") as d:
        return bench_recorder_loop(quick, Path(d))


# ------------------------------------------------------------------ replay, verify


def _spread(values: list[float]) -> tuple[float, float, float]:
    return statistics.median(values), min(values), max(values)


def bench_replay_memory(session: Path | str, repeats: int, what: str) -> dict[str, Any]:
    """:func:`corral.replay.replay` on the in-memory bus (a subscriber counting), in
    this thread: wall and CPU time per message."""
    from agent.bus import MemoryBus
    from corral.replay import replay

    walls, cpus, published, span = [], [], 0, 0.0
    for _ in range(repeats):
        bus = MemoryBus()
        seen = [0]

        def on_msg(_k: str, _p: bytes, seen: list[int] = seen) -> None:
            seen[0] += 1

        bus.subscribe(f"corral/{SWARM}/**", on_msg)
        cpu0 = time.thread_time()
        stats = replay(session, bus, speed=None)
        cpus.append(time.thread_time() - cpu0)
        if seen[0] != stats.published:
            raise RuntimeError(f"{what}: {stats.published} published, {seen[0]} delivered")
        walls.append(stats.wall_s)
        published, span = stats.published, stats.span_s
    med, lo, hi = _spread(walls)
    return _row(what=what, code="this", messages=published, msg_s=published / med,
                x_realtime=span / med, cpu_us_msg=1e6 * statistics.median(cpus) / published,
                wall_s=med, wall_min_s=lo, wall_max_s=hi, load1=os.getloadavg()[0])


_DESCRIBE: Final = re.compile(r"replayed (\d+) messages .*\(([\d.]+) s of session\) in ([\d.]+) s")


def bench_replay_zenoh(session: Path, repeats: int, tmp: Path, what: str,
                       code: Path = ROOT) -> dict[str, Any]:
    """``corral replay --as-fast-as-possible`` (of the checkout ``code``) into a router
    here whose subscriber only counts arrivals (no lock, no wake-up per message: it
    must not be what holds the replay back)."""
    from agent.bus import ZenohBus, ZenohOptions
    from corral.swarm import hub_configs

    hub_cfg, client_cfg = hub_configs(tmp, free_port())
    walls, totals, published, span = [], [], 0, 0.0
    count = [0]
    want = [-1]
    arrived = threading.Event()

    def on_msg(_k: str, _p: bytes) -> None:
        count[0] += 1  # one callback thread: no lock needed
        if count[0] == want[0]:
            arrived.set()

    with ZenohBus(ZenohOptions(config_file=hub_cfg)) as hub:
        hub.subscribe(f"corral/{SWARM}/**", on_msg)
        for _ in range(repeats):
            count[0], want[0] = 0, -1
            arrived.clear()
            t0 = time.perf_counter()
            proc = subprocess.run(
                _corral("replay", str(session), "--as-fast-as-possible", "--config",
                        str(client_cfg)), cwd=code, env=_env(code), capture_output=True,
                text=True, timeout=120)
            totals.append(time.perf_counter() - t0)
            m = _DESCRIBE.search(proc.stdout)
            if proc.returncode != 0 or m is None:
                raise RuntimeError(f"corral replay exited with {proc.returncode}: "
                                   f"{proc.stdout}{proc.stderr}")
            published, span = int(m.group(1)), float(m.group(2))
            walls.append(float(m.group(3)))
            want[0] = published  # the replay has ended: all it published is on its way
            if count[0] < published and not arrived.wait(10):
                raise RuntimeError(f"{what}: {published} published, {count[0]} received")
    med, lo, hi = _spread(walls)
    return _row(what=what, code="this" if code == ROOT else "baseline", messages=published,
                msg_s=published / med, x_realtime=span / med, wall_s=med, wall_min_s=lo,
                wall_max_s=hi, wall_incl_startup_s=statistics.median(totals),
                load1=os.getloadavg()[0])


def bench_verify(session: Path, repeats: int, what: str) -> dict[str, Any]:
    from corral.replay import UNTIMED_KINDS
    from corral.session import read_session
    from corral.verify import verify

    messages = read_session(session).messages
    stamps = [m.log_time_ns for m in messages if m.kind not in UNTIMED_KINDS]
    span = (max(stamps) - min(stamps)) / 1e9
    walls, cpus = [], []
    for _ in range(repeats):
        t0, cpu0 = time.perf_counter(), time.thread_time()
        report = verify(session)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - cpu0)
        if not report.identical:
            raise RuntimeError(f"{what}: {report.describe()}")
    med, lo, hi = _spread(walls)
    return _row(what=what, messages=len(messages), msg_s=len(messages) / med,
                cpu_us_msg=1e6 * statistics.median(cpus) / len(messages),
                x_realtime=span / med, wall_s=med, wall_min_s=lo, wall_max_s=hi)


def bench_read(session: Path, repeats: int, what: str) -> dict[str, Any]:
    """:func:`corral.session.read_session`: what the summary, the report and verify read
    the file with (every message decoded and validated)."""
    from corral.replay import UNTIMED_KINDS
    from corral.session import read_session

    walls, cpus, messages = [], [], []
    for _ in range(repeats):
        t0, cpu0 = time.perf_counter(), time.thread_time()
        messages = read_session(session).messages
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - cpu0)
    stamps = [m.log_time_ns for m in messages if m.kind not in UNTIMED_KINDS]
    span = (max(stamps) - min(stamps)) / 1e9
    med, lo, hi = _spread(walls)
    return _row(what=what, messages=len(messages), msg_s=len(messages) / med,
                cpu_us_msg=1e6 * statistics.median(cpus) / len(messages),
                x_realtime=span / med, wall_s=med, wall_min_s=lo, wall_max_s=hi)


def _session(tmp: Path, name: str, argv: list[str]) -> Path:
    out = tmp / name
    proc = subprocess.run(_corral(*argv, "--out", str(out), "--quiet"), cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    if proc.returncode != 0:
        raise RuntimeError(f"corral {argv[0]} exited with {proc.returncode}: "
                           f"{proc.stdout}{proc.stderr}")
    return out / "session.mcap"


def run(quick: bool, baseline: Path | None = None) -> list[dict[str, Any]]:
    """The section's rows (see the module docstring); quick: shorter steps, one repeat,
    no lockstep swarm. ``baseline``: a checkout of earlier code (:mod:`bench._baseline`)
    whose recorder and replay are measured beside this code's, turn about."""
    repeats = 1 if quick else 3
    here = Path(__file__)
    with tempfile.TemporaryDirectory(prefix="corral-bench-sessions-") as d:
        tmp = Path(d)
        rows = bench_recorder(quick, tmp, baseline)
        rows.append(bench_recorder_loop(quick, tmp))
        if baseline is not None:
            rows.append(call_in(baseline, here, "_loop_row", quick) | {"code": "baseline"})
        sessions = {"sim": _session(tmp, "sim", ["sim", str(PAPER)])}
        if not quick:
            sessions["lockstep"] = _session(tmp, "lockstep",
                                            ["swarm", str(PAPER), "--clock", "lockstep"])
        for name, path in sessions.items():
            for code in [ROOT] + ([baseline] if baseline is not None else []):
                rows.append(bench_replay_zenoh(path, repeats, tmp, f"replay zenoh afap {name}",
                                               code))
            rows.append(bench_replay_memory(path, repeats, f"replay memory afap {name}"))
            if baseline is not None:
                rows.append(call_in(baseline, here, "bench_replay_memory", str(path), repeats,
                                    f"replay memory afap {name}") | {"code": "baseline"})
            rows.append(bench_verify(path, repeats, f"verify {name}"))
            rows.append(bench_read(path, repeats, f"read_session {name}"))
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_sessions")
    ap.add_argument("--quick", action="store_true", help="shorter steps, one repeat")
    ap.add_argument("--baseline", type=Path, metavar="DIR", help="a checkout of earlier code "
                    "to measure beside this one (git archive COMMIT | tar -x -C DIR)")
    args = ap.parse_args(argv)
    baseline = check(args.baseline) if args.baseline is not None else None
    for r in run(args.quick, baseline):
        print({k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()
               if v is not None})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

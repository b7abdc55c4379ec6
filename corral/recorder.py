"""The recorder: everything said under ``corral/<swarm>/**`` into one session.mcap.

Each payload is validated (:func:`agent.wire.decode_keyed`; foreign or malformed ones are
counted, not recorded) and its bytes written unchanged, at the record's own ``stamp_ns``,
by the bus's callback thread itself, under a lock the recorder's loop takes only to flush
an idle file and to finish it. There is no queue in between on purpose: a recorder that
cannot keep up holds its callback thread, which holds Zenoh's delivery to it and, through
reliable blocking publication, the publishers -- nothing is dropped, and what waits is in
Zenoh's bounded buffers rather than in a queue that grows without bound. (A callback on a
:class:`~agent.bus.MemoryBus` runs in the publishing thread: the same hold-back.)

The recorder says hello to the clock once subscribed, so the run starts only when nothing
can be missed, and after the clock's ``stop`` it waits until it has every follower's last
telemetry (or a grace period passes). The writer closes a chunk at least every half
second while messages come, and the loop flushes the open chunk once they stop coming, so
a SIGKILL loses at most about half a second of records.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from agent.bus import Bus
from agent.errors import SessionError, WireError
from agent.wire import Ack, ClockTick, Dims, Presence, decode_keyed, encode, key
from corral.session import SessionMeta, SessionWriter

__all__ = ["RecorderStats", "run_recorder"]

_log = logging.getLogger("corral.recorder")
RECORDER_ID = "recorder"
_IDLE_S = 0.1  # the loop's period: flush an idle file, say hello, check the stop


@dataclass
class RecorderStats:
    written: int = 0
    rejected: int = 0
    last_rejection: str = ""


def run_recorder(bus: Bus, path: Path, meta: SessionMeta, last_tick: int,
                 stop_event: threading.Event | None = None, grace_s: float = 3.0) -> RecorderStats:
    """Record the swarm ``meta.swarm`` to ``path`` until the clock's stop (then drain) or
    ``stop_event``. Blocks; owns the writer, which bus callbacks use under its lock."""
    swarm = meta.swarm
    n = len(meta.scenario.get("exosystem", {}).get("S", [])) or None
    dims = Dims(x=n, eta=n, position=len(meta.position))
    stats = RecorderStats()
    stop_event = stop_event or threading.Event()
    pending = set(meta.followers)  # followers whose last telemetry is still to come
    lock = threading.Lock()  # the writer, the stats, pending, last_stamp, open
    woken = threading.Event()  # the clock spoke, or the last telemetry came
    clock_heard = False
    stopped_at: float | None = None
    last_stamp = 0
    is_open = True
    failed: list[SessionError] = []  # what a callback could not write
    own_ack = key(swarm, "ack", RECORDER_ID)
    with SessionWriter(path, metadata=meta) as writer:
        write = writer.write

        def on_message(k: str, payload: bytes) -> None:
            """Validate and write one message (bus callback thread)."""
            nonlocal last_stamp, clock_heard, stopped_at
            if k == own_ack:
                return
            try:
                kind, _sender, rec = decode_keyed(k, payload, dims)
            except WireError as exc:
                with lock:
                    stats.rejected += 1
                    stats.last_rejection = f"{k}: {exc}"
                return
            stamp = rec.stamp_ns
            with lock:
                if not is_open:
                    return
                try:
                    write(k, kind, stamp, payload)
                except SessionError as exc:  # the loop raises it
                    failed.append(exc)
                    woken.set()
                    return
                stats.written += 1
                if stamp > last_stamp:
                    last_stamp = stamp
                if kind == "telemetry":
                    if rec.tick >= last_tick:  # type: ignore[union-attr]
                        pending.discard(rec.agent_id)  # type: ignore[union-attr]
                        if not pending:
                            woken.set()
                elif kind == "clock":
                    clock_heard = True
                    if isinstance(rec, ClockTick) and rec.phase == "stop" and stopped_at is None:
                        stopped_at = time.monotonic()
                    woken.set()

        def on_alive(k: str, joined: bool) -> None:
            """A liveliness change, stamped with the run's time as the recorder knows it."""
            agent_id = k.rsplit("/", 1)[-1]
            with lock:
                if not is_open:
                    return
                try:
                    writer.write(key(swarm, "alive", agent_id), "presence", last_stamp,
                                 encode(Presence(agent_id, joined, last_stamp)))
                except SessionError as exc:
                    failed.append(exc)
                    woken.set()

        subscriptions = [bus.subscribe(f"corral/{swarm}/**", on_message),
                         bus.watch_alive(f"corral/{swarm}/alive/*", on_alive)]
        bus.declare_alive(key(swarm, "alive", RECORDER_ID))
        hello = encode(Ack(RECORDER_ID, 0, 0, "hello"))
        next_hello = 0.0
        flushed_at = seen = 0
        try:
            while not stop_event.is_set():
                if failed:
                    raise failed[0]
                if not clock_heard and time.monotonic() >= next_hello:
                    # say hello until the clock speaks: it may subscribe after we first do
                    bus.publish(own_ack, hello)
                    next_hello = time.monotonic() + 0.2
                if stopped_at is not None and (not pending
                                               or time.monotonic() - stopped_at > grace_s):
                    break
                woken.wait(_IDLE_S)
                woken.clear()
                with lock:
                    n_written = writer.n_written
                    if n_written == seen != flushed_at:  # idle: put the open chunk on disk
                        writer.flush()
                        flushed_at = n_written
                    seen = n_written
        finally:
            for sub in subscriptions:
                sub.close()
            with lock:  # a delivery already running finishes first; none writes after
                is_open = False
    if stats.rejected:
        _log.warning("recorder: %d payloads rejected (last: %s)", stats.rejected,
                     stats.last_rejection)
    return stats

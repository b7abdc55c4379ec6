"""The recorder: everything said under ``corral/<swarm>/**`` into one session.mcap.

Bus callbacks only queue ``(key, payload)``; the recorder's loop validates each payload
(foreign or malformed ones are counted, not recorded) and writes the bytes unchanged,
at the record's own ``stamp_ns``. It says hello to the clock once subscribed, so the
run starts only when nothing can be missed, and after the clock's ``stop`` it drains
until it has every follower's last telemetry (or a grace period passes). The writer
flushes small chunks every half second, so a SIGKILL loses at most about that much.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from agent.bus import Bus
from agent.errors import WireError
from agent.wire import Ack, Dims, Presence, decode, decode_keyed, encode, key
from corral.session import SessionMeta, SessionWriter

__all__ = ["RecorderStats", "run_recorder"]

_log = logging.getLogger("corral.recorder")
RECORDER_ID = "recorder"
_PRESENCE = "@presence"  # queue tag of liveliness changes (not a key expression)


@dataclass
class RecorderStats:
    written: int = 0
    rejected: int = 0
    last_rejection: str = ""


def run_recorder(bus: Bus, path: Path, meta: SessionMeta, last_tick: int,
                 stop_event: threading.Event | None = None, grace_s: float = 3.0) -> RecorderStats:
    """Record the swarm ``meta.swarm`` to ``path`` until the clock's stop (then drain) or
    ``stop_event``. Blocks; owns the writer."""
    swarm = meta.swarm
    n = len(meta.scenario.get("exosystem", {}).get("S", [])) or None
    dims = Dims(x=n, eta=n, position=len(meta.position))
    inbox: queue.SimpleQueue[tuple[str, bytes]] = queue.SimpleQueue()
    stats = RecorderStats()
    stop_event = stop_event or threading.Event()
    pending = set(meta.followers)  # followers whose last telemetry is still to come
    stopped_at: float | None = None
    with SessionWriter(path, metadata=meta) as writer:

        last_stamp = 0
        own_ack = key(swarm, "ack", RECORDER_ID)

        def take(k: str, payload: bytes) -> str | None:
            """Validate and write one message; its kind, or None if not recorded."""
            nonlocal last_stamp
            if k == _PRESENCE:  # stamped with the run's time as the recorder knows it
                p = decode("presence", payload)
                assert isinstance(p, Presence)
                topic = key(swarm, "alive", p.agent_id)
                writer.write(topic, "presence", last_stamp,
                             encode(Presence(p.agent_id, p.alive, last_stamp)))
                return "presence"
            if k == own_ack:
                return None
            try:
                kind, _sender, rec = decode_keyed(k, payload, dims)
            except WireError as exc:
                stats.rejected += 1
                stats.last_rejection = f"{k}: {exc}"
                return None
            writer.write(k, kind, rec.stamp_ns, payload)
            stats.written += 1
            last_stamp = max(last_stamp, rec.stamp_ns)
            if kind == "telemetry" and rec.tick >= last_tick:  # type: ignore[union-attr]
                pending.discard(rec.agent_id)  # type: ignore[union-attr]
            return kind

        def on_alive(k: str, joined: bool) -> None:
            inbox.put((_PRESENCE, encode(Presence(k.rsplit("/", 1)[-1], joined, 0))))

        bus.subscribe(f"corral/{swarm}/**", lambda k, p: inbox.put((k, p)))
        bus.watch_alive(f"corral/{swarm}/alive/*", on_alive)
        bus.declare_alive(key(swarm, "alive", RECORDER_ID))
        hello = encode(Ack(RECORDER_ID, 0, 0, "hello"))
        clock_heard = False
        next_hello = 0.0
        flushed_at = 0
        while not stop_event.is_set():
            if not clock_heard and time.monotonic() >= next_hello:
                # say hello until the clock speaks: it may subscribe after we first do
                bus.publish(key(swarm, "ack", RECORDER_ID), hello)
                next_hello = time.monotonic() + 0.2
            if stopped_at is not None and (not pending or time.monotonic() - stopped_at > grace_s):
                break
            try:
                k, payload = inbox.get(timeout=0.1)
            except queue.Empty:
                if writer.n_written != flushed_at:  # idle: put the open chunk on disk
                    writer.flush()
                    flushed_at = writer.n_written
                continue
            if take(k, payload) == "clock":
                clock_heard = True
                if json.loads(payload).get("phase") == "stop":
                    stopped_at = time.monotonic()
        while True:  # whatever is already queued goes in too
            try:
                take(*inbox.get_nowait())
            except queue.Empty:
                break
    if stats.rejected:
        _log.warning("recorder: %d payloads rejected (last: %s)", stats.rejected,
                     stats.last_rejection)
    return stats

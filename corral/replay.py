"""``corral replay``: a recorded session published back on the bus, with its timing.

Every message of a Corral channel is published on its recorded key (the swarm renamed
with ``swarm``), with the bytes it was recorded with, through the same
:class:`~agent.bus.Bus` interface the runtime uses -- so a dashboard, the recorder or
``corral replay --foxglove`` sees the session as if it were live. Recorded liveliness
(``Presence`` records on ``corral/<swarm>/alive/<id>``) is replayed as liveliness:
a token is declared when the agent appeared and withdrawn when it left; every token
still held is withdrawn at the end (the session is over).

Timing. Messages go out in file order -- the order the recorder received them -- each
at ``start + (log_time - t0) / speed`` of the wall clock, or at once if that moment
has passed (a message stamped earlier than one already sent, e.g. an ``Ack``, whose
stamp is 0). ``t0`` is the stamp of the first timed record (any but an ack or a
presence record). With ``speed=None`` nothing waits.

Channels that are not Corral records (Foxglove scene channels, foreign data) are not
published: they are not bus traffic. The file may be cut off or damaged: whatever
could be read is replayed, and :attr:`ReplayStats.status` says how much that was.
"""

from __future__ import annotations

import itertools
import json
import os
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Final

from agent import wire
from agent.bus import Bus, Token
from agent.errors import CorralError, SessionError, WireError
from corral.scan import RawChannel, RawMessage, RawMetadata, RawScan, ScanStatus
from corral.session import METADATA_NAME, SessionMeta, corral_kind

__all__ = ["ReplayError", "ReplayStats", "read_meta", "replay", "retarget"]

#: record kinds whose stamp is not a time on the session's clock (an ack's is 0, a
#: presence record's the recorder's guess); every other kind's is
UNTIMED_KINDS: Final = frozenset({"ack", "presence"})


class ReplayError(CorralError, RuntimeError):
    """A replay cannot start or go on (nobody expected said hello, bad speed)."""


def retarget(topic: str, swarm: str | None) -> str:
    """``corral/<old>/rest`` with the swarm renamed (``swarm`` None: unchanged)."""
    if swarm is None:
        return topic
    parts = topic.split("/", 2)
    if len(parts) < 3 or parts[0] != "corral":
        return topic
    return f"corral/{swarm}/{parts[2]}"


@dataclass
class ReplayStats:
    """What a replay published. ``span_s``: the session time covered (first to last
    timed record); ``wall_s``: how long publishing took."""

    status: ScanStatus
    published: int = 0
    liveliness: int = 0
    skipped: int = 0
    wall_s: float = 0.0
    span_s: float = 0.0

    @property
    def messages_per_s(self) -> float:
        return self.published / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def speedup(self) -> float:
        """Session time replayed per wall second."""
        return self.span_s / self.wall_s if self.wall_s > 0 else float("inf")

    def describe(self) -> str:
        text = (f"replayed {self.published} messages and {self.liveliness} liveliness changes "
                f"({self.span_s:.3f} s of session) in {self.wall_s:.3f} s: "
                f"{self.messages_per_s:.0f} messages/s, {self.speedup:.1f}x real time")
        if self.skipped:
            text += f"; {self.skipped} messages of other channels not published"
        if self.status.truncated or self.status.problems:
            text += f"; file: {self.status.describe()}"
        return text


def _wait_for_hellos(bus: Bus, swarm: str, expect: Sequence[str], timeout_s: float) -> None:
    """Wait until every id in ``expect`` said hello on ``corral/<swarm>/ack/<id>``
    (a recorder does once it is subscribed, so nothing published after is missed)."""
    want = set(expect)
    heard: set[str] = set()
    cond = threading.Condition()

    def on_ack(k: str, payload: bytes) -> None:
        try:
            _kind, sender, rec = wire.decode_keyed(k, payload)
        except WireError:
            return
        if isinstance(rec, wire.Ack) and rec.phase == "hello" and sender is not None:
            with cond:
                heard.add(sender)
                cond.notify_all()

    with bus.subscribe(f"corral/{swarm}/ack/*", on_ack), cond:
        if not cond.wait_for(lambda: want <= heard, timeout=timeout_s):
            missing = ", ".join(sorted(want - heard))
            raise ReplayError(f"replay: no hello from {missing} in {timeout_s:g} s")


def replay(
    path: str | os.PathLike[str],
    bus: Bus,
    *,
    speed: float | None = 1.0,
    swarm: str | None = None,
    expect: Sequence[str] = (),
    expect_timeout_s: float = 30.0,
    stop: threading.Event | None = None,
    on_publish: Callable[[int, RawMessage], None] | None = None,
) -> ReplayStats:
    """Publish the session at ``path`` on ``bus`` (see the module docstring). Blocks
    until done or ``stop`` is set; returns what was published.

    ``speed``: session seconds per wall second (None: as fast as possible).
    ``swarm``: publish under this swarm name instead of the recorded one.
    ``expect``: ids whose hello to wait for first (e.g. ``recorder``).
    ``on_publish(i, msg)`` is called in this thread after the i-th publication.
    Raises :class:`~agent.errors.SessionError` for a file that is not MCAP,
    :class:`ReplayError` for a bad speed or a missing hello.
    """
    if speed is not None and not (speed > 0 and speed < float("inf")):
        raise ReplayError(f"replay speed: expected a positive number, found {speed!r}")
    if swarm is not None:
        wire.key(swarm, "topology")  # validates the name (ValueError/WireError)
    stop = stop or threading.Event()
    scan = RawScan(Path(path))
    stats = ReplayStats(scan.status)
    tokens: dict[str, Token] = {}
    batches = scan.batches()
    first = next(batches, [])  # a file that is not MCAP fails here, before any waiting
    if expect:
        target = swarm or _recorded_swarm(first[0] if first else None)
        if target is None:
            raise ReplayError(f"{path}: no corral metadata to name the swarm; pass a swarm name")
        _wait_for_hellos(bus, target, expect, expect_timeout_s)
    # per channel (by identity; the channel kept so that its id is not reused): its
    # record kind (None: not a Corral channel) and the topic it is published on
    routes: dict[int, tuple[RawChannel, str | None, str]] = {}
    publish = bus.publish
    published = 0
    t0: int | None = None
    t_last = 0
    start = time.perf_counter()
    try:
        for batch in itertools.chain([first], batches):
            for msg in batch:
                if stop.is_set():
                    return stats
                if not isinstance(msg, RawMessage):
                    continue
                channel = msg.channel
                route = routes.get(id(channel))
                if route is None or route[0] is not channel:
                    route = routes[id(channel)] = (channel, corral_kind(msg),
                                                   retarget(channel.topic, swarm))
                kind, topic = route[1], route[2]
                if kind is None:
                    stats.skipped += 1
                    continue
                if kind not in UNTIMED_KINDS:
                    if t0 is None:
                        t0 = msg.log_time
                    if msg.log_time > t_last:
                        t_last = msg.log_time
                    if speed is not None:
                        delay = start + (msg.log_time - t0) / 1e9 / speed - time.perf_counter()
                        if delay > 0 and stop.wait(delay):
                            return stats
                if kind == "presence":
                    _liveliness(bus, topic, msg.data, tokens)
                    stats.liveliness += 1
                    continue
                publish(topic, msg.data)
                published += 1
                if on_publish is not None:
                    on_publish(published, msg)
    finally:
        stats.published = published
        stats.wall_s = time.perf_counter() - start
        stats.span_s = (t_last - t0) / 1e9 if t0 is not None else 0.0
        for token in tokens.values():
            token.close()
    return stats


def read_meta(path: str | os.PathLike[str]) -> SessionMeta:
    """The ``corral`` metadata of a session, read from the start of the file only.
    Raises :class:`~agent.errors.SessionError` if the file does not start with it."""
    first = next(iter(RawScan(path)), None)
    if not (isinstance(first, RawMetadata) and first.name == METADATA_NAME):
        raise SessionError(f"{path}: no {METADATA_NAME!r} metadata record at its start; not a "
                           f"Corral session")
    return SessionMeta.from_metadata(dict(first.entries), str(path))


def _recorded_swarm(first: object) -> str | None:
    if isinstance(first, RawMetadata) and first.name == "corral":
        return dict(first.entries).get("swarm")
    return None


def _liveliness(bus: Bus, topic: str, payload: bytes, tokens: dict[str, Token]) -> None:
    try:
        alive = json.loads(payload).get("alive")
    except (ValueError, AttributeError):
        return
    if alive is True and topic not in tokens:
        tokens[topic] = bus.declare_alive(topic)
    elif alive is False and topic in tokens:
        tokens.pop(topic).close()

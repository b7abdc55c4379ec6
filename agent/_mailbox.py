"""Mailbox: the newest record of each sender, from bus callbacks to one owning loop.

Import its names from :mod:`agent.bus`.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass
from typing import Final, Generic, TypeVar

from agent.errors import WireError
from agent.wire import Dims, Record, decode_keyed, parse_key

__all__ = ["Mailbox", "MailboxStats"]

_log = logging.getLogger("agent.bus")

R = TypeVar("R", bound=Record)


@dataclass(frozen=True, slots=True)
class MailboxStats:
    """Counters of a :class:`Mailbox`: every payload received is accepted or rejected."""

    received: int
    accepted: int
    rejected: int
    last_rejection: str | None


class Mailbox(Generic[R]):
    """Hands the newest record of each sender from bus callbacks to one owning loop.

    Pass :meth:`on_message` to :meth:`Bus.subscribe`. It decodes each payload as
    ``record_type`` (with ``dims``) and keeps it as the newest of its sender, in
    arrival order (a restarted sender's ``seq`` starts again, so sequence numbers do not
    decide). The sender is the agent id of the key (``corral/<swarm>/<kind>/<id>``),
    which must be the record's ``agent_id``; for kinds without an id it is the key.
    A payload that does not decode (:class:`~agent.errors.WireError`) or whose key does
    not fit is counted as rejected and logged at debug level, never raised; any other
    exception from the decoder (a bug there) is counted as a rejection too, and logged
    with its traceback.

    Thread-safe: callbacks on any thread; :meth:`take`, :meth:`latest` and
    :meth:`stats` from the owning loop. Nothing blocks but :meth:`wait_received`.
    """

    def __init__(self, record_type: type[R], dims: Dims | None = None) -> None:
        self.record_type: Final = record_type
        self.dims: Final = dims
        self._cond = threading.Condition(threading.Lock())
        self._latest: dict[str, R] = {}
        self._fresh: dict[str, R] = {}
        self._received = 0
        self._accepted = 0
        self._rejected = 0
        self._last_rejection: str | None = None

    def on_message(self, key: str, payload: bytes) -> None:
        """Bus callback: decode and keep, or count as rejected. Never raises WireError."""
        try:
            sender, record = self._decode(key, payload)
        except Exception as exc:
            reason = f"{key}: {exc}"
            if isinstance(exc, WireError):
                _log.debug("rejected payload on %s", reason)
            else:  # the payload is still untrusted input; the decoder has a bug
                _log.exception("decoding a %s payload on %r raised %s, not WireError",
                               self.record_type.kind, key, type(exc).__name__)
            with self._cond:
                self._received += 1
                self._rejected += 1
                self._last_rejection = reason
                self._cond.notify_all()
            return
        with self._cond:
            self._received += 1
            self._accepted += 1
            self._latest[sender] = record
            self._fresh[sender] = record
            self._cond.notify_all()

    def take(self) -> dict[str, R]:
        """The newest record of each sender heard from since the last ``take``."""
        with self._cond:
            fresh, self._fresh = self._fresh, {}
        return fresh

    def latest(self) -> dict[str, R]:
        """The newest record of every sender ever heard from (and not discarded)."""
        with self._cond:
            return dict(self._latest)

    def discard(self, sender: str) -> None:
        """Forget ``sender`` (e.g. when its liveliness token goes)."""
        with self._cond:
            self._latest.pop(sender, None)
            self._fresh.pop(sender, None)

    def stats(self) -> MailboxStats:
        with self._cond:
            return MailboxStats(self._received, self._accepted, self._rejected,
                                self._last_rejection)

    def wait_received(self, count: int, timeout_s: float) -> bool:
        """Block until ``count`` payloads in all were received (accepted or rejected),
        or ``timeout_s`` seconds passed; return whether they were."""
        with self._cond:
            return self._cond.wait_for(lambda: self._received >= count, timeout=timeout_s)

    def _decode(self, key: str, payload: bytes) -> tuple[str, R]:
        _swarm, kind, _id = parse_key(key)
        if kind != self.record_type.kind:  # before decoding, to say what is wrong
            raise WireError(f"expected a {self.record_type.kind} key, found a {kind} key")
        _kind, sender, record = decode_keyed(key, payload, self.dims)
        if not isinstance(record, self.record_type):
            raise WireError(f"expected a {self.record_type.__name__}, found "
                            f"{type(record).__name__}")
        return (key if sender is None else sender), record

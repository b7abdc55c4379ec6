"""MemoryBus: the :class:`~agent.bus.Bus` in one process, for unit tests and replay.

Import its names from :mod:`agent.bus`. Several buses share a :class:`MemoryNetwork`;
delivery is synchronous, in the publishing thread, with Zenoh's key-expression rules
(:func:`agent.bus.key_expr_matches`).
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import Any, Final, Generic, Literal, Self, TypeVar

from agent.bus import (
    BusError,
    OnAliveChange,
    OnMessage,
    Subscription,
    Token,
    _Guard,
    _Handle,
    key_expr_matches,
    validate_key_expr,
)

__all__ = ["MemoryBus", "MemoryNetwork"]

_V = TypeVar("_V")



@dataclass(eq=False, slots=True)
class _MemorySub(Generic[_V]):
    key_expr: str
    callback: Callable[[str, _V], None]
    handle: Subscription | None = None

    @property
    def live(self) -> bool:
        return self.handle is None or not self.handle.closed


class MemoryNetwork:
    """The shared medium of several :class:`MemoryBus` instances.

    Delivery is synchronous: :meth:`MemoryBus.publish` (and a token appearing or going)
    calls the matching callbacks in the calling thread before it returns, under the
    network's re-entrant lock, so every bus on one network sees every event in the same
    order, and a unit test can assert right after ``publish`` without waiting.
    """

    def __init__(self) -> None:
        self._lock = threading.RLock()
        self._subs: list[_MemorySub[bytes]] = []
        self._watchers: list[_MemorySub[bool]] = []
        self._tokens: Counter[str] = Counter()

    def bus(self) -> MemoryBus:
        """A new bus attached to this network."""
        return MemoryBus(self)

    def alive_keys(self) -> frozenset[str]:
        """Keys with at least one live token (a test convenience)."""
        with self._lock:
            return frozenset(self._tokens)

    def _publish(self, key: str, payload: bytes) -> None:
        with self._lock:
            for sub in list(self._subs):
                if sub.live and key_expr_matches(sub.key_expr, key):
                    sub.callback(key, payload)

    def _subscribe(self, sub: _MemorySub[bytes]) -> None:
        with self._lock:
            self._subs.append(sub)

    def _watch(self, sub: _MemorySub[bool]) -> None:
        with self._lock:
            self._watchers.append(sub)
            for k in sorted(self._tokens):
                if key_expr_matches(sub.key_expr, k):
                    sub.callback(k, True)

    def _detach(self, sub: _MemorySub[Any]) -> None:
        with self._lock:
            for table in (self._subs, self._watchers):
                if sub in table:
                    table.remove(sub)

    def _token(self, key: str, delta: Literal[1, -1]) -> None:
        with self._lock:
            self._tokens[key] += delta
            count = self._tokens[key]
            if count <= 0:
                del self._tokens[key]
            if (delta == 1 and count == 1) or (delta == -1 and count == 0):
                for w in list(self._watchers):
                    if w.live and key_expr_matches(w.key_expr, key):
                        w.callback(key, delta == 1)


class MemoryBus:
    """An in-process :class:`Bus` on a :class:`MemoryNetwork` (a private one by default).

    Same contract as :class:`ZenohBus`, with synchronous delivery (see
    :class:`MemoryNetwork`). Closing the bus withdraws its tokens, as a Zenoh session
    that closes or dies does.
    """

    def __init__(self, network: MemoryNetwork | None = None) -> None:
        self.network: Final = network if network is not None else MemoryNetwork()
        self._lock = threading.Lock()
        self._handles: set[_Handle] = set()
        self._closed = False
        self._guard = _Guard()

    @property
    def callback_errors(self) -> int:
        return self._guard.count

    def publish(self, key: str, payload: bytes) -> None:
        validate_key_expr(key, concrete=True)
        self._check_open()
        self.network._publish(key, bytes(payload))

    def subscribe(self, key_expr: str, on_message: OnMessage) -> Subscription:
        sub = _MemorySub(validate_key_expr(key_expr), self._guard.wrap(on_message, "message"))
        return self._declare(sub, self.network._subscribe)

    def watch_alive(self, key_expr: str, on_change: OnAliveChange) -> Subscription:
        sub = _MemorySub(validate_key_expr(key_expr), self._guard.wrap(on_change, "liveliness"))
        return self._declare(sub, self.network._watch)

    def declare_alive(self, key: str) -> Token:
        validate_key_expr(key, concrete=True)
        with self._lock:
            self._check_open()
            token = Token(key, lambda: self._withdraw(token, key))
            self._handles.add(token)
        self.network._token(key, 1)
        return token

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            # subscriptions first, so that this bus does not watch its own tokens go
            handles = sorted(self._handles, key=lambda h: isinstance(h, Token))
        for handle in handles:
            handle.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    def _declare(self, sub: _MemorySub[_V],
                 attach: Callable[[_MemorySub[_V]], None]) -> Subscription:
        def undeclare() -> None:
            self.network._detach(sub)
            with self._lock:
                self._handles.discard(handle)

        with self._lock:
            self._check_open()
            handle = Subscription(sub.key_expr, undeclare)
            sub.handle = handle  # before attaching: history may be delivered right away
            self._handles.add(handle)
        attach(sub)
        return handle

    def _withdraw(self, token: Token, key: str) -> None:
        self.network._token(key, -1)
        with self._lock:
            self._handles.discard(token)

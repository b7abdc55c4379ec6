"""The bus: the only way agent code talks to the network.

:class:`Bus` is a small protocol over raw bytes and key strings, with two
implementations: :class:`ZenohBus` (Zenoh 1.x pub/sub and liveliness) and
:class:`MemoryBus` (several buses on one in-process :class:`MemoryNetwork`, for unit
tests and replay). This module is the protocol, its handles and errors and Zenoh's
key-expression rules; each implementation is a module of its own, loaded on first use of
one of its names, imported from here: ``agent._zenoh_bus`` (and Zenoh with it),
``agent._memory_bus``, ``agent._mailbox``. Zenoh types and errors never leave the bus:
callbacks receive ``(key, payload)`` as ``str`` and ``bytes``, and every Zenoh failure is
a :class:`BusError`.

Callbacks run on a bus thread (a Zenoh thread, or for :class:`MemoryBus` the
publishing thread) and must only hand data over, e.g. to a :class:`Mailbox`, which
keeps the newest record per sender for the one loop that owns the agent's state.
A callback that raises is logged and counted in :attr:`Bus.callback_errors`; the
exception never reaches the publisher or Zenoh.

Key expressions follow Zenoh: ``/``-separated non-empty chunks, ``*`` matches one
chunk, ``**`` any number of chunks (zero included), ``$*`` any part of a chunk, and
chunks starting with ``@`` match only themselves. Keys given to
:meth:`Bus.publish` and :meth:`Bus.declare_alive` are concrete (no wildcard).
"""

from __future__ import annotations

import functools
import importlib
import logging
import re
import threading
from collections.abc import Callable
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final, Protocol, Self, TypeVar

from agent.errors import CorralError

if TYPE_CHECKING:
    from agent._mailbox import Mailbox, MailboxStats
    from agent._memory_bus import MemoryBus, MemoryNetwork
    from agent._zenoh_bus import (
        Mode,
        ZenohBus,
        ZenohOptions,
        add_zenoh_arguments,
        zenoh_options_from_args,
    )

__all__ = [
    "Bus",
    "BusError",
    "Mailbox",
    "MailboxStats",
    "MemoryBus",
    "MemoryNetwork",
    "Mode",
    "OnAliveChange",
    "OnMessage",
    "Subscription",
    "Token",
    "ZenohBus",
    "ZenohOptions",
    "add_zenoh_arguments",
    "key_expr_matches",
    "validate_key_expr",
    "zenoh_options_from_args",
]

_log = logging.getLogger(__name__)

OnMessage = Callable[[str, bytes], None]
"""``on_message(key, payload)``: one publication, on a bus thread; must not block."""
OnAliveChange = Callable[[str, bool], None]
"""``on_change(key, alive)``: a liveliness token appeared (True) or went (False)."""


class BusError(CorralError, RuntimeError):
    """The bus cannot do what was asked: Zenoh refused the configuration or failed to
    open, a key expression is invalid, or the bus is already closed."""


# --------------------------------------------------------------------- protocol


class _Handle:
    """A declared thing (subscription, token) that ``close()`` withdraws; idempotent."""

    __slots__ = ("__weakref__", "_closed", "_lock", "_undeclare", "key_expr")

    def __init__(self, key_expr: str, undeclare: Callable[[], None]) -> None:
        self.key_expr: Final = key_expr
        self._undeclare = undeclare
        self._closed = False
        self._lock = threading.Lock()

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Withdraw it; any thread, idempotent. A delivery already running may finish."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._undeclare()

    def _mark_closed(self) -> None:
        """The bus went away and took this with it; nothing left to undeclare."""
        with self._lock:
            self._closed = True

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"{type(self).__name__}({self.key_expr!r}, {state})"


class Subscription(_Handle):
    """A subscription (to publications or to liveliness); ``close()`` stops delivery."""

    __slots__ = ()


class Token(_Handle):
    """A liveliness token: watchers see the key alive until ``close()`` or the bus
    (or its process) goes away."""

    __slots__ = ()


class Bus(Protocol):
    """What an agent may do on the network. Every method may be called from any thread.

    After :meth:`close`, every method but ``close`` raises :class:`BusError`.
    """

    def publish(self, key: str, payload: bytes) -> None:
        """Send ``payload`` to every subscription matching the concrete ``key``,
        this bus's own included. Reliable; may wait while the network is congested."""
        ...

    def subscribe(self, key_expr: str, on_message: OnMessage) -> Subscription:
        """Call ``on_message(key, payload)`` on a bus thread for each publication whose
        key matches ``key_expr``, until the subscription or the bus is closed."""
        ...

    def declare_alive(self, key: str) -> Token:
        """Declare a liveliness token on the concrete ``key`` (e.g. ``corral/s/alive/F1``)."""
        ...

    def watch_alive(self, key_expr: str, on_change: OnAliveChange) -> Subscription:
        """Call ``on_change(key, True)`` when a token matching ``key_expr`` appears and
        ``on_change(key, False)`` when it goes. Tokens alive at subscription time are
        reported (True) too. Tokens on the same key are counted once."""
        ...

    @property
    def callback_errors(self) -> int:
        """How many callback invocations raised (each one is logged)."""
        ...

    def close(self) -> None:
        """Withdraw every subscription and token of this bus and release it; idempotent."""
        ...

    def __enter__(self) -> Self: ...

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None: ...


_V = TypeVar("_V")


class _Guard:
    """Wraps callbacks so that one that raises is counted and logged, never propagated
    (the first few with their traceback, then one line in a thousand)."""

    _TRACEBACKS: Final = 5

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.count = 0

    def wrap(self, fn: Callable[[str, _V], None], what: str) -> Callable[[str, _V], None]:
        def guarded(key: str, value: _V) -> None:
            try:
                fn(key, value)
            except Exception:
                self.raised(what, key)

        return guarded

    def raised(self, what: str, key: str) -> None:
        """Count and log the exception being handled, raised by a ``what`` callback on
        ``key`` (for a caller that calls the callback inside its own ``try``)."""
        with self._lock:
            self.count += 1
            n = self.count
        if n <= self._TRACEBACKS:
            _log.exception("%s callback raised on %r", what, key)
        elif n % 1000 == 0:
            _log.error("%s callbacks have raised %d times", what, n)


# ------------------------------------------------------------- key expressions

_FORBIDDEN: Final = re.compile(r"[#?]")


def _chunks(key_expr: str) -> tuple[str, ...]:
    """Validate ``key_expr`` as Zenoh does (canonical form) and split it in chunks."""
    if not isinstance(key_expr, str):
        raise BusError(f"key expression: expected a string, found {type(key_expr).__name__}")
    return _canonical_chunks(key_expr)


@functools.lru_cache(maxsize=1024)
def _canonical_chunks(key_expr: str) -> tuple[str, ...]:
    where = f"invalid key expression {key_expr!r}"
    if _FORBIDDEN.search(key_expr):
        raise BusError(f"{where}: '#' and '?' are forbidden")
    chunks = tuple(key_expr.split("/"))
    for i, chunk in enumerate(chunks):
        if not chunk:
            raise BusError(f"{where}: empty chunk (leading, trailing or double '/')")
        if chunk in ("*", "**"):
            if chunk == "**" and i + 1 < len(chunks) and chunks[i + 1] in ("*", "**"):
                raise BusError(f"{where}: '**/{chunks[i + 1]}' is not canonical")
            continue
        if chunk == "$*":
            raise BusError(f"{where}: a chunk '$*' is not canonical, write '*'")
        if "$*$*" in chunk:
            raise BusError(f"{where}: '$*$*' is not canonical, write '$*'")
        if chunk.replace("$*", "").count("*") or chunk.replace("$*", "").count("$"):
            raise BusError(f"{where}: '*' must be a whole chunk, '**' or '$*', and '$' "
                           f"may only start '$*'")
    return chunks


def validate_key_expr(key_expr: str, *, concrete: bool = False) -> str:
    """Return ``key_expr`` if Zenoh accepts it as is (canonical form), else raise
    :class:`BusError`; with ``concrete``, wildcards are refused too."""
    chunks = _chunks(key_expr)
    if concrete and any("*" in c for c in chunks):
        raise BusError(f"expected a concrete key without wildcards, found {key_expr!r}")
    return key_expr


@functools.lru_cache(maxsize=256)
def _chunk_regex(chunk: str) -> re.Pattern[str]:
    return re.compile(".*".join(re.escape(part) for part in chunk.split("$*")), re.DOTALL)


def _chunk_matches(pattern: str, chunk: str) -> bool:
    if pattern == chunk:
        return True
    if chunk.startswith("@") or pattern.startswith("@"):
        return False  # verbatim chunks match only themselves
    if pattern == "*":
        return True
    return "$*" in pattern and _chunk_regex(pattern).fullmatch(chunk) is not None


def key_expr_matches(key_expr: str, key: str) -> bool:
    """Whether the concrete ``key`` is in the set of keys ``key_expr`` denotes, as Zenoh
    decides it (``KeyExpr(key_expr).intersects(key)``). Both are validated."""
    pattern = _chunks(key_expr)
    target = _chunks(validate_key_expr(key, concrete=True))

    @functools.cache
    def match(i: int, j: int) -> bool:
        if i == len(pattern):
            return j == len(target)
        if pattern[i] == "**":
            # zero chunks, or one more non-verbatim chunk
            return match(i + 1, j) or (
                j < len(target) and not target[j].startswith("@") and match(i, j + 1)
            )
        return j < len(target) and _chunk_matches(pattern[i], target[j]) and match(i + 1, j + 1)

    return match(0, 0)


#: where the implementations live: loaded on first use of one of their names (the Zenoh
#: side loads Zenoh itself)
_LAZY: Final = {
    **dict.fromkeys(("Mode", "ZenohBus", "ZenohOptions", "add_zenoh_arguments",
                     "zenoh_options_from_args"), "agent._zenoh_bus"),
    **dict.fromkeys(("MemoryBus", "MemoryNetwork"), "agent._memory_bus"),
    **dict.fromkeys(("Mailbox", "MailboxStats"), "agent._mailbox"),
}


def __getattr__(name: str) -> Any:
    """Load an implementation (``agent._zenoh_bus``, ``_memory_bus``, ``_mailbox``) on
    first use of one of its names."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if TYPE_CHECKING:
    def _implements_bus(memory: MemoryBus, zenoh_bus: ZenohBus) -> tuple[Bus, Bus]:
        return memory, zenoh_bus

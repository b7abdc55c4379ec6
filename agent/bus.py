"""The bus: the only way agent code talks to the network.

:class:`Bus` is a small protocol over raw bytes and key strings, with two
implementations: :class:`ZenohBus` (Zenoh 1.x pub/sub and liveliness) and
:class:`MemoryBus` (several buses on one in-process :class:`MemoryNetwork`, for unit
tests and replay). Zenoh types and errors never leave this module (whose Zenoh side,
``agent._zenoh_bus``, is loaded on first use of a Zenoh name): callbacks receive
``(key, payload)`` as ``str`` and ``bytes``, and every Zenoh failure is a
:class:`BusError`.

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
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from types import TracebackType
from typing import TYPE_CHECKING, Any, Final, Generic, Literal, Protocol, Self, TypeVar

from agent.errors import CorralError, WireError
from agent.wire import Dims, Record, decode_keyed, parse_key

if TYPE_CHECKING:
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
                with self._lock:
                    self.count += 1
                    n = self.count
                if n <= self._TRACEBACKS:
                    _log.exception("%s callback raised on %r", what, key)
                elif n % 1000 == 0:
                    _log.error("%s callbacks have raised %d times", what, n)

        return guarded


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


# ---------------------------------------------------------------- memory bus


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


# ------------------------------------------------------------------- mailbox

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


_ZENOH_NAMES: Final = frozenset(
    {"Mode", "ZenohBus", "ZenohOptions", "add_zenoh_arguments", "zenoh_options_from_args"})


def __getattr__(name: str) -> Any:
    """Load the Zenoh side (``agent._zenoh_bus``, and Zenoh itself) on first use."""
    if name in _ZENOH_NAMES:
        return getattr(importlib.import_module("agent._zenoh_bus"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


if TYPE_CHECKING:
    def _implements_bus(memory: MemoryBus, zenoh_bus: ZenohBus) -> tuple[Bus, Bus]:
        return memory, zenoh_bus

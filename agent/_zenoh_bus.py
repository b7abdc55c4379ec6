"""ZenohBus: the :class:`~agent.bus.Bus` on Zenoh 1.x, and how its session is configured.

The only module that imports ``zenoh``. Import its names from :mod:`agent.bus`, which
loads this module on first use, so that code using only the in-memory bus never loads
Zenoh.
"""

from __future__ import annotations

import argparse
import json
import logging
import re
import threading
import weakref
from collections.abc import Callable
from contextlib import suppress
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Final, Literal, Self, TypeVar, get_args

import zenoh

from agent.bus import (
    BusError,
    OnAliveChange,
    OnMessage,
    Subscription,
    Token,
    _Guard,
    _Handle,
    validate_key_expr,
)

__all__ = [
    "Mode",
    "ZenohBus",
    "ZenohOptions",
    "add_zenoh_arguments",
    "zenoh_options_from_args",
]

_log = logging.getLogger("agent.bus")

_T = TypeVar("_T")
_H = TypeVar("_H", bound=_Handle)

Mode = Literal["peer", "client", "router"]
_MODES: Final[tuple[str, ...]] = get_args(Mode)


@dataclass(frozen=True, slots=True)
class ZenohOptions:
    """How to open a Zenoh session (the shared ``--mode --connect --listen --config``).

    Without ``config_file`` the session starts from Corral's loopback default (see
    :func:`_loopback_json5`): mode ``peer``, listening on ``tcp/127.0.0.1:0``, multicast
    scouting pinned to ``lo``, so the agents of one machine find each other without a
    router and nothing is offered on another interface. With ``config_file`` (JSON5,
    JSON or YAML) the file is handed to Zenoh as is, Zenoh's defaults filling the rest.
    In both cases ``mode`` (unless None), ``connect`` and ``listen`` (unless empty)
    then replace what the default or the file says.
    """

    mode: Mode | None = None
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: Path | None = None

    def __post_init__(self) -> None:
        if self.mode is not None and self.mode not in _MODES:
            raise BusError(f"zenoh mode: expected one of {_MODES}, found {self.mode!r}")
        for name in ("connect", "listen"):
            value = getattr(self, name)
            if not isinstance(value, tuple) or not all(isinstance(e, str) and e for e in value):
                raise BusError(f"zenoh {name}: expected a tuple of endpoints such as "
                               f"'tcp/127.0.0.1:7447', found {value!r}")
        if self.config_file is not None and not isinstance(self.config_file, Path):
            raise BusError(f"zenoh config: expected a Path, found {self.config_file!r}")


def _loopback_json5(mode: Mode) -> str:
    """Corral's default Zenoh configuration: everything stays on loopback.

    Peers listen on an ephemeral port of 127.0.0.1 and find each other by multicast
    scouting pinned to ``lo`` (Zenoh's group 224.0.0.224:7446), gossip relaying what
    they learn; a router listens on the well-known 127.0.0.1:7447, which clients also
    find by scouting on ``lo``.
    """
    listen = {"peer": ["tcp/127.0.0.1:0"], "router": ["tcp/127.0.0.1:7447"], "client": []}
    return json.dumps({
        "mode": mode,
        "listen": {"endpoints": listen[mode]},
        "scouting": {
            "multicast": {"enabled": True, "interface": "lo"},
            "gossip": {"enabled": True},
        },
    })


def _zerror(exc: BaseException) -> str:
    """Zenoh's message without the Rust source location it appends."""
    return re.sub(r"\s+at \S+\.rs:\d+\.?\s*$", "", str(exc)).strip()


def _zenoh_config(options: ZenohOptions) -> zenoh.Config:
    try:
        if options.config_file is None:
            config = zenoh.Config.from_json5(_loopback_json5(options.mode or "peer"))
        else:
            if not options.config_file.is_file():
                raise BusError(f"zenoh config: no such file {str(options.config_file)!r}")
            config = zenoh.Config.from_file(options.config_file)
        if options.mode is not None:
            config.insert_json5("mode", json.dumps(options.mode))
        if options.connect:
            config.insert_json5("connect/endpoints", json.dumps(list(options.connect)))
        if options.listen:
            config.insert_json5("listen/endpoints", json.dumps(list(options.listen)))
    except zenoh.ZError as exc:
        where = f" in {str(options.config_file)!r}" if options.config_file else ""
        raise BusError(f"zenoh config{where}: {_zerror(exc)}") from None
    return config


class ZenohBus:
    """A :class:`Bus` on one Zenoh session, opened by the constructor.

    Use it as a context manager, or call :meth:`close`: an open session with Python
    callbacks keeps the interpreter from exiting, so a bus still open when the
    interpreter shuts down is closed then (with a warning) as a last resort.

    Publications are reliable, and block rather than drop while the link's queue is
    full: a lockstep run needs every beacon and ack. They are not ``express``: Zenoh
    sends a lone message at once either way (same round trip, measured), and batches
    what queues up while its transmit thread is busy -- an agent's telemetry, beacon and
    ack of one period -- which costs about 1 us of CPU a message instead of 15
    (``python -m bench costs``).
    With records of a few hundred bytes the queue does not fill on loopback; where it
    does, ``publish`` waits, and Zenoh closes a link blocked for longer than
    ``transport/link/tx/queue/congestion_control/block/wait_before_close`` (5 s).
    Publishers are declared once per key and cached. Callbacks run on Zenoh's callback
    threads; a publication by this bus reaches its own subscriptions.
    """

    def __init__(self, options: ZenohOptions | None = None) -> None:
        self.options: Final = options if options is not None else ZenohOptions()
        config = _zenoh_config(self.options)
        try:
            self._session = zenoh.open(config)
        except zenoh.ZError as exc:
            raise BusError(f"cannot open a Zenoh session ({_describe(self.options)}): "
                           f"{_zerror(exc)}") from None
        # re-entrant: a callback that Zenoh runs in the declaring thread may use the bus
        self._lock = threading.RLock()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._handles: set[_Handle] = set()
        self._closed = False
        self._guard = _Guard()
        _close_at_exit(self)

    @property
    def callback_errors(self) -> int:
        return self._guard.count

    @property
    def closed(self) -> bool:
        return self._closed

    def publish(self, key: str, payload: bytes) -> None:
        publisher = self._publishers.get(key)  # the hot path takes no lock (a dict read)
        if publisher is None or self._closed:
            with self._lock:
                self._check_open()
                publisher = self._publishers.get(key)
                if publisher is None:  # a key is validated once, when first published on
                    validate_key_expr(key, concrete=True)
                    publisher = self._zcall(
                        "declare a publisher on", key,
                        lambda: self._session.declare_publisher(
                            key, express=False,
                            congestion_control=zenoh.CongestionControl.BLOCK,
                            reliability=zenoh.Reliability.RELIABLE))
                    self._publishers[key] = publisher
        try:
            publisher.put(payload)
        except zenoh.ZError as exc:
            raise BusError(f"cannot publish on {key!r}: {_zerror(exc)}") from None

    def subscribe(self, key_expr: str, on_message: OnMessage) -> Subscription:
        validate_key_expr(key_expr)
        raised, put = self._guard.raised, zenoh.SampleKind.PUT

        def on_sample(sample: zenoh.Sample) -> None:
            # the guard inline, not wrapped: a Python call less for each message
            if sample.kind == put:
                k = str(sample.key_expr)
                try:
                    on_message(k, sample.payload.to_bytes())
                except Exception:
                    raised("message", k)

        with self._lock:
            self._check_open()
            sub = self._zcall("subscribe to", key_expr,
                              lambda: self._session.declare_subscriber(key_expr, on_sample))
            return self._track(Subscription(key_expr, sub.undeclare))

    def watch_alive(self, key_expr: str, on_change: OnAliveChange) -> Subscription:
        validate_key_expr(key_expr)
        deliver = self._guard.wrap(on_change, "liveliness")

        def on_sample(sample: zenoh.Sample) -> None:
            deliver(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

        with self._lock:
            self._check_open()
            sub = self._zcall("watch liveliness on", key_expr,
                              lambda: self._session.liveliness().declare_subscriber(
                                  key_expr, on_sample, history=True))
            return self._track(Subscription(key_expr, sub.undeclare))

    def declare_alive(self, key: str) -> Token:
        validate_key_expr(key, concrete=True)
        with self._lock:
            self._check_open()
            token = self._zcall("declare a liveliness token on", key,
                                lambda: self._session.liveliness().declare_token(key))
            return self._track(Token(key, token.undeclare))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            handles = list(self._handles)
            self._handles.clear()
            self._publishers.clear()
        for handle in handles:
            handle._mark_closed()
        try:
            # undeclares every subscriber, publisher and token
            self._session.close()  # type: ignore[no-untyped-call]
        except zenoh.ZError as exc:
            _log.warning("closing the Zenoh session failed: %s", _zerror(exc))

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"ZenohBus({_describe(self.options)}, {'closed' if self._closed else 'open'})"

    def _check_open(self) -> None:
        if self._closed:
            raise BusError("the bus is closed")

    def _zcall(self, what: str, key: str, fn: Callable[[], _T]) -> _T:
        try:
            return fn()
        except zenoh.ZError as exc:
            raise BusError(f"cannot {what} {key!r}: {_zerror(exc)}") from None

    def _track(self, handle: _H) -> _H:
        """Keep ``handle`` until it closes; called with ``self._lock`` held."""
        undeclare = handle._undeclare

        def undeclare_and_forget() -> None:
            with self._lock:
                self._handles.discard(handle)
            undeclare()

        handle._undeclare = undeclare_and_forget
        self._handles.add(handle)
        return handle


def _describe(options: ZenohOptions) -> str:
    source = f"config {str(options.config_file)!r}" if options.config_file else "loopback default"
    parts = [source, f"mode={options.mode or ('from file' if options.config_file else 'peer')}"]
    if options.connect:
        parts.append("connect=" + ",".join(options.connect))
    if options.listen:
        parts.append("listen=" + ",".join(options.listen))
    return ", ".join(parts)


def _close_at_exit(bus: ZenohBus) -> None:
    """Close ``bus`` at interpreter shutdown if it is still open then.

    ``atexit`` is too late: Zenoh runs Python callbacks on a non-daemon thread, and the
    interpreter joins non-daemon threads before atexit handlers run. ``threading``'s
    own exit hook runs before that join (concurrent.futures relies on it).
    """
    ref = weakref.ref(bus)

    def close_if_open() -> None:
        b = ref()
        if b is not None and not b.closed:
            _log.warning("%r was not closed; closing it at interpreter exit", b)
            b.close()

    register = getattr(threading, "_register_atexit", None)
    if register is not None:
        with suppress(RuntimeError):  # the interpreter is already shutting down
            register(close_if_open)


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the shared Zenoh flags ``--mode --connect --listen --config`` to ``parser``
    (read them back with :func:`zenoh_options_from_args`)."""
    group = parser.add_argument_group(
        "zenoh", "default: peer on loopback only, finding local peers by multicast on lo")
    group.add_argument("--mode", dest="zenoh_mode", choices=_MODES, default=None,
                       help="Zenoh session mode (default: peer, or the config file's)")
    group.add_argument("--connect", dest="zenoh_connect", action="append", default=None,
                       metavar="ENDPOINT", help="endpoint to connect to, e.g. "
                       "tcp/127.0.0.1:7447 (repeatable)")
    group.add_argument("--listen", dest="zenoh_listen", action="append", default=None,
                       metavar="ENDPOINT", help="endpoint to listen on (repeatable)")
    group.add_argument("--config", dest="zenoh_config", type=Path, default=None,
                       metavar="FILE", help="Zenoh configuration file (JSON5), passed "
                       "to Zenoh as is")


def zenoh_options_from_args(ns: argparse.Namespace) -> ZenohOptions:
    """The :class:`ZenohOptions` given by the flags of :func:`add_zenoh_arguments`."""
    return ZenohOptions(
        mode=ns.zenoh_mode,
        connect=tuple(ns.zenoh_connect or ()),
        listen=tuple(ns.zenoh_listen or ()),
        config_file=ns.zenoh_config,
    )



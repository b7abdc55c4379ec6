"""Sockets for one simulated vehicle: TCP listeners and clients, UDP peers, one selector.

Each TCP client and each UDP peer (by source address, like ArduPilot's ``udpin``) is a
:class:`Link` with its own pymavlink parser, sequence numbers, signing state and stream
table. A *push* endpoint is PX4 SITL's offboard link: a UDP socket of its own that sends
to ``udp:HOST:PORT`` (127.0.0.1:14540) from boot, whether anyone listens or not, and takes
what comes back from anyone as that one link. Sockets are non-blocking; a slow TCP
client's backlog is capped and the excess dropped (and counted), so one stuck client
cannot stall the vehicle.

Threading: everything here runs on the simulator's loop thread, except
:meth:`Transport.wake`, which any thread may call.
"""

from __future__ import annotations

import contextlib
import logging
import selectors
import socket
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from sim_plant._errors import SimConfigError
from sim_plant._telemetry import Streams
from sim_plant.mavlink_vocabulary import signing_timestamp

__all__ = ["Endpoint", "Link", "Transport"]

_LOG = logging.getLogger(__name__)
MAX_BACKLOG_BYTES = 1 << 20
MAX_UDP_PEERS = 16
MAX_UDP_QUEUE = 4096  # datagrams waiting for the next flush
# may arrive unsigned on a signed link (as ArduPilot accepts them)
_UNSIGNED_OK = frozenset({mavlink2.MAVLINK_MSG_ID_HEARTBEAT, mavlink2.MAVLINK_MSG_ID_RADIO_STATUS})


@dataclass(frozen=True)
class Endpoint:
    """``tcp:HOST:PORT`` or ``udp:HOST:PORT``; port 0 asks the OS for a free one."""

    scheme: str
    host: str
    port: int

    @classmethod
    def parse(cls, text: str) -> Endpoint:
        parts = text.strip().split(":")
        if len(parts) != 3 or parts[0] not in ("tcp", "udp") or not parts[1]:
            raise SimConfigError(
                f"listen address: expected tcp:HOST:PORT or udp:HOST:PORT, found {text!r}"
            )
        try:
            port = int(parts[2])
        except ValueError:
            raise SimConfigError(
                f"listen address {text!r}: port {parts[2]!r} is not a number"
            ) from None
        if not 0 <= port <= 65535:
            raise SimConfigError(f"listen address {text!r}: port {port} outside 0..65535")
        return cls(parts[0], parts[1], port)

    def __str__(self) -> str:
        return f"{self.scheme}:{self.host}:{self.port}"


class Link:
    """One MAVLink peer. ``sender`` puts encoded bytes on the wire (or in a backlog)."""

    def __init__(
        self,
        name: str,
        sysid: int,
        sender: Callable[[bytes], None],
        signing_key: bytes | None,
        link_id: int,
        streams: Streams,
    ) -> None:
        self.name = name
        self.streams = streams
        self._sender = sender
        self.mav = mavlink2.MAVLink(self, sysid, mavlink2.MAV_COMP_ID_AUTOPILOT1)
        self.mav.robust_parsing = True
        if signing_key is not None:
            sig = self.mav.signing
            sig.secret_key = signing_key
            sig.sign_outgoing = True
            sig.link_id = link_id & 0xFF
            sig.timestamp = signing_timestamp(time.time())
            sig.allow_unsigned_callback = lambda _mav, msg_id: msg_id in _UNSIGNED_OK

    def write(self, data: bytes) -> None:
        """Called by pymavlink's ``MAVLink.send`` with one encoded frame."""
        self._sender(bytes(data))

    def send(self, msg: Any) -> None:
        self.mav.send(msg)

    def send_raw(self, data: bytes) -> None:
        """Bytes that are not MAVLink (ArduPilot SITL's console text on its first port)."""
        self._sender(data)

    def parse(self, data: bytes) -> list[Any]:
        """Decode what arrived; bad bytes come back as BAD_DATA / UNKNOWN_n messages."""
        try:
            return list(self.mav.parse_buffer(data) or [])
        except (mavlink2.MAVError, ValueError, IndexError) as exc:
            # robust_parsing should return BAD_DATA instead; if the parser still
            # throws, drop its buffer and report one malformed frame.
            self.mav.buf = bytearray()
            self.mav.buf_index = 0
            return [mavlink2.MAVLink_bad_data(bytearray(data[:16]), f"parser error: {exc}")]


class _TcpClient:
    def __init__(
        self, sock: socket.socket, link_factory: Callable[[Callable[[bytes], None]], Link]
    ):
        self.sock = sock
        self.backlog = bytearray()
        self.dropped = 0
        self.link = link_factory(self._queue)

    def _queue(self, data: bytes) -> None:
        if len(self.backlog) + len(data) > MAX_BACKLOG_BYTES:
            self.dropped += 1
            return
        self.backlog += data


class Transport:
    """Owns the vehicle's sockets. Call :meth:`poll` and :meth:`flush` from one thread."""

    def __init__(
        self,
        endpoints: tuple[Endpoint, ...],
        new_link: Callable[[str, Callable[[bytes], None]], Link],
        closed_link: Callable[[Link], None],
        push: tuple[Endpoint, ...] = (),
    ) -> None:
        self._new_link = new_link
        self._closed_link = closed_link
        self._sel = selectors.DefaultSelector()
        self._listeners: list[socket.socket] = []
        self._udp: dict[socket.socket, dict[Any, Link]] = {}
        self._pushed: dict[socket.socket, Link] = {}
        self._datagrams: list[tuple[socket.socket, bytes, Any]] = []
        self._clients: dict[socket.socket, _TcpClient] = {}
        self.bound: list[Endpoint] = []
        self.pushing: list[Endpoint] = []
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, "wake")
        try:
            for ep in endpoints:
                self._bind(ep)
        except OSError as exc:
            self.close()
            raise SimConfigError(f"cannot listen on {ep}: {exc.strerror or exc}") from None
        try:
            for ep in push:
                self._push(ep)
        except OSError as exc:
            self.close()
            raise SimConfigError(f"cannot send to {ep}: {exc.strerror or exc}") from None

    def _push(self, ep: Endpoint) -> None:
        family = socket.AF_INET6 if ":" in ep.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.bind((ep.host, 0))
        sock.setblocking(False)
        self._sel.register(sock, selectors.EVENT_READ, "push")
        self._pushed[sock] = self._new_link(f"push:{ep}", _udp_sender(sock, (ep.host, ep.port),
                                                                      self._datagrams))
        self.pushing.append(ep)

    def _bind(self, ep: Endpoint) -> None:
        family = socket.AF_INET6 if ":" in ep.host else socket.AF_INET
        if ep.scheme == "tcp":
            sock = socket.socket(family, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            self._listeners.append(sock)
            sock.bind((ep.host, ep.port))
            sock.listen(8)
        else:
            sock = socket.socket(family, socket.SOCK_DGRAM)
            self._udp[sock] = {}
            sock.bind((ep.host, ep.port))
        sock.setblocking(False)
        self._sel.register(sock, selectors.EVENT_READ, ep.scheme)
        self.bound.append(Endpoint(ep.scheme, ep.host, sock.getsockname()[1]))

    def wake(self) -> None:
        """Interrupt a blocking :meth:`poll`; safe from any thread."""
        with contextlib.suppress(OSError):
            self._wake_w.send(b"\0")

    @property
    def tx_dropped(self) -> int:
        return sum(c.dropped for c in self._clients.values())

    def poll(self, timeout_s: float) -> list[tuple[Link, bytes]]:
        """Wait up to ``timeout_s`` for input; returns what each link received."""
        received: list[tuple[Link, bytes]] = []
        for key, events in self._sel.select(max(0.0, timeout_s)):
            sock = key.fileobj
            assert isinstance(sock, socket.socket)
            if key.data == "wake":
                with contextlib.suppress(OSError):
                    sock.recv(4096)
            elif key.data == "tcp":
                self._accept(sock)
            elif key.data == "udp":
                self._recv_udp(sock, received)
            elif key.data == "push":
                self._recv_push(sock, received)
            elif events & selectors.EVENT_READ:
                self._recv_tcp(sock, received)
        return received

    def _accept(self, listener: socket.socket) -> None:
        try:
            sock, addr = listener.accept()
        except OSError:
            return
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        name = f"tcp:{addr[0]}:{addr[1]}"
        client = _TcpClient(sock, lambda sender: self._new_link(name, sender))
        self._clients[sock] = client
        self._sel.register(sock, selectors.EVENT_READ, "client")
        _LOG.info("client connected: %s", name)

    def _recv_tcp(self, sock: socket.socket, out: list[tuple[Link, bytes]]) -> None:
        client = self._clients[sock]
        try:
            data = sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._drop(sock)
            return
        out.append((client.link, data))

    def _recv_udp(self, sock: socket.socket, out: list[tuple[Link, bytes]]) -> None:
        peers = self._udp[sock]
        for _ in range(64):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. ICMP port unreachable from a departed peer
            link = peers.get(addr)
            if link is None:
                if len(peers) >= MAX_UDP_PEERS:
                    continue
                link = self._new_link(f"udp:{addr[0]}:{addr[1]}",
                                      _udp_sender(sock, addr, self._datagrams))
                peers[addr] = link
            out.append((link, data))

    def _recv_push(self, sock: socket.socket, out: list[tuple[Link, bytes]]) -> None:
        link = self._pushed[sock]
        for _ in range(64):
            try:
                data, _addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # ICMP port unreachable: nobody listens yet, as PX4 does not care
            out.append((link, data))

    def flush(self) -> None:
        """Write queued output without blocking: the datagrams, then TCP (slow clients
        keep a backlog)."""
        datagrams, self._datagrams[:] = list(self._datagrams), []
        for sock, data, addr in datagrams:
            with contextlib.suppress(OSError):  # e.g. nobody listens: PX4 does not care
                sock.sendto(data, addr)
        for sock, client in list(self._clients.items()):
            if not client.backlog:
                continue
            try:
                sent = sock.send(client.backlog)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError:
                self._drop(sock)
                continue
            del client.backlog[:sent]

    def _drop(self, sock: socket.socket) -> None:
        client = self._clients.pop(sock, None)
        with contextlib.suppress(KeyError, ValueError):
            self._sel.unregister(sock)
        sock.close()
        if client is not None:
            _LOG.info("client disconnected: %s", client.link.name)
            self._closed_link(client.link)

    def close(self) -> None:
        for sock in list(self._clients):
            self._drop(sock)
        for sock in [*self._listeners, *self._udp, *self._pushed, self._wake_r, self._wake_w]:
            with contextlib.suppress(KeyError, ValueError):
                self._sel.unregister(sock)
            sock.close()
        self._listeners.clear()
        self._udp.clear()
        self._pushed.clear()
        self._sel.close()


def _udp_sender(sock: socket.socket, addr: Any,
                queue: list[tuple[socket.socket, bytes, Any]]) -> Callable[[bytes], None]:
    """Datagrams wait for :meth:`Transport.flush`, as TCP output does, so that a client
    never sees a reply before the simulator has published its effect."""

    def send(data: bytes) -> None:
        if len(queue) < MAX_UDP_QUEUE:
            queue.append((sock, data, addr))

    return send

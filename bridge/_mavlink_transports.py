"""The transports under a MAVLink link: TCP client, UDP (listening or sending first), serial.

Each is non-blocking and moves bytes only; framing and decoding are the link's
(:mod:`bridge._mavlink_link`). :meth:`Transport.read` raises :class:`LinkDown` when the
peer is gone (a TCP close); the link then calls :meth:`Transport.reconnect` until it
answers True. A TCP client retries its first connection until the link's deadline, since
the vehicle may not be listening yet. UDP in ``udpin`` mode replies to whoever sent last,
as MAVProxy's udpin does. Serial needs pyserial, imported only for a serial link.

Threading: owned by the link's I/O thread, except :meth:`Transport.write`, which the
link calls under its send lock from any thread.
"""

from __future__ import annotations

import contextlib
import errno
import socket
import time
from typing import Protocol

from agent.errors import PlantError
from bridge._mavlink_uri import LinkSpec

__all__ = ["LinkDown", "Serial", "Tcp", "Transport", "Udp", "open_transport"]


class LinkDown(Exception):
    """The transport lost its peer (TCP closed); the thread tries to reconnect."""


class Transport(Protocol):
    def fileno(self) -> int: ...

    def read(self) -> bytes: ...

    def write(self, data: bytes) -> None: ...

    def reconnect(self) -> bool: ...

    def close(self) -> None: ...


class Tcp:
    def __init__(self, host: str, port: int, deadline: float) -> None:
        self.addr = (host, port)
        last: OSError | None = None
        while True:
            try:
                self.sock = socket.create_connection(self.addr, timeout=1.0)
                break
            except OSError as exc:  # the vehicle may not be listening yet
                last = exc
                if time.monotonic() > deadline:
                    raise PlantError(f"cannot connect to tcp {host}:{port}: "
                                     f"{last.strerror or last}") from None
                time.sleep(0.2)
        self._setup()

    def _setup(self) -> None:
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data = self.sock.recv(65536)
        except BlockingIOError:
            return b""
        except OSError as exc:
            raise LinkDown(str(exc)) from None
        if not data:
            raise LinkDown("closed by the vehicle")
        return data

    def write(self, data: bytes) -> None:
        try:
            self.sock.sendall(data)
        except (BlockingIOError, InterruptedError):
            pass  # a full send buffer: this frame is lost, the stream goes on
        except OSError as exc:
            if exc.errno not in (errno.EPIPE, errno.ECONNRESET, errno.EBADF):
                raise

    def reconnect(self) -> bool:
        with contextlib.suppress(OSError):
            self.sock.close()
        try:
            self.sock = socket.create_connection(self.addr, timeout=0.5)
        except OSError:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            return False
        self._setup()
        return True

    def close(self) -> None:
        self.sock.close()


class Udp:
    def __init__(self, host: str, port: int, listen: bool) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.peer: tuple[str, int] | None = None
        try:
            if listen:
                self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
                self.sock.bind((host, port))
            else:
                self.peer = (socket.gethostbyname(host), port)
                self.sock.bind(("0.0.0.0" if host not in ("127.0.0.1", "localhost") else
                                "127.0.0.1", 0))
        except OSError as exc:
            self.sock.close()
            raise PlantError(f"cannot open udp {host}:{port}: {exc.strerror or exc}") from None
        self.listen = listen
        self.sock.setblocking(False)

    def fileno(self) -> int:
        return self.sock.fileno()

    def read(self) -> bytes:
        try:
            data, addr = self.sock.recvfrom(65536)
        except (BlockingIOError, ConnectionRefusedError):
            return b""
        if self.listen:
            self.peer = addr  # reply to whoever sent last, as MAVProxy's udpin does
        return data

    def write(self, data: bytes) -> None:
        if self.peer is not None:
            with contextlib.suppress(BlockingIOError, ConnectionRefusedError):
                self.sock.sendto(data, self.peer)

    def reconnect(self) -> bool:
        return True

    def close(self) -> None:
        self.sock.close()


class Serial:
    def __init__(self, device: str, baud: int) -> None:
        try:
            import serial  # type: ignore[import-untyped]  # pyserial, only for serial links
        except ModuleNotFoundError:
            raise PlantError("mavlink+serial needs pyserial (pip install pyserial)") from None
        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0.1)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise PlantError(f"cannot open serial {device}: {exc}") from None
        self._errors: tuple[type[BaseException], ...] = (serial.SerialException, OSError)

    def fileno(self) -> int:
        return int(self.port.fileno())

    def read(self) -> bytes:
        try:
            return bytes(self.port.read(max(1, self.port.in_waiting)))
        except self._errors as exc:
            raise LinkDown(str(exc)) from None

    def write(self, data: bytes) -> None:
        with contextlib.suppress(*self._errors):
            self.port.write(data)

    def reconnect(self) -> bool:
        return False

    def close(self) -> None:
        self.port.close()


def open_transport(spec: LinkSpec, deadline: float) -> Transport:
    if spec.transport == "tcp":
        return Tcp(spec.host, spec.port, deadline)
    if spec.transport in ("udpin", "udpout"):
        return Udp(spec.host, spec.port, listen=spec.transport == "udpin")
    return Serial(spec.device, spec.baud)

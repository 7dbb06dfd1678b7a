"""Where the vehicle is and how to reach it: connection strings as pymavlink / MAVProxy users
write them, and the asyncio byte transports behind them.

==============================  ==============================================================
``tcp:HOST:PORT``               TCP client (SITL's ``--serial0 tcp:0``, mavlink-router's TCP)
``udpin:ADDR:PORT``             bind and listen; replies go to the last sender (``udp:`` too)
``udpout:HOST:PORT``            send to HOST:PORT and accept its replies
``/dev/ttyUSB0[,BAUD]``         serial port, raw 8N1, default 115200 baud (``serial:`` prefix
                                optional)
==============================  ==============================================================

A transport moves bytes and nothing else: it never blocks the event loop (a non-blocking
socket or tty of its own, read by ``loop.add_reader``'s callback or, paced, by its period's
timer) and reports the end of the connection by raising :class:`TransportClosed` from
:meth:`Transport.recv`.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import errno
import logging
import math
import os
import re
import socket
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

log = logging.getLogger(__name__)

Kind = Literal["tcp", "udpin", "udpout", "serial"]
DEFAULT_BAUD = 115200
_BAUDS = (1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 500000, 576000,
          921600, 1000000, 1500000, 2000000, 3000000)
_MAX_INBOX_BYTES = 1 << 20  # pause reading (TCP) / drop (UDP, serial) beyond this backlog
_RECV_BYTES = 65536  # one TCP read at most (a MAVLink frame is at most 280 bytes)
_SERIAL_READ_BYTES = 4096
_UDP_RCVBUF_BYTES = 4 << 20  # asked for; the kernel caps it at net.core.rmem_max
_UDP_DATAGRAM_COST_BYTES = 1024  # of the receive buffer, a short datagram held
_MAX_OUTBOX_BYTES = 1 << 18  # TCP, serial: drop writes beyond this unsent backlog


class EndpointError(ValueError):
    """A connection string that cannot be used; ``text`` is what was given."""

    def __init__(self, text: str, problem: str) -> None:
        super().__init__(f"bad connection {text!r}: {problem}")
        self.text = text
        self.problem = problem


class TransportClosed(ConnectionError):
    """The transport ended: TCP EOF or reset, serial device gone, or closed by us."""


@dataclass(frozen=True)
class Endpoint:
    """A parsed connection string; ``str()`` gives it back in canonical form."""

    kind: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = DEFAULT_BAUD

    @property
    def is_stream(self) -> bool:
        """True when the transport itself tells us it ended (TCP); datagram and serial links
        are judged lost by the vehicle falling silent."""
        return self.kind == "tcp"

    def __str__(self) -> str:
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"{self.kind}:{host}:{self.port}"


_HOSTPORT = re.compile(r"^(?:\[(?P<v6>[0-9A-Fa-f:.]+)\]|(?P<host>[^:\s\[\]]+)):(?P<port>\d+)$")


def parse_endpoint(text: str) -> Endpoint:
    """Parse ``tcp:HOST:PORT``, ``udpin:ADDR:PORT`` (alias ``udp:``), ``udpout:HOST:PORT`` or a
    serial device ``/dev/ttyX[,BAUD]`` (also ``serial:/dev/ttyX:BAUD``).

    Raises :class:`EndpointError` with a one-line reason.
    """
    raw = text
    text = text.strip()
    if not text:
        raise EndpointError(raw, "empty; expected e.g. tcp:127.0.0.1:5760 or /dev/ttyUSB0,57600")
    scheme, sep, rest = text.partition(":")
    scheme = scheme.lower()
    if scheme == "serial" and sep:
        device, _, baud = rest.rpartition(":") if re.search(r":\d+$", rest) else (rest, "", "")
        return _serial(raw, device, baud)
    if text.startswith("/"):
        device, _, baud = text.partition(",")
        return _serial(raw, device, baud)
    kinds: dict[str, Kind] = {"tcp": "tcp", "udpin": "udpin", "udp": "udpin", "udpout": "udpout"}
    if not sep or scheme not in kinds:
        raise EndpointError(raw, "expected tcp:HOST:PORT, udpin:ADDR:PORT, udpout:HOST:PORT "
                                 "or a serial device /dev/ttyX[,BAUD]")
    m = _HOSTPORT.match(rest)
    if not m:
        raise EndpointError(raw, f"expected {scheme}:HOST:PORT")
    host = m.group("v6") or m.group("host")
    port = int(m.group("port"))
    if not 1 <= port <= 65535:
        raise EndpointError(raw, f"port {port} is not in 1..65535")
    return Endpoint(kinds[scheme], host=host, port=port)


def _serial(raw: str, device: str, baud_text: str) -> Endpoint:
    if not device.startswith("/") or device.endswith("/"):
        raise EndpointError(raw, "a serial device is a path such as /dev/ttyUSB0")
    baud = DEFAULT_BAUD
    if baud_text:
        if not baud_text.isdigit():
            raise EndpointError(raw, f"baud rate {baud_text!r} is not a number")
        baud = int(baud_text)
        if baud not in _BAUDS:
            raise EndpointError(raw, f"baud rate {baud} is not a standard rate "
                                     f"({', '.join(map(str, _BAUDS[4:10]))}, ...)")
    return Endpoint("serial", device=device, baud=baud)


# --- transports ------------------------------------------------------------------------------

class _Inbox:
    """Received chunks waiting for :meth:`Transport.recv`, and how the transport ended."""

    def __init__(self) -> None:
        self.chunks: collections.deque[bytes] = collections.deque()
        self.size = 0
        self.dropped_bytes = 0
        self.closed: BaseException | None = None
        self._ready = asyncio.Event()
        self.sink: Callable[[bytes], None] | None = None  # Transport.deliver_to

    def put(self, data: bytes) -> None:
        if self.closed is None and data:
            if self.sink is not None:
                self.sink(data)
                return
            self.chunks.append(data)
            self.size += len(data)
            self._ready.set()

    def close(self, exc: BaseException | None) -> None:
        if self.closed is None:
            self.closed = exc if exc is not None else TransportClosed("connection closed")
        self._ready.set()

    async def get(self) -> bytes:
        while not self.chunks:
            if self.closed is not None:
                raise TransportClosed(str(self.closed)) from self.closed
            self._ready.clear()
            await self._ready.wait()
        data = b"".join(self.chunks)
        self.chunks.clear()
        self.size = 0
        return data


class Transport:
    """Bytes in and out of one connection. :meth:`recv` waits for data and raises
    :class:`TransportClosed` at the end; :meth:`write` never blocks (it buffers or drops)."""

    max_pace_s = 0.0  # how long this kind of connection can hold bytes back unread, unharmed

    def __init__(self, endpoint: Endpoint) -> None:
        self.endpoint = endpoint
        self._inbox = _Inbox()
        self._pace_s = 0.0
        self._held: asyncio.TimerHandle | None = None
        self._next_read_s = -math.inf  # the event loop's clock

    def pace(self, period_s: float) -> None:
        """Read at most once every ``period_s`` (0: as the bytes arrive; a period over
        :attr:`max_pace_s` in equal parts of at most that). Between two reads what arrives
        waits in the kernel's buffer, and the process is woken once a period instead of once
        a chunk: on this machine a wake-up costs some 100 µs of CPU, ten messages' worth.
        With :meth:`deliver_to` only: the period's timer then reads what waits itself, no
        reader registered in between (no second wake-up, and no poll of the descriptor, for
        the read)."""
        if period_s <= 0 or self.max_pace_s <= 0:
            self._pace_s = 0.0
        else:
            self._pace_s = period_s / max(1, math.ceil(period_s / self.max_pace_s))
        if self._pace_s <= 0 and self._held is not None:
            self._held.cancel()
            self._let_read()

    def _drained(self) -> None:
        """A read took all that waited (it did not fill its buffer): paced, the next read
        waits until the period since the last one is over."""
        if self._pace_s > 0 and self._held is None and self._inbox.sink is not None \
                and not self.closed:
            loop = asyncio.get_running_loop()
            self._pause_reading()
            self._held = loop.call_at(max(self._next_read_s, loop.time()), self._let_read)

    def _let_read(self) -> None:
        self._held = None
        self._next_read_s = asyncio.get_running_loop().time() + self._pace_s
        if self._pace_s > 0 and self._inbox.sink is not None and not self.closed:
            self._read_waiting()  # all of it: drained, the next read is timed (_drained)
        if self._held is None and not self.closed:
            self._resume_reading()  # as the bytes come (unpaced, or more than a read took)

    def _read_waiting(self) -> None:
        """Read what waits now, as the reader callback does when the descriptor is ready."""

    def _pause_reading(self) -> None:
        pass

    def _resume_reading(self) -> None:
        pass

    async def recv(self) -> bytes:
        data = await self._inbox.get()
        self._after_recv()
        return data

    def _after_recv(self) -> None:
        pass

    def deliver_to(self, sink: Callable[[bytes], None]) -> None:
        """From now on hand every chunk received to ``sink`` at once, in the transport's own
        callback (no task woken per chunk: on a loaded machine every wake-up costs tens of µs
        of CPU), what waited first; :meth:`wait_closed` then waits for the end."""
        inbox = self._inbox
        if inbox.chunks:
            data = b"".join(inbox.chunks)
            inbox.chunks.clear()
            inbox.size = 0
            self._after_recv()
            sink(data)
        inbox.sink = sink

    async def wait_closed(self) -> str:
        """Until the connection ends; why it did."""
        inbox = self._inbox
        while inbox.closed is None:
            inbox._ready.clear()
            await inbox._ready.wait()
        return str(inbox.closed)

    @property
    def closed(self) -> bool:
        return self._inbox.closed is not None

    def write(self, data: bytes) -> None:
        raise NotImplementedError

    def close(self) -> None:
        self._inbox.close(TransportClosed("closed"))
        if self._held is not None:
            self._held.cancel()
            self._held = None

    def end(self, reason: str) -> None:
        """Declare the connection over for ``reason`` (what :meth:`recv` raises next)."""
        self._inbox.close(TransportClosed(reason))


class _FdTransport(Transport):
    """A non-blocking descriptor of our own (a TCP socket's, a tty), driven by the event
    loop's reader and writer callbacks: one read of at most ``_read_bytes`` a callback, what
    could not be written at once sent as the descriptor takes it (up to ``_MAX_OUTBOX_BYTES``
    waiting, dropped beyond: a peer that stopped reading)."""

    _read_bytes = _SERIAL_READ_BYTES

    def __init__(self, endpoint: Endpoint, fd: int, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(endpoint)
        self._fd = fd
        self._loop = loop
        self._outbox = bytearray()
        self._writing = False
        loop.add_reader(fd, self._on_readable)

    def _pause_reading(self) -> None:
        if self._fd >= 0:
            self._loop.remove_reader(self._fd)

    def _resume_reading(self) -> None:
        if self._fd >= 0:
            self._loop.add_reader(self._fd, self._on_readable)

    def _read_waiting(self) -> None:
        self._on_readable()

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, self._read_bytes)
        except (BlockingIOError, InterruptedError):
            self._drained()
            return
        except OSError as exc:  # a reset connection; EIO when a USB adapter is unplugged
            self._fail(self._lost(exc))
            return
        if not data:
            self._fail(self._ended())
            return
        self._received(data)
        if len(data) < self._read_bytes:
            self._drained()

    def _received(self, data: bytes) -> None:
        if self._inbox.size > _MAX_INBOX_BYTES:
            self._inbox.dropped_bytes += len(data)
        else:
            self._inbox.put(data)

    def _lost(self, exc: OSError) -> TransportClosed:
        raise NotImplementedError  # why the connection ended on ``exc``

    def _ended(self) -> TransportClosed:
        raise NotImplementedError  # why it ended on an end of file

    def write(self, data: bytes) -> None:
        if self.closed:
            raise TransportClosed(f"{self.endpoint} is closed")
        if len(self._outbox) + len(data) > _MAX_OUTBOX_BYTES:
            log.warning("%s: output backlog full, dropping %d bytes", self.endpoint, len(data))
            return
        self._outbox += data
        self._flush()

    def _flush(self) -> None:
        try:
            while self._outbox:
                n = os.write(self._fd, self._outbox)
                del self._outbox[:n]
        except BlockingIOError:
            pass
        except OSError as exc:  # EPIPE, ECONNRESET, EIO
            self._fail(self._lost(exc))
            return
        if self._outbox and not self._writing:
            self._loop.add_writer(self._fd, self._flush)
            self._writing = True
        elif not self._outbox and self._writing:
            self._loop.remove_writer(self._fd)
            self._writing = False

    def _fail(self, exc: BaseException) -> None:
        self._inbox.close(exc)
        self._release()

    def _release(self) -> None:
        if self._fd >= 0:
            self._loop.remove_reader(self._fd)
            if self._writing:
                self._loop.remove_writer(self._fd)
            os.close(self._fd)
            self._fd = -1

    def close(self) -> None:
        super().close()
        self._release()


class TcpTransport(_FdTransport):
    """A connected TCP socket's descriptor (``socket.detach``: ours to read, write and
    close). A read takes up to 64 KiB into one new bytes (asyncio's protocol allocates 256 KiB
    a read, some 40 µs here); beyond ``_MAX_INBOX_BYTES`` unread (no consumer of
    :meth:`deliver_to`) reading stops and the sender waits (TCP flow control)."""

    max_pace_s = math.inf  # the sender waits while the socket is full (TCP flow control)
    _read_bytes = _RECV_BYTES

    def __init__(self, endpoint: Endpoint, sock: socket.socket,
                 loop: asyncio.AbstractEventLoop) -> None:
        self._held_back = False  # the inbox over its bound: reading stopped until recv
        super().__init__(endpoint, sock.detach(), loop)

    def _received(self, data: bytes) -> None:
        self._inbox.put(data)
        if self._inbox.size > _MAX_INBOX_BYTES and not self._held_back:
            self._held_back = True
            self._pause_reading()

    def _after_recv(self) -> None:
        if self._held_back:
            self._held_back = False
            self._resume_reading()

    def _resume_reading(self) -> None:
        if not self._held_back:
            super()._resume_reading()

    def _lost(self, exc: OSError) -> TransportClosed:
        return TransportClosed(f"connection lost: {exc}")

    def _ended(self) -> TransportClosed:
        return TransportClosed("connection closed by the peer (EOF)")


class UdpTransport(Transport):
    """A non-blocking UDP socket of our own, read by the event loop's reader callback: one
    callback reads every datagram waiting (asyncio's datagram transport reads one a wake-up),
    and paced (:meth:`Transport.pace`) they wait in the socket's receive buffer meanwhile. A
    datagram held there takes some 1 KiB of it however short (830 B measured for a 40-byte one,
    256 in the default 208 KiB), and UDP has no flow control: the period is bounded by what the
    buffer holds at the rate datagrams come (:attr:`max_pace_s`, measured), a quarter of it."""

    def __init__(self, endpoint: Endpoint, sock: socket.socket,
                 loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(endpoint)
        self._sock = sock
        self._loop = loop
        self._reply_to_sender = endpoint.kind == "udpin"
        self._peer: tuple[str, int] | None = None if self._reply_to_sender \
            else (endpoint.host, endpoint.port)
        with contextlib.suppress(OSError):  # the kernel caps it at net.core.rmem_max
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, _UDP_RCVBUF_BYTES)
        rcvbuf = sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF)  # (Linux: twice that
        self._capacity = max(1, rcvbuf // _UDP_DATAGRAM_COST_BYTES)  # asked) datagrams held
        self.max_pace_s = 0.0  # not paced until the datagrams' rate is known
        self._asked_pace_s = 0.0
        self._window_s, self._window_n = loop.time(), 0
        loop.add_reader(sock.fileno(), self._on_readable)

    def pace(self, period_s: float) -> None:
        self._asked_pace_s = period_s
        super().pace(period_s)

    @property
    def peer(self) -> tuple[str, int] | None:
        """Where datagrams go: the last sender (udpin) or the fixed remote (udpout)."""
        return self._peer

    @property
    def local_address(self) -> tuple[str, int]:
        addr = self._sock.getsockname()
        return (str(addr[0]), int(addr[1]))

    def _pause_reading(self) -> None:
        if self._sock.fileno() >= 0:
            self._loop.remove_reader(self._sock.fileno())

    def _resume_reading(self) -> None:
        if self._sock.fileno() >= 0:
            self._loop.add_reader(self._sock.fileno(), self._on_readable)

    def _read_waiting(self) -> None:
        self._on_readable()

    def _on_readable(self) -> None:
        chunks: list[bytes] = []
        addr = None
        for _ in range(self._capacity):  # what was held, and no more (a sender may not stop)
            try:
                data, addr = self._sock.recvfrom(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                break
            except OSError as exc:  # ICMP port unreachable and friends: nobody listens (yet);
                log.debug("udp: %s", exc)  # the vehicle's silence decides the link is lost
                break
            chunks.append(data)
        if self._reply_to_sender and addr is not None and addr != self._peer:
            log.debug("udpin: replying to %s:%s", *addr[:2])
            self._peer = addr
        if chunks:
            data = b"".join(chunks)  # (MAVLink frames delimit themselves: one stream)
            if self._inbox.size > _MAX_INBOX_BYTES:
                self._inbox.dropped_bytes += len(data)
            else:
                self._inbox.put(data)
        self._measure_rate(len(chunks))
        if len(chunks) < self._capacity:
            self._drained()

    def _measure_rate(self, datagrams: int) -> None:
        """The datagrams' rate over the last second or more, and the read period it allows."""
        self._window_n += datagrams
        elapsed_s = self._loop.time() - self._window_s
        if elapsed_s >= 1.0:
            rate_hz = self._window_n / elapsed_s
            self.max_pace_s = 0.25 * self._capacity / max(rate_hz, 1.0)
            self._window_s, self._window_n = self._loop.time(), 0
            if self._asked_pace_s > 0:
                super().pace(self._asked_pace_s)

    def write(self, data: bytes) -> None:
        if self.closed:
            raise TransportClosed("socket closed")
        if self._peer is None:
            return  # nobody has spoken yet: nowhere to send
        try:
            if self._reply_to_sender:
                self._sock.sendto(data, self._peer)
            else:
                self._sock.send(data)  # (connected to the remote, its address resolved)
        except (BlockingIOError, InterruptedError):
            log.debug("udp: send buffer full, %d bytes dropped", len(data))
        except OSError as exc:  # refused (nobody listens yet), unreachable: UDP is lossy
            log.debug("udp: %s", exc)

    def close(self) -> None:
        super().close()
        if self._sock.fileno() >= 0:
            self._loop.remove_reader(self._sock.fileno())
            self._sock.close()


class SerialTransport(_FdTransport):
    """A tty in raw mode (:func:`_open_serial_fd`); beyond ``_MAX_INBOX_BYTES`` unread,
    what comes is dropped (a serial line has no flow control here)."""

    def __init__(self, endpoint: Endpoint, fd: int, loop: asyncio.AbstractEventLoop) -> None:
        super().__init__(endpoint, fd, loop)
        # the tty's input buffer is 4 KiB: at most 2 KiB of the line's bytes held back
        self.max_pace_s = 2048 * 10 / (endpoint.baud or DEFAULT_BAUD)

    def _lost(self, exc: OSError) -> TransportClosed:
        return TransportClosed(f"{self.endpoint.device}: {exc.strerror}")

    def _ended(self) -> TransportClosed:
        return TransportClosed(f"{self.endpoint.device}: end of file")


def _open_serial_fd(device: str, baud: int) -> int:
    """Open a tty raw 8N1 at ``baud``, non-blocking (termios; no pyserial)."""
    import termios
    import tty

    speed = getattr(termios, f"B{baud}", None)
    if speed is None:
        raise OSError(errno.EINVAL, f"{baud} baud is not supported here", device)
    fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    try:
        if not os.isatty(fd):
            raise OSError(errno.ENOTTY, "not a terminal device", device)
        tty.setraw(fd)
        attrs = termios.tcgetattr(fd)
        attrs[2] = (attrs[2] | termios.CLOCAL | termios.CREAD) & ~termios.CRTSCTS
        attrs[4] = attrs[5] = speed  # ispeed, ospeed
        termios.tcsetattr(fd, termios.TCSANOW, attrs)
        termios.tcflush(fd, termios.TCIOFLUSH)
    except termios.error as exc:  # not an OSError: make it one
        os.close(fd)
        code, text = exc.args if len(exc.args) == 2 else (errno.EIO, str(exc))
        raise OSError(code, text, device) from exc
    except BaseException:
        os.close(fd)
        raise
    return fd


async def open_transport(endpoint: Endpoint, *, connect_timeout_s: float = 5.0) -> Transport:
    """Open the connection described by ``endpoint``; raises ``OSError`` (including
    ``TimeoutError``) when it cannot."""
    loop = asyncio.get_running_loop()
    if endpoint.kind == "tcp":
        async with asyncio.timeout(connect_timeout_s):
            return TcpTransport(endpoint, await _connect_tcp(endpoint.host, endpoint.port),
                                loop)
    if endpoint.kind in ("udpin", "udpout"):
        listen = endpoint.kind == "udpin"
        family, _, _, _, addr = (await loop.getaddrinfo(
            endpoint.host, endpoint.port, type=socket.SOCK_DGRAM))[0]
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.setblocking(False)
            if listen:
                sock.bind(addr)
            else:
                sock.connect(addr)  # its replies only, as asyncio's remote_addr did
        except OSError:
            sock.close()
            raise
        return UdpTransport(endpoint, sock, loop)
    fd = _open_serial_fd(endpoint.device, endpoint.baud)
    return SerialTransport(endpoint, fd, loop)


async def _connect_tcp(host: str, port: int) -> socket.socket:
    """A non-blocking TCP socket connected to the first of ``host``'s addresses that answers
    (Nagle off, as asyncio sets it: a frame goes when written); the last one's error if none
    does."""
    loop = asyncio.get_running_loop()
    error: OSError | None = None
    for family, kind, proto, _, addr in await loop.getaddrinfo(host, port,
                                                               type=socket.SOCK_STREAM):
        sock = socket.socket(family, kind, proto)
        try:
            sock.setblocking(False)
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            await loop.sock_connect(sock, addr)
            return sock
        except OSError as exc:
            sock.close()
            error = exc
        except BaseException:
            sock.close()
            raise
    raise error or OSError(errno.EADDRNOTAVAIL, f"no address for {host}")

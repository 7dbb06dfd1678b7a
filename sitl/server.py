"""Drivers of the :class:`~sitl.autopilot.Simulator`: live endpoints and the tlog writer.

- :func:`generate_tlog` runs the simulated clock as fast as the CPU allows and writes what a
  ground station asking for the scenario's rates would have recorded (MAVProxy's format: every
  packet preceded by its UNIX time in µs as a big-endian uint64), plus the truth as JSON.
- :class:`SimServer` paces the simulated clock to the wall clock × speedup and serves it on a
  TCP port (several clients at once, each gets every packet) or sends it to a UDP address and
  accepts commands coming back (``udpout:``), like ``ardurover`` SITL; with link faults
  (:mod:`sitl.faults`: the scenario's ``[faults]`` or ``faults=``) between it and its peers.
- :class:`BackgroundServer` runs a SimServer on its own event loop in a thread (tests, demos).
"""

from __future__ import annotations

import asyncio
import json
import logging
import struct
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self, TypeVar

from companion.ardupilot import atomic_write_text
from sitl.autopilot import TELEMETRY, Outgoing, Simulator
from sitl.faults import LinkFaults
from sitl.scenario import FaultConfig, Scenario, load_scenario

log = logging.getLogger(__name__)
T = TypeVar("T")

TLOG_STAMP = struct.Struct(">Q")
TLOG_CHUNK_S = 10.0  # simulated seconds per vectorised step when writing a tlog
LIVE_MAX_CHUNK_S = 2.0  # largest step of the live loop before it yields to I/O
TICK_S = 0.01  # wall-clock pace of the live loop
MAX_CLIENT_BUFFER = 4 << 20  # bytes queued for a slow TCP client before packets are dropped


class EndpointError(ValueError):
    """An endpoint string that is not ``tcp:HOST:PORT`` or ``udpout:HOST:PORT``."""


@dataclass(frozen=True)
class Endpoint:
    kind: str  # "tcp" (listen) or "udpout" (send to)
    host: str
    port: int

    def __str__(self) -> str:
        return f"{self.kind}:{self.host}:{self.port}"


def parse_endpoint(text: str, kinds: tuple[str, ...] = ("tcp", "udpout")) -> Endpoint:
    """``tcp:127.0.0.1:5760`` (listen) or ``udpout:127.0.0.1:14550`` (send to)."""
    parts = text.split(":")
    kind = {"tcpin": "tcp"}.get(parts[0], parts[0])
    if len(parts) != 3 or kind not in kinds or not parts[2].isdigit() or int(parts[2]) > 65535:
        raise EndpointError(f"bad endpoint {text!r}: expected "
                            + " or ".join(f"{k}:HOST:PORT" for k in kinds))
    return Endpoint(kind, parts[1] or "127.0.0.1", int(parts[2]))


def _as_scenario(scenario: Scenario | str | Path) -> Scenario:
    return scenario if isinstance(scenario, Scenario) else load_scenario(scenario)


# --- tlog ------------------------------------------------------------------------------------

class TlogWriter:
    """Appends time-stamped packets to a tlog file (MAVProxy's layout)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh: BinaryIO = open(self.path, "wb")  # noqa: SIM115 (closed by close())
        self.packets = 0

    def write(self, packets: Iterable[Outgoing]) -> None:
        chunk = [TLOG_STAMP.pack(t) + p for t, p in packets]
        self.packets += len(chunk)
        self._fh.write(b"".join(chunk))

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def truth_path(tlog_path: str | Path) -> Path:
    """``run.tlog`` -> ``run.truth.json``."""
    p = Path(tlog_path)
    stem = p.name.removesuffix(".tlog")
    return p.with_name(stem + ".truth.json")


def request_logging_rates(sim: Simulator, rate_hz: float, gps_rate_hz: float) -> None:
    """What a ground station recording for the companion asks for: mag and attitude at
    ``rate_hz``, GPS and position at ``gps_rate_hz``, SYSTEM_TIME at 1 Hz, all parameters."""
    for name in ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE"):
        sim.set_message_interval(TELEMETRY[name], 1e6 / rate_hz)
    for name in ("GPS_RAW_INT", "GLOBAL_POSITION_INT"):
        sim.set_message_interval(TELEMETRY[name], 1e6 / gps_rate_hz)
    sim.set_message_interval(TELEMETRY["SYSTEM_TIME"], 1e6)
    sim.request_param_list()


def generate_tlog(scenario: Scenario | str | Path, path: str | Path, duration_s: float,
                  seed: int = 0, rate_hz: float | None = None) -> dict[str, Any]:
    """Write ``path`` (tlog) and ``<path minus .tlog>.truth.json``; return the truth dict."""
    sc = _as_scenario(scenario)
    rate = float(rate_hz) if rate_hz is not None else sc.rate_hz
    sim = Simulator(sc, seed=seed)
    request_logging_rates(sim, rate, sc.gps.rate_hz)
    end_s = float(duration_s)
    with TlogWriter(path) as writer:
        while end_s - sim.elapsed_s >= 1e-6:  # the simulator steps whole microseconds
            writer.write(sim.advance(min(TLOG_CHUNK_S, end_s - sim.elapsed_s)))
        packets = writer.packets
    truth = sim.truth()
    truth.update({"duration_s": end_s, "rate_hz": rate, "tlog": str(path), "packets": packets})
    atomic_write_text(truth_path(path), json.dumps(truth, indent=2) + "\n")
    log.info("wrote %s: %d packets, %.0f s of %s", path, packets, end_s, sc.name)
    return truth


# --- live ------------------------------------------------------------------------------------

class _UdpOut(asyncio.DatagramProtocol):
    def __init__(self, server: SimServer) -> None:
        self._server = server
        self._mav = server.sim.new_parser()  # checks signatures when the vehicle signs

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        self._server._handle(self._mav.parse_buffer(data))

    def error_received(self, exc: Exception) -> None:  # nobody listening (yet): keep sending
        log.debug("udp: %s", exc)


class SimServer:
    """Serve a simulator live: ``async with SimServer(sim, endpoint=...) as s: await s.run()``."""

    def __init__(self, sim: Simulator, *, endpoint: Endpoint, speedup: float = 1.0,
                 tlog: str | Path | None = None, faults: FaultConfig | None = None) -> None:
        if speedup <= 0:
            raise ValueError("speedup must be positive")
        self.sim, self.endpoint, self.speedup = sim, endpoint, float(speedup)
        fc = sim.scenario.faults if faults is None else faults
        self.faults = LinkFaults(fc, seed=sim.seed) if fc.active else None
        self._down = False  # an outage of the faults is on
        self._clock0_s = 0.0  # loop time the faults' clock counts from
        self.port = endpoint.port
        self._tlog_path = tlog
        self._tlog: TlogWriter | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._tcp: asyncio.Server | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self.dropped = 0

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        self._clock0_s = loop.time()
        self.sim.update_signing_timestamp(time.time())
        if self.endpoint.kind == "tcp":
            self._tcp = await asyncio.start_server(self._client, self.endpoint.host,
                                                   self.endpoint.port)
            self.port = self._tcp.sockets[0].getsockname()[1]
            log.info("listening on tcp:%s:%d", self.endpoint.host, self.port)
        else:
            self._udp, _ = await loop.create_datagram_endpoint(
                lambda: _UdpOut(self), remote_addr=(self.endpoint.host, self.endpoint.port))
            log.info("sending to %s", self.endpoint)
        if self._tlog_path is not None:
            self._tlog = TlogWriter(self._tlog_path)
        return self

    async def __aexit__(self, exc_type: type[BaseException] | None,
                        exc: BaseException | None, tb: TracebackType | None) -> None:
        if self._tcp is not None:
            self._tcp.close()
        for w in list(self._writers):
            w.close()
        for w in list(self._writers):
            try:
                await asyncio.wait_for(w.wait_closed(), 1.0)
            except (TimeoutError, OSError):
                pass
        if self._tcp is not None:
            await self._tcp.wait_closed()
        if self._udp is not None:
            self._udp.close()
        if self._tlog is not None:
            self._tlog.close()

    async def run(self, duration_s: float | None = None,
                  stop: asyncio.Event | None = None) -> None:
        """Advance the simulated clock with the wall clock × speedup until stopped."""
        stop = stop or asyncio.Event()
        loop = asyncio.get_running_loop()
        wall0, sim0 = loop.time(), self.sim.elapsed_s
        while not stop.is_set():
            if self.faults is not None:
                await self._tick_faults()
            self.sim.update_signing_timestamp(time.time())  # signing follows the wall clock
            target = sim0 + (loop.time() - wall0) * self.speedup
            if duration_s is not None:
                target = min(target, duration_s)
            dt = min(target - self.sim.elapsed_s, LIVE_MAX_CHUNK_S)
            if dt > 0:
                self._broadcast(self.sim.advance(dt))
            if duration_s is not None and self.sim.elapsed_s >= duration_s - 1e-9:
                break
            if target - self.sim.elapsed_s > 1e-6:
                await asyncio.sleep(0)  # behind: let I/O run, then catch up
                continue
            try:
                await asyncio.wait_for(stop.wait(), TICK_S)
            except TimeoutError:
                pass

    async def _client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        peer = writer.get_extra_info("peername")
        log.info("client %s connected", peer)
        mav = self.sim.new_parser()  # checks signatures when the vehicle signs
        if self._down:  # came in before the listener closed
            writer.close()
            return
        self._writers.add(writer)
        try:
            while data := await reader.read(65536):
                self._handle(mav.parse_buffer(data))
        except (ConnectionError, OSError):
            pass
        finally:
            self._writers.discard(writer)
            writer.close()
            if self.faults is not None:
                self.faults.forget(writer)
            log.info("client %s gone", peer)

    def _handle(self, messages: list[Any] | None) -> None:
        if self.faults is not None:
            if self._down:
                return  # the link is down: nothing is heard
            messages = self.faults.hear(messages or (), self._now_s())
        for msg in messages or ():
            self.sim.receive(msg)
        self._broadcast(self.sim.advance(0.0))  # answer now, not at the next tick

    def _broadcast(self, packets: list[Outgoing]) -> None:
        if not packets:
            return
        if self._tlog is not None:
            self._tlog.write(packets)
        if self.faults is not None:
            self._send_faulty([p for _, p in packets])
            return
        if self._udp is not None:
            for _, p in packets:
                self._udp.sendto(p)
        data = b"".join(p for _, p in packets)
        for w in list(self._writers):
            if w.is_closing():
                self._writers.discard(w)
            elif w.transport.get_write_buffer_size() > MAX_CLIENT_BUFFER:
                self.dropped += len(packets)  # a slow link loses packets, as a radio would
            else:
                w.write(data)

    # --- link faults (sitl.faults): the sockets side ---------------------------------------

    def _now_s(self) -> float:
        return asyncio.get_running_loop().time() - self._clock0_s

    def disconnect(self, for_s: float) -> None:
        """Take the link down from now for ``for_s`` wall seconds (TCP clients closed and new
        ones refused; UDP silent and deaf), at the next tick."""
        if self.faults is None:
            self.faults = LinkFaults(FaultConfig(), seed=self.sim.seed)
        self.faults.outages.add(self._now_s(), for_s)

    def _send_faulty(self, packets: list[bytes]) -> None:
        assert self.faults is not None
        if self._down:
            return  # what the vehicle sends during an outage is lost
        now = self._now_s()
        if self._udp is not None:
            for p in self.faults.send("udp", packets, now):
                self._udp.sendto(p)
        for w in list(self._writers):
            self._write(w, self.faults.send(w, packets, now))

    def _write(self, w: asyncio.StreamWriter, packets: list[bytes]) -> None:
        if not packets:
            return
        if w.is_closing():
            self._writers.discard(w)
        elif w.transport.get_write_buffer_size() > MAX_CLIENT_BUFFER:
            self.dropped += len(packets)
        else:
            w.write(b"".join(packets))

    async def _tick_faults(self) -> None:
        """Outages begin and end; delayed and held-back packets go out."""
        f, now = self.faults, self._now_s()
        assert f is not None
        if f.down(now) != self._down:
            self._down = not self._down
            log.info("link %s (fault injection)", "down" if self._down else "up")
            if self._down:
                if self._tcp is not None:
                    self._tcp.close()  # refuse new connections
                for w in list(self._writers):
                    w.close()
                    f.forget(w)
                f.forget("udp")
            elif self.endpoint.kind == "tcp":
                try:
                    self._tcp = await asyncio.start_server(self._client, self.endpoint.host,
                                                           self.port)
                except OSError as exc:
                    log.warning("cannot listen again on port %d: %s", self.port, exc)
                    self._down = True  # try again at the next tick
        if self._down:
            return
        if self._udp is not None:
            for p in f.due("udp", now):
                self._udp.sendto(p)
        for w in list(self._writers):
            self._write(w, f.due(w, now))
        heard = f.heard(now)
        for msg in heard:
            self.sim.receive(msg)
        if heard:
            self._broadcast(self.sim.advance(0.0))


class BackgroundServer:
    """A :class:`SimServer` on its own event loop in a daemon thread.

    ``with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=50) as srv:`` then connect
    to ``srv.port``; ``srv.call(fn)`` runs ``fn()`` on the server's thread (safe access to the
    simulator while it runs).
    """

    def __init__(self, sim: Simulator, *, listen: str | None = "tcp:127.0.0.1:0",
                 connect: str | None = None, speedup: float = 1.0,
                 tlog: str | Path | None = None, faults: FaultConfig | None = None) -> None:
        self.sim, self.faults = sim, faults
        self.server: SimServer | None = None  # while it runs; touch it only through call()
        self.endpoint = parse_endpoint(connect) if connect else parse_endpoint(listen or "")
        self.speedup, self.tlog = speedup, tlog
        self.port = self.endpoint.port
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread = threading.Thread(target=self._main, name="sitl-server", daemon=True)

    def _main(self) -> None:
        try:
            asyncio.run(self._serve())
        except BaseException as exc:  # noqa: BLE001 (reported to the starting thread)
            self._error = exc
            self._ready.set()

    async def _serve(self) -> None:
        self._loop, self._stop = asyncio.get_running_loop(), asyncio.Event()
        async with SimServer(self.sim, endpoint=self.endpoint, speedup=self.speedup,
                             tlog=self.tlog, faults=self.faults) as server:
            self.port, self.server = server.port, server
            self._ready.set()
            await server.run(stop=self._stop)

    def __enter__(self) -> Self:
        self._thread.start()
        if not self._ready.wait(10.0):
            raise TimeoutError("simulator server did not start")
        if self._error is not None:
            raise self._error
        return self

    def call(self, fn: Callable[[], T], timeout_s: float = 10.0) -> T:
        assert self._loop is not None

        async def run() -> T:
            return fn()
        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    def __exit__(self, *exc: object) -> None:
        if self._loop is not None and self._stop is not None and self._loop.is_running():
            self._loop.call_soon_threadsafe(self._stop.set)
        self._thread.join(10.0)

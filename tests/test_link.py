"""MavlinkLink and ParamClient against the built-in simulator, over real sockets.

The simulator (sitl.autopilot.Simulator behind sitl.server.BackgroundServer) runs on its own
thread and event loop; the link runs in the test's loop. Where the simulator has no endpoint
of the kind under test (it listens on TCP and sends to UDP), a small relay of real sockets
stands in for mavlink-router: UDP on one side, TCP to the simulator on the other, optionally
dropping a fraction of the MAVLink packets in each direction, or all of them for a while.

Helpers here are shared with tests/test_push.py.
"""

from __future__ import annotations

import asyncio
import contextlib
import functools
import os
import pty
import random
import socket
import time
import tty
from collections.abc import Awaitable, Callable, Iterator
from contextlib import contextmanager
from typing import Any, Self, TypeVar

import numpy as np
import pytest

from companion.link import (
    Endpoint,
    EndpointError,
    LinkError,
    LinkTimeout,
    MavlinkLink,
    ParamClient,
    mavlink,
    parse_endpoint,
)
from sitl.autopilot import Simulator
from sitl.scenario import load_scenario
from sitl.server import BackgroundServer
from helpers.tlog import pack_counted
from helpers.waiting import until

T = TypeVar("T")
SPEEDUP = 20.0  # simulated seconds per wall second: heartbeats every 50 ms
FAST: dict[str, Any] = {"reconnect_backoff_s": (0.05, 0.4), "heartbeat_period_s": 0.2}
RAW_IMU = mavlink.MAVLINK_MSG_ID_RAW_IMU


# ---- the simulator and real-socket plumbing --------------------------------------------------

class RecordingSimulator(Simulator):
    """The project's simulator, remembering what it heard (type, system, component, message)."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.heard: list[tuple[str, int, int, Any]] = []
        self.on_receive: Callable[[Any], None] | None = None

    def receive(self, msg: Any) -> None:
        self.heard.append((msg.get_type(), msg.get_srcSystem(), msg.get_srcComponent(), msg))
        super().receive(msg)
        if self.on_receive is not None:
            self.on_receive(msg)


def make_sim(**scenario_changes: Any) -> RecordingSimulator:
    import dataclasses

    scenario = dataclasses.replace(load_scenario("calm_turn"), **scenario_changes)
    return RecordingSimulator(scenario, seed=3)


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def run(coro: Awaitable[T], timeout_s: float = 25.0) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(bounded())


def split_frames(buf: bytearray) -> list[bytes]:
    """Whole MAVLink 1/2 frames off the front of a byte stream (the rest stays in ``buf``)."""
    out = []
    while buf:
        starts = [i for i in (buf.find(0xFD), buf.find(0xFE)) if i >= 0]
        if not starts:
            buf.clear()
            break
        del buf[:min(starts)]
        if len(buf) < 3:
            break
        n = 12 + buf[1] + (13 if buf[2] & 0x01 else 0) if buf[0] == 0xFD else 8 + buf[1]
        if len(buf) < n:
            break
        out.append(bytes(buf[:n]))
        del buf[:n]
    return out


def frame_msgid(frame: bytes) -> int:
    return frame[7] | frame[8] << 8 | frame[9] << 16 if frame[0] == 0xFD else frame[5]


class Relay:
    """UDP (listens; replies to the last sender) <-> TCP client of the simulator.

    ``loss`` drops that fraction of MAVLink packets in each direction (seeded);
    ``blackout(s)`` drops everything for ``s`` seconds.
    """

    def __init__(self, sim_port: int, *, loss: float = 0.0, seed: int = 1) -> None:
        self.sim_port, self.loss = sim_port, loss
        self.rng = random.Random(seed)
        self.udp_port = 0
        self.passed = self.dropped = 0
        self.to_sim: list[int] = []  # message ids that reached the simulator
        self.on_to_sim: Callable[[int], None] | None = None
        self._blackout_until = 0.0
        self._peer: tuple[str, int] | None = None
        self._udp: asyncio.DatagramTransport | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task[None] | None = None

    def blackout(self, seconds: float) -> None:
        self._blackout_until = time.monotonic() + seconds

    def _keep(self) -> bool:
        if time.monotonic() < self._blackout_until or self.rng.random() < self.loss:
            self.dropped += 1
            return False
        self.passed += 1
        return True

    async def __aenter__(self) -> Self:
        loop = asyncio.get_running_loop()
        reader, self._writer = await asyncio.open_connection("127.0.0.1", self.sim_port)
        relay = self

        class Udp(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
                relay._peer = addr
                for frame in split_frames(bytearray(data)):
                    if relay._keep() and relay._writer is not None:
                        relay.to_sim.append(frame_msgid(frame))
                        relay._writer.write(frame)
                        if relay.on_to_sim is not None:
                            relay.on_to_sim(frame_msgid(frame))

        self._udp, _ = await loop.create_datagram_endpoint(Udp, local_addr=("127.0.0.1", 0))
        self.udp_port = self._udp.get_extra_info("sockname")[1]

        async def pump() -> None:
            buf = bytearray()
            while data := await reader.read(65536):
                buf += data
                for frame in split_frames(buf):
                    if self._peer is not None and self._udp is not None and self._keep():
                        self._udp.sendto(frame, self._peer)

        self._task = asyncio.create_task(pump())
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._task is not None:
            self._task.cancel()
        if self._udp is not None:
            self._udp.close()
        if self._writer is not None:
            self._writer.close()


@contextmanager
def tcp_sim(sim: Simulator | None = None, port: int = 0) -> Iterator[BackgroundServer]:
    with BackgroundServer(sim or make_sim(), listen=f"tcp:127.0.0.1:{port}",
                          speedup=SPEEDUP) as srv:
        yield srv


async def raw_imu_rate_hz(link: MavlinkLink, samples: int = 41) -> float:
    """RAW_IMU rate from the vehicle's own time stamps (time_usec), median of the spacings."""
    stamps: list[int] = []
    with link.subscribe("RAW_IMU") as inbox:
        while len(stamps) < samples:
            stamps.append((await inbox.get()).time_usec)
    return float(1e6 / np.median(np.diff(stamps)))


async def check_vehicle_and_streams(link: MavlinkLink, sim: RecordingSimulator) -> None:
    assert await link.wait_vehicle(5.0) == (1, 1)
    assert link.armed is False
    await until(lambda: any(t == "HEARTBEAT" and (s, c) == (42, 191)
                            for t, s, c, _ in sim.heard), what="our heartbeat at the sim")
    ours = next(m for t, s, c, m in sim.heard if t == "HEARTBEAT" and (s, c) == (42, 191))
    assert ours.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    assert ours.autopilot == mavlink.MAV_AUTOPILOT_INVALID
    assert await link.request_streams({RAW_IMU: 10.0}) == {RAW_IMU: "interval"}
    rate = await raw_imu_rate_hz(link)
    assert rate == pytest.approx(10.0, abs=1.0)


# ---- endpoints -------------------------------------------------------------------------------

@pytest.mark.parametrize("text, expected", [
    ("tcp:127.0.0.1:5760", Endpoint("tcp", host="127.0.0.1", port=5760)),
    ("udpin:0.0.0.0:14550", Endpoint("udpin", host="0.0.0.0", port=14550)),
    ("udp:0.0.0.0:14550", Endpoint("udpin", host="0.0.0.0", port=14550)),
    ("udpout:192.168.1.5:14550", Endpoint("udpout", host="192.168.1.5", port=14550)),
    ("tcp:[::1]:5760", Endpoint("tcp", host="::1", port=5760)),
    ("tcp:localhost:5760", Endpoint("tcp", host="localhost", port=5760)),
    ("/dev/ttyUSB0,57600", Endpoint("serial", device="/dev/ttyUSB0", baud=57600)),
    ("/dev/ttyACM0", Endpoint("serial", device="/dev/ttyACM0", baud=115200)),
    ("serial:/dev/ttyS1:921600", Endpoint("serial", device="/dev/ttyS1", baud=921600)),
    ("  TCP:10.0.0.1:1  ", Endpoint("tcp", host="10.0.0.1", port=1)),
])
def test_parse_endpoint(text: str, expected: Endpoint) -> None:
    assert parse_endpoint(text) == expected
    assert parse_endpoint(str(expected)) == expected  # str() is canonical and parses back


@pytest.mark.parametrize("text, says", [
    ("", "empty"), ("tcp:127.0.0.1", "HOST:PORT"), ("tcp:127.0.0.1:0", "port 0"),
    ("tcp:127.0.0.1:70000", "port 70000"), ("http://x:80", "expected tcp"),
    ("udpout::14550", "HOST:PORT"), ("/dev/ttyUSB0,fast", "not a number"),
    ("/dev/ttyUSB0,12345", "not a standard rate"), ("ttyUSB0", "expected tcp"),
    ("tcp:host:port", "HOST:PORT"),
])
def test_parse_endpoint_rejects(text: str, says: str) -> None:
    with pytest.raises(EndpointError, match=says) as info:
        parse_endpoint(text)
    assert isinstance(info.value, ValueError) and "\n" not in str(info.value)


def test_frame_splitter_on_real_packets() -> None:
    mav = mavlink.MAVLink(None, 1, 1)
    packets = [mav.heartbeat_encode(1, 3, 0, 0, 4).pack(mav),
               mav.param_value_encode(b"COMPASS_OFS_X", 1.5, 9, 10, 0).pack(mav)]
    buf = bytearray(b"\x00junk" + packets[0] + packets[1][:5])
    assert split_frames(buf) == packets[:1]
    buf += packets[1][5:]
    assert split_frames(buf) == packets[1:] and not buf
    assert frame_msgid(packets[1]) == mavlink.MAVLINK_MSG_ID_PARAM_VALUE



def test_named_floats_packed_as_pymavlink_packs_them() -> None:
    """The heading output's own packing (framing.frame_v2) is byte for byte pymavlink's, the
    sequence carried on, NaN, zeros (the payload's trailing zeros cut) and long names too."""
    link = MavlinkLink("tcp:127.0.0.1:1", source_system=7, source_component=191)
    written: list[bytes] = []
    link._transport = object()  # type: ignore[assignment]
    link._write = written.append  # type: ignore[method-assign]
    link.mav.seq = 254
    values = [("HDG_MAG1", 123.4), ("HDG_TRUE1", float("nan")), ("HDG_ERR1", 0.0),
              ("HDG_TERR12", -1e30), ("X", float("inf"))]

    async def send() -> None:  # two calls in one turn of the event loop: one write
        link.send_named_floats(4_000_000_000, values[:2])
        link.send_named_floats(4_000_000_000, values[2:])
        assert written == []
        await asyncio.sleep(0)

    asyncio.run(send())
    ref = mavlink.MAVLink(None, 7, 191)
    ref.seq = 254
    expected = b""
    for name, value in values:
        expected += bytes(ref.named_value_float_encode(4_000_000_000, name.encode(),
                                                       value).pack(ref))
        ref.seq = (ref.seq + 1) % 256
    assert written == [expected]
    assert link.mav.seq == ref.seq == 3 and link.stats.messages_sent == len(values)


# ---- the link ----------------------------------------------------------------------------------

def test_tcp_vehicle_heartbeat_streams_and_reconnect() -> None:
    sim = make_sim()
    server = BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=SPEEDUP)
    server.__enter__()
    port = server.port

    async def main() -> None:
        async with MavlinkLink(f"tcp:127.0.0.1:{port}", source_system=42, **FAST) as link:
            await check_vehicle_and_streams(link, sim)
            stats = link.stats
            assert stats.messages_received > 40 and stats.crc_errors == 0
            assert stats.bad_data == 0 and stats.packets_lost == 0 and stats.reconnects == 0

            # the server goes away (EOF), stays away a while (refused, backing off), comes back
            await asyncio.to_thread(server.__exit__, None, None, None)
            await until(lambda: not link.connected, 5.0, "the link to notice the EOF")
            await asyncio.sleep(0.5)
            again = BackgroundServer(sim, listen=f"tcp:127.0.0.1:{port}", speedup=SPEEDUP)
            await asyncio.to_thread(again.__enter__)
            try:
                await link.wait_connected(5.0)
                hb = await link.wait_heartbeat(5.0)
                assert hb.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
                assert link.stats.reconnects >= 1
                assert link.vehicle == (1, 1)  # kept across the reconnect
                # the vehicle kept our stream rate: messages flow again at 10 Hz
                assert await raw_imu_rate_hz(link, 21) == pytest.approx(10.0, abs=1.0)
            finally:
                await asyncio.to_thread(again.__exit__, None, None, None)
    try:
        run(main())
    finally:
        server.__exit__(None, None, None)


def test_udpin_vehicle_streams_and_silence_reconnect() -> None:
    sim = make_sim()
    port = free_port()

    async def main() -> None:
        async with MavlinkLink(f"udpin:127.0.0.1:{port}", source_system=42,
                               vehicle_timeout_s=0.5, **FAST) as link:
            with pytest.raises(LinkTimeout, match="vehicle heartbeat"):
                await link.wait_vehicle(0.2)  # nobody sends yet
            sender = BackgroundServer(sim, connect=f"udpout:127.0.0.1:{port}", speedup=SPEEDUP)
            await asyncio.to_thread(sender.__enter__)
            try:
                await check_vehicle_and_streams(link, sim)
                assert link.udp_peer is not None  # replies go to the simulator's socket
            finally:
                await asyncio.to_thread(sender.__exit__, None, None, None)
            # the vehicle falls silent: after vehicle_timeout_s the link reopens its socket
            await until(lambda: link.stats.reconnects >= 1, 5.0, "a reconnect after silence")
            again = BackgroundServer(sim, connect=f"udpout:127.0.0.1:{port}", speedup=SPEEDUP)
            await asyncio.to_thread(again.__enter__)
            try:
                hb = await link.wait_heartbeat(5.0)
                assert hb.get_srcSystem() == 1
            finally:
                await asyncio.to_thread(again.__exit__, None, None, None)
    run(main())


def test_udpout_through_a_relay_and_stream_fallback() -> None:
    sim = make_sim()
    with tcp_sim(sim) as srv:
        async def main() -> None:
            async with Relay(srv.port) as relay, MavlinkLink(
                    f"udpout:127.0.0.1:{relay.udp_port}", source_system=42, **FAST) as link:
                await check_vehicle_and_streams(link, sim)
                # SCALED_PRESSURE: the simulator has no such message and DENIES the
                # interval; the RAW_SENSORS stream that carries it (with RAW_IMU) is set
                how = await link.request_streams({"SCALED_PRESSURE": 5.0})
                assert how == {mavlink.MAVLINK_MSG_ID_SCALED_PRESSURE: "stream"}
                streams = [m for t, s, c, m in sim.heard
                           if t == "REQUEST_DATA_STREAM" and s == 42]
                assert streams and streams[-1].req_stream_id == \
                    mavlink.MAV_DATA_STREAM_RAW_SENSORS
                assert streams[-1].req_message_rate == 5 and streams[-1].start_stop == 1
                await asyncio.sleep(0.1)
                assert await raw_imu_rate_hz(link, 21) == pytest.approx(5.0, abs=0.5)
        run(main())


def test_serial_over_a_pty() -> None:
    """The termios / O_NONBLOCK path: a pseudo-terminal bridged to the simulator's TCP."""
    sim = make_sim()
    master, slave = pty.openpty()
    tty.setraw(master)
    path = os.ttyname(slave)
    try:
        with tcp_sim(sim) as srv:
            async def main() -> None:
                loop = asyncio.get_running_loop()
                reader, writer = await asyncio.open_connection("127.0.0.1", srv.port)
                os.set_blocking(master, False)
                loop.add_reader(master, lambda: writer.write(os.read(master, 4096)))

                async def down() -> None:
                    while data := await reader.read(4096):
                        view = memoryview(data)
                        while view:  # the pty buffer is small: wait for the link to read
                            try:
                                view = view[os.write(master, view):]
                            except BlockingIOError:
                                await asyncio.sleep(0.002)
                task = asyncio.create_task(down())
                try:
                    async with MavlinkLink(f"{path},57600", source_system=42, **FAST) as link:
                        assert link.endpoint.kind == "serial"
                        assert await link.wait_vehicle(5.0) == (1, 1)
                        values = await ParamClient(link).read(["COMPASS_DEV_ID"], 2.0)
                        assert values == {"COMPASS_DEV_ID": 97539.0}
                        assert link.stats.crc_errors == 0
                finally:
                    loop.remove_reader(master)
                    task.cancel()
                    writer.close()
            run(main())
    finally:
        os.close(master)
        os.close(slave)


def count_reads(link: MavlinkLink) -> list[float]:
    """When the link's transport hands it bytes (the list filled as it reads)."""
    reads: list[float] = []
    feed = link._feed

    def counted(data: bytes) -> None:
        reads.append(time.monotonic())
        feed(data)

    link._feed = counted  # type: ignore[method-assign]
    return reads


async def collect_raw_imu(link: MavlinkLink, got: list[int]) -> None:
    """The RAW_IMU stamps the link delivers, in order, into ``got`` (until cancelled)."""
    while True:
        for msg in await link.messages.batch():
            if msg.get_type() == "RAW_IMU":
                got.append(msg.time_usec)


def test_paced_reads_wake_once_a_period_and_lose_nothing() -> None:
    """MavlinkLink.pace over a real TCP socket: a vehicle sending a RAW_IMU every 10 ms is
    read at most once a period (the bytes wait in the socket), by the period's timer itself
    (the socket not watched in between), every message still arrives in order; a reply
    awaited (a subscription open) reads as the bytes come; link.sleep ends with a read, half a
    period early at most."""
    pace_s, window_s = 0.1, 1.5
    sent: list[int] = []

    async def vehicle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        mav = mavlink.MAVLink(None, 1, 1)
        writer.write(mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                          mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0).pack(mav))
        k = 0
        with contextlib.suppress(ConnectionError):
            while True:
                k += 1
                sent.append(k)
                writer.write(mav.raw_imu_encode(k, 0, 0, 1000, 0, 0, 0, 200, -100, 300, 0,
                                                0).pack(mav))
                await writer.drain()
                await asyncio.sleep(0.01)

    async def main() -> None:
        server = await asyncio.start_server(vehicle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        got: list[int] = []
        link = MavlinkLink(f"tcp:127.0.0.1:{port}", source_system=42)
        reads = count_reads(link)
        async with server, link:
            await link.wait_vehicle(10.0)
            link.pace(pace_s)
            transport = link.transport
            assert transport is not None and transport._pace_s == pytest.approx(pace_s)
            with link.subscribe("RAW_IMU", maxsize=100_000):
                assert transport._pace_s == 0.0  # a reply awaited: unpaced
                t1, n1 = time.monotonic(), len(reads)
                await asyncio.sleep(0.5)
                unpaced_s, unpaced_reads = time.monotonic() - t1, len(reads) - n1
            assert transport._pace_s == pytest.approx(pace_s)

            task = asyncio.create_task(collect_raw_imu(link, got))
            await asyncio.sleep(0.5)
            watched = []  # the socket given to the event loop to watch, in the window
            resume = transport._resume_reading
            transport._resume_reading = lambda: (watched.append(1), resume())
            t0, n0 = time.monotonic(), len(reads)
            await asyncio.sleep(window_s)
            elapsed_s, paced_reads = time.monotonic() - t0, len(reads) - n0
            transport._resume_reading = resume
            t_sleep = time.monotonic()
            await link.sleep(0.35)
            slept_s = time.monotonic() - t_sleep
            task.cancel()
        chunks = len(sent)
        # unpaced: read as the bytes come (a write every 10 ms), not once a period
        assert unpaced_reads >= 2 * unpaced_s / pace_s, (unpaced_reads, unpaced_s)
        assert paced_reads <= elapsed_s / pace_s + 2, (paced_reads, elapsed_s)
        assert paced_reads < 0.5 * (elapsed_s / 0.01)  # far fewer than the vehicle's writes
        assert paced_reads >= 5 and not watched, (paced_reads, len(watched))  # the timer read
        assert got == list(range(got[0], got[0] + len(got)))  # in order, none lost
        assert len(got) >= chunks - 0.6 / 0.01 - 50, (len(got), chunks)
        assert 0.35 - 0.5 * pace_s - 0.01 <= slept_s <= 0.35 + 1.5 * pace_s + 1.0, slept_s
        assert reads and min(abs(r - (t_sleep + slept_s)) for r in reads) < 0.2  # woken by one

    run(main())


def paced_udp_window(burst: int, period_s: float, pace_s: float, window_s: float
                     ) -> dict[str, Any]:
    """A link on ``udpout`` to a vehicle sending ``burst`` RAW_IMU datagrams (their stamps
    1, 2, ...) every ``period_s`` and a HEARTBEAT before every hundredth, paced at
    ``pace_s``: once the datagrams' rate is measured (a second) and half a second more, what a
    window of ``window_s`` gave: its length, the link's reads in it, the RAW_IMU delivered in
    it and all the stamps delivered, the transport's read period and datagrams held."""
    mav = mavlink.MAVLink(None, 1, 1)
    vehicle = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    vehicle.bind(("127.0.0.1", 0))
    vehicle.setblocking(False)

    async def send(loop: asyncio.AbstractEventLoop) -> None:
        _, peer = await loop.sock_recvfrom(vehicle, 1024)  # the link's first heartbeat
        k = 0
        while True:
            for _ in range(burst):
                k += 1
                if k % 100 == 1:
                    vehicle.sendto(mav.heartbeat_encode(
                        mavlink.MAV_TYPE_SURFACE_BOAT, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0,
                        0, 0).pack(mav), peer)
                vehicle.sendto(mav.raw_imu_encode(k, 0, 0, 1000, 0, 0, 0, 200, -100, 300, 0,
                                                  0).pack(mav), peer)
            await asyncio.sleep(period_s)

    async def main() -> dict[str, Any]:
        got: list[int] = []
        link = MavlinkLink(f"udpout:127.0.0.1:{vehicle.getsockname()[1]}", source_system=42)
        reads = count_reads(link)
        sender = asyncio.create_task(send(asyncio.get_running_loop()))
        async with link:
            await link.wait_vehicle(10.0)
            transport = link.transport
            assert transport is not None
            task = asyncio.create_task(collect_raw_imu(link, got))
            link.pace(pace_s)
            await until(lambda: transport._pace_s > 0, 10.0, "the datagrams' rate measured")
            await asyncio.sleep(0.5)
            t0, n0, k0 = time.monotonic(), len(reads), len(got)
            await asyncio.sleep(window_s)
            window = {"elapsed_s": time.monotonic() - t0, "reads": len(reads) - n0,
                      "received": len(got) - k0, "got": got, "pace_s": transport._pace_s,
                      "capacity": transport._capacity}
            task.cancel()
            sender.cancel()
        vehicle.close()
        return window

    return run(main())


def test_paced_udp_reads_every_datagram_waiting_once_a_period() -> None:
    """UDP paced too (udpout to a vehicle sending a RAW_IMU datagram every 10 ms): once the
    datagrams' rate is measured (a second), the link reads at most once a period, every
    datagram that waited in one callback, and every message arrives, in order."""
    pace_s = 0.1
    w = paced_udp_window(1, 0.01, pace_s, 1.5)
    got = w["got"]
    assert w["pace_s"] == pytest.approx(pace_s)  # 100 a second: far within the buffer
    assert w["reads"] <= w["elapsed_s"] / pace_s + 2, (w["reads"], w["elapsed_s"])
    assert w["received"] >= 0.5 * w["elapsed_s"] / 0.01  # (the sender is late when loaded)
    assert w["reads"] < 0.3 * w["received"], (w["reads"], w["received"])  # several a read
    assert got == list(range(got[0], got[0] + len(got)))  # in order, none lost


def test_paced_udp_reads_before_a_small_receive_buffer_overflows(monkeypatch) -> None:
    """UDP has no flow control: paced, the datagrams wait in the socket's receive buffer, so
    the period shrinks to what the buffer holds at their rate. With a buffer of some 8
    datagrams (the kernel's smallest) and a vehicle sending 5 every 50 ms, a read once the
    0.2 s asked would lose half of them; none is lost, and a read still takes several."""
    monkeypatch.setattr("companion.link.endpoint._UDP_RCVBUF_BYTES", 4096)  # (Linux: 8 KiB)
    pace_s, burst = 0.2, 5
    w = paced_udp_window(burst, 0.05, pace_s, 2.0)
    got = w["got"]
    assert w["capacity"] <= 10, w["capacity"]
    assert got == list(range(got[0], got[0] + len(got)))  # in order, none lost
    # 8 datagrams held at 100 a second: 80 ms; a quarter of it
    assert w["pace_s"] < 0.25 * pace_s, w["pace_s"]
    assert w["received"] >= 0.5 * w["elapsed_s"] * burst / 0.05  # (a loaded machine is late)
    assert w["reads"] < 0.6 * w["received"], (w["reads"], w["received"])  # several a read


def test_decode_only_counts_every_frame_and_delivers_what_is_read() -> None:
    """MavlinkLink.decode_only: frames of other types are counted (by type, packets lost, in
    their order among the others) but not delivered; HEARTBEAT always is, and so is what an
    open subscription waits for."""
    mav = mavlink.MAVLink(None, 1, 1)
    pack = functools.partial(pack_counted, mav)
    link = MavlinkLink("tcp:127.0.0.1:9")

    def chunk(k: int) -> bytes:
        return (pack(mav.raw_imu_encode(k, 0, 0, 1000, 0, 0, 0, 200, -100, 300, 0, 0))
                + pack(mav.statustext_encode(6, f"text {k}".encode()))
                + pack(mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                            mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 0)))

    def delivered() -> list[str]:
        out = []
        while (msg := link.messages.get_nowait()) is not None:
            out.append(msg.get_type())
        return out

    link.decode_only(["RAW_IMU"])
    link._feed(chunk(1) + chunk(2))
    assert delivered() == ["RAW_IMU", "HEARTBEAT"] * 2
    with link.subscribe("STATUSTEXT") as inbox:
        link._feed(chunk(3))
        assert inbox.get_nowait().text == "text 3"
    assert delivered() == ["RAW_IMU", "STATUSTEXT", "HEARTBEAT"]
    link._feed(chunk(4))
    link.decode_only(None)
    link._feed(chunk(5))
    assert delivered() == ["RAW_IMU", "HEARTBEAT", "RAW_IMU", "STATUSTEXT", "HEARTBEAT"]
    assert link.messages_by_type == {"RAW_IMU": 5, "STATUSTEXT": 5, "HEARTBEAT": 5}
    assert link.stats.packets_lost == 0 and link.stats.crc_errors == 0
    link.decode_only(["RAW_IMU"])
    pack(mav.statustext_encode(6, b"lost on the way"))
    link._feed(chunk(6))
    assert link.stats.packets_lost == 1


def test_blocks_of_rows_for_big_reads_and_their_messages_as_pymavlink_decodes_them() -> None:
    """MavlinkLink.deliver_blocks: a read of BLOCK_MIN_BYTES or more gives its RAW_IMU,
    SCALED_IMU2 and ATTITUDE frames as RowBlocks (split where another message is decoded),
    a shorter one a message each, none while another inbox reads those types; turned off, the
    blocks still waiting become their messages, field for field as pymavlink decodes them."""
    from companion.link.framing import BLOCK_MIN_BYTES, RowBlock

    mav = mavlink.MAVLink(None, 1, 1)
    pack = functools.partial(pack_counted, mav)
    link = MavlinkLink("tcp:127.0.0.1:9")

    def frames(k: int) -> list[bytes]:
        out = []
        for j in range(k, k + 20):
            out += [pack(mav.raw_imu_encode(j * 20000, 0, 0, 1000, 0, 0, 0, 200 + j, -100,
                                            300 - j, 0, 0)),
                    pack(mav.attitude_encode(j * 20, 0.01 * j, -0.02, 1.5, 0.1, 0.2, 0.3)),
                    pack(mav.scaled_imu2_encode(j * 20, 0, 0, 1000, 0, 0, 0, j, 2 * j, 3 * j, 0))]
            if j == k + 9:
                out.append(pack(mav.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                                     mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0,
                                                     0)))
        return out

    def items() -> list[Any]:
        out = list(link.messages._items)
        link.messages._items.clear()
        return out

    link.decode_only(["RAW_IMU", "SCALED_IMU2", "ATTITUDE"])
    link.deliver_blocks(True)
    big = frames(0)
    assert len(b"".join(big)) >= BLOCK_MIN_BYTES > len(b"".join(big[:20]))
    link._feed(b"".join(big))
    got = items()
    assert [type(x).__name__ if type(x) is RowBlock else x.get_type() for x in got] == \
        ["RowBlock", "HEARTBEAT", "RowBlock"]
    assert [len(got[0]), len(got[2])] == [30, 30]
    link._feed(b"".join(big[:20]))  # a short read (again: late, not counted lost): a message each
    assert [x.get_type() for x in items()][:3] == ["RAW_IMU", "ATTITUDE", "SCALED_IMU2"]
    with link.subscribe("ATTITUDE") as inbox:  # another reader of those types: messages
        link._feed(b"".join(frames(20)))
        assert not any(type(x) is RowBlock for x in items()) and len(inbox) == 20
    more = frames(40)
    link._feed(b"".join(more))
    assert sum(type(x) is RowBlock for x in link.messages._items) == 2
    link.deliver_blocks(False)
    got = items()
    assert not any(type(x) is RowBlock for x in got) and len(got) == len(more)
    more.remove(next(f for f in more if frame_msgid(f) == mavlink.MAVLINK_MSG_ID_HEARTBEAT))
    got = [x for x in got if x.get_type() != "HEARTBEAT"]
    parser = mavlink.MAVLink(None)
    for msg, frame in zip(got, more):
        want = parser.decode(bytearray(frame))
        assert msg.get_type() == want.get_type() and msg.get_msgbuf() == frame
        assert msg.to_dict() == want.to_dict()
        assert (msg.get_seq(), msg.get_srcSystem(), msg.get_srcComponent()) == \
            (want.get_seq(), 1, 1)
    assert link.stats.packets_lost == 0 and link.messages_by_type["RAW_IMU"] == 20 + 7 + 20 + 20


def test_connect_refused_is_one_line_link_error() -> None:
    port = free_port(socket.SOCK_STREAM)

    async def main() -> None:
        with pytest.raises(LinkError, match=f"cannot connect to tcp:127.0.0.1:{port}") as info:
            async with MavlinkLink(f"tcp:127.0.0.1:{port}"):
                pass
        assert info.value.endpoint == f"tcp:127.0.0.1:{port}"
    run(main())


def test_slow_consumer_drops_oldest_and_counts() -> None:
    with tcp_sim() as srv:
        async def main() -> None:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", queue_size=8, **FAST) as link:
                await link.wait_vehicle(5.0)
                await link.request_streams({RAW_IMU: 10.0})
                # nobody reads link.messages: wait for enough to come (an event, not a time)
                await until(lambda: link.stats.messages_received > 80, 30.0, "80 messages")
                assert len(link.messages) == 8
                assert link.stats.dropped > 50
                newest = [await link.messages.__anext__() for _ in range(8)]
                assert len(newest) == 8 and link.stats.messages_received > 60
        run(main())


# ---- commands and parameters ---------------------------------------------------------------------

def test_command_long_arm_and_disarm() -> None:
    with tcp_sim() as srv:
        async def main() -> None:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                await link.wait_vehicle(5.0)
                arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
                assert await link.command_long(arm, 1) == mavlink.MAV_RESULT_ACCEPTED
                await until(lambda: link.armed is True, 2.0, "an armed heartbeat")
                assert await link.command_long(arm, 0) == mavlink.MAV_RESULT_ACCEPTED
                await until(lambda: link.armed is False, 2.0, "a disarmed heartbeat")
                assert await link.command_long(31999) == mavlink.MAV_RESULT_UNSUPPORTED
        run(main())


def test_param_read_known_and_unknown() -> None:
    with tcp_sim() as srv:
        async def main() -> None:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                await link.wait_vehicle(5.0)
                client = ParamClient(link)
                t0 = time.monotonic()
                values = await client.read(["COMPASS_OFS_X", "compass_dev_id", "COMPASS_ORIENT",
                                            "NO_SUCH_PARAM", "COMPASS_OFFS_MAX"], timeout_s=1.0)
                elapsed = time.monotonic() - t0
                assert values == {"COMPASS_OFS_X": 0.0, "COMPASS_DEV_ID": 97539.0,
                                  "COMPASS_ORIENT": 0.0, "COMPASS_OFFS_MAX": 1800.0}
                assert 0.9 < elapsed < 1.5  # the unknown name is given up at the deadline
                assert client.types["COMPASS_OFS_X"] == mavlink.MAV_PARAM_TYPE_REAL32
                assert client.types["COMPASS_DEV_ID"] == mavlink.MAV_PARAM_TYPE_INT32
                assert client.types["COMPASS_ORIENT"] == mavlink.MAV_PARAM_TYPE_INT8
                requests = [m for t, s, c, m in srv.sim.heard if t == "PARAM_REQUEST_READ"]
                assert {m.param_id for m in requests} >= {"COMPASS_OFS_X", "NO_SUCH_PARAM"}
                assert all(m.param_index == -1 and m.target_component == 1 for m in requests)
        run(main())


def test_param_set_ok_rejected_silent() -> None:
    sim = make_sim()
    with tcp_sim(sim) as srv:
        async def main() -> None:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                await link.wait_vehicle(5.0)
                client = ParamClient(link)
                await client.read(["COMPASS_ORIENT"], 1.0)  # learns its type: INT8

                ok = await client.set("COMPASS_OFS_X", 123.456789)
                assert ok.status == "ok" and ok.attempts == 1
                assert ok.echoed == float(np.float32(123.456789)) != 123.456789
                assert srv.call(lambda: sim.params["COMPASS_OFS_X"]) == ok.echoed

                orient = await client.set("COMPASS_ORIENT", 6.0)
                assert orient.status == "ok" and orient.echoed == 6.0
                sets = [m for t, s, c, m in sim.heard if t == "PARAM_SET"]
                assert sets[-1].param_type == mavlink.MAV_PARAM_TYPE_INT8
                assert sets[-1].target_system == 1 and sets[-1].target_component == 1
                assert sets[0].param_type == mavlink.MAV_PARAM_TYPE_REAL32

                dev = await client.set("COMPASS_DEV_ID", 12345, retries=5, timeout_s=0.3)
                assert dev.status == "rejected" and dev.echoed == 97539.0
                assert dev.attempts == 2  # asked twice, then believed
                assert srv.call(lambda: sim.params["COMPASS_DEV_ID"]) == 97539.0

                t0 = time.monotonic()
                silent = await client.set("NO_SUCH_PARAM", 1.0, retries=3, timeout_s=0.2)
                elapsed = time.monotonic() - t0
                assert silent.status == "silent" and silent.echoed is None
                assert silent.attempts == 3
                assert 0.55 < elapsed < 0.9  # retries × timeout, not forever
        run(main())

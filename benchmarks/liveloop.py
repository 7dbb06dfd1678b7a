"""The live loop's weight and steadiness: CPU per message (solves included), the heading
output's gaps and staleness, memory over a simulated day, beside real ArduPilot SITL, and a
live push at sea (issue 16, item 3).

    python benchmarks/liveloop.py [--seconds 60] [--day-hours 24 --day-speedup 100] [--sitl]
                                  [--push] [--udp]

The simulator runs in its own process (``companion sitl --listen``) at real time, streaming
RAW_IMU, SCALED_IMU2 and ATTITUDE at the rate asked; the companion's service runs here, with
its solves scheduled as in ``companion run`` (on new information, in a worker thread). CPU is
this process's CPU time, all its threads (reading, framing, the collector, flushes, solves,
publishing), over the messages received in the window after a warm-up. The heading output is
HDG_MAG1 (NAMED_VALUE_FLOAT) at ``--nvf-hz`` (the service's default, 5 Hz, unless told): its
longest gap between two sends, and its staleness — the age of the magnetometer sample it was
made from when it goes out, on the vehicle's clock (the send time less the sample's boot time
and the smallest arrival-minus-boot-time offset of the window: time waiting in the socket
counts, since the link reads once an output period). Latency is the time from the link's
read of that sample (its arrival stamp) to the send.

Where the CPU goes at 50 Hz at sea follows the table (:func:`where_it_goes`: the thread CPU
of each event-loop callback, of the collector's calls and of the worker threads). What the
figures are made of follows that (:func:`fixed_rows`): the per-message path
warm, and the floor at 50 Hz — what a Python reader that does nothing but read the socket
once an output period (and cut the bytes into messages) pays on this machine.

``--sitl``: the same figures with the companion against the real ArduRover SITL of
``../shared/ardupilot-sitl`` at real time (started by the tests' harness,
tests/helpers/ardupilot_sitl.py; its ground station, in a process of its own so that its CPU
is not counted: waves, compass 1 disturbed, armed and circling), every stream as SITL sends
it (the messages the companion does not read counted too); skipped with the reason where SITL
is absent.

``--day-hours``: the simulator at ``--day-speedup`` (``companion sitl --speedup``) over a real
socket, the service here for that much simulated time: its resident memory over the day, and
its CPU per message in each interval, solves included.

``--udp``: also at 50 and 400 Hz over UDP (``udpin``), the simulator sending a datagram a
message as mavlink-router does.

``--push``: ``companion run --push --reboot`` against the simulator at 40× until the push is
verified, scored on the simulator's truth.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import math
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))  # (its helpers: SITL, packing)

import sitl  # noqa: E402
from companion import service  # noqa: E402
from companion.live import FLUSH_PERIOD_S, State  # noqa: E402
from sitl import evaluate  # noqa: E402
from sitl.server import SimServer, parse_endpoint  # noqa: E402

PUSH_SCENARIOS = ("moderate_turn", "moderate_compass_yaw", "local_anomaly")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


NVF_HZ = service.RunConfig.nvf_hz  # the heading output measured (--nvf-hz)
# at sea, the window starts once the flushes have grown to their period (a quarter of the time
# since the service started, at most FLUSH_PERIOD_S: Collector.flush_due)
AT_SEA_WARMUP_S = 4.0 * FLUSH_PERIOD_S + 5.0


class TimedService(service.Service):
    """The service, recording when each message arrived and when its heading went out."""

    latencies_s: list[float]
    sends: list[tuple[float, float]]  # (monotonic send time, wall send time - boot time s)
    offset_s = math.inf  # the smallest arrival - boot time of compass 1's samples

    parts: collections.Counter[str] | None = None  # thread CPU s by part (where_it_goes)

    async def consume(self) -> None:
        self.latencies_s, self.sends, self._arrival = [], [], {}
        if self.parts is not None:
            c = self.collector
            c.take, c.heading = (_cpu_of(self.parts, "take", c.take),
                                 _cpu_of(self.parts, "heading", c.heading))
        take = self.collector.take

        def timed(msg):  # the arrival of each compass's latest sample
            index = take(msg)
            if index:
                self._arrival[index] = msg._timestamp
                if index == 1:
                    boot_s = (msg.time_usec * 1e-6 if msg.get_type() == "RAW_IMU"
                              else msg.time_boot_ms * 1e-3)
                    self.offset_s = min(self.offset_s, msg._timestamp - boot_s)
            return index

        take_block = self.collector.take_block

        def timed_block(block):  # the same for a block of rows (RowBlock)
            indices = take_block(block)
            for index in indices:
                self._arrival[index] = block.arrival_s
            if 1 in indices:
                at, rows = block.columns()["RAW_IMU"]
                self.offset_s = min(self.offset_s,
                                    block.arrival_s - float(rows["time_usec"][-1]) * 1e-6)
            return indices

        self.collector.take = timed
        self.collector.take_block = timed_block
        await super().consume()

    def publish(self, h, now=None) -> None:
        t0 = time.thread_time()
        super().publish(h, now)
        if self.parts is not None:
            self.parts["publish"] += time.thread_time() - t0
            self.parts["publish#"] += 1
        if h.index == 1:
            sent = time.time()
            self.latencies_s.append(sent - self._arrival[1])
            self.sends.append((time.monotonic(), sent - h.boot_time_s))


def start_sim(port: int, rate_hz: float, speedup: float = 1.0,
              udp: bool = False) -> subprocess.Popen:
    """The simulator in its own process, once it listens (a loaded machine: up to 60 s);
    ``udp``: sending a datagram a message to ``port`` (``udpout:``, as mavlink-router does)."""
    where = ["--connect", f"udpout:127.0.0.1:{port}"] if udp else \
        ["--listen", f"tcp:127.0.0.1:{port}"]
    proc = subprocess.Popen([sys.executable, "-m", "sitl", "--scenario", "moderate_turn",
                             *where, "--speedup", str(speedup)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    if udp:
        return proc  # (the companion waits for its heartbeat)
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        with socket.socket() as s:
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return proc
        time.sleep(0.2)
    proc.terminate()
    raise RuntimeError("the simulator did not listen within 60 s")


async def warm_state(state_dir: Path, rate_hz: float, sim_s: float = 900.0,
                     speedup: float = 40.0) -> None:
    """A companion that has been at sea a while: ``sim_s`` simulated seconds collected (the
    simulator at ``speedup``) into ``state_dir``, which the measured run starts from."""
    port = free_port()
    sim = start_sim(port, rate_hz, speedup)
    try:
        await service.run(service.RunConfig(endpoint=f"tcp:127.0.0.1:{port}", rate_hz=rate_hz,
                                            state_dir=state_dir, max_run_s=sim_s / speedup))
    finally:
        sim.terminate()
        sim.wait(10)


async def measure(rate_hz: float, seconds: float, warmup_s: float = 5.0,
                  state_dir: Path | None = None, page=None, udp: bool = False,
                  parts: collections.Counter[str] | None = None) -> dict[str, float]:
    """At real time; from the samples in ``state_dir`` (a companion at sea a while), else
    from nothing (the first minute: solves come often while every sample is new). ``page``:
    None, or a function called with the live page's URL once it is served (a browser to open
    it: benchmarks/web.py); the page is served only then."""
    port = free_port()
    sim = start_sim(port, rate_hz, udp=udp)
    try:
        return await measured(f"{'udpin' if udp else 'tcp'}:127.0.0.1:{port}", rate_hz,
                              seconds, warmup_s, state_dir, page, parts)
    finally:
        sim.terminate()
        sim.wait(10)


async def measured(endpoint: str, rate_hz: float, seconds: float, warmup_s: float = 5.0,
                   state_dir: Path | None = None, page=None,
                   parts: collections.Counter[str] | None = None) -> dict[str, float]:
    """The figures of the service against the vehicle on ``endpoint`` (see :func:`measure`);
    ``parts``: filled with the window's CPU by part (:func:`where_it_goes`)."""
    cfg = service.RunConfig(endpoint=endpoint, rate_hz=rate_hz, nvf_hz=NVF_HZ)
    async with service.MavlinkLink(cfg.endpoint) as link:
        svc = TimedService(cfg, link)
        await svc.start()
        if state_dir is not None:  # (not cfg.state_dir: no reports written meanwhile)
            service.load_state(state_dir, svc.collector)
        async with contextlib.AsyncExitStack() as stack:
            if page is not None:
                from companion.outputs.web import WebOutput

                svc.web = await stack.enter_async_context(WebOutput(
                    "127.0.0.1:0", token="bench", endpoint=cfg.endpoint,
                    collector=svc.collector, link=link, push=svc.do_push))
                await asyncio.to_thread(page, svc.web.url)
            svc.parts = parts  # (the consumer times its calls from its start: kept from the window)
            task = asyncio.create_task(svc.consume())
            solver = asyncio.create_task(svc.solve_loop())
            await asyncio.sleep(warmup_s)
            solves0 = svc.collector.solves
            cpu0, n0, wall0 = time.process_time(), link.stats.messages_received, \
                time.perf_counter()
            svc.latencies_s.clear()
            svc.sends.clear()
            svc.offset_s = math.inf
            main0 = time.thread_time()
            if parts is not None:
                parts.clear()
            with _cpu_by_callback(parts) if parts is not None else contextlib.nullcontext():
                await asyncio.sleep(seconds)
            cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
            if parts is not None:
                window = {**parts, "main thread": time.thread_time() - main0, "all threads": cpu}
            n = link.stats.messages_received - n0  # (those not decoded too: decode_only)
            lat = np.array(svc.latencies_s)
            sends = np.array(svc.sends)
            task.cancel()
            solver.cancel()
            await asyncio.gather(task, solver, return_exceptions=True)
            if parts is not None:
                parts.clear()
                parts.update(window)
    return {"rate_hz": rate_hz, "messages_per_s": n / wall, "cpu_us_per_message": 1e6 * cpu / n,
            "cpu_percent": 100 * cpu / wall, "latency_median_us": 1e6 * float(np.median(lat)),
            "latency_p99_us": 1e6 * float(np.percentile(lat, 99)),
            "gap_max_s": float(np.diff(sends[:, 0]).max()),
            "stale_max_s": float(sends[:, 1].max() - svc.offset_s),
            "solves": svc.collector.solves - solves0, "wall_s": wall,
            "state": svc.collector.state.value if svc.collector else State.COLLECTING.value}


def sitl_rows(seconds: float, rate_hz: float = 50.0) -> list[str]:
    """:func:`measured` beside real ArduPilot SITL at real time (module doc), or the reason
    it was skipped."""
    from helpers import ardupilot_sitl as ap

    why = ap.unavailable()
    if why is not None:
        return [f"Beside real SITL: skipped, {why}."]
    import tempfile

    with tempfile.TemporaryDirectory() as d, \
            ap.ArduPilotSitl.start(Path(d), speedup=1.0) as sim:
        # the ground station in a process of its own (its CPU is not the companion's)
        gcs = subprocess.Popen([sys.executable, "-c", GCS_CODE, sim.gcs_url], cwd=ROOT,
                               env={**os.environ, "PYTHONPATH": f"{ROOT}:{ROOT / 'tests'}"},
                               stdout=subprocess.PIPE, text=True)
        try:
            assert gcs.stdout is not None and gcs.stdout.readline().strip() == "driving", \
                "the ground station did not arm and drive SITL"
            r = asyncio.run(measured(sim.url, rate_hz, seconds, warmup_s=10.0))
        finally:
            gcs.terminate()
            gcs.wait(30)
    return [f"Beside real ArduRover SITL (start-motorboat, real time, waves, circling; the "
            f"companion asks {rate_hz:g} Hz, SITL sends what it sends: all its streams), "
            f"{seconds:g} s window:", "", *table([("SITL, from nothing", r)])]


GCS_CODE = """
import asyncio, types, sys
from helpers import ardupilot_sitl as ap

async def main():  # waves, compass 1 disturbed, armed, circling
    async with ap.Gcs(types.SimpleNamespace(gcs_url=sys.argv[1])) as gcs:
        await gcs.set_params({"ARMING_CHECK": 0.0, **ap.WAVES, **ap.injected_errors()})
        await gcs.wait_gps()
        await gcs.arm()
        gcs.drive()
        print("driving", flush=True)
        await asyncio.Event().wait()

asyncio.run(main())
"""


def _cpu_of(parts: collections.Counter[str], name: str, fn):
    """``fn``, its thread CPU and calls added to ``parts`` under ``name``."""
    def timed(*args):
        t0 = time.thread_time()
        try:
            return fn(*args)
        finally:
            parts[name] += time.thread_time() - t0
            parts[name + "#"] += 1
    return timed


@contextlib.contextmanager
def _cpu_by_callback(parts: collections.Counter[str]):
    """While on: the thread CPU of every event-loop callback (asyncio's ``Handle._run``,
    wrapped) added to ``parts`` by what it runs — a task's coroutine, or the callback."""
    from asyncio import events

    run = events.Handle._run

    def timed(handle) -> None:
        cb = handle._callback  # (before it runs: a reader's handle is emptied when removed)
        task = getattr(cb, "__self__", None)
        name = getattr(task.get_coro(), "__qualname__", "?") if hasattr(task, "get_coro") \
            else getattr(cb, "__qualname__", "?")
        t0 = time.thread_time()
        try:
            run(handle)
        finally:
            parts["cb " + name] += time.thread_time() - t0
            parts["cb " + name + "#"] += 1

    events.Handle._run = timed
    try:
        yield
    finally:
        events.Handle._run = run


# what each part of where_it_goes() is (in this order), from the callbacks' names
_PARTS = (
    ("the socket read, by the period's timer (recv, framing, dispatch)",
     ("cb Transport._let_read", "cb _FdTransport._on_readable")),
    ("the collector taking each message (Collector.take)", ("take",)),
    ("headings made (Collector.heading)", ("heading",)),
    ("headings published (5 NAMED_VALUE_FLOAT a compass packed)", ("publish",)),
    ("the rest of the consumer task (its loop, the inbox)", ("cb TimedService.consume",)),
    ("sending (the socket write)", ("cb MavlinkLink._flush_outbox",)),
    ("the link's other tasks (heartbeat, watchdog) and the solve loop's wake-ups",
     ("cb MavlinkLink._heartbeat_loop", "cb MavlinkLink._watch_silence",
      "cb Service.solve_loop")),
)


def where_it_goes(rate_hz: float = 50.0, seconds: float = 60.0,
                  us_a_message: dict[str, float] | None = None) -> list[str]:
    """The at-sea figure taken apart: the CPU of each part of the live loop (thread CPU of
    the event loop's callbacks, of the collector's calls, of the worker threads), the
    companion restarted on 15 minutes of samples as in the table. Timing every take costs
    some 1 µs of CPU a message itself: the total is a little over the table's.
    ``us_a_message``: filled with each part's µs a message, by the part's name."""
    import tempfile

    parts: collections.Counter[str] = collections.Counter()
    with tempfile.TemporaryDirectory() as d:
        asyncio.run(warm_state(Path(d), rate_hz))
        r = asyncio.run(measure(rate_hz, seconds, warmup_s=AT_SEA_WARMUP_S, state_dir=Path(d),
                                parts=parts))
    wall, n = r["wall_s"], r["messages_per_s"] * r["wall_s"]
    callbacks = sum(v for k, v in parts.items() if k.startswith("cb ") and not k.endswith("#"))
    rows = [(name, sum(parts[k] for k in keys), sum(parts[k + "#"] for k in keys))
            for name, keys in _PARTS]
    consume = parts["cb TimedService.consume"]  # (take, heading and publish run inside it)
    rows[4] = (rows[4][0], consume - parts["take"] - parts["heading"] - parts["publish"],
               rows[4][2])
    named = sum(parts[k] for _, keys in _PARTS for k in keys if k.startswith("cb "))
    rows += [("other callbacks", callbacks - named, 0),
             ("the event loop itself (waiting, timers; between the callbacks)",
              parts["main thread"] - callbacks, 0),
             ("worker threads (flushes, solves)", parts["all threads"] - parts["main thread"], 0),
             ("all", parts["all threads"], 0)]
    out = [f"Where the CPU goes at {rate_hz:g} Hz at sea ({r['messages_per_s']:.0f} messages "
           f"a second, {seconds:g} s window, {r['solves']:.0f} solves in it; "
           "`where_it_goes()`):", "",
           "| part | CPU ms a second | µs a message | calls a second | µs a call |",
           "|---|---:|---:|---:|---:|"]
    for name, cpu_s, calls in rows:
        rate = f"{calls / wall:.1f} | {1e6 * cpu_s / calls:.0f}" if calls else "— | —"
        out.append(f"| {name} | {1e3 * cpu_s / wall:.2f} | {1e6 * cpu_s / n:.1f} | {rate} |")
        if us_a_message is not None:
            us_a_message[name] = 1e6 * cpu_s / n
    return out


def fixed_costs() -> dict[str, float]:
    """What the figures are made of, measured here and now (µs of CPU): a blocking wake-up of
    the event loop (a task sleeping 5 ms: the process sleeps and is woken, as for every chunk
    the link reads at 50 Hz); the per-message path warm (the link's framing and dispatch and
    the collector taking them, as the service does, on a stream of RAW_IMU, SCALED_IMU2 and
    ATTITUDE read 27 messages a chunk — a message each, as at 50 Hz — and 270 a chunk — as
    RowBlocks, as at 400 Hz; best of 5); a heading made and its five NAMED_VALUE_FLOAT packed
    (warm)."""
    from companion.link.framing import RowBlock
    from companion.link.mavlink import MavlinkLink, mavlink
    from companion.live import Collector
    from companion.pipeline import Settings

    async def wakeups(n: int = 400) -> float:
        t0 = time.process_time()
        for _ in range(n):
            await asyncio.sleep(0.005)
        return 1e6 * (time.process_time() - t0) / n

    from helpers.tlog import pack_counted

    mav = mavlink.MAVLink(None, 1, 1)
    pack = functools.partial(pack_counted, mav)  # (sequence numbers as a vehicle sends them)
    frames = []
    for k in range(3600):
        t_s = 1000.0 + 0.002 * k
        frames += [pack(mav.raw_imu_encode(int(t_s * 1e6), 0, 0, 1000, 0, 0, 0, 200, -100, 300,
                                           0, 0)),
                   pack(mav.scaled_imu2_encode(int(t_s * 1e3), 0, 0, 1000, 0, 0, 0, 201, -101,
                                               301, 0)),
                   pack(mav.attitude_encode(int(t_s * 1e3), 0.01, 0.02, 1.0, 0.0, 0.0, 0.0))]

    async def paths() -> tuple[float, float, float]:  # (the per-message path as live, unpaced)
        link = MavlinkLink("tcp:127.0.0.1:9")
        link._vehicle = (1, 1)
        link.deliver_blocks(True)
        sub = link.messages
        per_message = []
        for size in (27, 270):
            chunks = [b"".join(frames[k:k + size]) for k in range(0, len(frames), size)]
            best = math.inf
            for _ in range(5):
                c = Collector(Settings())
                c.auto_flush = False
                link._last_seq.clear()
                t0 = time.process_time()
                for chunk in chunks:
                    link._feed(chunk)
                    while (msg := sub.get_nowait()) is not None:
                        c.take_block(msg) if type(msg) is RowBlock else c.take(msg)
                best = min(best, time.process_time() - t0)
            per_message.append(1e6 * best / len(frames))
        link._transport = object()  # no socket: the packing alone
        link._write = lambda data: None
        svc = service.Service(service.RunConfig(endpoint="tcp:127.0.0.1:9"), link)
        svc.collector = c
        t0 = time.process_time()
        for _ in range(1000):
            svc.publish(c.heading(1))
            svc._last_nvf.clear()
        await asyncio.sleep(0)
        return *per_message, 1e6 * (time.process_time() - t0) / 1000

    message_us, block_us, publish_us = asyncio.run(paths())
    return {"wakeup_us": asyncio.run(wakeups()), "message_us": message_us,
            "block_us": block_us, "publish_us": publish_us, "load": os.getloadavg()[0]}


def wakeup_costs(period_s: float, n: int = 100) -> dict[str, float]:
    """µs of CPU a wake-up after sleeping ``period_s`` (an output period: what ran before is
    out of the caches by then): the process in the kernel alone (epoll), and an asyncio task."""
    import select

    poll = select.epoll()
    t0 = time.process_time()
    for _ in range(n):
        poll.poll(period_s)
    kernel_us = 1e6 * (time.process_time() - t0) / n
    poll.close()

    async def task() -> float:
        t0 = time.process_time()
        for _ in range(n):
            await asyncio.sleep(period_s)
        return 1e6 * (time.process_time() - t0) / n

    return {"kernel_us": kernel_us, "asyncio_us": asyncio.run(task())}


async def floor_cost(rate_hz: float, seconds: float, frame: bool) -> float:
    """CPU µs a message of the least a Python reader of the stream can do at real time: the
    simulator's TCP socket (RAW_IMU, SCALED_IMU2 and ATTITUDE at ``rate_hz``) read once an
    output period by a timer of the event loop (no reader registered between, as the link's
    pacing does), the bytes dropped, or (``frame``) cut into the messages the companion's
    framer decodes; nothing else."""
    from companion.link.framing import Framer
    from companion.link.mavlink import mavlink

    port = free_port()
    sim = start_sim(port, rate_hz)
    try:
        loop = asyncio.get_running_loop()
        framer = Framer(lambda _: [], collections.Counter())
        frames, kept = [0], []  # (reading only: the bytes kept, their frames counted after)
        sock = socket.create_connection(("127.0.0.1", port), timeout=10.0)
        mav = mavlink.MAVLink(None, 255, 190)
        for msgid in (mavlink.MAVLINK_MSG_ID_RAW_IMU, mavlink.MAVLINK_MSG_ID_SCALED_IMU2,
                      mavlink.MAVLINK_MSG_ID_ATTITUDE):
            sock.sendall(mav.command_long_encode(
                1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msgid, 1e6 / rate_hz, 0, 0, 0, 0,
                0).pack(mav))
        sock.setblocking(False)

        def read() -> None:
            while True:
                try:
                    data = sock.recv(1 << 16)
                except BlockingIOError:
                    break
                if frame:
                    frames[0] += len(framer.feed(data))
                else:
                    kept.append(data)
                if len(data) < 1 << 16:
                    break
            reading[0] = loop.call_later(1.0 / NVF_HZ, read)

        reading = [loop.call_later(1.0 / NVF_HZ, read)]
        await asyncio.sleep(5.0)
        cpu0, n0, k0 = time.process_time(), frames[0], len(kept)
        await asyncio.sleep(seconds)
        cpu, n, k = time.process_time() - cpu0, frames[0] - n0, len(kept)
        reading[0].cancel()
        sock.close()
        if not frame:
            framer.feed(b"".join(kept[:k0]))  # (up to the window: a frame cut there)
            n = len(framer.feed(b"".join(kept[k0:k])))
    finally:
        sim.terminate()
        sim.wait(10)
    return 1e6 * cpu / max(n, 1)


def fixed_rows(rate_hz: float = 50.0, seconds: float = 20.0,
               floor: dict[str, float] | None = None) -> list[str]:
    """What the figures are made of, and the floor (``floor``: filled with its µs a message,
    reading only and with framing)."""
    f = fixed_costs()
    w = wakeup_costs(1.0 / NVF_HZ)
    read_us, frame_us = (asyncio.run(floor_cost(rate_hz, seconds, frame))
                         for frame in (False, True))
    if floor is not None:
        floor.update(read_us=read_us, frame_us=frame_us)
    return [f"Made of (this machine, now, load average {f['load']:.1f} on {os.cpu_count()} "
            f"cores): a blocking wake-up of the event loop {f['wakeup_us']:.0f} µs of CPU; the "
            f"per-message path warm (framing, dispatch, the collector) {f['message_us']:.1f} µs "
            f"a message in reads of 27 (a message each), {f['block_us']:.1f} µs in reads of 270 "
            "(RowBlocks); "
            f"a heading made and published (5 NAMED_VALUE_FLOAT packed) {f['publish_us']:.0f} µs.",
            "",
            f"The floor at {rate_hz:g} Hz (what any Python reader of the stream pays here, once "
            f"an output period, {1e3 / NVF_HZ:.0f} ms): a wake-up after sleeping that long costs "
            f"{w['kernel_us']:.0f} µs of CPU in the kernel alone and {w['asyncio_us']:.0f} µs as "
            f"an asyncio task (its code is out of the caches by then); a timer of the event loop "
            f"that only reads the simulator's socket then costs {read_us:.1f} µs a message, "
            f"{frame_us:.1f} µs if it also cuts the bytes into messages ({seconds:g} s each)."]


GOAL_US = 20.0  # issue 16: CPU a message at 50 and 400 Hz, solves included


def budget_line(parts: dict[str, float], floor: dict[str, float]) -> str:
    """At 50 Hz, the least a Python live loop here pays against the goal: the floor with
    framing, the collector's take and the alignment and solves in the worker threads (from
    :func:`where_it_goes` and :func:`fixed_rows` of the same run)."""
    take = parts["the collector taking each message (Collector.take)"]
    workers = parts["worker threads (flushes, solves)"]
    least = floor["frame_us"] + take + workers
    return (f"The goal at 50 Hz ({GOAL_US:g} µs a message) against the floor with framing "
            f"({floor['frame_us']:.1f} µs a message) and the two parts a live loop cannot skip, "
            f"as they cost in this run: the collector's take {take:.1f} and the alignment (and "
            f"solves) in worker threads {workers:.1f}: {least:.1f} µs a message before any "
            "heading is made or published, any message counted or dispatched by the link, or "
            f"any other turn of the event loop ({parts['all']:.1f} in all in the breakdown).")


def table(results: list[tuple[str, dict[str, float]]]) -> list[str]:
    rows = [f"| stream rate Hz, start | messages/s in | CPU µs/message (solves included) | "
            f"CPU % of a core | solves in the window | HDG_MAG1 at {NVF_HZ:.0f} Hz: longest "
            "gap ms | its staleness, max ms | latency median µs | latency p99 µs |",
            "|---|---|---|---|---|---|---|---|---|"]
    for start, r in results:
        rows.append(f"| {start} | {r['messages_per_s']:.0f} | {r['cpu_us_per_message']:.1f} | "
                    f"{r['cpu_percent']:.1f} | {r['solves']:.0f} | {1e3 * r['gap_max_s']:.0f} | "
                    f"{1e3 * r['stale_max_s']:.1f} | {r['latency_median_us']:.0f} | "
                    f"{r['latency_p99_us']:.0f} |")
    return rows


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


async def day(hours: float, speedup: float, samples: int = 12
              ) -> list[tuple[float, float, int, float, int]]:
    """(simulated h, RSS MB, rows buffered, CPU µs per message over the interval, solves in
    it) over ``hours`` against the simulator at ``speedup`` over a real socket, the service as
    ``companion run`` runs it. CPU is this process's, all its threads, solves included; at
    ``speedup`` the link reads bigger chunks than at real time (fewer wake-ups a message), but
    the solves follow the vehicle's time, so their share per message is as at sea."""
    port = free_port()
    sim = start_sim(port, 20.0, speedup)
    rows: list[tuple[float, float, int, float, int]] = []
    try:
        cfg = service.RunConfig(endpoint=f"tcp:127.0.0.1:{port}")
        async with service.MavlinkLink(cfg.endpoint) as link:
            svc = service.Service(cfg, link)
            await svc.start()
            c = svc.collector
            tasks = [asyncio.create_task(svc.consume()), asyncio.create_task(svc.solve_loop())]
            step_h = hours / samples
            cpu0, n0, solves0 = time.process_time(), link.stats.messages_received, c.solves
            while not rows or rows[-1][0] < hours - 1e-6:
                while c.boot_time_s < (len(rows) + 1) * step_h * 3600.0:
                    await asyncio.sleep(0.5)
                cpu, n = time.process_time(), link.stats.messages_received
                rows.append((c.boot_time_s / 3600.0, rss_mb(), c.buffered(),
                             1e6 * (cpu - cpu0) / max(1, n - n0), c.solves - solves0))
                cpu0, n0, solves0 = cpu, n, c.solves
                print(f"{rows[-1][0]:.2f} simulated h: RSS {rows[-1][1]:.0f} MB, "
                      f"{rows[-1][2]} rows buffered, {rows[-1][3]:.1f} µs CPU/message, "
                      f"{rows[-1][4]} solves", file=sys.stderr, flush=True)
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    finally:
        sim.terminate()
        sim.wait(10)
    return rows


async def push_at_sea(scenario: str, backups: Path, speedup: float = 40.0) -> dict[str, object]:
    """``companion run --push --reboot`` against the simulator (in this process, at
    ``speedup``) until the push is verified; scored on the simulator's truth."""
    sim = sitl.Simulator(sitl.load_scenario(scenario), seed=3)
    t0 = time.perf_counter()
    async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"), speedup=speedup) as srv:
        stop = asyncio.Event()
        task = asyncio.create_task(srv.run(stop=stop))
        try:
            result = await service.run(service.RunConfig(  # at the default push limit
                endpoint=f"tcp:127.0.0.1:{srv.port}", push=True, reboot=True,
                push_min_span_deg=359.0, solve_period_s=1.0,
                backup_dir=backups, max_run_s=150.0,
                stop_after=(State.VERIFIED, State.ROLLED_BACK)))
        finally:
            stop.set()
            await task
    wall = time.perf_counter() - t0
    truth, cal = sim.truth(), result.calibration
    vehicle, own = [], []
    for r in cal.compasses:
        o = r.observability
        kw = {"max_roll_deg": max(abs(v) for v in o.roll_range_deg),
              "max_pitch_deg": max(abs(v) for v in o.pitch_range_deg),
              "attitude_bias_deg": evaluate.attitude_bias_deg(truth)}
        # the vehicle with what was pushed, turned true with its own (the chart's) declination
        read = evaluate.vehicle_reader(truth, r.index, sim.params.snapshot())
        vehicle.append(evaluate.rms(evaluate.true_heading_error_deg(
            read, truth, cal.earth_field.declination_deg, **kw)))
        # the companion's own heading (HDT, MQTT): its model, its local declination
        ship, _ = evaluate.truth_model(truth, r.index)
        mine = (lambda b, f=r.fit.model, t=ship: f.correct(t.distort(b)))
        own.append(evaluate.rms(evaluate.true_heading_error_deg(
            mine, truth, float(np.median(r.declination_deg)), **kw)))
    # what was predicted for each: the vehicle's magnetic heading (V3, what the push limit is
    # held to) and, with the σ of the declination it turns true with (the chart's, or the
    # anomaly's estimate the written model takes in), its true heading; the companion's own
    # true heading's
    v3 = [r.vehicle.predicted_heading_error_deg for r in cal.compasses]
    return {"state": result.state.value, "reference": cal.reference.yaw_source,
            "vehicle_predicted": v3,
            "vehicle_true_predicted": [float(np.hypot(v, r.declination_sigma_deg))
                                       for v, r in zip(v3, cal.compasses)],
            "own_predicted": [r.true_heading_error_deg for r in cal.compasses],
            "vehicle": vehicle, "own": own, "sim_s": sim.elapsed_s, "wall_s": wall}


def push_rows() -> list[str]:
    import tempfile

    rows = [f"Live push at sea (40× speed-up, push at ≤ {service.RunConfig.push_limit_deg}° "
            "predicted (the default) after a full turn; "
            "scored on the truth after the reboot, independent headings and tilts seen; the "
            "vehicle turns true with its chart declination, the companion with the local "
            "one):", "",
            "| scenario | reference | state | sim s at push | vehicle magnetic: predicted ° "
            "(c1 / c2) | vehicle true: predicted / RMS after ° (c1; c2) | companion true: "
            "predicted / RMS ° (c1; c2) | wall s |",
            "|---|---|---|---|---|---|---|---|"]

    def pairs(predicted: list[float], got: list[float]) -> str:
        return "; ".join(f"{p:.3f} / {g:.3f}" for p, g in zip(predicted, got))

    with tempfile.TemporaryDirectory() as d:
        for name in PUSH_SCENARIOS:
            r = asyncio.run(push_at_sea(name, Path(d) / name))
            rows.append(f"| {name} | {r['reference']} | {r['state']} | {r['sim_s']:.0f} | "
                        f"{' / '.join(f'{v:.3f}' for v in r['vehicle_predicted'])} | "
                        f"{pairs(r['vehicle_true_predicted'], r['vehicle'])} | "
                        f"{pairs(r['own_predicted'], r['own'])} | {r['wall_s']:.0f} |")
    return rows


def main(seconds: float = 60.0, day_hours: float = 0.0, day_speedup: float = 100.0,
         beside_sitl: bool = False, push: bool = False, udp: bool = False) -> list[str]:
    import tempfile

    results = []
    for rate, warm in ((50.0, False), (50.0, True), (400.0, False), (400.0, True)):
        with tempfile.TemporaryDirectory() as d:
            if warm:
                asyncio.run(warm_state(Path(d), rate))
            r = asyncio.run(measure(rate, seconds, warmup_s=AT_SEA_WARMUP_S if warm else 5.0,
                                    state_dir=Path(d) if warm else None))
        start = f"at sea (15 min kept, {AT_SEA_WARMUP_S:.0f} s in)" if warm else "from nothing"
        results.append((f"{rate:.0f}, {start}", r))
    for rate in (50.0, 400.0) if udp else ():
        results.append((f"{rate:.0f}, from nothing, UDP (a datagram a message)",
                        asyncio.run(measure(rate, seconds, udp=True))))
    parts: dict[str, float] = {}
    floor: dict[str, float] = {}
    rows = table(results) + ["", *where_it_goes(50.0, seconds, parts), "",
                             *fixed_rows(floor=floor), "", budget_line(parts, floor)]
    print("\n".join(rows), flush=True)
    if beside_sitl:
        rows += ["", *sitl_rows(seconds)]
    if push:
        rows += ["", *push_rows()]
    if day_hours > 0:
        d = asyncio.run(day(day_hours, day_speedup))
        rows += ["", f"Memory over {day_hours:g} simulated hours (`companion sitl --speedup "
                 f"{day_speedup:g}`, real socket, 20 Hz streams):", "",
                 "| simulated h | RSS MB | rows buffered | CPU µs/message in the interval "
                 "(solves included) | solves in it |", "|---:|---:|---:|---:|---:|",
                 *(f"| {h:.1f} | {m:.0f} | {b:,} | {u:.1f} | {k} |" for h, m, b, u, k in d)]
    print("\n".join(rows))
    return rows


if __name__ == "__main__":
    import argparse

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--nvf-hz", type=float, default=NVF_HZ, help="the heading output's rate")
    p.add_argument("--day-hours", type=float, default=0.0)
    p.add_argument("--day-speedup", type=float, default=100.0)
    p.add_argument("--sitl", action="store_true", help="also beside real ArduPilot SITL")
    p.add_argument("--push", action="store_true", help="also a live push at sea (simulator)")
    p.add_argument("--udp", action="store_true",
                   help="also over UDP (udpin), the simulator sending a datagram a message")
    a = p.parse_args()
    NVF_HZ = a.nvf_hz
    main(a.seconds, a.day_hours, a.day_speedup, a.sitl, a.push, a.udp)

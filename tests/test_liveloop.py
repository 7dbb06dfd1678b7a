"""The live loop's weight and steadiness: the heading output never waits for a solve, solves
come on new information only, and the collector's memory is bounded (issue 16, item 3)."""

from __future__ import annotations

import math
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import sitl
from companion.live import FLUSH_PERIOD_S, Collector
from companion.pipeline import Settings
from companion.samples import CompassSamples, SampleReservoir
from companion.schedule import SolveSchedule
from helpers.tlog import pack_counted


def chunk(heading_deg: float, n: int = 400, t0_s: float = 0.0, roll_deg: float = 10.0,
          seed: int = 0) -> CompassSamples:
    """``n`` samples at one heading, rolling ±``roll_deg`` (8 s) and pitching ±3° (2 s): the
    same attitudes again in every 8 s."""
    rng = np.random.default_rng(seed)
    t = t0_s + 0.02 * np.arange(n)
    roll = np.radians(roll_deg) * np.sin(2 * np.pi * t / 8.0)
    pitch = np.radians(3.0) * np.sin(2 * np.pi * t / 2.0)
    field = rng.normal(0.0, 1.0, (n, 3)) + [200.0, 0.0, 450.0]
    return CompassSamples(1, "RAW_IMU", t, np.zeros(n, np.int64), field, field, roll, pitch,
                          np.full(n, np.radians(heading_deg)), np.full(n, 60.0),
                          np.full(n, 30.0), np.tile([150.0, 10.0, 480.0], (n, 1)))


def test_the_schedule_solves_on_new_attitudes_and_time_not_on_the_clock():
    res = SampleReservoir(2000)
    reservoirs = {1: res}
    s = SolveSchedule(min_period_s=5.0, refresh_s=300.0, min_samples=200)
    res.add(chunk(10.0, n=100, roll_deg=1.0), np.eye(3))
    assert s.due(0.0, 2.0, reservoirs) is None  # too few samples for a fit
    res.add(chunk(10.0, n=400, t0_s=8.0), np.eye(3))
    assert s.due(1.0, 10.0, reservoirs) == "first"
    s.started(1.0, 10.0, reservoirs, "first")
    cells = res.cells_seen
    for k in range(1, 20):  # the same heading and tilts, again and again: nothing new
        res.add(chunk(10.0, n=400, t0_s=16.0 + 8.0 * k, seed=k), np.eye(3))
        assert s.due(1.0 + 10.0 * k, 10.0 + 8.0 * k, reservoirs) is None, k
    assert res.cells_seen <= cells + 1  # (rounding at a cell's edge)
    res.add(chunk(100.0, n=400, t0_s=170.0), np.eye(3))  # a turn: new headings
    assert res.cells_seen > cells
    assert s.due(300.0, 178.0, reservoirs) == "new attitudes"
    s.started(300.0, 178.0, reservoirs, "new attitudes")
    assert s.due(303.0, 180.0, reservoirs) is None  # never sooner than min_period_s
    res.add(chunk(100.0, n=400, t0_s=480.0, seed=99), np.eye(3))
    assert s.due(400.0, 477.0, reservoirs) is None  # 299 s of data: not yet
    assert s.due(400.0, 478.0, reservoirs) == "refresh"
    s.started(400.0, 478.0, reservoirs, "refresh")
    assert s.due(500.0, 900.0, reservoirs) is None  # time alone, no sample added: nothing new
    s.invalidate()  # a push changed the parameters
    assert s.due(500.0, 900.0, reservoirs) == "parameters"
    assert s.reasons == {"first": 1, "new attitudes": 1, "refresh": 1}
    s.started(500.0, 900.0, reservoirs, "parameters")
    s.cost(0.3)  # that solve took 0.3 s of CPU: the next not within 30 s (1 % of a core)
    s.invalidate()
    assert s.due(600.0, 929.0, reservoirs) is None
    assert s.due(600.0, 931.0, reservoirs) == "parameters"


def test_full_reservoirs_refresh_only_when_the_samples_since_pay_for_it():
    """Once the reservoirs are full (at sea), a refresh (time alone, no new attitude) starts
    only when the samples added since the last solve have earned its CPU at
    max_cost_per_sample_s each; while they fill (the first minutes) it comes after refresh_s."""
    s = SolveSchedule(min_period_s=5.0, refresh_s=300.0, min_samples=200,
                      max_cost_per_sample_s=1e-4, max_duty=0.01)
    filling, full = SampleReservoir(20000), SampleReservoir(1000)
    for res in (filling, full):
        res.add(chunk(10.0, n=1000), np.eye(3))
        s.started(0.0, 10.0, {1: res}, "first")
        s.cost(0.2)  # 0.2 s of CPU: 2000 samples at 100 µs each before a refresh, once full
        res.add(chunk(10.0, n=1000, t0_s=100.0, seed=2), np.eye(3))  # the same attitudes
    assert s.due(400.0, 400.0, {1: filling}) == "refresh"
    assert s.due(400.0, 400.0, {1: full}) is None  # 1000 samples since: not yet
    full.add(chunk(10.0, n=999, t0_s=200.0, seed=3), np.eye(3))
    assert s.due(400.0, 400.0, {1: full}) is None  # 1999
    full.add(chunk(10.0, n=1, t0_s=230.0, seed=4), np.eye(3))
    assert s.due(400.0, 400.0, {1: full}) == "refresh"  # 2000
    s.started(400.0, 400.0, {1: full}, "refresh")
    full.add(chunk(100.0, n=500, t0_s=400.0), np.eye(3))  # a turn: new information, at once
    assert s.due(500.0, 500.0, {1: full}) == "new attitudes"


def feed(collector, sim, until_s: float, rate_hz: float, every_s: float = 5.0,
         each=lambda: None) -> int:
    """The simulator's packets, parsed as the link does (its framer), into the collector
    (which flushes by itself); ``each()`` every ``every_s`` simulated s. Returns messages."""
    import collections

    from companion.link.framing import Framer
    from companion.link.signing import SigningParser
    from sitl.server import request_logging_rates

    request_logging_rates(sim, rate_hz, 5.0)
    framer = Framer(SigningParser(None).parse_buffer, collections.Counter())
    n = 0
    while sim.elapsed_s < until_s - 1e-9:
        packets = sim.advance(every_s)
        for (t_us, _), msg in zip(packets, framer.feed(b"".join(p for _, p in packets))):
            msg._timestamp = t_us * 1e-6
            collector.take(msg)
            n += 1
        each()
    return n


@pytest.mark.parametrize(("scenario", "most", "least"), [
    ("roll_only_fixed_heading", 6, 1),  # one heading: the first solve, a refresh or two
    ("moderate_turn", 200, 8),  # a turn through all headings: solves while it turns
])
def test_solves_follow_new_information(scenario, most, least):
    """Against the simulator for 20 simulated minutes, solving when the schedule says (the
    service's rule, with data time for the wall clock): a steady heading is not solved again
    and again (every 5 s would be 240 solves), a turn is."""
    sim = sitl.Simulator(sitl.load_scenario(scenario), seed=1)
    c = Collector(Settings(), source=(1, 1))
    c.set_params(sim.params.snapshot())
    s = SolveSchedule(min_period_s=5.0, refresh_s=300.0)

    def check():
        why = s.due(c.boot_time_s, c.boot_time_s, c.reservoirs)
        if why is not None:
            s.started(c.boot_time_s, c.boot_time_s, c.reservoirs, why)

    feed(c, sim, 1200.0, 20.0, each=check)
    solves = sum(s.reasons.values())
    assert least <= solves <= most, s.reasons
    assert s.reasons.get("first") == 1
    if scenario == "roll_only_fixed_heading":
        assert s.reasons.get("refresh", 0) <= 1200.0 / 300.0


def test_the_collectors_memory_is_bounded_over_hours():
    """An hour simulated at 20 Hz into a small reservoir: the rows left between flushes, the
    reservoirs, the cells seen and the arrival offsets stay bounded; the Python objects
    allocated do not grow between the first quarter hour and the end (tracemalloc would make
    this test ten times slower)."""
    import sys

    sim = sitl.Simulator(sitl.load_scenario("moderate_turn"), seed=1)
    c = Collector(Settings(), source=(1, 1), capacity=3000)
    c.set_params(sim.params.snapshot())
    buffered: list[int] = []
    blocks: list[int] = []
    messages = feed(c, sim, 3600.0, 20.0, every_s=60.0, each=lambda: (
        buffered.append(c.buffered()), blocks.append(sys.getallocatedblocks())))
    # what waits between flushes: at most a flush period and a few seconds of every message,
    # each making its own row and, when timed, its arrival's clock-offset row (cut to 512 at
    # every flush), on top of the offsets kept
    per_s = messages / 3600.0
    assert max(buffered) <= (FLUSH_PERIOD_S + 5.0) * 2 * per_s + 3 * 512, (max(buffered), per_s)
    assert max(buffered[30:]) <= max(buffered[:15]) * 1.05  # nothing grows with time
    assert all(len(r) <= 3000 for r in c.reservoirs.values())
    assert all(len(r._chunks) <= 3 for r in c.reservoirs.values())
    assert len(c._arrival) <= 256 and len(c._corrections) <= 6
    growth = max(blocks[15:]) - max(blocks[:15])
    assert growth < 20_000, growth  # about a megabyte of small objects
    assert math.isfinite(c.boot_time_s) and c.boot_time_s == pytest.approx(3600.0, abs=1.0)


def test_the_heading_output_has_no_gap_across_solves(tmp_path):
    """`companion run` (its service, with --state-dir: the reports are written after every
    solve) in its own process beside the built-in simulator at real time, over a real TCP
    socket: the vehicle hears HDG_MAG1 at the output's rate with no gap over two of its periods
    and no value staler than that, while the companion solves several times (it used to stall
    0.5-1.1 s after every solve, then send 5-9° stale values). The output at 2 Hz: on this
    loaded 2-core machine the operating system alone delays a process by a few tenths of a
    second now and then (benchmarks/liveloop.py measures the gaps at 5 and 20 Hz)."""
    nvf_hz = 2.0
    heard: list[tuple[float, str, float]] = []  # (receipt, name or text, staleness s)

    class Recording(sitl.Simulator):
        def receive(self, msg):
            if msg.get_type() == "NAMED_VALUE_FLOAT" and msg.name == "HDG_MAG1":
                heard.append((time.monotonic(), "HDG_MAG1",
                              self.elapsed_s - msg.time_boot_ms * 1e-3))
            elif msg.get_type() == "STATUSTEXT":
                heard.append((time.monotonic(), msg.text, math.nan))
            return super().receive(msg)

    sim = Recording(sitl.load_scenario("moderate_turn"), seed=2)
    with sitl.BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=1.0) as srv:
        code = ("import asyncio, pathlib, sys; from companion import service; "
                "asyncio.run(service.run(service.RunConfig(endpoint=sys.argv[1], "
                f"nvf_hz={nvf_hz}, solve_period_s=1.0, max_run_s=300.0, "
                "state_dir=pathlib.Path(sys.argv[2]))))")
        proc = subprocess.Popen([sys.executable, "-c", code, f"tcp:127.0.0.1:{srv.port}",
                                 str(tmp_path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True)
        try:
            deadline = time.monotonic() + 240.0
            while time.monotonic() < deadline and sum(
                    "SOLVING" in h[1] for h in heard[:]) < 3:
                time.sleep(0.5)
            time.sleep(2.0)  # and the output after the last solve
        finally:
            proc.terminate()
            out, err = proc.communicate(timeout=60)
    assert "Traceback" not in err, err
    solves = [t for t, text, _ in heard if "SOLVING" in text]
    assert len(solves) >= 3, out
    assert (tmp_path / "calibration" / "deviation.png").exists()  # the reports were written
    values = [(t, stale) for t, name, stale in heard if name == "HDG_MAG1"]
    t = np.array([v[0] for v in values])
    t = t[t > solves[0] - 1.0]  # from a second before the first solve
    period_s = 1.0 / nvf_hz
    gaps = np.diff(t)
    assert len(gaps) > 10 and gaps.max() <= 2 * period_s, (gaps.max(), len(gaps))
    stale = np.array([v[1] for v in values if v[0] > solves[0] - 1.0])
    assert stale.max() <= 2 * period_s, stale.max()


def vehicle_stream(seconds: float = 24.0, rate_hz: float = 50.0) -> list[bytes]:
    """Reads (bytes) of a vehicle's mag, attitude, position and clock messages, as the link
    gets them: the vehicle (1/1) reboots 14 s in (its clock back to 0.5 s) within a read,
    another vehicle's RAW_IMU (2/1, the first 5 s), our own echoed ATTITUDE (the link's
    255/190) and VFR_HUD (read by nobody) come in between, every 50th frame is lost on the way
    and a few come late."""
    from companion.link.mavlink import mavlink

    packers = {src: mavlink.MAVLink(None, *src) for src in ((1, 1), (2, 1), (255, 190))}
    frames, k = [], 0
    for step in range(int(seconds * rate_hz)):
        t = step / rate_hz
        boot_s = t if t < 14.0 else 0.5 + (t - 14.0)
        ms, us = int(boot_s * 1e3), int(boot_s * 1e6)
        v = packers[(1, 1)]
        msgs = [(v, v.raw_imu_encode(us, 0, 0, 1000, 0, 0, 0, 200 + step % 7, -100, 300, 0, 0)),
                (v, v.scaled_imu2_encode(ms, 0, 0, 1000, 0, 0, 0, 201, -101 - step % 5, 301,
                                         0)),
                (v, v.attitude_encode(ms, 0.01 * (step % 9), 0.02, 1.0 + 0.001 * step, 0.1,
                                      0.2, 0.3))]
        if step % 10 == 0:
            msgs += [(v, v.gps_raw_int_encode(us, 3, 600000000, 300000000, 1000, 100, 100,
                                              250, 9000, 12)),
                     (v, v.global_position_int_encode(ms, 600000000, 300000000, 1000, 500,
                                                      100, 20, 0, 9000))]
        if step % 50 == 0:
            msgs.append((v, v.system_time_encode(1_700_000_000_000_000 + us, ms)))
        if step % 4 == 0:  # read by nobody: counted, not decoded
            msgs.append((v, v.vfr_hud_encode(1.0, 2.0, 90, 50, 10.0, 0.5)))
        if step % 37 == 0 and t < 5.0:
            o = packers[(2, 1)]
            msgs.append((o, o.raw_imu_encode(us, 0, 0, 1000, 0, 0, 0, 1, 2, 3, 0, 0)))
        if step % 41 == 0:
            o = packers[(255, 190)]
            msgs.append((o, o.attitude_encode(ms, 0.5, 0.5, 0.5, 0.0, 0.0, 0.0)))
        for mav, msg in msgs:
            k += 1
            frame = pack_counted(mav, msg)
            if k % 50:
                frames.append(frame)
    for k in (2000, 2600, 3200, 3800):  # packets late
        frames[k], frames[k + 3] = frames[k + 3], frames[k]
    reads, at = [], 0
    while at < len(frames):  # reads of 40 to 200 frames: blocks and messages both
        n = 40 + (at * 7) % 160
        reads.append(b"".join(frames[at:at + n]))
        at += n
    return reads


def test_blocks_of_rows_leave_the_collector_as_a_message_each_does(monkeypatch):
    """The live link's RowBlocks (a read of BLOCK_MIN_BYTES or more: its RAW_IMU, SCALED_IMU2
    and ATTITUDE rows taken at once, with numpy) leave the collector and the link's counts
    exactly as the same bytes taken a message each: rows, clocks, the latest field and
    attitude, arrival offsets, messages counted and lost, the reboot seen — over a stream
    with a reboot within a read, another vehicle, our own echo, lost and late frames, an
    unusable compass and a push (rows of a compass not taken meanwhile)."""
    import asyncio

    from companion.link.framing import RowBlock
    from companion.link.mavlink import MavlinkLink
    from companion.live import State

    reads = vehicle_stream()
    now = [0.0]  # the arrival of each read, the same in both runs
    monkeypatch.setattr(time, "time", lambda: now[0])

    def run(blocks: bool):
        link = MavlinkLink("tcp:127.0.0.1:9")
        link._vehicle = (1, 1)
        restores: list[str] = []
        link._schedule_restore = restores.append
        link.decode_only(["RAW_IMU", "SCALED_IMU2", "ATTITUDE", "GPS_RAW_INT",
                          "GLOBAL_POSITION_INT", "SYSTEM_TIME"])
        link.deliver_blocks(blocks)
        c = Collector(Settings(), source=(1, 1))
        c.auto_flush = False
        taken, kinds = [], {RowBlock: 0, "message": 0}
        for k, read in enumerate(reads):
            part = k / len(reads)
            c.state = State.PUSHING if 0.4 <= part < 0.45 else State.COLLECTING
            c.unusable = {2: ("COMPASS_OFS2_X",)} if 0.8 <= part < 0.85 \
                else {3: ("COMPASS_OFS3_X",)}
            now[0] = 1.8e9 + 0.2 * k
            link._feed(read)
            for item in list(link.messages._items):
                if type(item) is RowBlock:
                    kinds[RowBlock] += 1
                    for index in c.take_block(item):
                        taken.append((k, index))
                else:
                    kinds["message"] += 1
                    if index := c.take(item):
                        taken.append((k, index))
            link.messages._items.clear()
        r = c._rows
        state = (r.mag, r.attitude, r.gps, r.global_position, r.system_time, r.record_time,
                 dict(r.counts), (r.clock.boot, r.clock.t_s), c._latest, c._attitude,
                 list(c._arrival), c._boot_t, c._first_s, c._flushed_s, c._epoch,
                 sorted(set(taken)), dict(link._by_type), link._counts["packets_lost"],
                 restores)
        return state, kinds

    async def both():
        return run(False), run(True)

    (one_by_one, kinds_one), (blocked, kinds_blocked) = asyncio.run(both())
    assert kinds_one[RowBlock] == 0 and kinds_blocked[RowBlock] > 20
    names = ["mag", "attitude", "gps", "global_position", "system_time", "record_time",
             "counts", "clock", "latest", "attitude now", "arrival", "boot_t", "first_s",
             "flushed_s", "epoch", "taken", "by_type", "packets_lost", "restores"]
    for name, a, b in zip(names, one_by_one, blocked):
        assert a == b, name
    mag, attitude = one_by_one[0], one_by_one[1]  # (the rows since the reboot)
    assert len(attitude) > 400 and len(mag["RAW_IMU"]) > 400 and not mag["SCALED_IMU3"]
    assert one_by_one[-1] == ["rebooted"] and 50 < one_by_one[-2] < 150  # (1 in 50 of some 4,200)
    assert one_by_one[16]["VFR_HUD"] > 100
    assert one_by_one[16]["RAW_IMU"] > 2 * len(mag["RAW_IMU"])  # before it, another vehicle's

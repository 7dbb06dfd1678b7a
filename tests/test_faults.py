"""Link faults (sitl.faults): the pure decisions, the scenario and CLI settings, and the
companion's MavlinkLink against a faulty simulator over real sockets.

The socket tests run the simulator at a high speedup, so that the vehicle's 1 Hz HEARTBEAT comes
every 10 ms of wall time, and give the link small back-off and silence timeouts. The 100-cycle
tests run ``companion sitl --disconnect-every-s`` in its own process, so that the memory,
threads and descriptors counted are the link's alone (about 8 s for TCP, 13 s for UDP); the
others run it on a thread (BackgroundServer).
"""

from __future__ import annotations

import asyncio
import gc
import logging
import os
import random
import socket
import subprocess
import sys
import threading
import time
import tracemalloc
from collections.abc import Awaitable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from companion.link import LinkError, MavlinkLink, ParamClient
from companion.live import Collector
from companion.pipeline import Settings
from companion.service import NEEDED_PARAMS, STREAMS
from sitl import BackgroundServer, Simulator, load_scenario
from sitl.cli import main as sitl_main
from sitl.cli import parse_config
from sitl.faults import MAX_HOLD_S, LinkFaults, Outages, PacketFaults
from sitl.scenario import CONFIG_DIR, FaultConfig, ScenarioError, faults_from_dict
from helpers.waiting import until

T = TypeVar("T")
ROOT = Path(__file__).resolve().parents[1]
SPEEDUP = 100.0  # simulated s per wall s: the vehicle's HEARTBEAT every 10 ms
FAST: dict[str, Any] = {"reconnect_backoff_s": (0.005, 0.02), "heartbeat_period_s": 0.05,
                        "vehicle_timeout_s": 0.04, "connect_timeout_s": 1.0}
CYCLES = 100
HEARTBEAT_WAIT_S = 30.0  # a loaded 2-core machine: generous; it returns at the next heartbeat


def run(coro: Awaitable[T], timeout_s: float = 45.0) -> T:
    async def bounded() -> T:
        async with asyncio.timeout(timeout_s):
            return await coro
    return asyncio.run(bounded())


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def open_fds() -> int:
    return len(os.listdir("/proc/self/fd"))


def push_all(faults: PacketFaults[int], n: int, dt_s: float = 0.001) -> list[int]:
    """Offer 0..n-1, one every dt_s, collecting what is due; then everything left."""
    out: list[int] = []
    for i in range(n):
        faults.push(i, i * dt_s)
        out += faults.pop_due(i * dt_s)
    out += faults.pop_due(n * dt_s + 3600.0)
    return out


# ---- the pure decisions ------------------------------------------------------------------------

@pytest.mark.parametrize("config", [
    FaultConfig(drop=0.2),
    FaultConfig(duplicate=0.3),
    FaultConfig(reorder=0.25, reorder_max=5),
    FaultConfig(drop=0.2, duplicate=0.1, reorder=0.1, reorder_max=3),
])
def test_rates_and_conservation(config: FaultConfig) -> None:
    n = 20000
    f: PacketFaults[int] = PacketFaults(config, random.Random(7))
    out = push_all(f, n)
    c = f.counts
    # drop, then hold back of what is left, then duplicate of what is left (sitl.faults doc)
    p_drop = config.drop
    p_held = (1 - p_drop) * config.reorder
    p_dup = (1 - p_drop) * (1 - config.reorder) * config.duplicate
    for count, p in ((c.dropped, p_drop), (c.held, p_held), (c.duplicated, p_dup)):
        sigma = np.sqrt(n * p * (1 - p))
        assert abs(count - n * p) <= 4 * sigma + 1e-9, (count, n * p)
    assert c.offered == n and len(f) == 0
    assert len(out) == c.delivered == n - c.dropped + c.duplicated
    assert len(set(out)) == n - c.dropped  # every packet not lost arrives (once or twice)


def test_reordering_displaces_by_at_most_reorder_max() -> None:
    f: PacketFaults[int] = PacketFaults(FaultConfig(reorder=0.3, reorder_max=3),
                                        random.Random(2))
    out = push_all(f, 5000)
    assert sorted(out) == list(range(5000))  # nothing lost or repeated
    position = {p: i for i, p in enumerate(out)}
    passed_by = [sum(1 for q in range(p + 1, min(p + 10, 5000)) if position[q] < position[p])
                 for p in range(5000)]
    assert max(passed_by) == 3 and 0.2 < np.mean([k > 0 for k in passed_by]) < 0.4
    assert out != list(range(5000))


def test_delay_and_jitter_delay_in_order() -> None:
    f: PacketFaults[int] = PacketFaults(FaultConfig(delay_ms=50.0, jitter_ms=20.0),
                                        random.Random(3))
    for i in range(100):
        f.push(i, 0.0)
    assert f.pop_due(0.0499) == []
    assert f.pop_due(0.0701) == list(range(100))  # all within delay + jitter, in order
    assert f.counts.delivered == 100 and len(f) == 0


def test_a_held_packet_goes_out_when_traffic_stops() -> None:
    f: PacketFaults[str] = PacketFaults(FaultConfig(reorder=1.0, reorder_max=5),
                                        random.Random(0))
    f.push("a", 0.0)
    assert f.pop_due(MAX_HOLD_S - 0.01) == [] and len(f) == 1
    assert f.pop_due(MAX_HOLD_S) == ["a"]


def test_same_seed_same_faults() -> None:
    config = FaultConfig(drop=0.2, duplicate=0.1, reorder=0.1, jitter_ms=5.0)
    a = push_all(PacketFaults(config, random.Random("x")), 2000)
    b = push_all(PacketFaults(config, random.Random("x")), 2000)
    c = push_all(PacketFaults(config, random.Random("y")), 2000)
    assert a == b and a != c


@pytest.mark.parametrize("config, extra, down_at, up_at", [
    (FaultConfig(disconnect_every_s=2.0, disconnect_for_s=0.5), None,
     [2.0, 2.49, 4.0, 10.2], [0.0, 1.99, 2.5, 3.9, 4.5]),
    (FaultConfig(disconnect_at_s=(1.0, 5.0), disconnect_for_s=0.25), None,
     [1.0, 1.2, 5.0], [0.9, 1.25, 3.0, 5.25, 100.0]),
    (FaultConfig(), (3.0, 0.1), [3.0, 3.09], [2.99, 3.1, 1e6]),
])
def test_outage_windows(config: FaultConfig, extra: tuple[float, float] | None,
                        down_at: list[float], up_at: list[float]) -> None:
    for t in sorted(down_at + up_at):  # in time order: the past is forgotten
        outages = Outages(config)
        if extra is not None:
            outages.add(*extra)
        assert outages.down(t) == (t in down_at), t


def test_link_faults_per_destination_and_incoming() -> None:
    lf = LinkFaults(FaultConfig(drop=0.5, incoming=True), seed=1)
    a = lf.send("a", [b"%d" % i for i in range(1000)], 0.0)
    b = lf.send("b", [b"%d" % i for i in range(1000)], 0.0)
    assert a != b and 400 < len(a) < 600 and 400 < len(b) < 600  # independent connections
    heard = lf.hear(list(range(1000)), 0.0)
    assert 400 < len(heard) < 600 and lf.heard_counts.dropped == 1000 - len(heard)
    lf.forget("a")
    assert lf.counts().offered == 2000 and lf.counts("a").offered == 0
    assert LinkFaults(FaultConfig(drop=0.5), seed=1).hear([1, 2, 3], 0.0) == [1, 2, 3]


# ---- settings: scenario [faults] and the simulator's options -----------------------------------

def scenario_with(tmp_path: Path, faults: str) -> Path:
    path = tmp_path / "faulty.toml"
    path.write_text((CONFIG_DIR / "calm_turn.toml").read_text() + "\n[faults]\n" + faults)
    return path


def test_faults_table_in_a_scenario(tmp_path: Path) -> None:
    s = load_scenario(scenario_with(tmp_path, "drop = 0.2\nreorder = 0.1\nreorder_max = 4\n"
                                              "delay_ms = 30\ndisconnect_at_s = [5, 12.5]\n"
                                              "incoming = true\n"))
    assert s.faults == FaultConfig(drop=0.2, reorder=0.1, reorder_max=4, delay_ms=30.0,
                                   disconnect_at_s=(5.0, 12.5), incoming=True)
    assert s.faults.active and not load_scenario("calm_turn").faults.active


@pytest.mark.parametrize("table, says", [
    ("drop = 1.5", "faults.drop: must be <= 1.0, got 1.5"),
    ("dorp = 0.1", "faults.dorp: unknown key"),
    ("reorder_max = 0", "faults.reorder_max: must be >= 1, got 0"),
    ("disconnect_at_s = [1, -2]", "faults.disconnect_at_s[1]: must be >= 0.0, got -2.0"),
    ("disconnect_at_s = 3", "faults.disconnect_at_s: expected an array of numbers, got 3"),
    ("disconnect_every_s = 2\ndisconnect_for_s = 2",
     "faults.disconnect_for_s: must be shorter than disconnect_every_s (2)"),
    ("incoming = 1", "faults.incoming: expected true or false, got 1"),
])
def test_bad_faults_table_names_file_and_key(tmp_path: Path, table: str, says: str) -> None:
    path = scenario_with(tmp_path, table + "\n")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: {says}"


def test_sitl_options_override_the_scenario(tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = scenario_with(tmp_path, "drop = 0.2\nduplicate = 0.05\n")
    cfg = parse_config(["--scenario", str(path), "--drop", "0.1", "--reorder", "0.2",
                        "--delay-ms", "20", "--disconnect-at-s", "3,9", "--faults-incoming"])
    assert cfg.scenario.faults == FaultConfig(drop=0.1, duplicate=0.05, reorder=0.2,
                                              delay_ms=20.0, disconnect_at_s=(3.0, 9.0),
                                              incoming=True)
    assert parse_config(["--scenario", "calm_turn"]).scenario.faults == FaultConfig()
    assert faults_from_dict({"jitter_ms": 5}) == FaultConfig(jitter_ms=5.0)
    for argv, says in ((["--drop", "2"], "--drop: must be <= 1.0, got 2.0"),
                       (["--disconnect-every-s", "1", "--disconnect-for-s", "1"],
                        "--disconnect-for-s: must be shorter than disconnect_every_s (1)"),
                       (["--tlog", str(tmp_path / "x.tlog"), "--drop", "0.1"],
                        "link faults need a live endpoint")):
        assert sitl_main(["--scenario", "calm_turn", *argv]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and says in err


# ---- the link against a faulty simulator, over real sockets ------------------------------------

@contextmanager
def sim_process(tmp_path: Path, *args: str) -> Iterator[None]:
    """``companion sitl`` in its own process (its memory, threads and sockets are not ours)."""
    with open(tmp_path / "sitl.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "sitl", "--scenario", "calm_turn",
                                 "--speedup", str(SPEEDUP), *args], cwd=ROOT,
                                stdout=subprocess.DEVNULL, stderr=log)
        try:
            yield
        finally:
            proc.terminate()
            assert proc.wait(10.0) == 0, (tmp_path / "sitl.log").read_text()


async def connect_when_listening(url: str, timeout_s: float = 15.0) -> MavlinkLink:
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        link = MavlinkLink(url, source_system=42, **FAST)
        try:
            return await link.__aenter__()
        except LinkError:
            if loop.time() > deadline:
                raise
            await asyncio.sleep(0.1)


@pytest.mark.parametrize("kind", ["tcp", "udp"])
def test_100_disconnect_cycles_leave_memory_tasks_and_fds_flat(
        kind: str, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    """``companion sitl --disconnect-every-s`` takes the link down over and over; after each
    outage the link has reconnected (TCP: when the port listens again; UDP: a fresh socket once
    the vehicle has been silent for vehicle_timeout_s) and messages flow again."""
    if kind == "tcp":
        port, every_s, for_s = free_port(socket.SOCK_STREAM), 0.07, 0.02
        where, url = ["--listen", f"tcp:127.0.0.1:{port}"], f"tcp:127.0.0.1:{port}"
    else:
        port, every_s, for_s = free_port(socket.SOCK_DGRAM), 0.12, 0.08
        where, url = ["--connect", f"udpout:127.0.0.1:{port}"], f"udpin:127.0.0.1:{port}"
    caplog.set_level(logging.ERROR, "companion.link")  # pytest keeps every record it captures

    async def cycle(link: MavlinkLink, i: int) -> None:
        before = link.stats.reconnects
        await until(lambda: link.stats.reconnects > before, HEARTBEAT_WAIT_S, f"reconnect {i}")
        received = link.stats.messages_received
        hb = await link.wait_heartbeat(HEARTBEAT_WAIT_S)
        assert hb.get_srcSystem() == 1 and link.stats.messages_received > received
        while link.messages.get_nowait() is not None:  # the application's part: consume
            pass

    async def main() -> dict[str, object]:
        link = await connect_when_listening(url)
        try:
            await link.wait_vehicle(10.0)
            for i in range(3):  # warm up: first reconnect, logging, caches
                await cycle(link, i)
            gc.collect()
            fds0, tasks0 = open_fds(), asyncio.all_tasks()
            threads0, rss0 = threading.active_count(), rss_mb()
            reconnects0, t0 = link.stats.reconnects, time.monotonic()
            tracemalloc.start()
            try:
                for i in range(CYCLES):
                    await cycle(link, i)
                gc.collect()
                grown_b, _ = tracemalloc.get_traced_memory()
            finally:
                tracemalloc.stop()
            tasks = asyncio.all_tasks()
            return {"fds": open_fds() - fds0, "tasks": len(tasks) - len(tasks0),
                    "new_tasks": sorted(t.get_coro().__qualname__ for t in tasks - tasks0),
                    "threads": threading.active_count() - threads0, "rss_mb": rss_mb() - rss0,
                    "traced_mb": grown_b / 2**20, "crc": link.stats.crc_errors,
                    "reconnects": link.stats.reconnects - reconnects0,
                    "outages": (time.monotonic() - t0) / every_s}
        finally:
            await link.__aexit__(None, None, None)

    with sim_process(tmp_path, *where, "--disconnect-every-s", str(every_s),
                     "--disconnect-for-s", str(for_s)):
        got = run(main(), timeout_s=600.0)  # 100 outages: slow on a loaded machine
    assert CYCLES <= got["reconnects"] <= got["outages"] + 2, got  # one per outage at most
    assert abs(got["fds"]) <= 2, got
    # the streams' restore after a reconnect may still be running at either count (it waits for
    # the heartbeat the cycle has just seen); a task leaked per cycle would leave 100
    assert abs(got["tasks"]) <= 1 and got["threads"] == 0, got
    assert got["traced_mb"] < 0.25, got  # net Python allocations over 100 cycles (~0.02)
    assert got["rss_mb"] < 8.0, got  # tracemalloc's own bookkeeping included
    assert got["crc"] == 0


def test_periodic_disconnects_from_the_settings() -> None:
    faults = FaultConfig(disconnect_every_s=0.3, disconnect_for_s=0.05)
    sim = Simulator(load_scenario("calm_turn"), seed=6)
    with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=SPEEDUP, faults=faults) as srv:
        async def main() -> int:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                loop = asyncio.get_running_loop()
                t0 = loop.time()
                # outages every 0.3 s of the server: wait for four (an event, not 1.35 s)
                await until(lambda: link.stats.reconnects >= 4, 60.0, "four reconnects")
                await link.wait_heartbeat(HEARTBEAT_WAIT_S)
                return link.stats.reconnects, (loop.time() - t0) / 0.3
        reconnects, outages = run(main())
        assert 4 <= reconnects <= outages + 1, (reconnects, outages)  # one per outage


class CountingSimulator(Simulator):
    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.heard = 0

    def receive(self, msg: Any) -> None:
        self.heard += 1
        super().receive(msg)


def test_lossy_link_parses_and_counts_what_the_simulator_did() -> None:
    """20 % drop, 10 % held back by up to 3 packets, 10 % duplicated, both ways on TCP: every
    packet the simulator wrote is parsed (no CRC errors: the faults act on whole packets), the
    link counts the drops as sequence gaps, and the vehicle hears what the faults let through."""
    faults = FaultConfig(drop=0.2, duplicate=0.1, reorder=0.1, reorder_max=3, incoming=True)
    sim = CountingSimulator(load_scenario("calm_turn"), seed=7)
    with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=50.0, faults=faults) as srv:
        async def main() -> Any:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                await link.wait_vehicle(5.0)
                how = await link.request_streams({"RAW_IMU": 20.0, "ATTITUDE": 20.0},
                                                 timeout_s=0.2, retries=5)
                assert set(how.values()) <= {"interval", "stream"}
                await until(lambda: link.stats.messages_received > 3000, 120.0, "3000 messages")
                assert srv.server is not None and srv.server.faults is not None
                server, lf = srv.server, srv.server.faults
                srv.call(lambda: server.disconnect(30.0))  # the flow stops; then compare
                await until(lambda: not link.connected, 5.0, "the link to see the close")
                await asyncio.sleep(0.2)  # (anything the vehicle still holds back is lost)
                return link.stats, srv.call(lf.counts), srv.call(lambda: lf.heard_counts)
        stats, counts, heard = run(main())
    assert counts.offered > 3000
    assert stats.messages_received == counts.delivered  # all that was written, duplicates too
    assert stats.crc_errors == 0 and stats.bad_data == 0
    assert counts.dropped / counts.offered == pytest.approx(0.2, abs=0.03)
    # each drop is a gap; so is a held-back packet when it is skipped (once: the late packet
    # itself neither counts nor moves the last sequence number), about dropped + 0.9 × held
    # (a drop next to a held packet is one gap); it was dropped + 2.6 × held when the late
    # packet's number was taken as the last one and the gap counted again after it
    assert counts.dropped <= stats.packets_lost <= counts.dropped + 1.2 * counts.held
    # the other way: the vehicle parsed all we sent, and heard what was not dropped
    assert heard.offered <= stats.messages_sent <= heard.offered + 3
    assert sim.heard == heard.delivered
    through = heard.offered - heard.dropped + heard.duplicated
    assert through - 5 <= heard.delivered <= through  # a few may be held back at the end
    assert heard.dropped / heard.offered == pytest.approx(0.2, abs=0.15)  # of ~60 packets


def test_live_collector_gets_samples_through_a_lossy_link() -> None:
    faults = FaultConfig(drop=0.2, duplicate=0.1, reorder=0.1, reorder_max=3)
    sim = Simulator(load_scenario("moderate_turn"), seed=3)
    with BackgroundServer(sim, listen="tcp:127.0.0.1:0", speedup=40.0, faults=faults) as srv:
        async def main() -> tuple[Collector, int]:
            async with MavlinkLink(f"tcp:127.0.0.1:{srv.port}", **FAST) as link:
                vehicle = await link.wait_vehicle(5.0)
                await link.request_streams({**{m: 20.0 for m in STREAMS}, "GPS_RAW_INT": 5.0,
                                            "SYSTEM_TIME": 1.0}, timeout_s=0.2, retries=5)
                c = Collector(Settings(), source=vehicle)
                # what the vehicle has (the CUST_ROTn_* are hidden while CUST_ROT_ENABLE is 0)
                names = [n for n in NEEDED_PARAMS if not n.startswith("CUST_ROT1")
                         and not n.startswith("CUST_ROT2")]
                params = await ParamClient(link).read(names, timeout_s=5.0)
                assert sorted(params) == sorted(names)  # retried through the losses
                c.set_params(params)
                headings = 0
                loop = asyncio.get_running_loop()
                end = loop.time() + 120.0  # generous: it stops once enough came through
                flush_at = loop.time() + 0.5

                def enough() -> bool:
                    return (len(c.reservoirs) == 2 and headings > 2000
                            and min(len(r) for r in c.reservoirs.values()) > 6000)

                while (now := loop.time()) < end and not enough():
                    try:
                        async with asyncio.timeout(0.1):
                            msg = await link.messages.get()
                    except TimeoutError:
                        continue
                    headings += len(c.add(msg))
                    if now >= flush_at:
                        c.flush()
                        flush_at = now + 0.5
                c.flush()
                return c, headings
        c, headings = run(main())
    sizes = {i: len(r) for i, r in c.reservoirs.items()}
    # at 20 Hz, 80 % of RAW_IMU / SCALED_IMU2 and ATTITUDE through, until enough came (about
    # 400 s of the turning ship: with fewer the honest prediction stays above 1°)
    assert set(sizes) == {1, 2} and min(sizes.values()) > 6000, sizes
    assert headings > 2000
    cal = c.solve()
    assert cal is not None and cal.status == "ok"
    assert all(r.observability.predicted_heading_error_deg < 1.0 for r in cal.compasses)

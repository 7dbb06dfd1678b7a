"""Live companion cost: CPU per message and message -> published-heading latency.

    python benchmarks/live.py

The simulator runs in its own process (``companion sitl --listen``) at real time, streaming
RAW_IMU, SCALED_IMU2 and ATTITUDE at the rate asked; the companion's service runs here. CPU is
this process's CPU time over the messages received (parsing, alignment, solving every 5 s,
publishing); latency is from the moment the link hands a message over to the moment its
compensated heading is published (NAMED_VALUE_FLOAT), per magnetometer message.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import sitl  # noqa: E402
from companion import service  # noqa: E402
from companion.live import State  # noqa: E402
from sitl import evaluate  # noqa: E402
from sitl.server import SimServer, parse_endpoint  # noqa: E402

PUSH_SCENARIOS = ("moderate_turn", "moderate_compass_yaw", "local_anomaly")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def listening(port: int, timeout_s: float = 60.0) -> None:
    """Until the simulator's process accepts on ``port`` (slow to start on a loaded machine)."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while True:
        try:
            _, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.close()
            return
        except OSError:
            if loop.time() > deadline:
                raise
            await asyncio.sleep(0.2)


class TimedService(service.Service):
    latencies_s: list[float]

    async def consume(self) -> None:
        assert self.collector is not None
        self.latencies_s = []
        self.count = 0
        async for msg in self.link.messages:
            t0 = time.perf_counter()
            msg._timestamp = time.time()
            self.count += 1
            for h in self.collector.add(msg):
                self.publish(h)
                self.latencies_s.append(time.perf_counter() - t0)


async def measure(rate_hz: float, seconds: float, page=None) -> dict[str, float]:
    """``page``: None, or a function called with the live page's URL once it is served (a
    browser to open it: benchmarks/web.py); the page is served only then."""
    port = free_port()
    sim = subprocess.Popen([sys.executable, "-m", "sitl", "--scenario", "moderate_turn",
                            "--listen", f"tcp:127.0.0.1:{port}", "--speedup", "1"],
                           cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        await listening(port)
        cfg = service.RunConfig(endpoint=f"tcp:127.0.0.1:{port}", rate_hz=rate_hz,
                                solve_period_s=5.0, nvf_hz=1e9)
        async with service.MavlinkLink(cfg.endpoint) as link:
            svc = TimedService(cfg, link)
            await svc.start()
            async with contextlib.AsyncExitStack() as stack:
                if page is not None:
                    from companion.outputs.web import WebOutput

                    svc.web = await stack.enter_async_context(WebOutput(
                        "127.0.0.1:0", token="bench", endpoint=cfg.endpoint,
                        collector=svc.collector, link=link, push=svc.do_push))
                    await asyncio.to_thread(page, svc.web.url)
                return await _timed(svc, rate_hz, seconds)
    finally:
        sim.terminate()
        sim.wait(10)


async def _timed(svc: TimedService, rate_hz: float, seconds: float) -> dict[str, float]:
    """CPU and latency over ``seconds`` of the service consuming and solving."""
    task = asyncio.create_task(svc.consume())
    solver = asyncio.create_task(svc.solve_loop())
    await asyncio.sleep(1.0)
    cpu0, n0, wall0 = time.process_time(), svc.count, time.perf_counter()
    svc.latencies_s.clear()
    await asyncio.sleep(seconds)
    cpu, n, wall = time.process_time() - cpu0, svc.count - n0, time.perf_counter() - wall0
    lat = np.array(svc.latencies_s)
    task.cancel()
    solver.cancel()
    await asyncio.gather(task, solver, return_exceptions=True)
    return {"rate_hz": rate_hz, "messages_per_s": n / wall, "cpu_us_per_message": 1e6 * cpu / n,
            "cpu_percent": 100 * cpu / wall, "latency_median_us": 1e6 * float(np.median(lat)),
            "latency_p99_us": 1e6 * float(np.percentile(lat, 99)),
            "state": svc.collector.state.value if svc.collector else State.COLLECTING.value}


async def push_at_sea(scenario: str, backups: Path, speedup: float = 40.0) -> dict[str, object]:
    """``companion run --push --reboot`` against the simulator (in this process, at
    ``speedup``) until the push is verified; scored on the simulator's truth."""
    sim = sitl.Simulator(sitl.load_scenario(scenario), seed=3)
    t0 = time.perf_counter()
    async with SimServer(sim, endpoint=parse_endpoint("tcp:127.0.0.1:0"), speedup=speedup) as srv:
        stop = asyncio.Event()
        task = asyncio.create_task(srv.run(stop=stop))
        try:
            result = await service.run(service.RunConfig(
                endpoint=f"tcp:127.0.0.1:{srv.port}", push=True, reboot=True,
                push_limit_deg=0.05, push_min_span_deg=359.0, solve_period_s=1.0,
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
    return {"state": result.state.value, "reference": cal.reference.yaw_source,
            "predicted": max(r.observability.predicted_heading_error_deg for r in cal.compasses),
            "vehicle": vehicle, "own": own, "sim_s": sim.elapsed_s, "wall_s": wall}


def push_rows() -> list[str]:
    import tempfile

    rows = ["| scenario | reference | state | sim s at push | predicted ° | vehicle true heading "
            "RMS after ° (c1 / c2) | companion true heading RMS ° | wall s |",
            "|---|---|---|---|---|---|---|---|"]
    with tempfile.TemporaryDirectory() as d:
        for name in PUSH_SCENARIOS:
            r = asyncio.run(push_at_sea(name, Path(d) / name))
            rows.append(f"| {name} | {r['reference']} | {r['state']} | {r['sim_s']:.0f} | "
                        f"{r['predicted']:.3f} | {' / '.join(f'{v:.3f}' for v in r['vehicle'])} | "
                        f"{' / '.join(f'{v:.3f}' for v in r['own'])} | {r['wall_s']:.0f} |")
    return rows


def main(seconds: float = 12.0) -> list[str]:
    rows = ["| stream rate Hz | messages/s in | CPU µs/message | CPU % of a core | "
            "latency median µs | latency p99 µs |", "|---|---|---|---|---|---|"]
    for rate in (50.0, 400.0):
        r = asyncio.run(measure(rate, seconds))
        rows.append(f"| {rate:.0f} | {r['messages_per_s']:.0f} | {r['cpu_us_per_message']:.0f} | "
                    f"{r['cpu_percent']:.1f} | {r['latency_median_us']:.0f} | "
                    f"{r['latency_p99_us']:.0f} |")
    rows += ["", "Live push at sea (40× speed-up, push at ≤ 0.05° predicted after a full turn; "
             "scored on the truth after the reboot, independent headings and tilts seen; the "
             "vehicle turns true with its chart declination, the companion with the local "
             "one):", "",
             *push_rows()]
    print("\n".join(rows))
    return rows


if __name__ == "__main__":
    main()

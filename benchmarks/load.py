"""Load: hours of 50 Hz traffic through the live collector — memory over time, CPU per hour.

    python benchmarks/load.py [--hours 8] [--solve-every-s 300] [--tracemalloc]

Path measured (no sockets, no pacing: as fast as the CPU goes): :class:`sitl.Simulator` makes
the vehicle's packets in 10-s chunks — RAW_IMU, SCALED_IMU2 and ATTITUDE at 50 Hz, GPS_RAW_INT
and GLOBAL_POSITION_INT at 5 Hz, SYSTEM_TIME, HEARTBEAT and the other 1 Hz streams — as a
ground station asking for them would get them (``request_logging_rates``); each chunk's bytes
are parsed by pymavlink's ``MAVLink.parse_buffer`` with robust parsing (what
:class:`~companion.link.MavlinkLink` does with what it reads), stamped with their arrival time
and given one by one to :meth:`companion.live.Collector.add`, as ``Service.consume`` does.
:meth:`Collector.flush` runs every 5 simulated seconds (the service's ``solve_period_s`` at real
time) and a solve (``solve_job`` + ``accept``, the service's thread job) every
``--solve-every-s`` simulated seconds; solving every 5 s as the service does would make eight
hours take half an hour, so the cost per solve is measured and scaled to the service's period.

CPU is this process's CPU time in the companion's part only (parsing, add, flush, solve), not
in making the traffic. Memory is the resident set (``/proc/self/statm``) and, with
``--tracemalloc`` (twice as slow), the Python heap traced since the start.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion.live import Collector
from companion.pipeline import Settings
from sitl import Simulator, load_scenario
from sitl.server import request_logging_rates

RATE_HZ = 50.0
CHUNK_S = 10.0  # simulated seconds of traffic made and parsed at once
FLUSH_S = 5.0  # the service flushes (and solves) every solve_period_s = 5 s by default
SERVICE_SOLVE_PERIOD_S = 5.0


@dataclass(frozen=True)
class Sample:
    """The state after ``sim_h`` simulated hours."""

    sim_h: float
    rss_mb: float
    traced_mb: float  # NaN without --tracemalloc
    buffered: int  # messages waiting in the collector for alignment
    samples: int  # in the reservoirs, all compasses
    cpu_messages_s: float  # since the previous sample: parse + add + flush
    solves: int  # since the previous sample
    cpu_solves_s: float


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def measure(hours: float, solve_every_s: float, scenario: str = "moderate_turn",
            samples: int = 8, trace: bool = False) -> tuple[list[Sample], dict[str, Any]]:
    sim = Simulator(load_scenario(scenario), seed=1)
    request_logging_rates(sim, RATE_HZ, 5.0)
    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    collector = Collector(Settings(), source=(1, 1))
    collector.set_params(sim.params.snapshot())
    end_s, every_s = hours * 3600.0, hours * 3600.0 / samples
    next_flush_s, next_solve_s, next_sample_s = FLUSH_S, solve_every_s, every_s
    cpu_msg = cpu_solve = 0.0
    solves = messages = headings = 0
    rows: list[Sample] = []
    solve_costs: list[float] = []
    if trace:
        tracemalloc.start()
    wall0 = time.perf_counter()
    while sim.elapsed_s < end_s - 1e-9:
        packets = sim.advance(min(CHUNK_S, end_s - sim.elapsed_s))
        t0 = time.process_time()
        msgs = parser.parse_buffer(b"".join(p for _, p in packets)) or []
        for (t_us, _), msg in zip(packets, msgs):  # one message per packet: none is corrupt
            msg._timestamp = t_us * 1e-6  # arrival, as the service stamps it
            headings += len(collector.add(msg))
        messages += len(msgs)
        if sim.elapsed_s >= next_flush_s:
            collector.flush()
            next_flush_s += FLUSH_S
        cpu_msg += time.process_time() - t0
        if sim.elapsed_s >= next_solve_s:
            next_solve_s += solve_every_s
            t0 = time.process_time()
            job = collector.solve_job()
            if job is not None:
                collector.accept(job())
                solves += 1
            dt = time.process_time() - t0
            cpu_solve += dt
            if job is not None:
                solve_costs.append(dt)
        if sim.elapsed_s >= next_sample_s - 1e-9:
            next_sample_s += every_s
            traced = tracemalloc.get_traced_memory()[0] / 2**20 if trace else float("nan")
            rows.append(Sample(sim.elapsed_s / 3600.0, rss_mb(), traced,
                               len(getattr(collector, "_pending", ())),
                               sum(len(r) for r in collector.reservoirs.values()),
                               cpu_msg, solves, cpu_solve))
            r = rows[-1]
            print(f"{r.sim_h:.3g} simulated h: RSS {r.rss_mb:.0f} MB, {r.buffered} buffered, "
                  f"{r.cpu_messages_s:.1f} s CPU", file=sys.stderr, flush=True)  # progress
            cpu_msg = cpu_solve = 0.0
            solves = 0
    wall = time.perf_counter() - wall0
    if trace:
        tracemalloc.stop()
    cal = collector.calibration
    per_solve = sorted(solve_costs)[len(solve_costs) // 2] if solve_costs else float("nan")
    return rows, {"hours": hours, "wall_s": wall, "messages": messages, "headings": headings,
                  "solve_median_s": per_solve, "solves": len(solve_costs),
                  "status": cal.status if cal is not None else "none",
                  "predicted_deg": max((r.observability.predicted_heading_error_deg
                                        for r in cal.compasses), default=float("nan"))
                  if cal is not None else float("nan")}


def table(rows: list[Sample], info: dict[str, Any], scenario: str) -> list[str]:
    hours, span_h = info["hours"], rows[0].sim_h
    cpu_h = [r.cpu_messages_s / span_h for r in rows]
    per_solve = info["solve_median_s"]
    solve_h = per_solve * 3600.0 / SERVICE_SOLVE_PERIOD_S
    first, last = rows[0], rows[-1]
    out = [(f"{hours:g} simulated hours of `{scenario}` ({info['messages']:,.0f} messages, "
            f"{info['messages'] / hours / 3600:.0f}/s: mag and ATTITUDE at {RATE_HZ:.0f} Hz, "
            f"2 compasses) parsed by pymavlink and fed to `Collector.add`, no sockets; a flush "
            f"every {FLUSH_S:.0f} simulated s, a solve every {info['solve_every_s']:.0f} s; "
            f"{info['wall_s']:.0f} s wall ({hours * 3600 / info['wall_s']:.0f}× real time, "
            "making the traffic included)."),
           "",
           ("| simulated h | RSS MB | traced MB | messages buffered | samples kept | "
            "CPU s per simulated h (parse + add + flush) |"),
           "|---:|---:|---:|---:|---:|---:|"]
    for r, cpu in zip(rows, cpu_h):
        traced = "–" if r.traced_mb != r.traced_mb else f"{r.traced_mb:.1f}"
        out.append(f"| {r.sim_h:.3g} | {r.rss_mb:.0f} | {traced} | {r.buffered:,} | "
                   f"{r.samples:,} | {cpu:.1f} |")
    figures = [
        ("companion CPU per simulated hour for the messages, first / last interval",
         f"{cpu_h[0]:.1f} s / {cpu_h[-1]:.1f} s"),
        (f"one solve of the full reservoirs (median of {info['solves']:.0f})",
         f"{per_solve:.2f} s CPU"),
        (f"solving every {SERVICE_SOLVE_PERIOD_S:.0f} s, as the service does",
         f"{solve_h:.0f} s CPU per hour ({100 * solve_h / 3600:.1f} % of a core)"),
        ("RSS after the first / last interval", f"{first.rss_mb:.0f} / {last.rss_mb:.0f} MB"),
        ("messages buffered for alignment, first / last interval",
         f"{first.buffered:,} / {last.buffered:,}"),
        ("calibration at the end", f"{info['status']}, predicted {info['predicted_deg']:.3f}°"),
    ]
    out += ["", "| what | figure |", "|---|---|", *(f"| {k} | {v} |" for k, v in figures)]
    return out


def main(hours: float = 8.0, solve_every_s: float = 300.0, scenario: str = "moderate_turn",
         trace: bool = False) -> list[str]:
    rows, info = measure(hours, solve_every_s, scenario, trace=trace)
    info["solve_every_s"] = solve_every_s
    out = table(rows, info, scenario)
    print("\n".join(out), flush=True)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=8.0)
    p.add_argument("--solve-every-s", type=float, default=300.0)
    p.add_argument("--scenario", default="moderate_turn")
    p.add_argument("--tracemalloc", action="store_true")
    a = p.parse_args()
    main(a.hours, a.solve_every_s, a.scenario, a.tracemalloc)

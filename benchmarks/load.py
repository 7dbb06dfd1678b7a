"""Load: hours of 50 Hz traffic through the live collector — memory over time, CPU per hour.

    python benchmarks/load.py [--hours 8] [--solve-every-s 0] [--tracemalloc]

Path measured (no sockets, no pacing: as fast as the CPU goes): :class:`sitl.Simulator` makes
the vehicle's packets in 10-s chunks — RAW_IMU, SCALED_IMU2 and ATTITUDE at 50 Hz, GPS_RAW_INT
and GLOBAL_POSITION_INT at 5 Hz, SYSTEM_TIME, HEARTBEAT and the other 1 Hz streams — as a
ground station asking for them would get them (``request_logging_rates``); each chunk's bytes
are cut and decoded by the link's :class:`~companion.link.framing.Framer` (what
:class:`~companion.link.MavlinkLink` does with what it reads), stamped with their arrival time
and given one by one to :meth:`companion.live.Collector.take`, as ``Service.consume`` does, a
heading made at 10 Hz (the outputs' rate); the collector flushes itself every
``FLUSH_PERIOD_S``; a solve (``solve_job`` + ``accept``, the service's thread job) when the
service's :class:`~companion.schedule.SolveSchedule` says so (the vehicle's time for the wall
clock), or every ``--solve-every-s`` simulated seconds when that is given.

CPU is this process's CPU time in the companion's part only (framing, take, flush, solve), not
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

from collections import Counter

from companion.link.framing import Framer
from companion.link.signing import SigningParser
from companion.live import FLUSH_PERIOD_S, Collector
from companion.schedule import SolveSchedule
from companion.pipeline import Settings
from sitl import Simulator, load_scenario
from sitl.server import request_logging_rates

RATE_HZ = 50.0
CHUNK_S = 10.0  # simulated seconds of traffic made and parsed at once
HEADING_PERIOD_S = 0.1  # headings are made at the outputs' rate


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
    messages: int  # since the previous sample


def rss_mb() -> float:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def measure(hours: float, solve_every_s: float, scenario: str = "moderate_turn",
            samples: int = 8, trace: bool = False) -> tuple[list[Sample], dict[str, Any]]:
    sim = Simulator(load_scenario(scenario), seed=1)
    request_logging_rates(sim, RATE_HZ, 5.0)
    framer = Framer(SigningParser(None).parse_buffer, Counter())  # as the link parses
    schedule = SolveSchedule()  # the service's rule, on the vehicle's time
    collector = Collector(Settings(), source=(1, 1))
    collector.set_params(sim.params.snapshot())
    end_s, every_s = hours * 3600.0, hours * 3600.0 / samples
    next_solve_s, next_sample_s = solve_every_s, every_s
    cpu_msg = cpu_solve = 0.0
    solves = messages = headings = interval_messages = 0
    rows: list[Sample] = []
    solve_costs: list[float] = []
    if trace:
        tracemalloc.start()
    wall0 = time.perf_counter()
    next_heading_s = total_cpu = 0.0
    while sim.elapsed_s < end_s - 1e-9:
        packets = sim.advance(min(CHUNK_S, end_s - sim.elapsed_s))
        t0 = time.process_time()
        msgs = framer.feed(b"".join(p for _, p in packets))
        for (t_us, _), msg in zip(packets, msgs):  # one message per packet: none is corrupt
            msg._timestamp = t_us * 1e-6  # arrival, as the service stamps it
            collector.take(msg)  # (it flushes itself every FLUSH_PERIOD_S)
            if sim.elapsed_s >= next_heading_s:  # the outputs' rate (NMEA's 10 Hz)
                next_heading_s += HEADING_PERIOD_S
                headings += collector.heading(1) is not None
        messages += len(msgs)
        interval_messages += len(msgs)
        cpu_msg += time.process_time() - t0
        why = (schedule.due(sim.elapsed_s, sim.elapsed_s, collector.reservoirs)
               if solve_every_s <= 0 else "period" if sim.elapsed_s >= next_solve_s else None)
        if why is not None:
            next_solve_s += solve_every_s
            schedule.started(sim.elapsed_s, sim.elapsed_s, collector.reservoirs, why)
            t0 = time.process_time()
            job = collector.solve_job()
            if job is not None:
                collector.accept(job())
                solves += 1
            dt = time.process_time() - t0
            cpu_solve += dt
            if job is not None:
                solve_costs.append(dt)
                schedule.cost(dt)  # (as the service tells it: the next refresh waits for it)
        if sim.elapsed_s >= next_sample_s - 1e-9:
            next_sample_s += every_s
            traced = tracemalloc.get_traced_memory()[0] / 2**20 if trace else float("nan")
            rows.append(Sample(sim.elapsed_s / 3600.0, rss_mb(), traced,
                               collector.buffered(),
                               sum(len(r) for r in collector.reservoirs.values()),
                               cpu_msg, solves, cpu_solve, interval_messages))
            r = rows[-1]
            print(f"{r.sim_h:.3g} simulated h: RSS {r.rss_mb:.0f} MB, {r.buffered} buffered, "
                  f"{r.cpu_messages_s:.1f} s CPU", file=sys.stderr, flush=True)  # progress
            total_cpu += cpu_msg + cpu_solve
            cpu_msg = cpu_solve = 0.0
            solves = interval_messages = 0
    wall = time.perf_counter() - wall0
    if trace:
        tracemalloc.stop()
    cal = collector.calibration
    per_solve = sorted(solve_costs)[len(solve_costs) // 2] if solve_costs else float("nan")
    return rows, {"hours": hours, "wall_s": wall, "messages": messages, "headings": headings,
                  "solve_median_s": per_solve, "solves": len(solve_costs),
                  "solve_cpu_s": sum(solve_costs), "cpu_s": total_cpu + cpu_msg + cpu_solve,
                  "reasons": ", ".join(f"{k} {v}" for k, v in schedule.reasons.items()),
                  "status": cal.status if cal is not None else "none",
                  "predicted_deg": max((r.observability.predicted_heading_error_deg
                                        for r in cal.compasses), default=float("nan"))
                  if cal is not None else float("nan")}


def table(rows: list[Sample], info: dict[str, Any], scenario: str) -> list[str]:
    hours, span_h = info["hours"], rows[0].sim_h
    cpu_h = [r.cpu_messages_s / span_h for r in rows]
    per_solve = info["solve_median_s"]
    solve_h = info["solve_cpu_s"] / hours
    first, last = rows[0], rows[-1]
    out = [(f"{hours:g} simulated hours of `{scenario}` ({info['messages']:,.0f} messages, "
            f"{info['messages'] / hours / 3600:.0f}/s: mag and ATTITUDE at {RATE_HZ:.0f} Hz, "
            f"2 compasses) framed as the link does and fed to `Collector.take`, no sockets; a "
            f"flush every {FLUSH_PERIOD_S:.0f} simulated s, solves "
            + (f"every {info['solve_every_s']:.0f} s; " if info["solve_every_s"] > 0 else
               f"on new information ({info['reasons']}); ") +
            f"{info['wall_s']:.0f} s wall ({hours * 3600 / info['wall_s']:.0f}× real time, "
            "making the traffic included)."),
           "",
           ("| simulated h | RSS MB | traced MB | rows buffered | samples kept | "
            "CPU s per simulated h (framing + take + flush) | solves | their CPU s | "
            "CPU µs/message, solves included |"),
           "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r, cpu in zip(rows, cpu_h):
        traced = "–" if r.traced_mb != r.traced_mb else f"{r.traced_mb:.1f}"
        per_message = 1e6 * (r.cpu_messages_s + r.cpu_solves_s) / max(r.messages, 1)
        out.append(f"| {r.sim_h:.3g} | {r.rss_mb:.0f} | {traced} | {r.buffered:,} | "
                   f"{r.samples:,} | {cpu:.1f} | {r.solves} | {r.cpu_solves_s:.1f} | "
                   f"{per_message:.1f} |")
    figures = [
        ("companion CPU per simulated hour for the messages, first / last interval",
         f"{cpu_h[0]:.1f} s / {cpu_h[-1]:.1f} s"),
        (f"one solve of the full reservoirs (median of {info['solves']:.0f})",
         f"{per_solve:.2f} s CPU"),
        (f"the {info['solves']} solves", f"{solve_h:.1f} s CPU per hour ("
         f"{100 * solve_h / 3600:.2f} % of a core)"),
        ("CPU per message, solves included", f"{1e6 * info['cpu_s'] / info['messages']:.1f} µs"),
        ("RSS after the first / last interval", f"{first.rss_mb:.0f} / {last.rss_mb:.0f} MB"),
        ("rows buffered for alignment, first / last interval",
         f"{first.buffered:,} / {last.buffered:,}"),
        ("calibration at the end", f"{info['status']}, predicted {info['predicted_deg']:.3f}°"),
    ]
    out += ["", "| what | figure |", "|---|---|", *(f"| {k} | {v} |" for k, v in figures)]
    return out


def main(hours: float = 8.0, solve_every_s: float = 0.0, scenario: str = "moderate_turn",
         trace: bool = False) -> list[str]:
    rows, info = measure(hours, solve_every_s, scenario, trace=trace)
    info["solve_every_s"] = solve_every_s
    out = table(rows, info, scenario)
    print("\n".join(out), flush=True)
    return out


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--hours", type=float, default=8.0)
    p.add_argument("--solve-every-s", type=float, default=0.0, help="0: on new information")
    p.add_argument("--scenario", default="moderate_turn")
    p.add_argument("--tracemalloc", action="store_true")
    a = p.parse_args()
    main(a.hours, a.solve_every_s, a.scenario, a.tracemalloc)

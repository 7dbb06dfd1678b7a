"""The benchmark suite: ``make bench`` (or ``python benchmarks/run.py``).

Prints each table and writes benchmarks/results.md with the machine description:
simulator speed, log reading (ours vs pymavlink), replay of a one-hour 50 Hz tlog (wall time,
peak memory), the simulator's attitude errors beside real SITL's, the honesty of the predicted
error on randomised voyages, accuracy per scenario and seconds of rolling, live CPU and latency, and the load
of hours of 50 Hz traffic on the live collector (1 simulated hour; ``BENCH_LOAD_HOURS=8`` for
the full eight, about half an hour).
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))


def machine() -> list[str]:
    import numpy

    cpu = "unknown"
    with open("/proc/cpuinfo") as fh:
        for line in fh:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem_gb = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") / 2**30
    return [f"- {time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {platform.node()}",
            f"- {cpu}, {os.cpu_count()} cores, {mem_gb:.0f} GiB; Python "
            f"{platform.python_version()}, numpy {numpy.__version__}"]


def simulator() -> list[str]:
    from bench_sitl import bench_tlog

    speed = bench_tlog("moderate_turn", 600.0, 50.0)
    return ["| what | figure |", "|---|---|",
            f"| tlog generation at 50 Hz (moderate_turn, 600 sim-s) | {speed:.0f}× real time |"]


def replay_hour() -> list[str]:
    """``companion replay`` of one-hour 50 Hz tlogs as a user runs it: with a trusted heading
    (dual-antenna GPS yaw) and with the EKF's compass-derived yaw (ArduPilot's default: the
    yaw-free solve)."""
    import sitl

    rows = ["| one-hour 50 Hz tlog (2 compasses) | size | generated in | `companion replay` wall "
            "time (process start included), best of 3 | peak memory (max RSS) |",
            "|---|---|---|---|---|"]
    for scenario, what in (("moderate_turn", "GPS yaw reference"),
                           ("moderate_compass_yaw", "compass-derived yaw: yaw-free")):
        with tempfile.TemporaryDirectory() as d:
            tlog = Path(d) / "hour.tlog"
            t0 = time.perf_counter()
            sitl.generate_tlog(scenario, tlog, 3600.0, seed=1, rate_hz=50.0)
            gen = time.perf_counter() - t0
            size_mb = tlog.stat().st_size / 1e6
            code = ("import resource, sys; from companion.cli import main; "
                    f"rc = main(['replay', {str(tlog)!r}, '--out', {str(Path(d) / 'out')!r}, "
                    "'-q']); print(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss); "
                    "sys.exit(rc)")
            walls, peaks = [], []
            for _ in range(3):
                t0 = time.perf_counter()
                run = subprocess.run([sys.executable, "-c", code], check=True, cwd=ROOT,
                                     capture_output=True, text=True)
                walls.append(time.perf_counter() - t0)
                peaks.append(int(run.stdout.strip().splitlines()[-1]) / 1024)  # this process
        rows.append(f"| {scenario} ({what}) | {size_mb:.0f} MB | {gen:.1f} s | "
                    f"{min(walls):.2f} s (all: {', '.join(f'{w:.2f}' for w in walls)}) | "
                    f"{max(peaks):.0f} MB |")
    return rows


def solver() -> list[str]:
    import numpy as np

    from companion.estimation.fit import fit_poisson
    from companion.model import PoissonModel

    rng = np.random.default_rng(0)
    truth = PoissonModel(rng.normal(0, 0.03, (3, 3)), np.array([50.0, -20.0, 100.0]))
    rows = ["| samples | batch fit wall s (best of 3) | with 1 % spikes of 300 mG |",
            "|---|---|---|"]
    for n in (100_000, 1_000_000):
        t = rng.normal(0, 300, (n, 3))
        raw = truth.distort(t) + rng.normal(0, 1.5, (n, 3))
        spiky = raw.copy()
        hit = rng.random(n) < 0.01
        spiky[hit] += 300.0
        cells = []
        for data in (raw, spiky):
            best = float("inf")
            for _ in range(3):
                t0 = time.perf_counter()
                fit_poisson(t, data)
                best = min(best, time.perf_counter() - t0)
            cells.append(f"{best:.2f}")
        rows.append(f"| {n:,} | {cells[0]} | {cells[1]} |")
    return rows


def main() -> int:
    sections: list[tuple[str, list[str]]] = [("Machine", machine())]
    steps = [("Simulator", simulator), ("Replay of a one-hour 50 Hz log", replay_hour),
             ("Poisson fit scaling", solver)]
    def readers() -> list[str]:  # the readers' own benchmark, as its own process
        out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "bench_readers.py")],
                             capture_output=True, text=True, check=True, cwd=ROOT).stdout
        return out.strip().splitlines()

    if (ROOT / "benchmarks" / "bench_readers.py").exists():
        steps.insert(1, ("Log reading", readers))
    from accuracy import main as accuracy
    from localfield import main as localfield
    from liveloop import main as liveloop

    def live() -> list[str]:  # benchmarks/liveloop.py --sitl --push
        return liveloop(beside_sitl=True, push=True)

    def attitude_errors() -> list[str]:  # the simulator's reference errors beside real SITL's
        real = sorted(str(p) for p in (ROOT / "tests" / "data" / "sitl").glob("*.tlog"))
        out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "attitude_errors.py"),
                              *real], capture_output=True, text=True, check=True, cwd=ROOT).stdout
        return out.strip().splitlines()

    from sitl_study import main as sitl_study

    def honesty() -> list[str]:  # randomised voyages: does the predicted error hold?
        out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "honesty.py"),
                              "--cases", os.environ.get("BENCH_HONESTY_CASES", "60")],
                             capture_output=True, text=True, check=True, cwd=ROOT).stdout
        return out.strip().splitlines()

    steps += [("Attitude reference errors: simulator against real ArduPilot SITL",
               attitude_errors),
              ("Honesty: predicted against delivered heading error", honesty),
              ("Calibration study on real ArduPilot SITL logs", sitl_study),
              ("Accuracy against the simulator's truth", accuracy),
              ("Local field against the chart", localfield),
              ("Live loop: CPU per message with solves, heading gaps and staleness; beside "
               "real SITL; a live push at sea", live)]

    def load() -> list[str]:  # its own process: the memory measured is the collector's alone
        hours = os.environ.get("BENCH_LOAD_HOURS", "1")  # benchmarks/load.py alone: 8 h
        out = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "load.py"), "--hours",
                              hours], capture_output=True, text=True, check=True, cwd=ROOT).stdout
        return out.strip().splitlines()

    steps.append(("Load: hours of 50 Hz traffic through the live collector", load))
    for title, fn in steps:
        print(f"\n## {title}\n", flush=True)
        rows = fn()
        sections.append((title, list(rows) if rows else []))
        if fn not in (accuracy, localfield, live, sitl_study) and rows:
            print("\n".join(rows), flush=True)
    text = "# Benchmark results\n\nWritten by `make bench` (benchmarks/run.py).\n"
    for title, rows in sections:
        text += f"\n## {title}\n\n" + "\n".join(rows) + "\n"
    (ROOT / "benchmarks" / "results.md").write_text(text)
    print(f"\nwrote {ROOT / 'benchmarks' / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""`companion replay` over a folder of real logs: what each log was recognised as and how it ended.

    .venv/bin/python benchmarks/real_logs.py ../shared/real-logs [--out benchmarks/real_logs_results.md]

Every log (.bin/.BIN, .tlog, text .log) under DIR is replayed as a user would (a subprocess of
`companion replay`, two at a time, each with a time limit), and a table row says: the format and
firmware the reader recognised, the outcome (exit code) and why (the error line, or the motion
missing), per compass the predicted heading error, the fit's residual, the heading reference and
the hard iron, and the wall time. The summary counts the outcomes and checks the goal of issue
13: of the logs with magnetometer and attitude data, the share that end in exit 0 or in exit 3
with the missing motion named; no traceback; no replay over ``SLOW_S``; exit 2 only where the
log has no magnetometer or no attitude.

Logs are read in place and never copied (their licences differ).
"""

from __future__ import annotations

import argparse
import concurrent.futures
import json
import multiprocessing
import os
import re
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
# `python -m companion`, saying its own CPU time at exit (wall time on a loaded machine is not
# the replay's alone); the plot's forked child is not counted
COMPANION = [sys.executable, "-c", (
    "import atexit, resource, runpy, sys\n"
    "atexit.register(lambda: sys.stderr.write('CPU_S %.3f\\n' % sum(resource.getrusage("
    "resource.RUSAGE_SELF)[:2])))\n"
    "sys.argv[0] = 'companion'\n"
    "runpy.run_module('companion', run_name='__main__')")]
SUFFIXES = {".bin", ".tlog", ".log"}
SLOW_S = 10.0  # the goal: no replay over this
TIMEOUT_S = 60.0  # a replay still running then is stopped and counted as a timeout
WORKERS = 2
MOTION_WORDS = re.compile(r"\b(turn|roll|pitch|heading|motion|tilt|samples)\b", re.I)


@dataclass
class Outcome:
    path: str
    log_format: str = ""
    firmware: str = ""
    has_mag: bool = False
    has_attitude: bool = False
    exit_code: int | None = None  # None: timed out
    why: str = ""
    traceback: bool = False
    wall_s: float = 0.0
    cpu_s: float = float("nan")
    compasses: list[dict[str, object]] = field(default_factory=list)
    reference: str = ""

    @property
    def usable(self) -> bool:
        """Has magnetometer and attitude data (the goal's denominator)."""
        return self.has_mag and self.has_attitude

    @property
    def motion_named(self) -> bool:
        return (self.exit_code == 3 and bool(MOTION_WORDS.search(self.why))
                and "cannot be written" not in self.why  # the vehicle's limit, not motion
                and "check the compass" not in self.why)  # the compass's, not the motion's

    @property
    def good(self) -> bool:
        """Exit 0, or exit 3 with the missing motion named."""
        return self.exit_code == 0 or self.motion_named


def logs_in(folder: Path) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.is_file() and p.suffix.lower() in SUFFIXES)


def recognise(path: Path) -> tuple[str, str, bool, bool, str]:
    """(format, firmware, has magnetometer, has attitude, reader error) as the reader sees it."""
    from companion.sources import LogError
    from companion.sources.read import read_streams

    try:
        data = read_streams(path)
    except LogError as exc:
        return "", "", False, False, str(exc)
    return data.log_format or data.kind, data.firmware, bool(data.mags), \
        len(data.attitude.t_s) > 0, ""


def replay(path: Path, timeout_s: float = TIMEOUT_S) -> Outcome:
    """One `companion replay` of a log, in a subprocess, into a temporary folder."""
    out = Outcome(str(path))
    out.log_format, out.firmware, out.has_mag, out.has_attitude, _ = recognise(path)
    with tempfile.TemporaryDirectory(prefix="real-log-") as tmp:
        start = time.perf_counter()
        try:
            proc = subprocess.run([*COMPANION, "replay", str(path), "--out", tmp],
                                  capture_output=True, text=True, timeout=timeout_s, cwd=ROOT,
                                  env={**os.environ, "MPLBACKEND": "Agg"})
        except subprocess.TimeoutExpired:
            out.wall_s = time.perf_counter() - start
            out.why = f"timed out after {timeout_s:.0f} s"
            return out
        out.wall_s = time.perf_counter() - start
        cpu = re.findall(r"^CPU_S ([\d.]+)$", proc.stderr, re.M)
        out.cpu_s = float(cpu[-1]) if cpu else float("nan")
        _finish(out, path, proc.returncode, proc.stdout, proc.stderr, Path(tmp))
    return out


class _Timeout(BaseException):
    """Raised by the alarm in an in-process replay (not an Exception: nothing catches it)."""


def replay_in_process(path: Path, timeout_s: float = TIMEOUT_S) -> Outcome:
    """The same, by ``companion.cli.main`` in this process (a worker: the imports are paid once
    per worker, not per log); a traceback is an exception that leaves ``main``."""
    import contextlib
    import io
    import signal
    import traceback

    from companion import cli

    out = Outcome(str(path))
    out.log_format, out.firmware, out.has_mag, out.has_attitude, _ = recognise(path)

    def alarm(signum: int, frame: object) -> None:
        raise _Timeout()

    with tempfile.TemporaryDirectory(prefix="real-log-") as tmp:
        stdout, stderr = io.StringIO(), io.StringIO()
        old = signal.signal(signal.SIGALRM, alarm)
        signal.setitimer(signal.ITIMER_REAL, timeout_s)
        start, cpu0 = time.perf_counter(), time.process_time()
        code: int | None = None
        try:
            with contextlib.redirect_stdout(stdout), contextlib.redirect_stderr(stderr):
                code = cli.main(["replay", str(path), "--out", tmp])
        except _Timeout:
            out.why = f"timed out after {timeout_s:.0f} s"
        except BaseException:  # noqa: BLE001 - what the user would see as a traceback
            stderr.write(traceback.format_exc())
        finally:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, old)
        out.wall_s, out.cpu_s = time.perf_counter() - start, time.process_time() - cpu0
        if out.why:
            return out
        _finish(out, path, code, stdout.getvalue(), stderr.getvalue(), Path(tmp))
    return out


def _finish(out: Outcome, path: Path, code: int | None, stdout: str, stderr: str,
            folder: Path) -> None:
    out.exit_code = code
    out.traceback = "Traceback (most recent call last)" in stderr + stdout
    errors = [ln.split(": ", 2)[-1] for ln in stderr.splitlines()
              if ln.startswith(("companion: error:", "companion: not calibrated:"))]
    out.why = (errors[-1] if errors else "").replace(str(path) + ": ", "")
    if "no usable magnetometer sample" in out.why:  # a dead sensor: no magnetometer to use
        out.has_mag = False
    cal = folder / "calibration.json"
    if cal.exists():
        _from_json(out, json.loads(cal.read_text()))


def _from_json(out: Outcome, cal: dict) -> None:
    out.reference = cal["reference"]["yaw_source"] + (" (circular)" if cal["reference"].get(
        "circular") else "")
    missing = []
    for c in cal["compasses"]:
        o, fit = c["observability"], c["fit"]
        out.compasses.append({
            "index": c["index"], "status": c["status"],
            "predicted_deg": fit.get("predicted_heading_error_deg"),
            "residual_mG": fit.get("residual_rms_mG"),
            "hard_iron_mG": c["hard_iron_mG"], "samples": fit.get("samples_used"),
        })
        if c["status"] != "ok" and o.get("missing_motion"):
            missing.append(f"compass {c['index']}: " + "; ".join(o["missing_motion"]))
    if missing and not out.why:
        out.why = "; ".join(missing)
    if not out.why and out.exit_code == 3:  # refused for what the vehicle can hold: its warning
        out.why = "; ".join(w for w in cal.get("warnings", []) if "cannot be written" in w)
    if not out.why and out.exit_code == 0:
        out.why = "calibrated"


def _cell(text: str, width: int = 160) -> str:
    text = text.replace("|", "/").replace("\n", " ")
    return text if len(text) <= width else text[:width - 1] + "…"


def _num(v: object, fmt: str) -> str:
    return "—" if v is None else format(v, fmt)


def table(results: list[Outcome], folder: Path) -> str:
    rows = ["| log | format | firmware | exit | why | compass: predicted error °, residual mG, "
            "hard iron mG | reference | wall s | CPU s |", "|---|---|---|---:|---|---|---|---:|---:|"]
    for r in results:
        comp = "<br>".join(
            f"{c['index']}: {_num(c['predicted_deg'], '.2f')}, {_num(c['residual_mG'], '.1f')}, "
            f"[{', '.join(f'{v:.0f}' for v in c['hard_iron_mG'])}]" for c in r.compasses) or "—"
        code = "timeout" if r.exit_code is None else str(r.exit_code)
        rows.append(f"| {_cell(str(Path(r.path).relative_to(folder)), 70)} | {_cell(r.log_format)}"
                    f" | {_cell(r.firmware) or '—'} | {code}{' TRACEBACK' * r.traceback} | "
                    f"{_cell(r.why)} | {comp} | {r.reference or '—'} | {r.wall_s:.1f} | "
                    f"{r.cpu_s:.1f} |")
    return "\n".join(rows)


def summary(results: list[Outcome]) -> tuple[str, bool]:
    """The summary lines, and whether the goal holds."""
    from collections import Counter

    usable = [r for r in results if r.usable]
    good = [r for r in usable if r.good]
    codes = Counter("timeout" if r.exit_code is None else r.exit_code for r in results)
    tracebacks = [r for r in results if r.traceback]
    slow = [r for r in results if r.wall_s > SLOW_S]
    bad_exit = [r for r in results if r.exit_code not in (0, 2, 3)]
    wrong_2 = [r for r in results if r.exit_code == 2 and r.usable]
    share = len(good) / len(usable) if usable else 1.0
    reasons = Counter(_reason(r) for r in results if r.exit_code != 0)
    lines = [
        f"- logs: {len(results)}; with magnetometer and attitude data: {len(usable)}",
        "- exits: " + ", ".join(f"{k}: {v}" for k, v in sorted(codes.items(), key=str)),
        f"- of those with magnetometer and attitude: exit 0 or exit 3 naming the motion "
        f"{len(good)}/{len(usable)} = {100 * share:.0f} % (goal ≥ 90 %)",
        f"- tracebacks: {len(tracebacks)}; exits other than 0/2/3: {len(bad_exit)}; exit 2 with "
        f"magnetometer and attitude data: {len(wrong_2)}",
        f"- replays over {SLOW_S:.0f} s of wall time: {len(slow)}; slowest "
        f"{max((r.wall_s for r in results), default=0):.1f} s wall, "
        f"{max((r.cpu_s for r in results), default=0):.1f} s CPU",
        "- not calibrated, by reason:",
        *(f"  - {n}× {reason}" for reason, n in reasons.most_common()),
    ]
    ok = share >= 0.9 and not tracebacks and not slow and not bad_exit and not wrong_2
    return "\n".join(lines), ok


def _reason(r: Outcome) -> str:
    """The why of a log without its numbers and compass (for counting)."""
    why = re.sub(r"compass \d", "compass N", r.why)
    why = re.sub(r"[-+]?\d+(\.\d+)?", "#", why)
    return f"exit {'timeout' if r.exit_code is None else r.exit_code}: {_cell(why, 140)}"


def run(folder: Path, workers: int = WORKERS, timeout_s: float = TIMEOUT_S,
        in_process: bool = True) -> list[Outcome]:
    """Every log of ``folder``, ``workers`` at a time: in worker processes (``in_process``) or
    as `companion replay` subprocesses, as a user runs it (slower: the imports every time)."""
    logs = logs_in(folder)
    if in_process:
        ctx = multiprocessing.get_context("fork")
        with concurrent.futures.ProcessPoolExecutor(workers, mp_context=ctx) as pool:
            return list(pool.map(replay_in_process, logs, [timeout_s] * len(logs)))
    with concurrent.futures.ThreadPoolExecutor(workers) as pool:
        return list(pool.map(lambda p: replay(p, timeout_s), logs))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("folder", type=Path)
    p.add_argument("--out", type=Path, help="write the table and summary (markdown) here")
    p.add_argument("--workers", type=int, default=WORKERS)
    p.add_argument("--timeout-s", type=float, default=TIMEOUT_S)
    p.add_argument("--subprocess", action="store_true",
                   help="each replay as a `companion replay` subprocess (imports included)")
    args = p.parse_args(argv)
    sys.path.insert(0, str(ROOT))
    start = time.perf_counter()
    results = run(args.folder.resolve(), args.workers, args.timeout_s, not args.subprocess)
    text, ok = summary(results)
    doc = (f"# companion replay over {args.folder} ({len(results)} logs, "
           f"{time.perf_counter() - start:.0f} s with {args.workers} workers)\n\n"
           f"Command: `.venv/bin/python benchmarks/real_logs.py {args.folder}"
           f"{' --subprocess' * args.subprocess}` (machine load at the end: "
           f"{os.getloadavg()[0]:.1f} on {os.cpu_count()} cores)\n\n"
           f"## Summary\n\n{text}\n\n## Per log\n\n{table(results, args.folder.resolve())}\n")
    if args.out:
        args.out.write_text(doc)
    print(doc if not args.out else text)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

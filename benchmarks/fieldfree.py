"""The field-free solve against the simulator's truth: voyages without their GPS, replayed
without a position (the field estimated from the samples) and with the true position given.

    .venv/bin/python benchmarks/fieldfree.py [--out benchmarks/fieldfree_results.md]

Per voyage (each scenario's reference errors, as a real EKF errs in waves; seed 7 unless
named): the exit, and per compass the predicted heading error and the delivered one (the
written parameters on independent headings and tilts, sitl/evaluate.py) of the field-free
replay beside those of the replay given the position. The claim checked: delivered within 2×
the prediction (+0.03°), accepted or not, and close to the solve with the position.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import sitl  # noqa: E402
from companion import cli  # noqa: E402
from test_log_eras import GLOBAL_POSITION_INT_ID, GPS_RAW_INT_ID, thin_tlog  # noqa: E402
from test_replay import after_rms  # noqa: E402

VOYAGES = (("moderate_compass_yaw", 7), ("moderate_compass_yaw", 8), ("compass_yaw", 7),
           ("moderate_turn", 7), ("white_sea", 7), ("existing_calibration", 7))


def replay(tlog: Path, out: Path, *extra: str) -> tuple[int, dict, float]:
    start = time.perf_counter()
    code = cli.main(["replay", str(tlog), "--out", str(out), "-q", *extra])
    return code, json.loads((out / "calibration.json").read_text()), time.perf_counter() - start


def voyage(d: Path, name: str, seed: int) -> list[str]:
    sc = sitl.load_scenario(name)
    tlog = d / f"{name}-{seed}.tlog"
    truth = sitl.generate_tlog(sc, tlog, sc.duration_s, seed=seed)
    blind = d / f"{name}-{seed}-no-gps.tlog"
    thin_tlog(tlog, blind, drop={GPS_RAW_INT_ID, GLOBAL_POSITION_INT_ID})
    free_code, free, free_s = replay(blind, d / f"{name}-{seed}-free")
    pos_code, pos, pos_s = replay(blind, d / f"{name}-{seed}-pos", "--position",
                                  f"{sc.ship.lat_deg},{sc.ship.lon_deg}")
    got_free = after_rms(truth, d / f"{name}-{seed}-free")
    got_pos = after_rms(truth, d / f"{name}-{seed}-pos")
    rows = []
    for c, p in zip(free["compasses"], pos["compasses"]):
        i = c["index"]
        pred, delivered = c["fit"]["predicted_heading_error_deg"], got_free[i]
        held = "yes" if delivered <= 2.0 * pred + 0.03 else "NO"
        rows.append(f"| {name} ({seed}) | {i} | {free_code} | {c['status']} | {pred:.3f} | "
                    f"{delivered:.3f} | {held} | {pos_code} | "
                    f"{p['fit']['predicted_heading_error_deg']:.3f} | {got_pos[i]:.3f} | "
                    f"{free['local_field']['inclination_deg']:.2f} / "
                    f"{pos['local_field']['inclination_deg']:.2f} | {free_s:.1f} / {pos_s:.1f} |")
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    lines = ["| voyage (seed) | compass | exit | status | predicted ° | delivered ° | "
             "within 2× +0.03° | exit, position given | predicted ° | delivered ° | "
             "inclination ° (free / chart) | wall s (free / position) |",
             "|---|---:|---:|---|---:|---:|---|---:|---:|---:|---|---|"]
    with tempfile.TemporaryDirectory() as tmp:
        for name, seed in VOYAGES:
            lines += voyage(Path(tmp), name, seed)
            print(lines[-1], flush=True)
    doc = ("# The field-free solve against the simulator's truth\n\n"
           "Command: `.venv/bin/python benchmarks/fieldfree.py --out "
           "benchmarks/fieldfree_results.md` (each voyage without its GPS packets)\n\n"
           + "\n".join(lines) + "\n")
    if args.out:
        args.out.write_text(doc)
    print(doc)
    return 0


if __name__ == "__main__":
    sys.exit(main())

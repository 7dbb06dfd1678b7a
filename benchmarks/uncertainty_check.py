"""Does the predicted heading error hold? A quick check on voyages the built-in simulator did not
make: tests/helpers/reference.py's ship, a Poisson truth and a reference attitude with a real
EKF's errors (Gauss-Markov roll/pitch, τ 8.5 s, σ 0.15° / 0.26°, biases 0.21° / 0.10°, a slow
drift; a yaw reference's noise and wander). Calibrated by ``companion.pipeline`` with its
defaults and scored against truth on fresh headings and tilts.

    .venv/bin/python benchmarks/uncertainty_check.py [--seeds 3] [--hour]

Prints per case and seed: status, delivered, predicted and their ratio, the anomaly taken (if
any), the residuals' correlation time; with ``--hour`` also the time the honest covariance
adds to a one-hour 50 Hz compass (CPU seconds, best of 3).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from companion.estimation import uncertainty  # noqa: E402
from companion.pipeline import Reference, Settings, calibrate_samples  # noqa: E402
from tests.helpers.reference import Errors, delivered_deg, ship  # noqa: E402

TRUSTED = Reference("attitude", False, 2, "EKF yaw from GPS")
YAW_FREE = Reference("none", False, 1, "yaw-free solve")
CASES = {
    "moderate_turn": dict(turn_deg=360.0),
    "calm_turn": dict(turn_deg=360.0, roll_deg=2.0, pitch_deg=1.0),
    "half_turn": dict(turn_deg=120.0),
    "two_axis_fixed_heading": dict(turn_deg=0.0, roll_deg=10.0, pitch_deg=4.0),
    "roll_only_fixed_heading": dict(turn_deg=0.0, roll_deg=10.0, pitch_deg=0.1,
                                    yaw_wander_true_deg=2.0),
    "moderate_turn_70N": dict(turn_deg=360.0, lat_deg=70.0),
    "moderate_turn_equator": dict(turn_deg=360.0, lat_deg=0.0),
}


def check(seeds: int, n: int) -> None:
    print(f"| case | reference | seed | status | delivered ° | predicted ° | ratio | anomaly "
          f"| τ_r s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for name, kw in CASES.items():
        for ref in (TRUSTED, YAW_FREE):
            for seed in range(seeds):
                s, truth = ship(n=n, seed=seed, **kw)
                r = calibrate_samples([s], {}, Settings(), 2026.5, ref).compasses[0]
                d = delivered_deg(r.fit.model, truth)
                p = r.observability.predicted_heading_error_deg
                tau = r.fit.honest.residual_correlation_s if r.fit.honest else float("nan")
                print(f"| {name} | {ref.yaw_source} | {seed} | {r.status} | {d:.3f} | {p:.3f} "
                      f"| {d / p:.2f} | {','.join(r.anomaly.estimated) or '-'} | {tau:.1f} |",
                      flush=True)


def hour_cost() -> None:
    s, _ = ship(n=180_000, hz=50.0, seed=0, turn_deg=360.0, errors=Errors())
    spent = []
    real = uncertainty.honest

    def timed(*a, **k):
        t0 = time.process_time()
        out = real(*a, **k)
        spent.append(time.process_time() - t0)
        return out

    uncertainty.honest = timed
    try:
        best = []
        for _ in range(3):
            spent.clear()
            t0 = time.process_time()
            calibrate_samples([s], {}, Settings(), 2026.5, TRUSTED)
            best.append((sum(spent), time.process_time() - t0, len(spent)))
    finally:
        uncertainty.honest = real
    honest_s, total_s, calls = min(best)
    print(f"one-hour 50 Hz compass: honest covariance {honest_s:.3f} s CPU in {calls} calls, "
          f"of {total_s:.2f} s for its calibration")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=2)
    p.add_argument("--samples", type=int, default=24_000, help="per voyage, at 20 Hz")
    p.add_argument("--hour", action="store_true", help="time the honest covariance on 1 h")
    args = p.parse_args()
    check(args.seeds, args.samples)
    if args.hour:
        hour_cost()


if __name__ == "__main__":
    main()

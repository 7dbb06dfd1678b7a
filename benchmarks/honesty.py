"""Does the predicted heading error hold? Randomised voyages with realistic reference errors.

Each case draws a voyage the configs/ do not contain: sea state (roll 1-15°, pitch 0.3-6°),
heading programme (a full turn, a partial turn, a zig-zag, or one heading), latitude 0-70°,
magnetometer noise 0.5-5 mG, the reference's errors as an EKF has them at 0.5-2.5× the real
ArduPilot figures (bias, slow wander with a correlation time of 3-30 s, wave and turn coupling,
white noise), and a random ship's iron. The simulator writes a telemetry log; `calibrate` runs
on it as `companion replay` does, with its default settings; the compass it returns is scored
against the truth on independent headings (all of them) and tilts within those seen
(sitl.evaluate), as the companion compensates it and as the vehicle does with the parameters
written.

The figure of merit is delivered / predicted for every accepted case (exit 0): a prediction
holds when it is within 2× (delivered ≤ 2 × predicted); none may exceed 3×. A case without
the geometry for every term (one heading, or roll with almost no pitch) must be refused (exit
3) unless what it delivers is within its prediction. No anomaly may be taken: there is none.

    .venv/bin/python benchmarks/honesty.py [--cases N] [--seed S] [--jobs J]
"""

from __future__ import annotations

import argparse
import concurrent.futures
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from sitl import evaluate  # noqa: E402
from sitl.scenario import scenario_from_dict  # noqa: E402

HOLDS_RATIO = 2.0
NEVER_RATIO = 3.0
LIMIT_DEG = 1.0  # --max-predicted-error-deg's default
PROGRAMMES = ("full turn", "partial turn", "zigzag", "one heading")


@dataclass(frozen=True)
class Case:
    """One randomised voyage and what came of it."""

    seed: int
    programme: str
    yaw: str  # "true" (a trusted EKF yaw from a dual-antenna GPS) or "compass"
    lat_deg: float
    roll_deg: float
    pitch_deg: float
    noise_mG: float
    error_scale: float
    tau_s: float
    geometry_poor: bool
    status: str = ""
    predicted_deg: float = math.nan
    delivered_deg: float = math.nan
    vehicle_predicted_deg: float = math.nan
    vehicle_deg: float = math.nan
    anomalies: str = ""
    error: str = ""
    seconds: float = 0.0

    @property
    def ratio(self) -> float:
        return self.delivered_deg / self.predicted_deg if self.predicted_deg > 0 else math.inf


def draw(seed: int) -> tuple[Case, dict]:
    """A random voyage: the case's description and the scenario table for the simulator."""
    rng = np.random.default_rng(seed)
    programme = PROGRAMMES[seed % len(PROGRAMMES)]
    yaw = "compass" if rng.random() < 0.3 else "true"
    lat = float(rng.uniform(0.0, 70.0) * rng.choice([-1.0, 1.0]) if rng.random() < 0.2
                else rng.uniform(0.0, 70.0))
    roll_only = programme == "one heading" and rng.random() < 0.5
    roll = float(rng.uniform(1.0, 15.0))
    pitch = float(rng.uniform(0.05, 0.2) if roll_only else rng.uniform(0.3, 6.0))
    noise = float(rng.uniform(0.5, 5.0))
    scale = float(rng.uniform(0.5, 2.5))
    tau = float(rng.uniform(3.0, 30.0))
    duration = float(rng.uniform(600.0, 1500.0))
    heading = float(rng.uniform(0.0, 360.0))
    if programme == "full turn":
        rate = float(rng.uniform(0.5, 2.0) * rng.choice([-1.0, 1.0]))
        legs = [{"kind": "straight", "duration_s": 120.0},
                {"kind": "turn", "duration_s": 360.0 / abs(rate), "rate_deg_s": rate},
                {"kind": "straight", "duration_s": 120.0}]
    elif programme == "partial turn":
        rate = float(rng.uniform(0.3, 1.0) * rng.choice([-1.0, 1.0]))
        span = float(rng.uniform(60.0, 200.0))
        legs = [{"kind": "straight", "duration_s": duration / 3},
                {"kind": "turn", "duration_s": span / abs(rate), "rate_deg_s": rate},
                {"kind": "straight", "duration_s": duration}]
    elif programme == "zigzag":
        legs = [{"kind": "zigzag", "duration_s": duration,
                 "amplitude_deg": float(rng.uniform(10.0, 40.0)),
                 "period_s": float(rng.uniform(60.0, 240.0))}]
    else:
        legs = [{"kind": "straight", "duration_s": duration}]
    sea = {"roll_amplitude_deg": roll, "roll_period_s": float(rng.uniform(5.0, 14.0)),
           "pitch_amplitude_deg": pitch, "pitch_period_s": float(rng.uniform(4.0, 9.0)),
           "yaw_amplitude_deg": float(0.3 if roll_only else rng.uniform(0.3, 3.0)),
           "components": 5, "period_spread": 0.2}
    err = {"roll_bias_deg": float(rng.normal(0.0, 0.2) * scale),
           "pitch_bias_deg": float(rng.normal(0.0, 0.15) * scale),
           "roll_wander_deg": 0.14 * scale, "pitch_wander_deg": 0.25 * scale,
           "correlation_time_s": tau, "wave_lever_m": float(rng.uniform(0.0, 2.0)),
           "turn_coupling": float(rng.uniform(0.0, 0.3)),
           "roll_noise_deg": 0.02 * scale, "pitch_noise_deg": 0.02 * scale,
           "yaw_noise_deg": 0.05 * scale, "yaw_wander_deg": 0.1 * scale}
    f = rng.normal(0.0, 0.04, (3, 3))
    m = rng.normal(0.0, 120.0, 3)
    table = {
        "name": f"honesty-{seed}", "description": f"honesty case {seed}",
        "duration_s": duration, "rate_hz": 10.0,
        "yaw_source": yaw, "lag_s": float(rng.uniform(0.0, 0.05)),
        "ship": {"lat_deg": lat, "lon_deg": float(rng.uniform(-180.0, 180.0)),
                 "speed_m_s": float(rng.uniform(2.0, 8.0)), "heading_deg": heading,
                 "heel_deg_per_deg_s": float(rng.uniform(0.0, 3.0)), "programme": legs},
        "sea": sea, "attitude_error": err,
        "gps": {"dual_antenna": yaw == "true", "yaw_noise_deg": 0.2 * scale,
                "yaw_wander_deg": 0.1 * scale},
        "compass": [{"soft_iron_F": f.tolist(), "hard_iron_mG": m.tolist(),
                     "noise_mG": noise}],
    }
    case = Case(seed, programme, yaw, lat, roll, pitch, noise, scale, tau,
                geometry_poor=programme == "one heading")
    return case, table


def run_case(seed: int) -> Case:
    """Simulate, calibrate and score one case (in a worker process)."""
    import dataclasses

    from companion.pipeline import Settings, calibrate
    from companion.sources import LogError
    from companion.estimation.fit import FitError
    from companion.insufficient import Insufficient
    from companion.sources.read import read_log
    from sitl import generate_tlog

    case, table = draw(seed)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        tlog = Path(d) / "case.tlog"
        sc = scenario_from_dict(table, f"honesty-{seed}")
        truth = generate_tlog(sc, tlog, sc.duration_s, seed=seed)
        try:
            cal = calibrate(read_log(tlog), Settings())
        except Insufficient as exc:  # refused (exit 3) before any prediction
            return dataclasses.replace(case, status="insufficient", error=str(exc),
                                       seconds=time.perf_counter() - start)
        except (LogError, FitError) as exc:
            return dataclasses.replace(case, status="error", error=str(exc),
                                       seconds=time.perf_counter() - start)
    r = cal.compasses[0]
    o = r.observability
    roll = max(abs(v) for v in o.roll_range_deg)
    pitch = max(abs(v) for v in o.pitch_range_deg)
    model, _ = evaluate.truth_model(truth, r.index)
    field = evaluate.local_field_ned_mG(truth)
    bias = evaluate.attitude_bias_deg(truth)

    def rms(read) -> float:
        return evaluate.rms(evaluate.heading_error_deg(read, field, max_roll_deg=roll,
                                                       max_pitch_deg=pitch,
                                                       attitude_bias_deg=bias))

    delivered = rms(lambda b: r.fit.model.correct(model.distort(b)))
    vehicle = rms(evaluate.vehicle_reader(truth, r.index, {**truth["params"],
                                                           **r.solution.params}))
    return dataclasses.replace(
        case, status=r.status, predicted_deg=o.predicted_heading_error_deg,
        delivered_deg=delivered,
        vehicle_predicted_deg=float(getattr(r, "vehicle_predicted_heading_error_deg", math.nan)),
        vehicle_deg=vehicle, anomalies=",".join(cal.anomaly.estimated),
        seconds=time.perf_counter() - start)


def report(cases: list[Case]) -> list[str]:
    rows = ["| case | programme | yaw | lat ° | roll ° | pitch ° | noise mG | ref err × | τ s | "
            "status | predicted ° | delivered ° | delivered / predicted | vehicle ° | anomaly |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for c in cases:
        rows.append(f"| {c.seed} | {c.programme} | {c.yaw} | {c.lat_deg:.0f} | "
                    f"{c.roll_deg:.1f} | {c.pitch_deg:.2f} | {c.noise_mG:.1f} | "
                    f"{c.error_scale:.1f} | {c.tau_s:.0f} | {c.status or '-'} | "
                    f"{c.predicted_deg:.3f} | {c.delivered_deg:.3f} | {c.ratio:.2f} | "
                    f"{c.vehicle_deg:.3f} | {c.anomalies or '-'} |"
                    + (f" {c.error}" if c.error else ""))
    accepted = [c for c in cases if c.status == "ok"]
    ratios = np.array([c.ratio for c in accepted])
    poor = [c for c in cases if c.geometry_poor]
    poor_accepted = [c for c in poor if c.status == "ok"]
    poor_bad = [c for c in poor_accepted if c.ratio > HOLDS_RATIO]
    refused = [c for c in cases if c.status == "insufficient"]
    refused_needlessly = [c for c in refused if c.delivered_deg <= LIMIT_DEG]
    errors = [c for c in cases if c.status == "error"]
    false_anomalies = [c for c in cases if c.anomalies]
    within = float(np.mean(ratios <= HOLDS_RATIO)) if len(ratios) else math.nan
    within_both = float(np.mean((ratios <= HOLDS_RATIO) & (ratios >= 1 / HOLDS_RATIO))) \
        if len(ratios) else math.nan
    q = np.percentile(ratios, [5, 25, 50, 75, 95]) if len(ratios) else [math.nan] * 5
    summary = [
        "| figure | value |", "|---|---|",
        f"| cases | {len(cases)} |",
        f"| accepted (exit 0) | {len(accepted)} |",
        f"| delivered / predicted ≤ {HOLDS_RATIO:.0f} (the prediction holds) | "
        f"{within:.0%} (goal ≥ 95 %) |",
        f"| within {HOLDS_RATIO:.0f}× either way | {within_both:.0%} |",
        f"| beyond {NEVER_RATIO:.0f}× | {int(np.sum(ratios > NEVER_RATIO))} (goal 0) |",
        "| delivered / predicted: 5 / 25 / 50 / 75 / 95 % | "
        + " / ".join(f"{v:.2f}" for v in q) + " |",
        f"| one-heading cases | {len(poor)}: {len(poor) - len(poor_accepted)} refused, "
        f"{len(poor_accepted)} accepted, {len(poor_bad)} of those beyond {HOLDS_RATIO:.0f}× "
        "(goal 0) |",
        f"| refused though it delivers ≤ {LIMIT_DEG:g}° (the default limit) | "
        f"{len(refused_needlessly)} of {len(refused)} refused |",
        f"| false anomalies | {len(false_anomalies)} (goal 0) |",
        f"| errors (exit 2) | {len(errors)} |",
    ]
    return ["### Predicted against delivered heading error (randomised voyages)", "",
            *summary, "", *rows]


def main(argv: list[str] | None = None) -> list[str]:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cases", type=int, default=60)
    ap.add_argument("--seed", type=int, default=1000)
    ap.add_argument("--jobs", type=int, default=2)
    args = ap.parse_args(argv)
    seeds = list(range(args.seed, args.seed + args.cases))
    with concurrent.futures.ProcessPoolExecutor(args.jobs) as pool:
        cases = list(pool.map(run_case, seeds))
    out = report(cases)
    print("\n".join(out))
    return out


if __name__ == "__main__":
    main()

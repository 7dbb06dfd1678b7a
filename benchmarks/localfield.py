"""The local field against the chart: what the joint fit recovers and what trusting the chart costs.

    python benchmarks/localfield.py          (prints markdown tables; used by benchmarks/run.py)

``local_anomaly`` (the local field 0.8° / 0.3° / 1 % off WMM2025, a trusted GPS-derived EKF yaw)
and the same voyage without the anomaly, seed 11. True-heading RMS on independent headings and
tilts within those seen: the companion's own heading (the fitted model, turned true with the
declination it reports: what NMEA HDT and MQTT carry), and the vehicle's (the written parameters
as ArduPilot applies them, turned true with its own declination, the chart's).
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sitl  # noqa: E402
from companion.pipeline import Settings, calibrate  # noqa: E402
from companion.outputs.report import local_field_json  # noqa: E402
from companion.sources.read import read_log  # noqa: E402
from sitl import evaluate  # noqa: E402

RUNS = (("chart trusted", Settings(local_field="chart")),
        ("joint (default)", Settings()),
        ("joint, --known-scale", Settings(known_scale=True)),
        ("yaw-free, chart", Settings(reference="none", local_field="chart")),
        ("yaw-free, joint", Settings(reference="none")))


def _fmt(value: float | None, sigma: float | None, digits: int = 3) -> str:
    if sigma is None:
        return "—"
    return f"{value:+.{digits}f} ± {sigma:.{digits}f}"


def rows_for(name: str, scenario: sitl.Scenario, workdir: Path) -> list[str]:
    tlog = workdir / f"{name}.tlog"
    truth = sitl.generate_tlog(scenario, tlog, scenario.duration_s, seed=11)
    log = read_log(tlog)
    an = truth["anomaly"]
    out = []
    for label, settings in RUNS:
        t0 = time.perf_counter()
        cal = calibrate(log, settings)
        took = time.perf_counter() - t0
        lf = local_field_json(cal)
        true_rms, vehicle_rms = [], []
        for r in cal.compasses:
            o = r.observability
            kw = {"max_roll_deg": max(abs(v) for v in o.roll_range_deg),
                  "max_pitch_deg": max(abs(v) for v in o.pitch_range_deg)}
            ship, _ = evaluate.truth_model(truth, r.index)
            own = (lambda b, f=r.fit.model, t=ship: f.correct(t.distort(b)))
            true_rms.append(evaluate.rms(evaluate.true_heading_error_deg(
                own, truth, lf["declination_deg"], **kw)))
            read = evaluate.vehicle_reader(truth, r.index, {**truth["params"], **r.solution.params})
            vehicle_rms.append(evaluate.rms(evaluate.true_heading_error_deg(
                read, truth, lf["chart"]["declination_deg"], **kw)))
        pred = max(r.true_heading_error_deg for r in cal.compasses)
        out.append(
            f"| {name} ({an['declination_deg']:g}° / {an['inclination_deg']:g}° / "
            f"{an['intensity_pct']:g} %) | {label} | "
            f"{_fmt(lf['declination_anomaly_deg'], lf['declination_anomaly_sigma_deg'])} | "
            f"{_fmt(lf['inclination_anomaly_deg'], lf['inclination_anomaly_sigma_deg'])} | "
            f"{_fmt(lf['intensity_anomaly_pct'], lf['intensity_anomaly_sigma_pct'])} | "
            f"{' / '.join(f'{v:.3f}' for v in true_rms)} | {pred:.3f} | "
            f"{' / '.join(f'{v:.3f}' for v in vehicle_rms)} | {took:.2f} |")
    return out


def main() -> list[str]:
    rows = ["| scenario (anomaly) | fit | declination anomaly ° | inclination anomaly ° | "
            "intensity anomaly % | companion true heading RMS ° (c1 / c2) | predicted true ° | "
            "vehicle true heading RMS ° (its chart declination) | calibrate s |", "|---|---|---|---|---|---|---|---|---|"]
    sc = sitl.load_scenario("local_anomaly")
    with tempfile.TemporaryDirectory() as d:
        rows += rows_for("local_anomaly", sc, Path(d))
        rows += rows_for("no anomaly", dataclasses.replace(
            sc, anomaly=sitl.scenario.AnomalyConfig()), Path(d))
    print("\n".join(rows))
    return rows


if __name__ == "__main__":
    main()

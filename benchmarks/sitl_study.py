"""The calibration study on logs recorded from real ArduPilot SITL (tests/data/sitl).

Each log was recorded beside the real ArduRover SITL (benchmarks/record_sitl.py) with a sea
state, a heading programme and magnetometer errors injected as SIM_MAG1_*; compasses 2 and 3
are exact (their COMPASS_* equal SIM_MAGn_*). The truth of each compass is therefore known in
the Poisson form of the vessel paper (1): SITL reads ``raw = M_sim⁻¹ B − OFS_sim`` (M_sim the
symmetric matrix of SIM_MAGn_DIA/ODI), i.e. ``I + F = M_sim⁻¹`` and ``M = −OFS_sim``.

`calibrate` runs on each log as `companion replay` does; each compass is scored on independent
headings and tilts within those seen (sitl.evaluate), tilt-compensated with the true attitude:
a compass is right when it gives the body's field. (The EKF's own tilt error is not the
compass's: in these logs its mean differs from run to run, roll −0.06..+0.17°, pitch
−0.30..+0.08°, benchmarks/attitude_errors.py; a calibration that absorbed one run's would carry
it into the next.) Scored as the companion compensates it, and as the vehicle does with the
parameters proposed. An exact compass must be left as it is.

    .venv/bin/python benchmarks/sitl_study.py [DIR]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion import ardupilot  # noqa: E402
from companion.model import PoissonModel  # noqa: E402
from companion.estimation.fit import FitError  # noqa: E402
from companion.pipeline import Settings, calibrate  # noqa: E402
from companion.sources import LogError  # noqa: E402
from companion.sources.read import read_log  # noqa: E402
from sitl import evaluate  # noqa: E402

DATA = ROOT / "tests" / "data" / "sitl"


def sim_truth(index: int, params: dict[str, float]) -> PoissonModel:
    """Compass ``index``'s raw reading of a body field in SITL, from its SIM_MAGn_* values."""
    n = str(index)
    ofs = np.array([params.get(f"SIM_MAG{n}_OFS_{a}", 0.0) for a in "XYZ"])
    dia = [params.get(f"SIM_MAG{n}_DIA_{a}", 1.0) for a in "XYZ"]
    odi = [params.get(f"SIM_MAG{n}_ODI_{a}", 0.0) for a in "XYZ"]
    m_sim = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]],
                      [odi[1], odi[2], dia[2]]])
    return PoissonModel(np.linalg.inv(m_sim) - np.eye(3), -ofs)


def study(tlog: Path) -> list[str]:
    meta = json.loads(tlog.with_suffix(".json").read_text())
    start = meta["params_at_start"]
    sim_params = {**{f"SIM_MAG{i}_{k}_{a}": start[f"COMPASS_{k}{'' if i == 1 else i}_{a}"]
                     for i in (1, 2, 3) for k in ("OFS", "DIA", "ODI") for a in "XYZ"
                     if f"COMPASS_{k}{'' if i == 1 else i}_{a}" in start},
                  **meta["injected"]}
    try:
        cal = calibrate(read_log(tlog), Settings())
    except (LogError, FitError) as exc:
        return [f"| {meta['case']} | - | - | - | - | - | - | - | - | - | - | refused: {exc} |"]
    field = cal.earth_field.ned_mG
    rows = []
    for r in cal.compasses:
        truth = sim_truth(r.index, sim_params)
        o = r.observability
        roll = max(abs(v) for v in o.roll_range_deg)
        pitch = max(abs(v) for v in o.pitch_range_deg)

        def rms(read) -> float:
            return evaluate.rms(evaluate.heading_error_deg(read, field, max_roll_deg=roll,
                                                           max_pitch_deg=pitch))

        # the body field as this compass publishes it with the parameters in effect or proposed
        def vehicle(params: dict[str, float]):
            corr = ardupilot.CompassCorrection.from_params(r.index, params)
            return lambda b: corr.apply(truth.distort(b))

        before = rms(vehicle(start))
        companion = rms(lambda b: r.fit.model.correct(truth.distort(b)))
        proposed = {**start, **r.solution.params}
        after = rms(vehicle(proposed))
        decision = r.vehicle.decision if r.vehicle is not None else ""
        vpred = r.vehicle_error_deg
        exact = r.index != 1 and not any(k.startswith(f"SIM_MAG{r.index}")
                                         for k in meta["injected"])
        rows.append(
            f"| {meta['case']} | {r.index}{' (exact)' if exact else ''} | "
            f"{cal.reference.yaw_source} | {o.heading_span_deg:.0f} | {before:.3f} | "
            f"{o.predicted_heading_error_deg:.3f} | {companion:.3f} | "
            f"{companion / o.predicted_heading_error_deg:.2f} | {vpred:.3f} | {after:.3f} | "
            f"{decision or '-'} | {r.status} |")
    return rows


def main(argv: list[str] | None = None) -> list[str]:
    argv = sys.argv[1:] if argv is None else argv
    folder = Path(argv[0]) if argv else DATA
    logs = sorted(folder.glob("*.tlog"))
    if not logs:
        print(f"no real-SITL logs in {folder} (benchmarks/record_sitl.py records them)")
        return []
    out = ["| log | compass | reference | headings ° | vehicle before ° | predicted ° | "
           "companion ° | companion / predicted | vehicle predicted ° | vehicle after ° | "
           "decision | status |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for tlog in logs:
        out += study(tlog)
    print("\n".join(out))
    return out


if __name__ == "__main__":
    main()

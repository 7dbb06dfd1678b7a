"""Accuracy per scenario against the simulator's truth, and seconds of rolling needed.

    python benchmarks/accuracy.py            (prints markdown tables; used by benchmarks/run.py)

Heading RMS on independent headings and tilts (within the roll/pitch the log saw), degrees:
uncalibrated (the vehicle's parameters in the scenario), an onboard-style ellipsoid fit
(offsets + symmetric matrix from the field magnitude only), the companion's own compensated
heading, and the vehicle after the push: the parameters written (a compass kept at its
calibration keeps it), applied as ArduPilot does (orientation for an external compass only,
offsets, scale, DIA/ODI), on its float field (its own heading) and from the int16 messages it
publishes; beside each, its prediction.
"""

from __future__ import annotations

import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import sitl  # noqa: E402
from companion import ardupilot  # noqa: E402
from companion.estimation.ellipsoid import fit_ellipsoid  # noqa: E402
from companion.pipeline import Settings, calibrate, calibrate_samples  # noqa: E402
from companion.sources.read import read_log  # noqa: E402
from sitl import evaluate  # noqa: E402

SCENARIOS = ("calm_turn", "moderate_turn", "two_axis_fixed_heading", "roll_only_fixed_heading",
             "white_sea", "existing_calibration", "spikes", "compass_yaw", "moderate_compass_yaw",
             "flat_water_circling", "three_compass_rotated")
ROLLING_STEPS_S = (5, 10, 15, 20, 30, 45, 60, 90, 120, 180, 240, 300, 450, 600)


def _rms(read, truth, roll, pitch) -> float:
    return evaluate.rms(evaluate.heading_error_deg(
        read, evaluate.local_field_ned_mG(truth), max_roll_deg=roll, max_pitch_deg=pitch,
        attitude_bias_deg=evaluate.attitude_bias_deg(truth)))


def scenario_rows(workdir: Path) -> tuple[list[str], dict[str, object]]:
    rows = ["| scenario | compass | uncalibrated ° | ellipsoid fit ° | companion's own ° | "
            "predicted ° | vehicle after push ° | vehicle predicted ° | from int16 ° | "
            "vehicle gets | reference | vehicle, attitude reference ° | vehicle, yaw-free ° | "
            "status |", "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    kept: dict[str, object] = {}
    for name in SCENARIOS:
        sc = sitl.load_scenario(name)
        tlog = workdir / f"{name}.tlog"
        truth = sitl.generate_tlog(sc, tlog, sc.duration_s, seed=11)
        log = read_log(tlog)
        cal = calibrate(log, Settings())
        kept[name] = (truth, cal)
        alt = {ref: calibrate(log, Settings(reference=ref)) for ref in ("attitude", "none")}
        for r in cal.compasses:
            o = r.observability
            roll = max(abs(v) for v in o.roll_range_deg)
            pitch = max(abs(v) for v in o.pitch_range_deg)
            params = {**truth["params"], **r.solution.params}
            before = _rms(evaluate.vehicle_reader(truth, r.index, truth["params"]), truth, roll,
                          pitch)
            read = evaluate.vehicle_reader(truth, r.index, params)
            after = _rms(read, truth, roll, pitch)
            after16 = _rms(lambda b: ardupilot.truncate_int16(read(b)), truth, roll, pitch)
            model, mount = evaluate.truth_model(truth, r.index)
            own = _rms(lambda b: r.fit.model.correct(model.distort(b)), truth, roll, pitch)
            v = r.vehicle
            shown = v.new if v.decision == "change" else v.current
            gets = "keeps its calibration" if v.decision == "keep" else v.method
            h = np.linalg.norm(r.samples.field_ned_mG.mean(axis=0))
            try:
                ell = fit_ellipsoid(r.samples.raw_mG, h)
                ell_rms = f"{_rms(lambda b: ell.correct(model.distort(b)), truth, roll, pitch):.3f}"
            except ValueError:
                ell_rms = "no fit"
            others = []
            for ref in ("attitude", "none"):
                other = next((x for x in alt[ref].compasses if x.index == r.index), None)
                if other is None:  # left out under that reference (see its warnings)
                    others.append("left out")
                    continue
                p = {**truth["params"], **other.solution.params}
                others.append(f"{_rms(evaluate.vehicle_reader(truth, r.index, p), truth, roll, pitch):.3f}"
                              + (" (circular)" if alt[ref].reference.circular else ""))
            rows.append(f"| {name} | {r.index} | {before:.2f} | {ell_rms} | {own:.3f} | "
                        f"{o.predicted_heading_error_deg:.3f} | {after:.3f} | "
                        f"{v.predicted_heading_error_deg:.3f} | {after16:.3f} "
                        f"({shown.published_deg:.3f}) | {gets} | {cal.reference.yaw_source} | "
                        f"{others[0]} | {others[1]} | {r.status} |")
    return rows, kept


def first_seconds(s, seconds: float):
    """The aligned samples ``s`` of their first ``seconds``."""
    keep = s.t_s - s.t_s[0] <= seconds
    return dataclasses.replace(s, **{f.name: getattr(s, f.name)[keep]
                                     for f in dataclasses.fields(s)
                                     if isinstance(getattr(s, f.name), np.ndarray)})


def rolling_rows(kept: dict[str, object]) -> list[str]:
    """The calibration of the first k s of each log, as the live companion would make it then
    (calibrate_samples: its honest prediction, its status), against the truth."""
    rows = ["| scenario | rate Hz | to 0.5° predicted s | to 0.5° actual s | to 0.1° predicted s |"
            " to 0.1° actual s |", "|---|---|---|---|---|---|"]
    for name in ("two_axis_fixed_heading", "moderate_turn", "calm_turn"):
        truth, cal = kept[name]  # type: ignore[misc]
        r = cal.compasses[0]
        s = r.samples
        t = s.t_s - s.t_s[0]
        rate = len(t) / max(t[-1], 1e-9)
        found: dict[str, float | None] = {k: None for k in ("p5", "a5", "p1", "a1")}
        model, _ = evaluate.truth_model(truth, r.index)
        for k in ROLLING_STEPS_S:
            if (t <= k).sum() < 200:
                continue
            sub = calibrate_samples([first_seconds(s, k)], cal.current_params, Settings(),
                                    cal.earth_field.decimal_year, cal.reference,
                                    cal.earth_field).compasses[0]
            o = sub.observability
            roll = max(abs(v) for v in o.roll_range_deg)
            pitch = max(abs(v) for v in o.pitch_range_deg)
            actual = _rms(lambda b: sub.fit.model.correct(model.distort(b)), truth, roll, pitch)
            predicted = o.predicted_heading_error_deg if sub.status == "ok" else np.inf
            for key, value, bar in (("p5", predicted, 0.5), ("a5", actual, 0.5),
                                    ("p1", predicted, 0.1), ("a1", actual, 0.1)):
                if found[key] is None and value <= bar:
                    found[key] = k
        cells = [f"{found[k]}" if found[k] is not None else f"> {int(t[-1])}"
                 for k in ("p5", "a5", "p1", "a1")]
        rows.append(f"| {name} | {rate:.0f} | " + " | ".join(cells) + " |")
    return rows


def main() -> list[str]:
    with tempfile.TemporaryDirectory() as d:
        rows, kept = scenario_rows(Path(d))
        out = ["### Heading RMS on independent headings and tilts", "", *rows, "",
               "### Seconds of rolling to reach a heading accuracy (the calibration of the "
               "first k s, as the companion makes it: predicted counts only when accepted)", "",
               *rolling_rows(kept)]
    print("\n".join(out))
    return out


if __name__ == "__main__":
    main()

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

The longer logs of the study (benchmarks/record_sitl.py LONG_CASES: several minutes of
simulated time, too large to commit) are recorded into .cache/sitl-logs when absent and SITL is
there (about a minute of wall time each at speedup 10). Beside each log with a trusted heading,
its EKF yaw against the truth: the median of ATTITUDE.yaw − SIMSTATE.yaw and of the yaw rate
(SIMSTATE is sent beside the ATTITUDE of the same loop; roll and pitch line up with it at 0 s
lag). SITL's GPS is 0.1 s late (SIM_GPS1_LAG_MS) and the EKF dates its yaw 0.2 s back (the NMEA
driver's lag): in a turn the EKF yaw leads, the heading reference's own timing error, which the
prediction counts as a stated σ (uncertainty.HEADING_LAG_SIGMA_S); the lag-matched case
(SIM_GPS1_LAG_MS = 200) is the check of that cause. SITL's gyro also drifts by default
(SIM_DRIFT_SPEED 0.05°/s per minute, reversing every 5 min); the EKF, holding a GPS yaw as at
least 5° accurate, follows it late and its yaw sits ±0.5° off for minutes, more than the default
wander (0.1° over 30 s); those logs are also run with that wander stated (SITL_EKF_WANDER), and
the steady-gyro cases (SIM_DRIFT_SPEED 0) are the check of that cause.

    .venv/bin/python benchmarks/sitl_study.py [DIR ...] [--no-record] [--dataflash]

(``--dataflash``: also SITL's own DataFlash logs in those folders, ATT against SIM, where
record_sitl.py ``--dataflash`` kept them: the EKF's yaw error without the link in between.)
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from companion import ardupilot  # noqa: E402
from companion.model import PoissonModel  # noqa: E402
from companion.estimation.fit import FitError  # noqa: E402
from companion.pipeline import Settings, calibrate  # noqa: E402
from companion.sources import LogError  # noqa: E402
from companion.sources.read import read_log  # noqa: E402
from sitl import evaluate  # noqa: E402

DATA = ROOT / "tests" / "data" / "sitl"
CACHE = ROOT / ".cache" / "sitl-logs"
WITHIN = 2.0  # the goal: delivered within 2x of predicted


def sim_truth(index: int, params: dict[str, float]) -> PoissonModel:
    """Compass ``index``'s raw reading of a body field in SITL, from its SIM_MAGn_* values."""
    n = str(index)
    ofs = np.array([params.get(f"SIM_MAG{n}_OFS_{a}", 0.0) for a in "XYZ"])
    dia = [params.get(f"SIM_MAG{n}_DIA_{a}", 1.0) for a in "XYZ"]
    odi = [params.get(f"SIM_MAG{n}_ODI_{a}", 0.0) for a in "XYZ"]
    m_sim = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]],
                      [odi[1], odi[2], dia[2]]])
    return PoissonModel(np.linalg.inv(m_sim) - np.eye(3), -ofs)


def yaw_error(tlog: Path) -> tuple[float, float]:
    """The EKF yaw against SITL's truth: the median of ATTITUDE.yaw − SIMSTATE.yaw (deg) and of
    the yaw rate (deg/s, SIMSTATE's body z rate), once the EKF has had 20 s."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(tlog))
    rows, att = [], None
    while (x := m.recv_match(type=["ATTITUDE", "SIMSTATE"])) is not None:
        if x.get_type() == "ATTITUDE":
            att = (x.time_boot_ms * 1e-3, x.yaw)
        elif att is not None:
            rows.append((att[0], att[1], x.yaw, x.zgyro))
    if len(rows) < 100:
        return float("nan"), float("nan")
    r = np.array(rows)
    keep = r[:, 0] > r[0, 0] + 20.0
    d = np.degrees(np.angle(np.exp(1j * (r[keep, 1] - r[keep, 2]))))
    return float(np.median(d)), float(np.median(np.degrees(r[keep, 3])))


def dataflash_yaw_error(log: Path, window_s: float = 60.0) -> list[str]:
    """The same from SITL's own DataFlash log (ATT against SIM on one clock, no link between):
    the median per window of ATT.Yaw − SIM.Yaw and of the yaw rate."""
    from pymavlink import DFReader

    f = DFReader.DFReader_binary(str(log), zero_time_base=True)
    att, sim = [], []
    while (m := f.recv_match(type=["ATT", "SIM"])) is not None:
        (att if m.get_type() == "ATT" else sim).append((m.TimeUS * 1e-6, m.Yaw))
    a, t = np.array(att), np.array(sim)
    truth = np.degrees(np.unwrap(np.radians(t[:, 1])))
    ekf = np.interp(t[:, 0], a[:, 0], np.degrees(np.unwrap(np.radians(a[:, 1]))))
    err = (ekf - truth + 180.0) % 360.0 - 180.0
    rate = np.gradient(truth, t[:, 0])
    since = t[:, 0] - t[0, 0]
    return [f"| {log.stem} | {lo:.0f}–{lo + window_s:.0f} | {np.median(err[k]):+.2f} | "
            f"{np.median(rate[k]):+.1f} |"
            for lo in np.arange(0.0, since[-1] - window_s / 2, window_s)
            if np.any(k := (since >= lo) & (since < lo + window_s))]


# SITL's EKF yaw as measured (ATTITUDE − SIMSTATE, and ATT − SIM in its DataFlash): +0.5..+0.7°
# for minutes, then −0.3..−0.6°, with the gyro drift's 5-min cycle (SIM_DRIFT_SPEED 0.05°/s per
# minute, SIM_DRIFT_TIME 5). Stated for the logs with that drift, beside the default (0.1° over
# 30 s: a warmed-up real gyro), as a user who knows the reference would state it.
SITL_EKF_WANDER = {"reference_wander_deg": 0.5, "reference_wander_s": 300.0}


def drifting_gps_yaw(meta: dict) -> bool:
    """A log whose heading reference is the EKF's GPS yaw with SITL's default gyro drift."""
    return meta.get("extra", {}).get("EK3_SRC1_YAW", 1.0) in (2.0, 3.0) \
        and meta["injected"].get("SIM_DRIFT_SPEED", 0.05) > 0


def study(tlog: Path, settings: Settings = Settings(), stated: str = "default") -> list[dict]:
    meta = json.loads(tlog.with_suffix(".json").read_text())
    start = meta["params_at_start"]
    sim_params = {**{f"SIM_MAG{i}_{k}_{a}": start[f"COMPASS_{k}{'' if i == 1 else i}_{a}"]
                     for i in (1, 2, 3) for k in ("OFS", "DIA", "ODI") for a in "XYZ"
                     if f"COMPASS_{k}{'' if i == 1 else i}_{a}" in start},
                  **meta["injected"]}
    yaw_err_deg, rate_dps = yaw_error(tlog)
    try:
        cal = calibrate(read_log(tlog), settings)
    except (LogError, FitError) as exc:
        return [{"case": meta["case"], "refused": str(exc).split(";")[0]}]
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
        rows.append({"case": meta["case"], "stated": stated, "compass": r.index, "exact": exact,
                     "reference": cal.reference.yaw_source, "span_s": meta["span_s"],
                     "headings_deg": o.heading_span_deg, "yaw_err": yaw_err_deg,
                     "rate": rate_dps, "before": before,
                     "predicted": o.predicted_heading_error_deg, "companion": companion,
                     "vpred": vpred, "after": after, "decision": decision or "-",
                     "status": r.status})
    return rows


def _row(r: dict) -> str:
    if "refused" in r:
        return f"| {r['case']} | - | - | - | - | - | - | - | - | - | - | - | - | refused: " \
               f"{r['refused']} |"
    # a yaw-free log's EKF fuses compass 1 itself: its yaw error is that compass's
    lead = f"{r['yaw_err']:+.2f} at {r['rate']:+.1f}" if r["reference"] != "none" else "-"
    return (f"| {r['case']} | {r['stated']} | {r['compass']}{' (exact)' if r['exact'] else ''} | "
            f"{r['reference']} | {r['span_s']:.0f} | {r['headings_deg']:.0f} | {lead} | "
            f"{r['before']:.3f} | {r['predicted']:.3f} | {r['companion']:.3f} | "
            f"{r['companion'] / r['predicted']:.2f} | {r['vpred']:.3f} | {r['after']:.3f} | "
            f"{r['after'] / r['vpred']:.2f} | {r['decision']} | {r['status']} |")


def summary(rows: list[dict]) -> list[str]:
    """The distribution over the accepted compasses, and whether the exact ones were kept."""
    ok = [r for r in rows if r.get("status") == "ok"]
    changed = [r for r in ok if r["decision"] == "change"]
    out = []
    for name, num, den, over, what in (
            ("companion / predicted", "companion", "predicted", ok, "accepted compasses"),
            ("vehicle after / vehicle predicted", "after", "vpred", changed,
             "accepted compasses changed")):
        x = np.array([r[num] / r[den] for r in over])
        if len(x):
            out.append(f"- {name} over the {len(x)} {what}: median "
                       f"{np.median(x):.2f}, max {x.max():.2f}, within {WITHIN:g}x: "
                       f"{np.count_nonzero(x <= WITHIN)}/{len(x)}")
        else:
            out.append(f"- {name}: no accepted compass")
    exact = [r for r in rows if r.get("exact")]
    kept = [r for r in exact if r["decision"] == "keep" and abs(r["after"] - r["before"]) < 1e-9]
    out.append(f"- exact compasses left unchanged (keep, vehicle after = before): "
               f"{len(kept)}/{len(exact)}")
    missed = [r for r in ok if r["companion"] / r["predicted"] > WITHIN]
    out += [f"- beyond {WITHIN:g}x: {r['case']} compass {r['compass']} "
            f"({r['companion'] / r['predicted']:.2f}x; EKF yaw − truth {r['yaw_err']:+.2f}° "
            f"at {r['rate']:+.1f}°/s)" for r in missed]
    return out


def ensure_cache(folder: Path = CACHE) -> str | None:
    """Record the study's long logs into ``folder`` where absent; None, or why not."""
    import asyncio

    import record_sitl
    from tests.helpers import ardupilot_sitl as ap

    missing = [c for c in record_sitl.LONG_CASES if not (folder / f"{c.name}.json").exists()]
    if not missing:
        return None
    why = ap.unavailable()
    if why:
        return f"long logs not recorded ({len(missing)} missing): {why}"
    folder.mkdir(parents=True, exist_ok=True)
    for case in missing:
        asyncio.run(record_sitl.record_case(case, folder, record_sitl.LONG_S, 10.0))
    return None


def main(argv: list[str] | None = None) -> list[str]:
    argv = sys.argv[1:] if argv is None else argv
    record = "--no-record" not in argv
    folders = [Path(a) for a in argv if not a.startswith("--")]
    notes = []
    if not folders:
        folders = [DATA, CACHE]
        if record:
            why = ensure_cache()
            notes += [f"- {why}"] if why else []
    logs = [t for f in folders for t in sorted(f.glob("*.tlog"))]
    if not logs:
        print(f"no real-SITL logs in {', '.join(map(str, folders))} "
              "(benchmarks/record_sitl.py records them)")
        return []
    out = ["| log | reference's errors | compass | reference | span s | headings ° | "
           "EKF yaw − truth ° at ψ̇ °/s | vehicle before ° | predicted ° | companion ° | "
           "companion / predicted | vehicle predicted ° | vehicle after ° | after / predicted | "
           "decision | status |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = []
    for tlog in logs:
        rows += study(tlog)
        if drifting_gps_yaw(json.loads(tlog.with_suffix(".json").read_text())):
            rows += study(tlog, Settings(**SITL_EKF_WANDER), "EKF wander 0.5°/300 s")
    out += [_row(r) for r in rows] + [""]
    for stated in dict.fromkeys(r["stated"] for r in rows if "stated" in r):
        out += [f"With the reference's errors {stated}:"] + summary(
            [r for r in rows if r.get("stated", stated) == stated])
    out += notes
    bins = [b for f in folders for b in sorted(f.glob("*.BIN"))] \
        if "--dataflash" in argv else []
    if bins:  # record_sitl.py --dataflash keeps them
        out += ["", "| SITL DataFlash log | s of the log | ATT.Yaw − SIM.Yaw ° | ψ̇ °/s |",
                "|---|---|---|---|"] + [r for b in bins for r in dataflash_yaw_error(b)]
    print("\n".join(out))
    return out


if __name__ == "__main__":
    main()

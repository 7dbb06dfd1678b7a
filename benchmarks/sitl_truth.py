"""How a compass's heading is measured against real ArduPilot SITL's truth, and what the
compass-to-attitude timing does to the live yaw-free fit.

    .venv/bin/python benchmarks/sitl_truth.py [RUN_DIR ...]

1. The measurement. An exact compass (2 and 3 of every log in tests/data/sitl: COMPASS_* equal
   SIM_MAGn_*) must measure near 0. Over MAVLink (the ground station's RAW_IMU/SCALED_IMU2/3 and
   SIMSTATE, as those logs hold them) a field is stamped by the message that first repeats it,
   0–100 ms after it was read, and SIMSTATE by the ATTITUDE sent beside it (before or after):
   printed are the exact compass's RMS for both pairings at the 50 ms lag the harness took.
   From SITL's own DataFlash log (SIM and MAG.S, the moment of the read; RUN_DIR/sitl/logs)
   the same compass measures at the floor of int16 and the 10 Hz compass.
2. The fit. RUN_DIR is a ``tests/test_real_sitl.py`` live-push run (``--basetemp``): its
   state/samples.npz holds the samples the companion fitted, stamped by the message time; the
   DataFlash log says when each field was read. The samples are refitted with the EKF attitude
   (ATT) at the companion's own stamp and at the field's moment, and with SIMSTATE there; each
   compass's proposed parameters are applied to SITL's own magnetometer model (SIM_MAGn_*, the
   test's injected errors) and scored over headings and tilts (sitl.evaluate) beside the
   vehicle-side prediction.
"""

from __future__ import annotations

import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from benchmarks.sitl_study import sim_truth  # noqa: E402
from companion import ardupilot  # noqa: E402
from companion.pipeline import Settings, calibrate_samples, choose_reference  # noqa: E402
from companion.samples import CompassSamples  # noqa: E402
from companion.service import _ARRAYS  # noqa: E402
from sitl import evaluate  # noqa: E402
from tests.helpers import ardupilot_sitl as ap  # noqa: E402

DATA = ROOT / "tests" / "data" / "sitl"
MESSAGES = {"RAW_IMU": 1, "SCALED_IMU2": 2, "SCALED_IMU3": 3}


def mavlink_floor(tlog: Path) -> str:
    """Exact compass 2's RMS against SIMSTATE over MAVLink, both pairings (deg)."""
    from pymavlink import mavutil

    m = mavutil.mavlink_connection(str(tlog))
    att, sim, mag, last, dec = [], [], [], None, None
    while (x := m.recv_match()) is not None:
        k = x.get_type()
        if k == "ATTITUDE":
            att.append(x.time_boot_ms * 1e-3)
        elif k == "SIMSTATE":
            sim.append((len(att), x.roll, x.pitch, x.yaw))
        elif k == "SCALED_IMU2" and (x.xmag, x.ymag, x.zmag) != last:
            last = (x.xmag, x.ymag, x.zmag)
            mag.append((x.time_boot_ms * 1e-3, *last))
        elif k == "PARAM_VALUE" and x.param_id == "COMPASS_DEC":
            dec = float(np.degrees(x.param_value))
    t_att, s, b = np.array(att), np.array(sim), np.array(mag)
    out = []
    for name, offset in (("before", -1), ("after", 0)):
        k = s[:, 0].astype(int) + offset
        ok = (k >= 0) & (k < len(t_att))
        mags = {2: (b[:, 0], b[:, 1:])}
        truth = ap.Truth(t_att[k[ok]], s[ok, 1], s[ok, 2], s[ok, 3], s[ok, 3], mags)
        out.append(f"{truth.heading_rms_deg(2, dec):.2f}° (SIMSTATE {name})")
    return f"| {tlog.stem} | " + " | ".join(out) + " |"


def dataflash_floor(run: Path) -> list[str]:
    rows = []
    for log in sorted((run / "sitl" / "logs").glob("*.BIN")):
        t = ap.Truth.from_dataflash(log)
        dec = _declination_deg(log)
        rows.append(f"| {run.name}/{log.name} | " + " | ".join(
            f"compass {i}: {t.heading_rms_deg(i, dec):.3f}°" for i in sorted(t.mags)) + " |")
    return rows


def _declination_deg(log: Path) -> float:
    from pymavlink import DFReader

    f = DFReader.DFReader_binary(str(log), zero_time_base=True)
    dec = 0.0
    while (m := f.recv_match(type=["PARM"])) is not None:
        if m.Name == "COMPASS_DEC":
            dec = float(np.degrees(m.Value))
    return dec


def refits(run: Path) -> list[str]:
    """Part 2: the run's samples refitted with the attitude at three moments."""
    meta = json.loads((DATA / "circles_moderate_sea.json").read_text())
    params = {k: v for k, v in meta["params_at_start"].items() if not k.startswith("SIM_")}
    sim_params = {**{f"SIM_MAG{i}_OFS_{a}": params[f"COMPASS_OFS{'' if i == 1 else i}_{a}"]
                     for i in (1, 2, 3) for a in "XYZ"}, **ap.injected_errors()}
    log = sorted((run / "sitl" / "logs").glob("*.BIN"))[0]
    truth = ap.Truth.from_dataflash(log)
    from pymavlink import DFReader

    f = DFReader.DFReader_binary(str(log), zero_time_base=True)
    att = []
    while (m := f.recv_match(type=["ATT"])) is not None:
        att.append((m.TimeUS * 1e-6, m.Roll, m.Pitch, m.Yaw))
    a = np.array(att)
    z = np.load(run / "state" / "samples.npz")
    # the companion's stamp minus the moment the field was read (MAG.S - MAG_LAG_S)
    t1, b1 = truth.mags[1]
    stamp = {tuple(v): t for t, v in zip(t1, b1.astype(int))}
    c1 = z["c1_t_s"]
    late = float(np.median([t - stamp[tuple(v)] for t, v in
                            zip(c1, z["c1_published_mG"].astype(int)) if tuple(v) in stamp]))
    late += ap.MAG_LAG_S
    rows = [f"field read {late * 1e3:.0f} ms before the companion's stamp of it", "",
            "| attitude | compass | decision | vehicle predicted ° | vehicle after (SITL's "
            "model) ° | after / predicted |", "|---|---|---|---|---|---|"]
    ref = choose_reference("auto", params, gps_yaw=False, gyrocompass=False)
    for label, src, shift in (("EKF at the message stamp (no lag)", a, 0.0),
                              ("EKF at the field's moment", a, -late),
                              ("SIMSTATE at the field's moment", None, -late)):
        samples = []
        for c in (1, 2, 3):
            s = CompassSamples(c, str(z[f"c{c}_message"]), **{n: z[f"c{c}_{n}"] for n in _ARRAYS})
            t = s.t_s + shift
            if src is None:
                r = np.interp(t, truth.t_s, truth.roll_rad)
                p = np.interp(t, truth.t_s, truth.pitch_rad)
                y = np.interp(t, truth.t_s, np.unwrap(truth.yaw_rad))
            else:
                r, p = (np.radians(np.interp(t, src[:, 0], src[:, k])) for k in (1, 2))
                y = np.interp(t, src[:, 0], np.unwrap(np.radians(src[:, 3])))
            samples.append(replace(s, roll_rad=r, pitch_rad=p, yaw_rad=y))
        cal = calibrate_samples(samples, params, Settings(), 2026.9, ref)
        field = cal.earth_field.ned_mG
        for res in cal.compasses:
            model = sim_truth(res.index, sim_params)
            corr = ardupilot.CompassCorrection.from_params(res.index,
                                                           {**params, **res.solution.params})
            after = evaluate.rms(evaluate.heading_error_deg(
                lambda b, corr=corr, model=model: corr.apply(model.distort(b)),
                field, max_roll_deg=7.0, max_pitch_deg=7.0))
            pred = res.vehicle_error_deg
            rows.append(f"| {label} | {res.index} | {res.vehicle.decision} | {pred:.3f} | "
                        f"{after:.3f} | {after / pred:.2f} |")
    return rows


def main(argv: list[str] | None = None) -> None:
    runs = [Path(a) for a in (sys.argv[1:] if argv is None else argv)]
    out = ["| log | exact compass 2 over MAVLink | |", "|---|---|---|"]
    out += [mavlink_floor(t) for t in sorted(DATA.glob("*.tlog"))]
    for run in runs:
        out += ["", "| DataFlash log | exact compasses from SIM and MAG.S |", "|---|---|"]
        out += dataflash_floor(run)
        out += [""] + refits(run)
    print("\n".join(out))


if __name__ == "__main__":
    main()

"""Record real ArduPilot SITL telemetry logs (ArduRover motorboat) for the accuracy study.

    .venv/bin/python benchmarks/record_sitl.py [--out tests/data/sitl] [--span-s 120]
        [--speedup 10] [--case NAME ...] [--long] [--dataflash]

``--long``: the study's long cases (LONG_CASES, 8 minutes of simulated time each, about a minute
of wall time at speedup 10; benchmarks/sitl_study.py records them into .cache/sitl-logs when
absent); ``--dataflash`` keeps SITL's own DataFlash log beside the tlog. Cases with
``settle_s`` are armed and driven that long before the log starts (the EKF's yaw has converged).

Each case starts its own SITL (../shared/ardupilot-sitl), sets a sea state (SIM_WAVE_*),
injects magnetometer errors (SIM_MAG1_*), optionally a GPS heading (NMEA HDT, EK3_SRC1_YAW 3,
as ArduPilot's own Rover GPSForYaw autotest sets it), arms and drives a heading programme by
RC override, and writes ``<case>.tlog``: every message of the ground-station link (SERIAL1, only
the streams asked for: RAW_IMU, SCALED_IMU2/3, ATTITUDE, SIMSTATE — the simulator's truth —,
GPS_RAW_INT, SYSTEM_TIME, and PARAM_VALUE of the COMPASS_*, EK3_SRC1_YAW, SIM_MAG*, SIM_WAVE*
parameters read at the start), stamped on the simulator's UNIX clock (SYSTEM_TIME), so that
the log reads as if recorded at 1x. ``<case>.json`` beside it says what was injected.

Real SITL facts this relies on are in ../shared/ardupilot-sitl/README.md (waves act only armed;
all three SIM_MAG1_DIA must be set; the compass changes at 10 Hz).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from sitl.server import TLOG_STAMP  # noqa: E402
from tests.helpers import ardupilot_sitl as ap  # noqa: E402

STREAMS_HZ = {"RAW_IMU": 10.0, "SCALED_IMU2": 10.0, "SCALED_IMU3": 10.0, "ATTITUDE": 10.0,
              "SIMSTATE": 10.0, "GPS_RAW_INT": 5.0, "SYSTEM_TIME": 1.0}
LOGGED_PARAMS = ([f"COMPASS_{p}{n}_{a}" for p in ("OFS", "DIA", "ODI") for n in ("", "2", "3")
                  for a in "XYZ"]
                 + ["COMPASS_SCALE", "COMPASS_SCALE2", "COMPASS_SCALE3", "COMPASS_ORIENT",
                    "COMPASS_ORIENT2", "COMPASS_ORIENT3", "COMPASS_EXTERNAL", "COMPASS_EXTERN2",
                    "COMPASS_EXTERN3", "COMPASS_DEV_ID", "COMPASS_DEV_ID2", "COMPASS_DEV_ID3",
                    "COMPASS_USE", "COMPASS_USE2", "COMPASS_USE3", "COMPASS_DEC",
                    "COMPASS_OFFS_MAX", "COMPASS_MOTCT", "CUST_ROT_ENABLE", "AHRS_ORIENTATION",
                    "AHRS_EKF_TYPE", "EK3_SRC1_YAW", "GPS1_TYPE"]
                 + [f"SIM_MAG1_{p}_{a}" for p in ("OFS", "DIA", "ODI") for a in "XYZ"]
                 + ["SIM_WAVE_ENABLE", "SIM_WAVE_AMP", "SIM_WAVE_LENGTH", "SIM_WAVE_DIR",
                    "SIM_WAVE_SPEED"])
KEPT = ("PARAM_VALUE", "HEARTBEAT", "STATUSTEXT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN")
CALM = {"SIM_WAVE_ENABLE": 0.0}
HEAD_SEA = {**ap.WAVES, "SIM_WAVE_DIR": 0.0}  # pitching
BEAM_SEA = {**ap.WAVES, "SIM_WAVE_DIR": 90.0}  # rolling
BIG_SOFT_IRON = {"SIM_MAG1_OFS_X": -80.0, "SIM_MAG1_OFS_Y": 25.0, "SIM_MAG1_OFS_Z": -60.0,
                 "SIM_MAG1_DIA_X": 0.92, "SIM_MAG1_DIA_Y": 1.08, "SIM_MAG1_DIA_Z": 0.97,
                 "SIM_MAG1_ODI_X": -0.05, "SIM_MAG1_ODI_Y": 0.04, "SIM_MAG1_ODI_Z": 0.02}
GPS_YAW = {"GPS1_TYPE": 5.0, "SIM_GPS1_TYPE": 5.0, "SIM_GPS1_HDG": 1.0, "GPS_AUTO_CONFIG": 0.0,
           "EK3_SRC1_YAW": 3.0}  # NMEA with HDT: GPS_RAW_INT.yaw (Rover GPSForYaw autotest)


# SITL's GPS is SIM_GPS1_LAG_MS = 100 ms late; ArduPilot's EKF dates its yaw by the NMEA
# driver's assumed 200 ms (AP_GPS::gps_yaw_deg): set to 200 the two agree (the cause check).
GPS_YAW_LAG_MATCHED = {**GPS_YAW, "SIM_GPS1_LAG_MS": 200.0}
GPS_YAW_ONLY = {**GPS_YAW, "EK3_SRC1_YAW": 2.0}  # GPS yaw without the compass fallback
# SITL's gyro drifts by default (SIM_DRIFT_SPEED 0.05°/s per minute, reversing every
# SIM_DRIFT_TIME 5 min): the EKF, holding a GPS yaw as >= 5° accurate, lags that ramp by ±0.5°
# of yaw. A warmed-up real gyro's bias moves far slower: this is SITL's gyro without it.
STEADY_GYRO = {"SIM_DRIFT_SPEED": 0.0}
SETTLE_S = 30.0  # driven before the log starts: the EKF's yaw has converged (a GPS yaw is taken
# over from the compass's in the first ~15 s, 24° off at first), as a companion joining a
# running vehicle sees it


@dataclass(frozen=True)
class Case:
    name: str
    sea: dict[str, float]
    errors: dict[str, float]
    steer: tuple[int, ...]  # RC channel 1 per leg (1500 straight), legs of equal length
    extra: dict[str, float] = field(default_factory=dict)  # needing a reboot (GPS type)
    span_s: float | None = None  # simulated seconds logged (None: --span-s)
    settle_s: float = 0.0  # simulated seconds driven before the log starts
    streams: tuple[str, ...] = tuple(STREAMS_HZ)  # fewer for a small committed log


CASES = (
    Case("circles_moderate_sea", ap.WAVES, ap.injected_errors(), (1620,)),
    Case("circles_calm", CALM, ap.injected_errors(), (1620,)),
    Case("straight_head_sea", HEAD_SEA, ap.injected_errors(), (1500,)),
    Case("straight_beam_sea", BEAM_SEA, ap.injected_errors(), (1500,)),
    Case("legs_big_soft_iron", ap.WAVES, BIG_SOFT_IRON, (1500, 1700, 1500, 1300)),
    Case("circles_gps_yaw", ap.WAVES, ap.injected_errors(), (1620,), GPS_YAW),
    # committed for tests/test_sitl_study.py: a turn long enough to be accepted, fast enough
    # that the EKF yaw's lead (0.1 s) counts, a gyro without SITL's drift; no SCALED_IMU3
    # (compass 3 is exact like 2) to stay small
    Case("turn_gps_yaw", ap.WAVES, {**ap.injected_errors(), **STEADY_GYRO}, (1555,), GPS_YAW,
         200.0, SETTLE_S, ("RAW_IMU", "SCALED_IMU2", "ATTITUDE", "SIMSTATE", "GPS_RAW_INT",
                           "SYSTEM_TIME")),
)
LONG_S = 480.0
# The study's longer logs (benchmarks/sitl_study.py records them into .cache/sitl-logs when
# absent): heading programmes, sea states, injected errors, GPS yaw and yaw-free
LONG_CASES = (
    Case("long_circles_moderate_sea", ap.WAVES, ap.injected_errors(), (1620,), {}, LONG_S,
         SETTLE_S),
    Case("long_circles_calm", CALM, ap.injected_errors(), (1620,), {}, LONG_S, SETTLE_S),
    Case("long_legs_beam_sea", BEAM_SEA, ap.injected_errors(), (1500, 1620, 1500, 1380), {},
         LONG_S, SETTLE_S),
    Case("long_legs_big_soft_iron", ap.WAVES, BIG_SOFT_IRON, (1500, 1700, 1500, 1300), {},
         LONG_S, SETTLE_S),
    Case("long_circles_gps_yaw", ap.WAVES, ap.injected_errors(), (1620,), GPS_YAW, LONG_S,
         SETTLE_S),
    Case("long_circles_gps_yaw_lag_matched", ap.WAVES, ap.injected_errors(), (1620,),
         GPS_YAW_LAG_MATCHED, LONG_S, SETTLE_S),
    Case("long_slow_turn_gps_yaw", ap.WAVES, ap.injected_errors(), (1540,), GPS_YAW, LONG_S,
         SETTLE_S),
    Case("long_legs_gps_yaw_beam_sea", BEAM_SEA, BIG_SOFT_IRON, (1500, 1560, 1500, 1440),
         GPS_YAW, LONG_S, SETTLE_S),
    Case("long_slow_turn_gps_yaw_only", ap.WAVES, ap.injected_errors(), (1540,), GPS_YAW_ONLY,
         LONG_S, SETTLE_S),
    Case("slow_turn_gps_yaw_240s", ap.WAVES, ap.injected_errors(), (1540,), GPS_YAW, 240.0,
         SETTLE_S),  # shorter: the drift's wander does not average out
    Case("long_slow_turn_gps_yaw_steady_gyro", ap.WAVES,
         {**ap.injected_errors(), **STEADY_GYRO}, (1540,), GPS_YAW, LONG_S, SETTLE_S),
    Case("long_legs_gps_yaw_steady_gyro", BEAM_SEA, {**BIG_SOFT_IRON, **STEADY_GYRO},
         (1500, 1560, 1500, 1440), GPS_YAW, LONG_S, SETTLE_S),
)


class Recorder:
    """Every message of the ground station's link into a tlog, on the simulator's UNIX clock."""

    def __init__(self, path: Path, only: set[str] | None = None) -> None:
        self.fh = open(path, "wb")  # noqa: SIM115 (closed by close())
        self.only = only  # the kinds written (None: all)
        self.offset_s: float | None = None  # UNIX - boot, from SYSTEM_TIME
        self.boot_s = 0.0
        self.start_s = math.inf  # nothing but PARAM_VALUE is written before this boot time
        self.count = 0

    def add(self, msg) -> None:
        kind = msg.get_type()
        if kind == "SYSTEM_TIME" and msg.time_unix_usec:
            self.offset_s = msg.time_unix_usec * 1e-6 - msg.time_boot_ms * 1e-3
        t = getattr(msg, "time_boot_ms", None)
        if t is not None:
            self.boot_s = max(self.boot_s, t * 1e-3)
        elif kind == "RAW_IMU":
            self.boot_s = max(self.boot_s, msg.time_usec * 1e-6)
        if self.offset_s is None:
            return  # no clock yet: nothing can be placed
        if self.boot_s < self.start_s and kind != "PARAM_VALUE":
            return  # settling
        if self.only is not None and kind not in self.only:
            return
        self.fh.write(TLOG_STAMP.pack(round((self.offset_s + self.boot_s) * 1e6))
                      + bytes(msg.get_msgbuf()))
        self.count += 1

    def close(self) -> None:
        self.fh.close()


async def record_case(case: Case, out: Path, span_s: float, speedup: float,
                      dataflash: bool = False) -> dict:
    span_s = case.span_s or span_s
    with tempfile.TemporaryDirectory() as work:
        info = await _record(case, out, span_s, speedup, Path(work))
        if dataflash:  # SITL's own log (SIM: the truth, ATT, MAG), beside the tlog
            logs = sorted((Path(work) / "logs").glob("*.BIN"))
            if logs:
                shutil.copy(logs[-1], out / f"{case.name}.BIN")
    (out / f"{case.name}.json").write_text(json.dumps(info, indent=2) + "\n")
    return info


async def _record(case: Case, out: Path, span_s: float, speedup: float, work: Path) -> dict:
    with ap.ArduPilotSitl.start(work, speedup=speedup) as sitl:
        async with ap.Gcs(sitl) as gcs:
            if case.extra:
                await gcs.set_params(case.extra)
                await gcs.link.command_long(246, 1.0, timeout_s=2.0)  # PREFLIGHT_REBOOT
                await gcs.link.wait_connected(60.0)
                await gcs.link.wait_heartbeat(60.0)
                await asyncio.sleep(1.0)
                await gcs.link.wait_vehicle(60.0)
            await gcs.link.request_streams({k: STREAMS_HZ[k] for k in case.streams},
                                           timeout_s=2.0, retries=5)
            await gcs.set_params({"ARMING_CHECK": 0.0, **case.sea, **case.errors})
            await gcs.wait_gps()
            tlog = out / f"{case.name}.tlog"
            small = case.streams != tuple(STREAMS_HZ)  # a small log: what the study reads
            rec = Recorder(tlog, {*case.streams, *KEPT} if small else None)
            with gcs.link.subscribe(maxsize=200000) as box:
                async def pump() -> None:
                    while True:
                        rec.add(await box.get())
                task = asyncio.create_task(pump())
                try:
                    while rec.offset_s is None:
                        await asyncio.sleep(0.1)
                    params = await gcs.read(LOGGED_PARAMS)  # into the log as PARAM_VALUE
                    await gcs.arm()
                    gcs.drive(steer=case.steer[0])
                    rec.start_s = rec.boot_s + case.settle_s
                    while rec.boot_s < rec.start_s:
                        await asyncio.sleep(0.1)
                    leg_s = span_s / len(case.steer)
                    start = rec.boot_s
                    for k, steer in enumerate(case.steer):
                        gcs.drive(steer=steer)
                        while rec.boot_s < start + (k + 1) * leg_s:
                            await asyncio.sleep(0.1)
                    gcs.stop_driving()
                finally:
                    task.cancel()
                    rec.close()
    return {"case": case.name, "tlog": tlog.name, "span_s": span_s, "speedup": speedup,
            "settle_s": case.settle_s, "streams": list(case.streams),
            "sea": case.sea, "injected": case.errors, "extra": case.extra,
            "steer_legs": list(case.steer), "params_at_start": params,
            "declination_deg": math.degrees(params.get("COMPASS_DEC", math.nan)),
            "messages": rec.count, "bytes": tlog.stat().st_size,
            "note": "truth: SIMSTATE in the log; the exact correction is COMPASS_* = SIM_MAG1_*"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "tests" / "data" / "sitl")
    p.add_argument("--span-s", type=float, default=120.0, help="simulated seconds per case")
    p.add_argument("--speedup", type=float, default=10.0)
    p.add_argument("--case", action="append", help="only these (default: the committed ones)")
    p.add_argument("--long", action="store_true",
                   help="the study's long cases (LONG_CASES) instead of the committed ones")
    p.add_argument("--dataflash", action="store_true", help="keep SITL's DataFlash log too")
    args = p.parse_args(argv)
    why = ap.unavailable()
    if why:
        print(f"record_sitl: {why}", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    for case in LONG_CASES if args.long else CASES:
        if args.case and case.name not in args.case:
            continue
        t0 = time.monotonic()
        info = asyncio.run(record_case(case, args.out, args.span_s, args.speedup,
                                       args.dataflash))
        print(f"{case.name}: {info['messages']} messages, {info['bytes'] / 1e6:.2f} MB, "
              f"{time.monotonic() - t0:.0f} s wall")
    return 0


if __name__ == "__main__":
    sys.exit(main())

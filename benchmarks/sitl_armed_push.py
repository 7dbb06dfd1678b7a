"""What real ArduPilot's EKF does when the compass correction changes while it runs (armed).

    .venv/bin/python benchmarks/sitl_armed_push.py [--speedup 10] [--after-s 90]

Real SITL (../shared/ardupilot-sitl) at sea — waves, circles, compass 1 disturbed (SIM_MAG1_*),
EK3_SRC1_YAW = 1 (the EKF fuses compass 1) — armed in MANUAL. Then the exact correction
(COMPASS_* = SIM_MAG1_*) is written while it runs, two ways, each on a fresh simulator:

- ``plain``: the parameters one by one (PARAM_SET, echo checked), as a ground station would;
- ``armed-mode``: ``companion.push`` with ``armed_modes = {MANUAL}``: compass by compass, each
  out of use while written, then the EKF's yaw reset (EK3_SRC1_YAW 1 -> 0 -> 1).

Printed: the EKF yaw error (ATTITUDE.yaw − SIMSTATE.yaw, degrees) before, in the first 10 s and
from 10 s on after the write, as mean and standard deviation, and its largest excursion; and the
roll error. Times are of the simulator's clock.
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from companion import frames  # noqa: E402
from companion.link.mavlink import MavlinkLink  # noqa: E402
from companion.link.params import ParamClient  # noqa: E402
from companion.push import ROVER_MODES, push  # noqa: E402
from tests.helpers import ardupilot_sitl as ap  # noqa: E402


def exact_correction() -> dict[str, float]:
    """COMPASS_* equal to SIM_MAG1_*: the exact correction (README of the SITL)."""
    out = {}
    for name, value in ap.injected_errors().items():
        kind, axis = name.split("_")[2], name.split("_")[3]
        out[f"COMPASS_{kind}_{axis}"] = value
    return out


def stats(truth: ap.Truth, t0: float, t1: float) -> str:
    ok = (truth.t_s >= t0) & (truth.t_s < t1)
    e = truth.ekf_yaw_error_deg()[ok]
    roll = frames.wrap_180(np.degrees(truth.roll_rad[ok]))  # SIMSTATE roll, for scale only
    if not len(e):
        return "no samples"
    return (f"yaw error mean {e.mean():+.2f} std {e.std():.2f} max |{np.abs(e).max():.1f}| deg "
            f"(n={len(e)}, roll range {roll.min():+.0f}..{roll.max():+.0f})")


async def run_case(way: str, speedup: float, after_s: float) -> None:
    with tempfile.TemporaryDirectory() as work, \
            ap.ArduPilotSitl.start(Path(work), speedup=speedup) as sitl:
        async with ap.Gcs(sitl) as gcs, MavlinkLink(sitl.url) as link:
            await link.wait_vehicle(60.0)
            await gcs.set_params({"ARMING_CHECK": 0.0, **ap.WAVES, **ap.injected_errors()})
            await gcs.wait_gps()
            await gcs.arm()
            gcs.drive()
            before = await gcs.record(60.0)
            recording = asyncio.create_task(gcs.record(after_s + 5.0))
            with link.subscribe("ATTITUDE") as attitudes:
                t_write = (await attitudes.get()).time_boot_ms * 1e-3  # the vehicle's clock
            if way == "plain":
                client = ParamClient(link)
                for name, value in exact_correction().items():
                    result = await client.set(name, value)
                    assert result.ok, result
                status = "written"
            else:
                report = await push(link, exact_correction(), backup_dir=Path(work) / "b",
                                    armed_modes=frozenset({ROVER_MODES["MANUAL"]}))
                status = f"{report.status}, yaw reset {report.yaw_reset}"
            after = await recording
    print(f"{way}: {status}")
    print(f"  before (60 s):      {stats(before, before.t_s[0], before.t_s[-1] + 1)}")
    print(f"  first 10 s after:   {stats(after, t_write, t_write + 10.0)}")
    print(f"  10 s on after:      {stats(after, t_write + 10.0, after.t_s[-1] + 1)}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--speedup", type=float, default=10.0)
    p.add_argument("--after-s", type=float, default=90.0)
    p.add_argument("--way", choices=("plain", "armed-mode"), action="append")
    args = p.parse_args(argv)
    if (why := ap.unavailable()) is not None:
        print(f"sitl_armed_push: {why}", file=sys.stderr)
        return 2
    for way in args.way or ("plain", "armed-mode"):
        asyncio.run(run_case(way, args.speedup, args.after_s))
    return 0


if __name__ == "__main__":
    sys.exit(main())

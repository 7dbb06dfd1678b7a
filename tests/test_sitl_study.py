"""The calibration study on a committed real ArduPilot SITL log with a GPS heading (issue 14).

tests/data/sitl/turn_gps_yaw.tlog: ArduRover motorboat SITL (benchmarks/record_sitl.py),
a moderate sea, 200 s of turning at 6°/s, a dual-antenna GPS heading fused by the EKF
(EK3_SRC1_YAW 3), SITL's gyro without its default drift, compass 1 with injected offsets and
soft iron, compass 2 exact. The truth is SITL's own magnetometer model (SIM_MAG1_*) and
attitude (SIMSTATE): what the companion delivers is scored against it, not against itself.
The EKF's yaw leads the truth by 0.1 s here (0.55° at 6°/s: SITL's GPS is 0.1 s late, the EKF
dates it 0.2 s back), which the fit takes for soft iron: without the reference's timing error
in the prediction (uncertainty.HEADING_LAG_SIGMA_S) it over-claims 2.7×.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))

LOG = ROOT / "tests" / "data" / "sitl" / "turn_gps_yaw.tlog"
# SITL's magnetometer is int16 mG and changes at 10 Hz; an exact compass scored this way
# measures 0.000°, but the companion's own model of it carries the fit's error: a floor far
# below any prediction here (0.6°) keeps a tiny prediction from failing on rounding alone.
FLOOR_DEG = 0.05


@pytest.fixture(scope="module")
def rows() -> list[dict]:
    if not LOG.exists():
        pytest.skip(f"{LOG} absent (benchmarks/record_sitl.py --case turn_gps_yaw)")
    from sitl_study import study

    return study(LOG)


def test_accepted_compass_within_twice_its_prediction(rows):
    one = next(r for r in rows if r["compass"] == 1)
    assert one["reference"] == "attitude"  # the EKF's yaw from the GPS heading
    assert one["status"] == "ok" and one["decision"] == "change", one
    assert one["before"] > 10.0  # the injected error: the study has something to correct
    assert one["companion"] <= 2.0 * one["predicted"] + FLOOR_DEG, one
    assert one["after"] <= 2.0 * one["vpred"] + FLOOR_DEG, one
    assert one["after"] < one["before"] / 10.0


def test_exact_compass_left_unchanged(rows):
    two = next(r for r in rows if r["compass"] == 2)
    assert two["exact"] and two["before"] == pytest.approx(0.0, abs=1e-6)
    assert two["decision"] == "keep", two
    assert two["after"] == pytest.approx(two["before"], abs=1e-9)

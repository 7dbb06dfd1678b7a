"""`companion replay` over the shared corpus of real logs (../shared/real-logs, read in place):
no traceback, no exit other than 0/2/3, exit 2 only where the log has no magnetometer or no
attitude data, and no replay stopped by the time limit. Two worker processes
(benchmarks/real_logs.py); the accuracy of each calibration is not judged here (no truth)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CORPUS = ROOT.parent / "shared" / "real-logs"
sys.path.insert(0, str(ROOT / "benchmarks"))

pytestmark = pytest.mark.skipif(not CORPUS.is_dir(),
                                reason=f"{CORPUS} is not here (the shared corpus of real logs)")
TIMEOUT_S = 60.0  # generous on a loaded 2-core machine; a replay's own CPU is a few seconds


@pytest.fixture(scope="module")
def results():
    import real_logs

    return real_logs.run(CORPUS, workers=2, timeout_s=TIMEOUT_S)


def test_every_log_is_replayed(results):
    import real_logs

    assert len(results) == len(real_logs.logs_in(CORPUS)) >= 70


def test_no_traceback_and_only_exits_0_2_3(results):
    bad = [(r.path, r.exit_code, r.why) for r in results
           if r.traceback or r.exit_code not in (0, 2, 3)]
    assert not bad


def test_exit_2_only_without_magnetometer_or_attitude(results):
    wrong = [(r.path, r.why) for r in results if r.exit_code == 2 and r.usable]
    assert not wrong


def test_every_refusal_is_one_line_with_a_reason(results):
    silent = [r.path for r in results if r.exit_code in (2, 3) and not r.why.strip()]
    assert not silent


def test_exit_3_names_what_is_missing(results):
    vague = [(r.path, r.why) for r in results if r.exit_code == 3
             and not (r.motion_named or "--position" in r.why or "--date" in r.why
                      or "cannot be written" in r.why or "check the compass" in r.why)]
    assert not vague


def test_a_fit_failed_on_enough_motion_sends_the_user_to_the_compass(results):
    """A copter's 20 minutes with 359° of headings and ±10° of roll and pitch, whose compass's
    field strength wanders 140-580 mG: its yaw-free solve fails, and more motion would not
    help (it once said "not enough motion ... collect for longer or in livelier sea")."""
    r = next((r for r in results if r.path.endswith("pxf-copter-PXFv2.0b+Rpi.BIN")), None)
    if r is None:
        pytest.skip("erlerobot+logs/pxf-copter-PXFv2.0b+Rpi.BIN is not in the corpus")
    assert r.exit_code == 3, r.why
    assert "check the compass" in r.why and "not enough motion" not in r.why, r.why
    assert "headings span 359°" in r.why, r.why


def test_most_usable_logs_calibrate_or_name_the_motion(results):
    """Issue 13's bar: of the logs with magnetometer and attitude data, at least 90 % end in
    exit 0 or in exit 3 naming the motion missing (no position is no longer a reason: the
    field-free solve; 23/23 in benchmarks/real_logs_results.md)."""
    usable = [r for r in results if r.usable]
    good = [r for r in usable if r.good]
    assert usable and len(good) >= 0.9 * len(usable), [
        (r.path, r.exit_code, r.why) for r in usable if not r.good]

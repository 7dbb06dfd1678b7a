"""The field-free solve (issue 13): a log with no position (no GPS fix, home or EKF origin) and
none given is calibrated against the field the samples themselves show — magnetic heading
only, the inclination an unknown the prediction counts, the declination unknown and said so —
and scored against the simulator's truth on independent headings and tilts.

The voyages carry the reference errors of a real EKF in waves (the scenarios' defaults), and
the EKF's yaw comes from the compass (EK3_SRC1_YAW = 1), as on a boat without GPS.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from test_log_eras import GLOBAL_POSITION_INT_ID, GPS_RAW_INT_ID, thin_tlog
from test_replay import after_rms

import sitl
from companion import cli, frames
from companion.ardupilot import read_param_file
from companion.estimation.fieldfree import sample_field
from companion.estimation.fit import Prior
from companion.model import PoissonModel
from companion.sources.read import read_log

FIELD_FREE = "estimated from the samples, no position"


def replay(path: Path, out: Path, *extra: str) -> int:
    return cli.main(["replay", str(path), "--out", str(out), "-q", *extra])


@pytest.fixture(scope="module")
def voyage(tmp_path_factory):
    """moderate_compass_yaw (seed 7) with its GPS packets taken out, replayed without a
    position and, for comparison, with the scenario's position given."""
    d = tmp_path_factory.mktemp("fieldfree")
    sc = sitl.load_scenario("moderate_compass_yaw")
    tlog = d / "ship.tlog"
    truth = sitl.generate_tlog(sc, tlog, sc.duration_s, seed=7)
    blind = d / "no-gps.tlog"
    thin_tlog(tlog, blind, drop={GPS_RAW_INT_ID, GLOBAL_POSITION_INT_ID})
    assert read_log(blind).position is None
    codes = {"free": replay(blind, d / "free"),
             "position": replay(blind, d / "position", "--position",
                                f"{sc.ship.lat_deg},{sc.ship.lon_deg}")}
    return truth, d, codes


def calibration(out: Path) -> dict:
    return json.loads((out / "calibration.json").read_text())


def test_field_free_heading_error_is_as_predicted_and_as_with_the_position(voyage):
    """Delivered within 2× the prediction (+0.03°), and within 0.1° of the yaw-free solve that
    was given the true position (0.315° and 0.684° against 0.324° and 0.679° seen)."""
    truth, d, codes = voyage
    assert codes["free"] in (0, 3) and codes["free"] == codes["position"]
    cal = calibration(d / "free")
    assert cal["earth_field"]["estimated"] is True
    assert cal["earth_field"]["model"] == FIELD_FREE
    assert cal["reference"]["yaw_source"] == "none" and "no position" in cal["reference"]["reason"]
    predicted = {c["index"]: c["fit"]["predicted_heading_error_deg"] for c in cal["compasses"]}
    free, given = after_rms(truth, d / "free"), after_rms(truth, d / "position")
    for index, value in free.items():
        assert value <= 2.0 * predicted[index] + 0.03, (index, value, predicted)
        assert abs(value - given[index]) <= 0.1, (index, value, given)
    ok = [c for c in cal["compasses"] if c["status"] == "ok"]
    assert ok, "no compass calibrated"  # compass 1: 0.36° predicted


def test_field_free_inclination_is_the_truths_and_counted(voyage):
    """The inclination is estimated (free, with its σ) near the truth's; the intensity is
    only a scale at the current gain, within 10 % of the truth's."""
    truth, d, _ = voyage
    cal = calibration(d / "free")
    ef = truth["earth_field"]
    true_incl = float(np.degrees(np.arctan2(ef["down_nT"], np.hypot(ef["north_nT"],
                                                                     ef["east_nT"]))))
    field = cal["local_field"]
    assert {"inclination", "intensity"} <= set(field["estimated"])
    assert field["inclination_deg"] == pytest.approx(true_incl, abs=0.5)
    assert 0.0 < field["inclination_sigma_deg"] < 1.0
    total = float(np.linalg.norm([ef["north_nT"], ef["east_nT"], ef["down_nT"]]))
    assert field["intensity_nT"] == pytest.approx(total, rel=0.1)


def test_field_free_says_what_it_cannot_know(voyage, capsys):
    """No declination: no true heading, no COMPASS_DEC; said in the summary and the JSON."""
    truth, d, _ = voyage
    cal = calibration(d / "free")
    assert cal["local_field"]["declination_deg"] is None
    assert cal["earth_field"]["declination_deg"] is None
    assert any(w.startswith(f"field: {FIELD_FREE}") and "no true heading" in w
               for w in cal["warnings"])
    for c in cal["compasses"]:
        assert c["true_heading_error_deg"] is None
    params = read_param_file(d / "free" / "calibration.param")
    assert not any(k.startswith("COMPASS_DEC") or k == "COMPASS_AUTODEC" for k in params)
    blind = d / "no-gps.tlog"
    cli.main(["replay", str(blind), "--out", str(d / "again")])
    out = capsys.readouterr().out
    assert f"field: {FIELD_FREE}" in out and "declination unknown" in out
    assert "nan" not in out.lower()


def test_a_named_heading_reference_without_a_position_is_refused(voyage, capsys):
    """A true-heading reference needs the chart's declination: asked for by name without a
    position, it is exit 3 asking for the position, as before."""
    truth, d, _ = voyage
    assert replay(d / "no-gps.tlog", d / "att", "--reference", "attitude") == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no position" in err and "--position LAT,LON" in err


def test_roll_at_one_heading_without_gps_is_exit_3_naming_the_turn(tmp_path, capsys):
    """Rolling at one heading, no GPS: not calibrated (exit 3), with the turn missing named,
    on one line (the field-free yaw-free solve does not converge on it)."""
    sc = sitl.load_scenario("roll_only_fixed_heading")
    tlog = tmp_path / "roll.tlog"
    sitl.generate_tlog(sc, tlog, sc.duration_s, seed=7)
    blind = tmp_path / "roll-no-gps.tlog"
    thin_tlog(tlog, blind, drop={GPS_RAW_INT_ID, GLOBAL_POSITION_INT_ID})
    assert read_log(blind).position is None
    assert replay(blind, tmp_path / "o") == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("companion: not calibrated: compass 1")
    assert "turn through at least 90°" in err
    if (tmp_path / "o" / "calibration.json").exists():  # a fit that was made is refused too
        cal = calibration(tmp_path / "o")
        assert cal["earth_field"]["model"] == FIELD_FREE and cal["status"] == "insufficient"


def test_sample_field_against_synthetic_truth():
    """The samples' own field (estimation/fieldfree.py) on a synthetic full turn with rolling
    and an uncalibrated compass (hard iron 165 mG down): the inclination within 0.3° of the
    truth's, the intensity within 6 % at the current (identity) gain (the truth's is 3 % up)."""
    rng = np.random.default_rng(3)
    n = 6000
    t = np.arange(n) * 0.1
    yaw = np.radians(360.0 * t / t[-1])
    roll = np.radians(8.0 * np.sin(2 * np.pi * t / 8.0))
    pitch = np.radians(3.0 * np.sin(2 * np.pi * t / 5.5 + 1.0))
    incl, total = np.radians(70.4), 505.0
    ned = total * np.array([np.cos(incl), 0.0, np.sin(incl)])
    truth = PoissonModel(np.array([[0.06, -0.03, 0.04], [0.03, -0.05, -0.02],
                                   [-0.04, 0.02, 0.08]]), np.array([48.0, -35.0, 165.0]))
    body = frames.earth_to_body(np.tile(ned, (n, 1)), roll, pitch, yaw)
    raw = truth.distort(body) + rng.normal(0.0, 1.5, (n, 3))
    prior = Prior.loose(PoissonModel(np.zeros((3, 3)), np.zeros(3)))
    f = sample_field(raw, raw, roll, pitch, yaw, prior)
    assert f.inclination_deg == pytest.approx(70.4, abs=0.3)
    assert f.total_mG == pytest.approx(total, rel=0.06)

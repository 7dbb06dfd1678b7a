"""`companion replay` on simulator logs, scored against the simulator's truth.

Every scenario in configs/ is simulated once (module cache), replayed through the CLI as a user
would run it, and the parameters it writes are scored on independent headings and tilts.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import sitl
from companion import cli, frames
from companion.ardupilot import read_param_file
from sitl import evaluate
from sitl.scenario import AttitudeErrorConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
# what a user with a perfect reference says of it (the prediction follows what is stated)
PERFECT_REFERENCE = ("--vertical-error-deg", "0.001", "--reference-correlation-s", "0",
                     "--vertical-drift-deg", "0", "--vertical-bias-deg", "0",
                     "--reference-error-deg", "0.001", "--reference-lag-s", "0")


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    cache: dict[str, tuple[dict, Path, int]] = {}

    def run(scenario: str, *extra: str, perfect: bool = False):
        """Replay a scenario: with its reference errors (as an EKF errs), or with ``perfect``
        a reference without error, for tests of mechanics rather than of accuracy."""
        key = scenario + " ".join(extra) + (" perfect" if perfect else "")
        if key not in cache:
            d = tmp_path_factory.mktemp(scenario)
            tlog = d / f"{scenario}.tlog"
            sc = sitl.load_scenario(scenario)
            if perfect:
                sc = dataclasses.replace(sc, attitude_error=AttitudeErrorConfig.perfect())
            truth = sitl.generate_tlog(sc, tlog, sc.duration_s, seed=7)  # each scenario's own
            code = cli.main(["replay", str(tlog), "--out", str(d / "out"), "-q", *extra,
                             *(PERFECT_REFERENCE if perfect else ())])
            cache[key] = (truth, d / "out", code)
        return cache[key]

    return run


def tilt_limits(truth_out: Path) -> tuple[float, float]:
    cal = json.loads((truth_out / "calibration.json").read_text())
    obs = cal["compasses"][0]["observability"]
    return (max(abs(v) for v in obs["roll_range_deg"]), max(abs(v) for v in obs["pitch_range_deg"]))


def after_rms(truth: dict, out: Path) -> dict[int, float]:
    """Heading RMS on independent headings/tilts with the written .param loaded (after reboot)."""
    params = {**truth["params"], **read_param_file(out / "calibration.param")}
    roll, pitch = tilt_limits(out)
    field = evaluate.local_field_ned_mG(truth)
    return {c["index"]: evaluate.rms(evaluate.heading_error_deg(
        evaluate.vehicle_reader(truth, c["index"], params), field, max_roll_deg=roll,
        max_pitch_deg=pitch, attitude_bias_deg=evaluate.attitude_bias_deg(truth)))
        for c in truth["compasses"]}


# With the reference's errors as a real EKF has them (bias, an 8.5 s wander, wave coupling),
# what these voyages deliver (seed 7): 0.19, 0.29, 0.27, 0.20, 0.16, 0.22°; the bars leave
# about 1.5× for another realisation.
@pytest.mark.parametrize("scenario,bar_deg,extra", [
    ("moderate_turn", 0.3, ()), ("calm_turn", 0.45, ()), ("two_axis_fixed_heading", 0.4, ()),
    ("spikes", 0.3, ()), ("existing_calibration", 0.3, ("--force-external",)),
    ("white_sea", 0.35, ()),
])
def test_heading_error_after_calibration(runs, scenario, bar_deg, extra):
    # existing_calibration's internal compass 3 needs COMPASS_EXTERN3 = 2 for its rotation:
    # without it the vehicle stays 1.8° off, and the replay says so (tests/test_vehicle.py)
    truth, out, code = runs(scenario, *extra)
    assert code == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["status"] == "ok" and not cal["reference"]["circular"]
    rms = after_rms(truth, out)
    assert set(rms) == {c["index"] for c in cal["compasses"]}
    split = {c["index"]: c["ardupilot_split"] for c in cal["compasses"]}
    vehicle = {c["index"]: c["vehicle_predicted_heading_error_deg"] for c in cal["compasses"]}
    for index, value in rms.items():
        if split[index]["rotation_kept"]:
            assert value <= bar_deg, f"compass {index}: {value:.3f}° > {bar_deg}°"
        else:  # ArduPilot does not get this compass's rotation: its own figure must be honest
            assert value <= vehicle[index] + bar_deg, (index, value, vehicle[index])
        before = evaluate.rms(evaluate.heading_error_deg(
            evaluate.vehicle_reader(truth, index, truth["params"]),
            evaluate.local_field_ned_mG(truth)))
        assert before > 5 * bar_deg  # the scenario's compass really was off


def test_spikes_are_rejected_and_counted(runs):
    truth, out, _ = runs("spikes")
    cal = json.loads((out / "calibration.json").read_text())
    fit = cal["compasses"][0]["fit"]
    n = fit["samples_used"] + fit["samples_rejected"]["outliers"]
    assert 0.005 * n <= fit["samples_rejected"]["outliers"] <= 0.02 * n


def test_roll_only_at_fixed_heading_is_refused(runs, capsys):
    truth, out, code = runs("roll_only_fixed_heading")
    assert code == 3
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["status"] == "insufficient"
    words = " ".join(cal["compasses"][0]["observability"]["missing_motion"])
    assert "turn through at least 90°" in words and "pitch as well as roll" in words
    assert cal["compasses"][0]["fit"]["predicted_heading_error_deg"] > 1.0


def test_compass_yaw_forced_as_reference_is_flagged_circular(runs):
    _, out, _ = runs("compass_yaw", "--reference", "attitude")
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["reference"]["circular"] is True and cal["reference"]["yaw_source"] == "attitude"
    assert cal["reference"]["ek3_src1_yaw"] == 1
    assert any("CIRCULAR" in w for w in cal["warnings"])


def test_compass_yaw_picks_the_yaw_free_solve_by_itself(runs):
    """Without a heading reference the circular deviation (the rotation of soft iron about the
    vertical) shows only through the tilt, and an EKF's tilt errors blur it to about the
    current calibration's own spread: refused (exit 3), the prediction at least what it
    delivers; with a reference stated good (and made so), accepted and within the old bar."""
    truth, out, code = runs("compass_yaw")
    assert code == 3
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["reference"]["yaw_source"] == "none" and not cal["reference"]["circular"]
    assert "EK3_SRC1_YAW=1" in cal["reference"]["reason"]
    for c in cal["compasses"]:  # nothing to compare with sample by sample: said so, not faked
        assert c["fit"]["heading_rms_after_deg"] is None
    predicted = {c["index"]: c["fit"]["predicted_heading_error_deg"] for c in cal["compasses"]}
    for index, value in after_rms(truth, out).items():  # 1.67° (held terms), refused at 2.6°
        assert value <= 2.0 * predicted[index], (index, value, predicted)
    truth, out, code = runs("compass_yaw", perfect=True)
    assert code == 0
    for index, value in after_rms(truth, out).items():
        assert value <= 0.1, (index, value)


def test_gps_yaw_reference(runs):
    truth, out, code = runs("moderate_turn", "--reference", "gps-yaw")
    assert code == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["reference"]["yaw_source"] == "gps-yaw"
    for index, value in after_rms(truth, out).items():  # 0.17° with an EKF's tilt errors
        assert value <= 0.3, (index, value)


def test_reference_not_in_the_log_is_one_line_exit_2(runs, capsys):
    truth, _, _ = runs("compass_yaw")
    code = cli.main(["replay", truth["tlog"], "--reference", "gps-yaw", "-q"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "GPS yaw" in err and len(err.splitlines()) == 1


def test_params_applied_as_ardupilot_does_match_the_model(runs):
    # the custom orientation is kept when it costs heading; with it the parameters are exact
    truth, out, _ = runs("moderate_turn", "--max-dropped-rotation-deg", "0.001", perfect=True)
    cal = json.loads((out / "calibration.json").read_text())
    field = evaluate.local_field_ned_mG(truth)
    params = {**truth["params"], **read_param_file(out / "calibration.param")}
    from companion.model import PoissonModel

    for c in cal["compasses"]:
        fitted = PoissonModel(np.array(c["soft_iron_F"]), np.array(c["hard_iron_mG"]))
        model, mount = evaluate.truth_model(truth, c["index"])
        via_params = evaluate.heading_error_deg(
            evaluate.vehicle_reader(truth, c["index"], params), field)
        via_model = evaluate.heading_error_deg(lambda b: fitted.correct(model.distort(b)), field)
        assert np.max(np.abs(frames.wrap_180(via_params - via_model))) <= 0.01


def test_outputs_shape(runs):
    truth, out, _ = runs("moderate_turn")
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["schema"] == "companion.calibration/1"
    for key in ("model", "north_nT", "east_nT", "down_nT", "declination_deg", "inclination_deg",
                "lat_deg", "lon_deg", "decimal_year"):
        assert key in cal["earth_field"]
    ef = truth["earth_field"]
    assert cal["earth_field"]["declination_deg"] == pytest.approx(ef["declination_deg"], abs=0.05)
    c = cal["compasses"][0]
    assert np.array(c["soft_iron_F"]).shape == (3, 3) and len(c["hard_iron_mG"]) == 3
    assert set(c["deviation_coefficients_deg"]) == set("ABCDE")
    assert "COMPASS_OFS_X" in c["ardupilot_params"]
    assert not any("DEV_ID" in k for k in c["ardupilot_params"])
    card = (out / "deviation.txt").read_text()
    assert card.count("\n   ") >= 24 * len(cal["compasses"])
    header = (out / "heading.csv").read_text().splitlines()[0].split(",")
    assert header[:4] == ["time_s", "roll_deg", "pitch_deg", "reference_heading_deg"]
    assert (out / "deviation.png").stat().st_size > 10_000


@pytest.mark.parametrize("content,words", [
    (None, "not found"), (b"", "empty"), (b"hello, this is text\n" * 20, "not a"),
])
def test_unusable_input_exits_2_with_one_line(tmp_path, capsys, content, words):
    path = tmp_path / "bad.tlog"
    if content is not None:
        path.write_bytes(content)
    code = cli.main(["replay", str(path), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and words in err.lower(), err
    assert "Traceback" not in err


def test_existing_calibration_is_undone(runs):
    # every compass, including the one whose rotation ArduPilot cannot hold: the fitted model
    # itself (in the raw frame recovered by undoing the log's parameters) matches the truth
    truth, out, _ = runs("existing_calibration", perfect=True)
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["params_source"] == "log"
    from companion.model import PoissonModel

    field = evaluate.local_field_ned_mG(truth)
    for c in cal["compasses"]:
        fitted = PoissonModel(np.array(c["soft_iron_F"]), np.array(c["hard_iron_mG"]))
        model, _ = evaluate.truth_model(truth, c["index"])
        err = evaluate.heading_error_deg(lambda b: fitted.correct(model.distort(b)), field,
                                         max_roll_deg=7.0, max_pitch_deg=3.0)
        assert evaluate.rms(err) <= 0.05, c["index"]


def test_round_trip_through_the_simulator(runs, tmp_path):
    # the written parameters, loaded into the simulator, remove the deviation there
    import dataclasses

    truth, out, _ = runs("moderate_turn", perfect=True)
    sc = dataclasses.replace(sitl.load_scenario("moderate_turn"),
                             attitude_error=AttitudeErrorConfig.perfect())
    sc = dataclasses.replace(sc, params={**sc.params, **read_param_file(out / "calibration.param")})
    tlog = tmp_path / "again.tlog"
    sitl.generate_tlog(sc, tlog, sc.duration_s, seed=8)
    assert cli.main(["replay", str(tlog), "--out", str(tmp_path / "o"), "-q",
                     *PERFECT_REFERENCE]) == 0
    again = json.loads((tmp_path / "o" / "calibration.json").read_text())
    first = {c["index"]: c for c in json.loads((out / "calibration.json").read_text())["compasses"]}
    for c in again["compasses"]:
        # the vehicle, now corrected, shows no deviation: by the model and in its own samples
        card = c["deviation_card"]
        assert max(abs(row["before_deg"]) for row in card) < 0.1
        measured = [abs(row["measured_before_deg"]) for row in card
                    if row["measured_before_deg"] is not None]
        assert len(measured) >= 20 and max(measured) < 0.25
        was = [abs(row["before_deg"]) for row in first[c["index"]]["deviation_card"]]
        assert max(was) > 3.0  # and it was off before the round trip


def write_bin_like(log, path):
    """The same session as a DataFlash .bin (MAG, ATT, GPS, PARM as AP_Logger writes them)."""
    from helpers.dataflash import write_like

    write_like(log, path)


def test_dataflash_log_calibrates_like_the_tlog(runs, tmp_path):
    from companion.sources.read import read_log

    truth, out, _ = runs("moderate_turn", perfect=True)
    log = read_log(Path(truth["tlog"]))
    bin_path = tmp_path / "00000001.BIN"
    write_bin_like(log, bin_path)
    assert cli.main(["replay", str(bin_path), "--out", str(tmp_path / "o"), "-q",
                     *PERFECT_REFERENCE]) == 0
    cal = json.loads((tmp_path / "o" / "calibration.json").read_text())
    assert [c["index"] for c in cal["compasses"]] == [1, 2]
    for index, value in after_rms(truth, tmp_path / "o").items():
        assert value <= 0.05, (index, value)  # ATT in centidegrees costs next to nothing


def test_an_80_ms_lag_is_estimated_and_costs_nothing(tmp_path):
    import dataclasses

    sc = dataclasses.replace(sitl.load_scenario("moderate_turn"), lag_s=0.08,
                             attitude_error=AttitudeErrorConfig.perfect())
    tlog = tmp_path / "lagged.tlog"
    truth = sitl.generate_tlog(sc, tlog, sc.duration_s, seed=5)
    results = {}
    for name, extra in (("estimated", []), ("ignored", ["--lag-s", "0"]),
                        ("known", ["--lag-s", "0.08"])):
        out = tmp_path / name
        assert cli.main(["replay", str(tlog), "--out", str(out), "-q", *extra,
                         *PERFECT_REFERENCE]) == 0
        results[name] = (json.loads((out / "calibration.json").read_text()), after_rms(truth, out))
    for c in results["estimated"][0]["compasses"]:
        assert c["fit"]["lag_s"] == pytest.approx(0.08, abs=0.003)
    for index in results["known"][1]:
        cost = results["estimated"][1][index] - results["known"][1][index]
        assert cost <= 0.03, (index, cost)
        # and it mattered: ignoring it is measurably worse
        assert results["ignored"][1][index] > results["estimated"][1][index] + 0.01


def test_a_lag_under_a_compass_derived_yaw_is_estimated_by_the_vertical(tmp_path):
    """EK3_SRC1_YAW = 1: the EKF's pull on the yaw moves with the rolling, and a lag fitted
    against it came out 0.1 s where there was none; by the vertical alone it is right."""
    import dataclasses

    base = dataclasses.replace(sitl.load_scenario("moderate_compass_yaw"),
                               attitude_error=AttitudeErrorConfig.perfect())
    for lag_s, seed in ((0.0, 3), (0.08, 4)):
        tlog = tmp_path / f"lag{lag_s}.tlog"
        truth = sitl.generate_tlog(dataclasses.replace(base, lag_s=lag_s), tlog, base.duration_s,
                                   seed=seed)
        out = tmp_path / f"out{lag_s}"
        assert cli.main(["replay", str(tlog), "--out", str(out), "-q", *PERFECT_REFERENCE]) == 0
        cal = json.loads((out / "calibration.json").read_text())
        assert cal["reference"]["yaw_source"] == "none"
        for c in cal["compasses"]:
            assert c["fit"]["lag_s"] == pytest.approx(lag_s, abs=0.005), (lag_s, c["fit"])
        for index, rms in after_rms(truth, out).items():
            assert rms <= 0.05, (lag_s, index, rms)


def test_gyrocompass_file_beside_the_log(runs, tmp_path):
    """A compass-derived EKF yaw, and a gyrocompass recorded beside the log (HDT lines with
    UNIX times, as the bridge's logger writes them): the reference is the gyrocompass."""
    from companion.sources.gyrocompass import write_nmea_file
    from companion.sources.read import read_log

    truth, _, _ = runs("compass_yaw")
    sim_log = read_log(truth["tlog"])
    sim = sitl.Simulator(sitl.load_scenario("compass_yaw"), seed=7)
    t_boot = np.arange(1.0, truth["duration_s"] - 1.0, 0.5)  # a 2 Hz gyrocompass
    yaw = np.array([np.degrees(sim.truth_at(sim.boot_to_unix_us(int(t * 1e6))).yaw_rad)
                    for t in t_boot]) % 360.0
    nmea = tmp_path / "gyro.nmea"
    write_nmea_file(nmea, t_boot + sim_log.unix_offset_s, yaw)
    out = tmp_path / "o"
    assert cli.main(["replay", truth["tlog"], "--gyrocompass", str(nmea), "--out", str(out),
                     "-q"]) == 0
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["reference"]["yaw_source"] == "gyrocompass"
    for index, value in after_rms(truth, out).items():  # 0.24° with an EKF's tilt errors
        assert value <= 0.35, (index, value)


def test_flat_water_circling_recovers_the_hard_iron_and_keeps_the_rest(runs):
    """Real SITL's motorboat: circling on flat water, ±2° of roll, compass-derived EKF yaw,
    hard iron only (SIM_MAG1_OFS_X/Y): P and Q within 3 mG; what flat water cannot show (the
    terms multiplying the vertical field) stays at the current calibration and is said so."""
    truth, out, code = runs("flat_water_circling")
    cal = json.loads((out / "calibration.json").read_text())
    c = cal["compasses"][0]
    want = truth["compasses"][0]["hard_iron_mG"]
    assert c["hard_iron_mG"][0] == pytest.approx(want[0], abs=3.0)
    assert c["hard_iron_mG"][1] == pytest.approx(want[1], abs=3.0)
    assert {"c", "f"} <= set(c["observability"]["kept_terms"])
    # b and d (with a and e the horizontal soft iron) were said estimated under a white-noise
    # covariance; without a heading their antisymmetric part shows only through ±2° of tilt,
    # which the EKF's own tilt errors blur: they are kept too, and the prediction counts it
    assert {"a", "e", "P", "Q"} <= set(c["observability"]["estimated_terms"])
    assert cal["reference"]["yaw_source"] == "none"


def test_a_report_that_cannot_be_written_is_one_line_exit_2(runs, tmp_path, capsys):
    """The plot is drawn in a child forked before the log is read: its failure still reaches
    the user as one line and exit 2, after the other reports are written."""
    _, out, _ = runs("moderate_turn")
    tlog = next(out.parent.glob("*.tlog"))
    bad = tmp_path / "out"
    (bad / "deviation.png").mkdir(parents=True)  # a directory where the plot should go
    capsys.readouterr()
    assert cli.main(["replay", str(tlog), "--out", str(bad), "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "could not write" in err[0] and "deviation.png" in err[0], err
    assert (bad / "calibration.json").exists() and (bad / "heading.csv").exists()


def test_a_dead_compass_is_left_out_and_the_others_calibrated(runs, tmp_path, capsys):
    """Compass 2 stuck (ArduPilot repeats one reading from start to end): the replay still
    calibrates compass 1 as well as with both alive, says why compass 2 is left out, exits 0;
    with compass 2 chosen alone, that reason is the one-line error and the exit 2."""
    import dataclasses

    from companion.sources.read import read_log

    truth, out, _ = runs("moderate_turn", perfect=True)
    log = read_log(Path(truth["tlog"]))
    dead = [m if m.index != 2 else dataclasses.replace(
        m, field_mG=np.tile(m.field_mG[0], (len(m.t_s), 1))) for m in log.mags]
    bin_path = tmp_path / "00000002.BIN"
    write_bin_like(dataclasses.replace(log, mags=dead), bin_path)
    assert cli.main(["replay", str(bin_path), "--out", str(tmp_path / "o"), "-q",
                     *PERFECT_REFERENCE]) == 0
    cal = json.loads((tmp_path / "o" / "calibration.json").read_text())
    assert [c["index"] for c in cal["compasses"]] == [1]
    assert any(w.startswith("left out: compass 2:") and "frozen" in w for w in cal["warnings"])
    assert after_rms(truth, tmp_path / "o")[1] <= 0.05
    capsys.readouterr()
    assert cli.main(["replay", str(bin_path), "--compass", "2", "--out", str(tmp_path / "p"),
                     "-q"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "compass 2" in err[0] and "frozen" in err[0], err

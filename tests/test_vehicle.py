"""What the vehicle gets, scored against the simulator's truth with ArduPilot's own order of
operations (orientation for an external compass only, offsets, scale, the DIA/ODI matrix,
int16 truncation): the heading it shows after the written parameters must hold the
companion's `vehicle_predicted_heading_error_deg`."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

import sitl
from companion import ardupilot, cli, frames
from companion.estimation import vehicle
from companion.model import PoissonModel
from companion.outputs import report
from companion.pipeline import Settings, calibrate
from companion.push import PushRefused, load_push_params
from companion.sources.read import read_log
from companion.vehicle_params import push_selection
from sitl import evaluate
from sitl.scenario import AttitudeErrorConfig

FIELD_NED_mG = np.array([160.0, 15.0, 480.0])  # 57°N-like: inclination ≈ 71°


def test_orientation_is_compass_orient_for_external_and_board_for_internal():
    # AP_Compass_Backend::rotate_field: never both
    params = {"AHRS_ORIENTATION": 2.0, "COMPASS_ORIENT3": 4.0, "COMPASS_EXTERN3": 0.0,
              "COMPASS_OFS3_X": 10.0}
    r = np.array([[100.0, 20.0, 300.0]])
    internal = ardupilot.CompassCorrection.from_params(3, params)
    yaw90 = ardupilot.rotation_matrix(2, {})
    np.testing.assert_allclose(internal.apply(r), r @ yaw90.T + [10.0, 0.0, 0.0])
    forced = ardupilot.CompassCorrection.from_params(3, {**params, "COMPASS_EXTERN3": 2.0})
    yaw180 = ardupilot.rotation_matrix(4, {})
    np.testing.assert_allclose(forced.apply(r), r @ yaw180.T + [10.0, 0.0, 0.0])
    np.testing.assert_allclose(ardupilot.truncate_int16([[-1.7, 1.7, 40000.0]]),
                               [[-1.0, 1.0, 32767.0]])


def test_symmetric_fit_is_exact_where_a_symmetric_correction_exists():
    s = np.array([[1.03, 0.02, -0.01], [0.02, 0.97, 0.015], [-0.01, 0.015, 1.01]])
    m = np.array([40.0, -25.0, 90.0])
    model = PoissonModel(np.linalg.inv(s) - np.eye(3), m)
    rng = np.random.default_rng(1)
    grid = vehicle.Grid.of(np.radians(rng.uniform(-8, 8, 500)),
                           np.radians(rng.uniform(-3, 3, 500)))
    # start from something else: a rotated model's split, then fit the real one
    fit = vehicle.fit_symmetric(model, FIELD_NED_mG, grid)
    assert fit.rms_deg < 1e-4
    np.testing.assert_allclose(fit.offsets_mG, -m, atol=1e-2)


def test_symmetric_fit_beats_dropping_the_rotation():
    # a 3° rotation about the body's y axis: at small tilt mostly an offset of the vertical field
    c, s_ = np.cos(np.radians(3.0)), np.sin(np.radians(3.0))
    ry = np.array([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]])
    model = PoissonModel(ry - np.eye(3), np.array([20.0, 10.0, -30.0]))
    rng = np.random.default_rng(2)
    grid = vehicle.Grid.of(np.radians(rng.uniform(-8, 8, 500)),
                           np.radians(rng.uniform(-3, 3, 500)))
    sym, _ = ardupilot.polar_split(model)
    drop = ardupilot.CompassCorrection(1, np.eye(3), -model.hard_iron_mG, 1.0, sym)
    dropped = evaluate.rms(vehicle.heading_errors_deg(drop, model, np.eye(3), FIELD_NED_mG,
                                                      grid, truncate=False))
    fit = vehicle.fit_symmetric(model, FIELD_NED_mG, grid)
    assert dropped > 5.0  # the vertical field's 3° lean, seen as heading
    assert fit.rms_deg < 0.2 * dropped


def test_decide_keeps_what_is_not_better_beyond_the_fit():
    def err(written, sigma=0.05):
        return vehicle.VehicleError(float(np.hypot(written, sigma)), 0.0, written, written, sigma)

    assert vehicle.decide(err(0.08), err(0.0))[0] == "keep"  # 0.08 < 2 σ = 0.10
    assert vehicle.decide(err(0.3), err(0.0))[0] == "change"
    assert "keep the current calibration" in vehicle.decide(err(0.02), err(0.01))[1]


# --- scenarios against truth ------------------------------------------------------------------

# What a perfect reference is stated as, where the log's reference has no error and the test
# needs the local field's anomaly taken (the honest default reference errors hide it).
PERFECT_REFERENCE = Settings(vertical_error_deg=0.001, reference_correlation_s=0.0,
                             vertical_drift_deg=0.0, vertical_bias_deg=0.0,
                             reference_heading_error_deg=0.001, reference_heading_lag_s=0.0)


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    cache: dict[str, tuple[dict, Path]] = {}

    def get(scenario, perfect: bool = True) -> tuple[dict, Path]:
        """A simulated log; ``perfect``: with a reference without errors (the mechanics of the
        vehicle side, not the honesty of the fit's own σ, which issue 14.2 makes count them)."""
        key = (scenario if isinstance(scenario, str) else scenario.description) + str(perfect)
        if key not in cache:
            d = tmp_path_factory.mktemp("vehicle")
            sc = sitl.load_scenario(scenario) if isinstance(scenario, str) else scenario
            if perfect:
                sc = dataclasses.replace(sc, attitude_error=AttitudeErrorConfig.perfect())
            tlog = d / "log.tlog"
            cache[key] = (sitl.generate_tlog(sc, tlog, sc.duration_s, seed=21), tlog)
        return cache[key]

    return get


def vehicle_rms(truth, r, params, truncate=True, seed=12345) -> float:
    """Heading RMS the vehicle shows with ``params`` (after a reboot), on independent headings
    and tilts within those seen: ArduPilot's order of operations on the truth."""
    read = evaluate.vehicle_reader(truth, r.index, params)
    o = r.observability
    return evaluate.rms(evaluate.heading_error_deg(
        (lambda b: ardupilot.truncate_int16(read(b))) if truncate else read,
        evaluate.local_field_ned_mG(truth), max_roll_deg=max(map(abs, o.roll_range_deg)),
        max_pitch_deg=max(map(abs, o.pitch_range_deg)), seed=seed,
        attitude_bias_deg=evaluate.attitude_bias_deg(truth)))


def own_rms(truth, r) -> float:
    model, _ = evaluate.truth_model(truth, r.index)
    o = r.observability
    return evaluate.rms(evaluate.heading_error_deg(
        lambda b: r.fit.model.correct(model.distort(b)), evaluate.local_field_ned_mG(truth),
        max_roll_deg=max(map(abs, o.roll_range_deg)),
        max_pitch_deg=max(map(abs, o.pitch_range_deg)),
        attitude_bias_deg=evaluate.attitude_bias_deg(truth)))


def best_symmetric_rms(truth, r) -> float:
    """The best any offsets-plus-symmetric-matrix correction does on the truth (fitted to the
    noise-free truth over the same headings and tilts the scoring draws from)."""
    model, _ = evaluate.truth_model(truth, r.index)
    o = r.observability
    rng = np.random.default_rng(3)
    roll_deg, pitch_deg = max(map(abs, o.roll_range_deg)), max(map(abs, o.pitch_range_deg))
    grid = vehicle.Grid.of(np.radians(rng.uniform(-roll_deg, roll_deg, 2000)),
                           np.radians(rng.uniform(-pitch_deg, pitch_deg, 2000)))
    field = evaluate.local_field_ned_mG(truth)
    fit = vehicle.fit_symmetric(model, field, grid)
    corr = ardupilot.CompassCorrection(r.index, np.eye(3), fit.offsets_mG, 1.0, fit.matrix)
    return evaluate.rms(evaluate.heading_error_deg(lambda b: corr.apply(model.distort(b)), field,
                                                   max_roll_deg=roll_deg,
                                                   max_pitch_deg=pitch_deg))


@pytest.mark.parametrize("scenario", ["existing_calibration", "three_compass_rotated"])
@pytest.mark.parametrize("force_external", [False, True])
def test_vehicle_heading_holds_its_prediction(logs, scenario, force_external):
    check_vehicle_prediction(*logs(scenario), force_external)


def test_vehicle_heading_holds_its_prediction_under_an_ekf_like_reference(logs):
    check_vehicle_prediction(*logs("three_compass_rotated", perfect=False), True)


def check_vehicle_prediction(truth, tlog, force_external):
    cal = calibrate(read_log(tlog), Settings(force_external=force_external))
    assert len(cal.compasses) == 3
    for r in cal.compasses:
        v = r.vehicle
        assert v is not None and v.decision == "change"  # none of these was calibrated well
        params = {**truth["params"], **r.solution.params}
        got16, got = vehicle_rms(truth, r, params), vehicle_rms(truth, r, params, False)
        assert got16 <= 2 * v.new.published_deg + 0.03, (r.index, got16, v.new.published_deg)
        assert got <= 2 * v.predicted_heading_error_deg + 0.03, (r.index, got, v.new)
        assert r.vehicle_error_deg == v.predicted_heading_error_deg
    c3 = cal.compasses[2]
    got3 = vehicle_rms(truth, c3, {**truth["params"], **c3.solution.params}, False)
    if force_external:  # a custom COMPASS_ORIENT3 holds the rotation: the companion's own
        assert c3.solution.params["COMPASS_EXTERN3"] == 2.0
        assert c3.vehicle.method == "custom rotation, forced external"
        assert got3 <= own_rms(truth, c3) + 0.02
        assert c3.status == "ok"
    else:  # internal: as good as a symmetric correction can be
        assert "COMPASS_EXTERN3" not in c3.solution.params
        assert "COMPASS_ORIENT3" not in c3.solution.params
        best = best_symmetric_rms(truth, c3)
        assert got3 <= 1.25 * best, (got3, best)
        assert got3 > 1.0 and c3.status == "insufficient"  # above --max-predicted-error-deg
        assert "on the vehicle" in c3.status_reason
        assert any("--force-external" in w for w in cal.warnings)


def test_custom_rotations_go_where_they_gain_most(logs):
    truth, tlog = logs("three_compass_rotated")
    cal = calibrate(read_log(tlog), Settings(force_external=True))
    gains = {r.index: r.vehicle.rotation_gain_deg for r in cal.compasses}
    rotated = {r.index for r in cal.compasses if r.solution.rotation_kept}
    assert len(rotated) == 2
    left = ({1, 2, 3} - rotated).pop()
    assert gains[left] == min(gains.values())
    slots = {r.solution.params[ardupilot.names(r.index)["orient"]] for r in cal.compasses
             if r.index in rotated}
    assert slots == {101.0, 102.0}


def slightly_rotated_scenario() -> sitl.Scenario:
    """moderate_turn with compass 2's iron a pure rotation of 0.1° about the body's z axis."""
    sc = sitl.load_scenario("moderate_turn")
    a = np.radians(0.1)
    f = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0],
                  [0.0, 0.0, 1.0]]) - np.eye(3)
    compasses = list(sc.compasses)
    compasses[1] = dataclasses.replace(compasses[1], soft_iron_F=tuple(map(tuple, f.tolist())))
    return dataclasses.replace(sc, compasses=tuple(compasses),
                               description="moderate_turn, compass 2 rotated 0.1°")


def test_a_rotation_the_fits_noise_hides_asks_no_reboot(logs):
    """A custom orientation costs a reboot, and the compass no longer follows AHRS_ORIENTATION:
    it is written when it lowers the heading error the vehicle is predicted to show, (V3) with
    the fit's σ, by more than max_dropped_rotation_deg. Compass 2's iron turns it 0.1°. With a
    perfect reference (σ about 0.02°) that is written; with an EKF's errors (σ about 0.2°) the
    rotation would lower (V3) by 0.04° only, though it is 0.13° of the fitted model (the rule
    on the model alone wrote it): the symmetric fit goes, no reboot. Either way the heading
    the vehicle shows holds its prediction."""
    bar_deg = Settings().max_dropped_rotation_deg
    for perfect, settings in ((True, PERFECT_REFERENCE), (False, Settings())):
        truth, tlog = logs(slightly_rotated_scenario(), perfect=perfect)
        r = calibrate(read_log(tlog), settings).compasses[1]
        v = r.vehicle
        assert v.decision == "change", v
        if perfect:
            assert v.method == "custom rotation" and v.rotation_gain_deg > bar_deg, v
            assert r.solution.needs_reboot
        else:
            assert v.method == "symmetric fit" and v.rotation_gain_deg < bar_deg, v
            assert v.new.written_deg > bar_deg, v  # what the fitted model alone would gain
            assert "COMPASS_ORIENT2" not in r.solution.params and not r.solution.needs_reboot
        got = vehicle_rms(truth, r, {**truth["params"], **r.solution.params}, truncate=False)
        assert got <= 2 * v.predicted_heading_error_deg + 0.03, (perfect, got, v)


def exact_scenario() -> sitl.Scenario:
    """existing_calibration with compass 2's iron symmetric and its COMPASS_*2 already exact."""
    sc = sitl.load_scenario("existing_calibration")
    s = np.array([[1.02, 0.01, -0.02], [0.01, 0.97, 0.015], [-0.02, 0.015, 1.01]])  # (I+F)⁻¹
    f = np.linalg.inv(s) - np.eye(3)
    m = np.array([-22.0, 31.0, -74.0])
    compasses = list(sc.compasses)
    compasses[1] = dataclasses.replace(compasses[1], soft_iron_F=tuple(map(tuple, f.tolist())),
                                       hard_iron_mG=tuple(m.tolist()))
    exact = {k: v for k, v in ardupilot.correction_params(2, s, -m).items()}
    params = {k: v for k, v in sc.params.items() if not k.startswith(("COMPASS_OFS2",
                                                                       "COMPASS_DIA2"))}
    return dataclasses.replace(sc, compasses=tuple(compasses), params={**params, **exact},
                               description="existing_calibration, compass 2 exact")


def test_an_exact_compass_is_kept(logs, tmp_path):
    truth, tlog = logs(exact_scenario())
    out = tmp_path / "out"
    code = cli.main(["replay", str(tlog), "--out", str(out), "-q", "--force-external"])
    assert code == 0
    doc = json.loads((out / "calibration.json").read_text())
    c2 = next(c for c in doc["compasses"] if c["index"] == 2)
    assert c2["vehicle"]["decision"] == "keep"
    assert "keep the current calibration" in c2["vehicle"]["reason"]
    assert c2["ardupilot_params"] == {}
    written = ardupilot.read_param_file(out / "calibration.param")
    assert not any(k.startswith(("COMPASS_OFS2", "COMPASS_DIA2", "COMPASS_ODI2", "COMPASS_SCALE2",
                                 "COMPASS_ORIENT2", "COMPASS_EXTERN2")) for k in written)
    assert any(k.startswith("COMPASS_OFS_") for k in written)  # the others are changed
    pushed = load_push_params(out / "calibration.json")
    assert not any("2" in k.split("_")[1] for k in pushed if k.startswith("COMPASS_"))
    # and what the vehicle keeps is as good as predicted (0.21° with the default reference
    # errors stated, σB 0.25°, though this log's reference has none)
    assert c2["vehicle_predicted_heading_error_deg"] < 0.3
    cal = calibrate(read_log(tlog), Settings(force_external=True))
    wanted, left = push_selection(cal.compasses, 0.5)
    assert any(w.startswith("compass 2: keeps") for w in left)
    assert not any(k.startswith("COMPASS_OFS2") for k in wanted)
    text = report.summary(cal)
    assert "KEEP the current calibration" in text


def test_replay_says_the_vehicle_is_not_ok(logs, tmp_path, capsys):
    truth, tlog = logs("existing_calibration")
    code = cli.main(["replay", str(tlog), "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 3
    doc = json.loads((tmp_path / "o" / "calibration.json").read_text())
    c3 = doc["compasses"][2]
    assert doc["status"] == "insufficient" and c3["status"] == "insufficient"
    assert c3["vehicle_predicted_heading_error_deg"] > 1.0
    assert "on the vehicle" in c3["status_reason"]
    assert "not ok: on the vehicle" in out
    card = (tmp_path / "o" / "deviation.txt").read_text()
    assert "on the vehicle: symmetric fit" in card
    # companion push leaves the compass that is not ok alone, pushes the others
    pushed = load_push_params(tmp_path / "o" / "calibration.json")
    assert "COMPASS_OFS_X" in pushed and not any(k.startswith("COMPASS_OFS3") for k in pushed)


def test_push_refuses_when_every_compass_keeps(tmp_path):
    doc = {"status": "ok", "compasses": [
        {"index": 1, "status": "ok", "ardupilot_params": {},
         "vehicle": {"decision": "keep", "reason": "keep the current calibration"}}]}
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(PushRefused, match="compass 1: keeps its current calibration"):
        load_push_params(path)


def test_sitl_drivers_reset_extern_at_boot_unless_forced():
    sim = sitl.Simulator(sitl.load_scenario("existing_calibration"), seed=1)
    sim.params.set("COMPASS_EXTERN3", 1.0)
    sim._boot(sim._t_us)
    assert sim.params["COMPASS_EXTERN3"] == 0.0  # the driver knows it is internal
    sim.params.set("COMPASS_EXTERN3", 2.0)
    sim.params.set("COMPASS_ORIENT3", 4.0)
    sim._boot(sim._t_us)
    assert sim.params["COMPASS_EXTERN3"] == 2.0
    np.testing.assert_allclose(sim.correction(3).orientation, ardupilot.rotation_matrix(4, {}),
                               atol=1e-12)
    assert frames.rotation_angle(sim.correction(1).orientation) == pytest.approx(0.0)


def test_which_compass_is_proposed_and_written_only_on_request(logs):
    truth, tlog = logs("three_compass_rotated")
    log = read_log(tlog)
    cal = calibrate(log, Settings())
    assert cal.vehicle.proposed.get("COMPASS_USE3") == 0.0  # compass 3 is not ok on the vehicle
    assert "COMPASS_USE3" not in report.all_params(cal)
    assert "compass 3 is not ok on the vehicle" in report.summary(cal)
    asked = calibrate(log, Settings(set_primary=True))
    assert report.all_params(asked)["COMPASS_USE3"] == 0.0


def test_write_declination_makes_the_vehicle_true(logs):
    truth, tlog = logs("local_anomaly")
    log = read_log(tlog)
    local = evaluate.local_field_ned_mG(truth)
    local_decl_deg = float(np.degrees(np.arctan2(local[1], local[0])))
    chart_decl_deg = truth["earth_field"]["declination_deg"]
    results = {}
    for write in (False, True):
        cal = calibrate(log, dataclasses.replace(PERFECT_REFERENCE, write_declination=write))
        params = {**truth["params"], **report.all_params(cal)}
        if write:
            assert params["COMPASS_AUTODEC"] == 0.0
            assert np.degrees(params["COMPASS_DEC"]) == pytest.approx(local_decl_deg, abs=0.05)
            assert "for the whole voyage" in report.summary(cal)
        else:
            assert "COMPASS_DEC" not in report.all_params(cal)
            assert "--write-declination" in report.summary(cal)
        decl = np.degrees(params["COMPASS_DEC"]) if write else chart_decl_deg
        r = cal.compasses[0]
        o = r.observability
        results[write] = evaluate.rms(evaluate.true_heading_error_deg(
            evaluate.vehicle_reader(truth, r.index, params), truth, decl,
            max_roll_deg=max(map(abs, o.roll_range_deg)),
            max_pitch_deg=max(map(abs, o.pitch_range_deg))))
        if write:  # the vehicle's magnetic figure is against the declination it then uses
            assert results[write] <= 2 * r.vehicle_error_deg + 0.05
    assert results[True] < 0.5 * results[False], results


def test_a_rotation_about_the_vertical_the_fit_does_not_fix_is_kept_as_the_vehicle_has_it():
    from types import SimpleNamespace

    from companion.estimation.fit import Prior
    from companion.estimation.localfield import FieldAnomaly
    from companion.vehicle_params import _written_model

    c, s = np.cos(np.radians(1.5)), np.sin(np.radians(1.5))
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    sym = np.array([[1.04, 0.01, 0.02], [0.01, 0.98, -0.01], [0.02, -0.01, 1.02]])
    fitted = PoissonModel(sym @ rz - np.eye(3), np.array([30.0, -20.0, 50.0]))
    assert np.degrees(vehicle.vertical_rotation_sigma_rad(np.eye(12) * 1e-4)) == \
        pytest.approx(np.degrees(np.sqrt(0.5e-4)))
    held = vehicle.without_vertical_rotation(fitted, PoissonModel.identity())
    np.testing.assert_allclose(held.gain, sym, atol=1e-12)  # the symmetric part stays
    prior = Prior.loose(PoissonModel.identity())
    for sigma_A, kept in ((1e-4, False), (0.02, True)):  # fixed by the data, or not
        cov = np.eye(12) * 2 * sigma_A ** 2
        cf = SimpleNamespace(fit=SimpleNamespace(model=fitted, prior=prior, covariance=cov),
                             samples=SimpleNamespace(index=1), anomaly=FieldAnomaly())
        written = _written_model(cf, {}, False, Settings())
        np.testing.assert_allclose(written.gain, sym if kept else fitted.gain, atol=1e-12)
        assert np.allclose(_written_model(cf, {}, True, Settings()).gain, fitted.gain)


def test_an_exact_compass_is_kept_under_an_ekf_like_reference(logs):
    """Under an EKF-like reference the fit moves an exact compass by the reference's bias
    (about 0.6° here, at an inclination near 72°): do no harm counts what such a bias makes;
    the compasses far off are still changed."""
    truth, tlog = logs(exact_scenario(), perfect=False)
    cal = calibrate(read_log(tlog), Settings(force_external=True))
    assert [r.vehicle.decision for r in cal.compasses] == ["change", "keep", "change"]
    assert "reference's bias" in cal.compasses[1].vehicle.reason
    # with a reference the user vouches has no bias, the same fit would change it
    cal = calibrate(read_log(tlog), Settings(force_external=True, vertical_bias_deg=0.0))
    assert cal.compasses[1].vehicle.decision == "change"

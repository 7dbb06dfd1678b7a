"""The honest covariance (companion/estimation/uncertainty.py) against truth.

The data are made here (tests/helpers/reference.py), not by the built-in simulator: a ship's
motion, a Poisson truth, and a reference attitude whose roll/pitch errors are those of a real
EKF in waves (Gauss-Markov, τ 8.5 s, σ 0.15° / 0.26°, biases 0.21° / 0.10° with a slow drift),
with a yaw reference's noise and wander. The delivered heading error is scored on fresh headings
and tilts (sitl.evaluate's scoring, levelled with the vehicle's own biased roll and pitch).
"""

import numpy as np
import pytest

from companion import frames
from companion.estimation import uncertainty
from companion.estimation.fit import Prior, fit_poisson
from companion.estimation.observability import observability
from companion.model import PoissonModel
from companion.pipeline import Reference, Settings, calibrate_samples
from tests.helpers.reference import Errors, delivered_deg, gauss_markov, ship

TRUSTED = Reference("attitude", False, 2, "EKF yaw from GPS (test)")
N = 24_000  # 20 minutes at 20 Hz


ON_TIME = Settings(reference_heading_lag_s=0.0)  # the yaw made here has no timing error


def calibrated(s, settings=ON_TIME):
    return calibrate_samples([s], {}, settings, 2026.5, TRUSTED).compasses[0]


# --- the pieces ---------------------------------------------------------------------------

def test_residual_correlation_time_is_read_from_the_residuals():
    rng = np.random.default_rng(4)
    t = np.arange(30_000) / 20.0
    slow = np.degrees(gauss_markov(rng, t, 1.0, 8.5))
    white = rng.normal(0.0, 1.0, (len(t), 2))
    tau = uncertainty.residual_correlation_s(t, np.stack([slow, slow], 1) + 0.3 * white)
    assert 0.8 * 8.5 <= tau <= 1.25 * 8.5
    assert uncertainty.residual_correlation_s(t, white) == 0.0


def test_lag_products_are_the_sums_over_pairs_of_bins():
    """The lag sums against the pairs counted one by one: dense bins with pauses shorter and
    longer than the reach (by FFT), and sparse ones (pair by pair)."""
    rng = np.random.default_rng(7)
    reach = 60
    for spacing in ([1, 1, 2, 5, 40, 900], [20, 50, 90]):  # dense (FFT), sparse (pairs)
        idx = np.cumsum(rng.choice(spacing, 400))
        values = rng.normal(0.0, 1.0, (len(idx), 3))
        cross, pairs = uncertainty._lag_products(idx, values, reach)
        want_cross, want_pairs = np.zeros(reach + 1), np.zeros(reach + 1)
        for i in range(len(idx)):
            for j in range(i, len(idx)):
                lag = idx[j] - idx[i]
                if lag <= reach:
                    want_cross[lag] += values[i] @ values[j]
                    want_pairs[lag] += 1
        assert np.array_equal(pairs, want_pairs)
        assert np.abs(cross - want_cross).max() < 1e-9 * np.abs(want_cross).max()


def test_block_sums_give_the_double_sum_of_a_gauss_markov_process():
    """(U4) by bins of τ/8 and lag sums against the exact Σ_i Σ_k d_i d_kᵀ σ² e^(−|Δt|/τ)."""
    rng = np.random.default_rng(1)
    t = np.sort(rng.uniform(0.0, 300.0, 1500))
    d = np.stack([np.sin(t / 7.0), np.cos(t / 3.0) + 0.2, rng.normal(0, 1, len(t))], 1)
    proc = uncertainty.GaussMarkov(0.01, 8.5)
    exact = 0.01 ** 2 * d.T @ np.exp(-np.abs(t[:, None] - t[None, :]) / 8.5) @ d
    fast = uncertainty.process_meat(t, d, proc, 1.0)
    scale = np.sqrt(np.outer(np.diag(exact), np.diag(exact)))
    assert np.abs(fast - exact).max() / scale.max() < 0.08
    white = uncertainty.process_meat(t, d, uncertainty.GaussMarkov(0.01, 0.0), 1.0)
    assert white == pytest.approx(0.01 ** 2 * d.T @ d)


def test_a_held_term_costs_what_its_spread_drags_the_free_one_by():
    """(U6) on two parameters: the free one moves by −A_fh/A_ff per unit of the held one's
    error; with meat M and held spread σ₀: var_f = (M_ff + A_fh² σ₀²)/A_ff²."""
    info = np.array([[4.0, 1.5], [1.5, 1e12]])  # the held one pinned in the fit
    meat = np.array([[4.0, 1.0], [1.0, 2.0]])
    cov = uncertainty.sandwich(info, meat, np.array([0.0, 1e12]), np.array([np.inf, 0.3]))
    assert cov[0, 0] == pytest.approx((4.0 + 1.5 ** 2 * 0.09) / 16.0)
    assert cov[1, 1] == pytest.approx(0.09)
    assert cov[0, 1] == pytest.approx(-1.5 / 4.0 * 0.09)


def _sensitivities(rng, n=6000, hz=10.0):
    """Synthetic sensitivities of a 12-term fit: J (n, 3, 12), K (n, 3, 3), yaw rate."""
    t = np.arange(n) / hz
    jac = rng.normal(0.0, 1.0, (n, 3, 12))
    periods = rng.uniform(5.0, 60.0, (3, 3))  # K moves with the waves and the heading
    by_angle = 100.0 * np.sin(2 * np.pi * t[:, None, None] / periods + rng.uniform(0, 6, (3, 3)))
    rate = np.zeros((n, 3))
    rate[n // 3: 2 * n // 3, 2] = np.radians(2.0)  # a turn between two straight legs
    return t, jac, by_angle, rate


def test_reference_errors_larger_than_stated_are_read_from_the_residuals():
    """(U8): residuals moved by roll/pitch errors 2.5× the stated σ give s² ≈ 6.25 (600 s:
    ±35 %); errors at half the stated give the stated (s = 1: never below)."""
    rng = np.random.default_rng(2)
    t, jac, by_angle, rate = _sensitivities(rng)
    stated = uncertainty.ReferenceErrors.stated(vertical_drift_deg=0.0, yaw_source="none")
    for k, lo, hi in ((2.5, 4.0, 8.5), (0.5, 1.0, 1.0)):  # 6.25 ± the spread of 70 τ
        da = np.stack([gauss_markov(rng, t, k * 0.25, 8.5), gauss_markov(rng, t, k * 0.25, 8.5),
                       np.zeros(len(t))], 1)
        res = np.einsum("nrc,nc->nr", by_angle, da) + rng.normal(0.0, 1.0, (len(t), 3))
        sens = uncertainty.Sensitivities(t, np.zeros(len(t), np.int64), jac, res, by_angle, rate)
        s2 = uncertainty.reference_scale2(sens, stated, uncertainty.white_level(t, res))
        assert lo <= s2 <= hi, (k, s2)


def test_a_tilt_coupled_to_the_turn_is_read_from_the_residuals():
    """(U9): a roll error of κ·r̄ in the residuals (κ = 0.1 s) is found within 3.5σ of its
    estimate's own σ (~5 % of κ), and none where there is none (within 3σ of 0); M_turn is
    (κ̂² + σ_κ̂²) L Lᵀ (a loose prior). Where the motion cannot show it (a steady turn all
    through), the prior's σ_κ0 is what counts."""
    rng = np.random.default_rng(3)
    t, jac, by_angle, rate = _sensitivities(rng)
    turn = uncertainty.turn_rate(t, rate[:, 2], 8.5)
    assert turn[len(t) // 2] == pytest.approx(np.radians(2.0)) and turn[0] == 0.0
    for kappa in (0.1, 0.0):
        res = by_angle[:, :, 0] * (kappa * turn)[:, None] + rng.normal(0, 1, (len(t), 3))
        sens = uncertainty.Sensitivities(t, np.zeros(len(t), np.int64), jac, res, by_angle, rate)
        meat, found = uncertainty.turn_coupling_meat(sens, t, 20.0, 8.5, prior_s=1.0)
        u = by_angle[:, :, 0] * turn[:, None]
        lever = np.einsum("nrp,nr->p", jac, u)
        sigma = 1.0 / np.sqrt(np.sum(u ** 2))  # κ̂'s own σ in unit white noise (~5 % of κ)
        if kappa:
            assert abs(found - kappa) < 3.5 * sigma
            assert abs(found * lever[0]) <= np.sqrt(meat[0, 0]) <= 1.2 * abs(found * lever[0])
        else:
            assert abs(found) < 3 * np.sqrt(meat[0, 0]) / abs(lever[0])
    steady = np.full_like(rate, np.radians(2.0)) * [0, 0, 1]
    jac = np.concatenate([jac, by_angle[:, :, :1] * np.radians(2.0)], axis=2)  # J takes u
    sens = uncertainty.Sensitivities(t, np.zeros(len(t), np.int64), jac, res, by_angle, steady)
    meat, _ = uncertainty.turn_coupling_meat(sens, t, 20.0, 8.5, prior_s=0.02)
    lever = np.einsum("nrp,nr->p", jac, by_angle[:, :, 0] * np.radians(2.0))
    assert np.sqrt(meat[0, 0]) == pytest.approx(0.02 * abs(lever[0]), rel=0.01)


# --- correlated residuals: the prediction holds -------------------------------------------

def test_prediction_holds_on_ekf_like_reference_errors():
    """A full turn, ±6.7° roll, 47°N, EKF-like reference errors, four voyages: the predicted
    1σ is the RMS over voyages, so the RMS delivered is within 2× of the RMS predicted and no
    voyage beyond 3× — where the white-noise covariance over-claims more than 3× on each."""
    delivered, predicted = [], []
    for seed in range(4):
        s, truth = ship(n=N, seed=seed, turn_deg=360.0)
        r = calibrated(s)
        assert r.status == "ok"
        delivered.append(delivered_deg(r.fit.model, truth))
        predicted.append(r.observability.predicted_heading_error_deg)
        # the old figure: white independent samples (the test fails without the honest one)
        t = frames.earth_to_body(s.field_ned_mG, s.roll_rad, s.pitch_rad, s.yaw_rad)
        white = fit_poisson(t, s.raw_mG, prior=Prior.loose(PoissonModel.identity()))
        old = observability(white, s.field_ned_mG[0], s.yaw_rad, s.roll_rad, s.pitch_rad, 1.0)
        assert delivered[-1] > 3.0 * old.predicted_heading_error_deg
        assert r.fit.honest is not None
        assert 6.0 <= r.fit.honest.residual_correlation_s <= 14.0  # the EKF's 8.5 s, seen
    d, p = np.array(delivered), np.array(predicted)
    ratio = float(np.sqrt(np.mean(d ** 2) / np.mean(p ** 2)))
    assert 0.5 <= ratio <= 2.0, (d, p)
    assert np.all(d / p <= 3.0) and np.all(d / p >= 1.0 / 3.0), (d, p)


def holds_over_voyages(seeds, **voyage) -> list:
    """The calibrations of one voyage sailed with each seed: the RMS delivered is within 2×
    of the RMS predicted, and no voyage beyond 3×."""
    results, delivered, predicted = [], [], []
    for seed in seeds:
        s, truth = ship(n=N, seed=seed, **voyage)
        results.append(calibrated(s))
        delivered.append(delivered_deg(results[-1].fit.model, truth))
        predicted.append(results[-1].observability.predicted_heading_error_deg)
    d, p = np.array(delivered), np.array(predicted)
    assert np.sqrt(np.mean(d ** 2) / np.mean(p ** 2)) <= 2.0, (d, p)
    assert np.all(d / p <= 3.0), (d, p)
    return results


def test_prediction_holds_on_reference_errors_larger_than_stated():
    """The reference's random errors 2.5× the honest defaults (a rougher sea, a worse IMU),
    not stated: the residuals show it (U8), and the prediction still holds over four voyages."""
    results = holds_over_voyages(range(20, 24), turn_deg=360.0, errors=Errors().scaled(2.5))
    assert all(r.fit.honest.reference_scale >= 1.5 for r in results)


def test_prediction_holds_with_a_tilt_coupled_to_the_turn():
    """A turn between two straight legs at one heading, 66°N, a reference whose roll errs by
    0.1 s × the turn rate (0.06° at 0.6°/s: 20 % of the centripetal acceleration missed at
    5 m/s, 20× ArduPilot SITL's EKF3) besides the EKF-like errors: the prediction holds over
    four voyages. (The fit absorbs most of such a tilt here, so the residuals hardly show it
    (U9); at 0.3 s and more the prediction under-claims.)"""
    holds_over_voyages(range(30, 34), turn_deg=360.0, lat_deg=66.0, straight_fraction=0.25,
                       errors=Errors(turn_coupling_s=0.1))


def test_a_perfect_reference_stated_as_such_is_not_penalised():
    """Stated errors are inputs: a reference stated (and made) exact gives back the
    magnetometer-limited figure, and it still holds."""
    exact = Errors(roll_sigma_deg=0, pitch_sigma_deg=0, drift_deg=0, yaw_noise_deg=0,
                   yaw_wander_deg=0)
    s, truth = ship(n=N, seed=3, turn_deg=360.0, errors=exact)
    r = calibrated(s, Settings(vertical_error_deg=1e-6, vertical_drift_deg=0.0,
                               reference_heading_error_deg=1e-6, reference_heading_lag_s=0.0))
    delivered = delivered_deg(r.fit.model, truth)
    predicted = r.observability.predicted_heading_error_deg
    assert predicted < 0.05  # magnetometer noise only (the honest default gives ~0.12°)
    assert predicted / 2.5 <= delivered <= 2.0 * predicted, (delivered, predicted)


# --- refusal from geometry, not from noise ------------------------------------------------

@pytest.mark.parametrize("noise_mG", [1.5, 0.05])
def test_roll_at_one_heading_is_refused_however_quiet_the_magnetometer(noise_mG):
    """±10° roll, pitch ±0.1°, a few degrees of yaw wander, at one heading (the issue's case):
    refused (insufficient: exit 3) with the missing motion in words, at any magnetometer
    noise; and rightly so — the delivered error is large."""
    s, truth = ship(n=N, seed=5, turn_deg=0.0, roll_deg=10.0, pitch_deg=0.1,
                    yaw_wander_true_deg=2.0, noise_mG=noise_mG,
                    errors=Errors(roll_sigma_deg=0.05, pitch_sigma_deg=0.05, tau_s=0.05,
                                  roll_bias_deg=0.0, pitch_bias_deg=0.0, drift_deg=0.0,
                                  yaw_wander_deg=0.0))
    r = calibrated(s)
    assert r.status == "insufficient"
    words = " ".join(r.observability.missing_motion)
    assert "turn through at least 90°" in words and "pitch as well as roll" in words
    assert delivered_deg(r.fit.model, truth) > 1.0


def test_partial_turn_says_turn_further():
    s, _ = ship(n=N, seed=6, turn_deg=60.0, roll_deg=3.0, pitch_deg=1.0)
    r = calibrated(s, Settings(max_predicted_error_deg=0.05))
    assert r.status == "insufficient"
    assert any("turn" in w for w in r.observability.missing_motion)


def test_terms_the_motion_does_not_show_are_counted_in_the_prediction():
    """A calm turn (±1.5° roll): the terms multiplying the vertical field are not seen; they
    stay near the current calibration, and what that costs is in the prediction, which holds."""
    s, truth = ship(n=N, seed=7, turn_deg=360.0, roll_deg=1.5, pitch_deg=0.7)
    r = calibrated(s)
    assert {"c", "f"} <= set(r.fit.kept)
    delivered = delivered_deg(r.fit.model, truth)
    predicted = r.observability.predicted_heading_error_deg
    assert predicted / 2.0 <= delivered <= 2.0 * predicted, (delivered, predicted)


# --- the local field only where the motion separates it ------------------------------------

@pytest.mark.parametrize("case", ["calm_turn", "two_axis_fixed_heading", "moderate_turn"])
def test_no_anomaly_is_invented_from_reference_errors(case):
    kw = {"calm_turn": dict(turn_deg=360.0, roll_deg=2.0, pitch_deg=1.0),
          "two_axis_fixed_heading": dict(turn_deg=0.0, roll_deg=10.0, pitch_deg=4.0),
          "moderate_turn": dict(turn_deg=360.0)}[case]
    for seed in (11, 12):
        s, _ = ship(n=N, seed=seed, **kw)
        r = calibrated(s)
        assert r.anomaly.estimated == (), (case, seed, r.anomaly)


def test_an_anomaly_is_found_when_the_reference_is_good_enough_to_show_it():
    """0.6° of inclination off the chart, a full turn, a reference with white 0.03° errors
    stated as such: the anomaly is taken and within 3σ of the truth."""
    good = Errors(roll_sigma_deg=0.03, pitch_sigma_deg=0.03, tau_s=0.05, drift_deg=0.0,
                  yaw_wander_deg=0.0, yaw_noise_deg=0.05)
    s, _ = ship(n=N, seed=8, turn_deg=360.0, errors=good, inclination_anomaly_deg=0.6)
    r = calibrated(s, Settings(vertical_error_deg=0.03, reference_correlation_s=0.0,
                               vertical_drift_deg=0.0, reference_heading_error_deg=0.05))
    assert "inclination" in r.anomaly.estimated
    assert abs(r.anomaly.inclination_deg - 0.6) <= 3.0 * r.anomaly.inclination_sigma_deg


def test_without_a_heading_reference_one_heading_is_refused():
    """The yaw-free solve on one heading (two-axis rolling): what no heading shows is held at
    the current calibration and its cost counted: refused, where the white-noise figure of the
    loose solve said well under 1° (and the truth is far worse)."""
    s, truth = ship(n=N, seed=9, turn_deg=0.0, roll_deg=10.0, pitch_deg=4.0)
    r = calibrate_samples([s], {}, Settings(), 2026.5,
                          Reference("none", False, 1, "yaw-free (test)")).compasses[0]
    assert r.status == "insufficient"
    assert r.fit.kept
    assert any("turn through at least 90°" in w for w in r.observability.missing_motion)
    assert delivered_deg(r.fit.model, truth) > 1.0

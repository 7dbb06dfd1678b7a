"""The Poisson fit and its predicted accuracy, on synthetic truth (no simulator needed)."""

import numpy as np
import pytest

from companion import frames, geomag, insufficient
from companion.estimation.fit import FitError, NormalEquations, fit_poisson
from companion.estimation.observability import error_budget, heading_span_deg, observability
from companion.model import PoissonModel

TRUTH = PoissonModel(np.array([[0.05, 0.03, -0.04], [-0.02, 0.06, 0.05], [0.01, -0.03, 0.08]]),
                     np.array([120.0, -80.0, 150.0]))
NED = geomag.earth_field(59.9, 30.3, 0.0, 2026.5).ned_mG
DECL = np.arctan2(NED[1], NED[0])


def motion(n, hz, roll_deg, pitch_deg, turn_deg, seed=0):
    t = np.arange(n) / hz
    roll = np.radians(roll_deg) * np.sin(2 * np.pi * t / 8 + 0.3) * (0.6 + 0.4 * np.sin(t / 5))
    pitch = np.radians(pitch_deg) * np.sin(2 * np.pi * t / 5.3 + 1.0)
    yaw = np.radians(30.0 + turn_deg * t / t[-1])
    return roll, pitch, yaw


def measure(roll, pitch, yaw, noise_mG=1.5, att_noise_deg=0.05, spikes=0.0, seed=0):
    rng = np.random.default_rng(seed)
    raw = np.round(TRUTH.distort(frames.earth_to_body(NED, roll, pitch, yaw))
                   + rng.normal(0, noise_mG, (len(roll), 3)))
    if spikes:
        hit = rng.random(len(roll)) < spikes
        raw[hit] += rng.choice([-300.0, 300.0], size=(hit.sum(), 3))
    e = np.radians(att_noise_deg)
    t_ref = frames.earth_to_body(NED, roll + rng.normal(0, e, len(roll)),
                                 pitch + rng.normal(0, e, len(roll)), yaw)
    return t_ref, raw


def independent_rms_deg(m: PoissonModel, roll_deg=10.0, pitch_deg=4.0, n=3000, seed=99):
    """Heading error on fresh headings and tilts within the limits seen."""
    rng = np.random.default_rng(seed)
    psi = rng.uniform(0, 2 * np.pi, n)
    r = np.radians(rng.uniform(-roll_deg, roll_deg, n))
    p = np.radians(rng.uniform(-pitch_deg, pitch_deg, n))
    b = frames.earth_to_body(NED, r, p, psi)
    err = frames.wrap_pi(frames.heading(m.correct(TRUTH.distort(b)), r, p) - (psi - DECL))
    return float(np.degrees(np.sqrt(np.mean(err ** 2))))


def test_exact_data_gives_exact_model():
    roll, pitch, yaw = motion(200, 10, 10, 4, 90)
    t = frames.earth_to_body(NED, roll, pitch, yaw)
    fit = fit_poisson(t, TRUTH.distort(t))
    assert fit.model.matrix == pytest.approx(TRUTH.matrix, rel=1e-9, abs=1e-9)


def test_moderate_sea_with_turn():
    roll, pitch, yaw = motion(6000, 20, 10, 4, 360)
    fit = fit_poisson(*measure(roll, pitch, yaw))
    # P and c Z are nearly collinear (Z hardly changes): only c Z + P is sharp, as in (3)
    sharp = fit.model.hard_iron_mG[:2] + fit.model.soft_iron_F[:2, 2] * NED[2]
    assert sharp == pytest.approx(TRUTH.hard_iron_mG[:2] + TRUTH.soft_iron_F[:2, 2] * NED[2],
                                  abs=0.3)
    assert np.abs(fit.model.soft_iron_F[:, :2] - TRUTH.soft_iron_F[:, :2]).max() < 0.003
    assert independent_rms_deg(fit.model) < 0.05
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    assert obs.missing_motion == ()
    assert obs.heading_span_deg == pytest.approx(360.0, abs=1.0)


def test_spikes_do_not_move_the_result():
    roll, pitch, yaw = motion(6000, 20, 10, 4, 360)
    clean = fit_poisson(*measure(roll, pitch, yaw, seed=3))
    spiky = fit_poisson(*measure(roll, pitch, yaw, spikes=0.01, seed=3))
    assert 40 <= spiky.outliers <= 80
    moved = abs(independent_rms_deg(spiky.model) - independent_rms_deg(clean.model))
    assert moved < 0.003
    plain = NormalEquations.from_samples(*measure(roll, pitch, yaw, spikes=0.01, seed=3)).solve()
    assert independent_rms_deg(plain[0]) > independent_rms_deg(clean.model) + 0.03  # LS moves


def test_roll_only_at_fixed_heading_is_insufficient_and_says_why():
    roll, pitch, yaw = motion(6000, 20, 10, 0, 0)
    fit = fit_poisson(*measure(roll, pitch, yaw))
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    assert obs.predicted_heading_error_deg > 1.0
    assert any("turn through at least 90°" in w for w in obs.missing_motion)
    assert any("pitch as well as roll" in w for w in obs.missing_motion)
    assert independent_rms_deg(fit.model) > 1.0  # and it really is bad


def test_a_failed_fit_blames_the_motion_only_where_motion_is_missing():
    """A fit that fails on a full turn with rolling and pitching is not sent back for more
    motion: the compass is to be checked. On a quarter turn the turn is what is missing."""
    cause = "the yaw-free solve did not converge to a usable model"
    t = np.arange(6000) / 20.0
    for yaw_span_deg, blamed in ((359.0, "compass"), (90.0, "motion")):
        roll, pitch, yaw = motion(6000, 20, 10, 4, yaw_span_deg)
        refusal = insufficient.describe(2, cause, t, yaw, roll, pitch)
        text = str(refusal)
        assert text.startswith("compass 2: ") and cause in text, text
        if blamed == "compass":
            assert "not enough motion" not in text and "check the compass" in text, text
            assert refusal.missing[0] == insufficient.COMPASS_SUSPECT
        else:
            assert text.startswith("compass 2: not enough motion to calibrate"), text
            assert "check the compass" not in text and "turn further" in text, text


def test_two_axis_rolling_at_fixed_heading_is_enough():
    roll, pitch, yaw = motion(6000, 20, 10, 4, 0)
    fit = fit_poisson(*measure(roll, pitch, yaw))
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    assert obs.predicted_heading_error_deg < 0.5
    assert independent_rms_deg(fit.model) < 0.3


@pytest.mark.parametrize("case", ["moderate_turn", "two_axis", "calm_turn"])
def test_predicted_error_is_the_right_size(case):
    args = {"moderate_turn": (10, 4, 360), "two_axis": (10, 4, 0), "calm_turn": (2, 1, 360)}[case]
    roll, pitch, yaw = motion(6000, 20, *args)
    fit = fit_poisson(*measure(roll, pitch, yaw, att_noise_deg=0.0))
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    actual = independent_rms_deg(fit.model, *args[:2])  # over the tilts seen
    # a 1σ prediction: the actual error of one realisation lies within a factor of a few
    assert actual < 4.0 * obs.predicted_heading_error_deg + 0.005
    assert obs.predicted_heading_error_deg < 10.0 * actual + 0.005


def test_too_few_samples():
    with pytest.raises(FitError, match="at least 4"):
        fit_poisson(np.ones((3, 3)), np.ones((3, 3)))


def test_normal_equations_add_up():
    roll, pitch, yaw = motion(1000, 20, 10, 4, 360)
    t, raw = measure(roll, pitch, yaw)
    whole = NormalEquations.from_samples(t, raw)
    parts = NormalEquations.from_samples(t[:400], raw[:400]) + NormalEquations.from_samples(
        t[400:], raw[400:])
    assert parts.solve()[0].matrix == pytest.approx(whole.solve()[0].matrix, abs=1e-9)


def test_error_budget_paper_figures():
    # heading-errors paper: 50-60 nT component error near Moscow (H ≈ 17 100 nT) -> 10'-13'
    b = error_budget(sigma_k_mG=0.55, horizontal_mG=171.0, inclination_deg=0.0, sigma_B_deg=0.0)
    assert 10.0 / 60 <= b.component_term_deg <= 13.0 / 60 + 0.01
    # (13): σψ = tan θ σB; (17) combines in quadrature
    b = error_budget(0.55, 171.0, inclination_deg=np.degrees(np.arctan(2.3)), sigma_B_deg=0.1)
    assert b.vertical_term_deg == pytest.approx(0.23)
    assert b.total_deg == pytest.approx(np.hypot(b.component_term_deg, 0.23))


@pytest.mark.parametrize("headings,span", [([0, 10, 20], 20), ([350, 10], 20), ([0, 90, 180, 270], 270),
                                           ([5], 0)])
def test_heading_span(headings, span):
    assert heading_span_deg(np.radians(headings)) == pytest.approx(span)


def test_ellipsoid_fit_recovers_symmetric_distortion_from_a_sphere():
    from companion.estimation.ellipsoid import fit_ellipsoid

    rng = np.random.default_rng(1)
    s = np.array([[1.05, 0.02, -0.01], [0.02, 0.97, 0.03], [-0.01, 0.03, 1.02]])  # symmetric
    o = np.array([40.0, -25.0, 60.0])
    b = rng.normal(size=(2000, 3))
    b = 500.0 * b / np.linalg.norm(b, axis=1)[:, None]  # a sphere of orientations
    raw = b @ s.T + o
    fit = fit_ellipsoid(raw, 500.0)
    assert fit.offset_mG == pytest.approx(o, abs=1e-6)
    assert np.linalg.norm(fit.correct(raw), axis=1) == pytest.approx(500.0, rel=1e-9)
    assert fit.matrix == pytest.approx(np.linalg.inv(s), abs=1e-9)


def test_yaw_free_recovers_the_model_without_any_heading():
    from companion.estimation.yawfree import fit_yaw_free

    roll, pitch, yaw = motion(6000, 20, 10, 4, 360)
    _, raw = measure(roll, pitch, yaw, att_noise_deg=0.05)
    fit = fit_yaw_free(raw, roll, pitch, np.tile(NED, (len(roll), 1)))
    assert independent_rms_deg(fit.model) < 0.1
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    assert obs.predicted_heading_error_deg < 0.2
    actual = independent_rms_deg(fit.model)
    assert actual < 4.0 * obs.predicted_heading_error_deg + 0.01


def test_yaw_free_on_a_level_hull_says_it_cannot_see_the_rotation():
    from companion.estimation.yawfree import fit_yaw_free

    roll, pitch, yaw = motion(6000, 20, 0.0, 0.0, 360)  # flat water circling
    _, raw = measure(roll, pitch, yaw, att_noise_deg=0.0)
    fit = fit_yaw_free(raw, roll, pitch, np.tile(NED, (len(roll), 1)))
    obs = observability(fit, NED, yaw, roll, pitch, limit_deg=1.0)
    assert obs.predicted_heading_error_deg > 1.0


def test_yaw_free_jacobian_is_the_derivative_of_its_residuals():
    from companion.estimation import yawfree

    roll, pitch, yaw = motion(400, 20, 12, 5, 360)
    _, raw = measure(roll, pitch, yaw)
    ned = np.tile(NED, (len(roll), 1))
    level = frames.euler_to_dcm(roll, pitch, np.zeros(len(roll)))
    s = yawfree._Samples(np.ascontiguousarray(raw.T),
                         np.ascontiguousarray(level.transpose(1, 2, 0)),
                         ned[:, 2], np.hypot(ned[:, 0], ned[:, 1]))
    g = np.linalg.inv(TRUTH.gain) + 0.02 * np.random.default_rng(3).standard_normal((3, 3))
    p = np.concatenate([g.ravel(), TRUTH.hard_iron_mG + [5.0, -3.0, 2.0], [0.01, 0.02]])
    _, jac = yawfree._evaluate(p, s, [1, 2], 0.5)
    for i in range(len(p)):  # central differences, parameter by parameter
        e = np.zeros(len(p))
        e[i] = 1e-6 * max(1.0, abs(p[i]))
        fd = (yawfree._evaluate(p + e, s, [1, 2], 0.5)[0]
              - yawfree._evaluate(p - e, s, [1, 2], 0.5)[0]) / (2 * e[i])
        assert np.max(np.abs(jac[i] - fd)) <= 1e-6 * np.max(np.abs(fd)), i


def test_yaw_free_reaches_the_same_model_from_a_poor_start_with_terms_pinned():
    from companion.estimation.fit import Prior
    from companion.estimation.yawfree import fit_yaw_free

    roll, pitch, yaw = motion(6000, 20, 20, 10, 360)
    _, raw = measure(roll, pitch, yaw, att_noise_deg=0.05)
    ned = np.tile(NED, (len(roll), 1))
    prior = Prior.loose(PoissonModel(TRUTH.soft_iron_F * [[1, 1, 0], [1, 1, 1], [1, 1, 1]],
                                     np.zeros(3))).pinning(["c"])  # c held at 0, not the truth's
    poor = PoissonModel(TRUTH.soft_iron_F + [[0.3, -0.2, 0.5], [0.1, 0.2, -0.4], [0.0, 0.1, 0.2]],
                        TRUTH.hard_iron_mG + [400.0, -250.0, 100.0])
    near = fit_yaw_free(raw, roll, pitch, ned, start=TRUTH, prior=prior)
    far = fit_yaw_free(raw, roll, pitch, ned, start=poor, prior=prior)
    assert far.model.soft_iron_F == pytest.approx(near.model.soft_iron_F, abs=1e-5)
    assert far.model.hard_iron_mG == pytest.approx(near.model.hard_iron_mG, abs=0.01)
    held = np.linalg.inv(far.model.gain)[0, 2] - np.linalg.inv(prior.model.gain)[0, 2]
    assert abs(held) < 1e-5  # the solve holds G = (I + F)⁻¹ there, F to first order
    assert independent_rms_deg(far.model) < 0.3


def test_yaw_free_rejects_spikes():
    from companion.estimation.yawfree import fit_yaw_free

    roll, pitch, yaw = motion(6000, 20, 20, 10, 360)
    _, raw = measure(roll, pitch, yaw, att_noise_deg=0.05, spikes=0.01)
    fit = fit_yaw_free(raw, roll, pitch, np.tile(NED, (len(roll), 1)))
    assert 0.008 * len(raw) <= fit.outliers <= 0.012 * len(raw)
    assert independent_rms_deg(fit.model) < 0.1


def test_stable_inverse_of_nothing_is_nothing():
    """Every term held (no free term left): the honest covariance's inverse of a 0×0 block is
    0×0, not an exception (a real-SITL straight run raised one)."""
    from companion.estimation.fit import stable_inverse

    assert stable_inverse(np.zeros((0, 0))).shape == (0, 0)

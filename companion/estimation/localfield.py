"""The local geomagnetic field: a joint fit with the Poisson model, and the field as measured.

Joint fit. The vessel paper's model (5) refers the magnetometer to the chart: ``T = C·Tg``
with ``Tg`` from the World Magnetic Model, and names the chart's constant error as a limit of
the method. Where the sea disagrees with the chart, the local field is

    Tg' = (1 + ε) · R(δD, δI) · Tg          declination δD, inclination δI, intensity ε

and every sample reads ``T'_i = (I + F) C_i Tg'(α) + M``, α = (δD, δI, ε). Gauss-Newton on the
12 Poisson terms and the anomalies together: at the current (F̂, α̂) the differences
``Δ_i = T'_i − C_i Tg'(α̂)`` are linear in ``S = [F | M]`` (vessel paper (6)-(8)) and, to first
order, in δα through ``K_i = (I + F̂) C_i ∂Tg'/∂α``:

    Δ_i = S [T_i; 1] + K_i δα

A field error fixed in the earth is told from soft iron fixed in the hull by the motion: the
inclination by turning (a rotation about a horizontal earth axis turns with the heading in the
body), the declination by rolling (a rotation about the vertical is a rotation about the body's
z axis only on a level hull — F absorbs it there, and the true heading stays right anyway), and
only with a trusted true heading. The intensity is *not* separable from the overall gain of the
magnetometer with the ship's iron (``(I + F)(1 + ε) = I + F'`` for every attitude): it is
estimated only when the user vouches for that gain (the trace of F held at the current
calibration's), otherwise the chart's intensity is kept and the report says why.

Measured field. After compensation, the heading-errors paper's (1)-(3): total T, vertical η and
horizontal H of the levelled field, inclination θ = atan(η/H), and the declination as the
difference of the reference's true heading and the compass's magnetic heading. Their errors from
the component noise σk (paper (4)-(6): σT = σk, σθ² = σk²/T² (cos²θ + sin²θ sin²ψ)) and the
vertical error σB of the attitude reference ((10)-(13): ση = H σB, σH = η σB, σθ = σB), added as
independent; the heading's is (17), and the declination's adds the reference heading's own.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames, geomag
from companion.estimation import uncertainty
from companion.estimation.fit import (OBSERVED_RATIO, TERMS, PoissonFit, Prior, fit_poisson,
                                      made_honest, stable_inverse)
from companion.model import PoissonModel

Array = NDArray[np.float64]
ANOMALY_TERMS = ("declination", "inclination", "intensity")
ANOMALY_PRIOR_SIGMA = np.array([np.radians(5.0), np.radians(5.0), 0.10])  # rad, rad, fraction
CHART_RATIO = 4.0  # an anomaly is the data's when they fix it this much better than the chart
SIGNIFICANT = 3.0  # ... and find it this many σ away from the chart
SCALE_PINNED = 1e-5  # σ of the trace of F when the user vouches for the magnetometer's gain
ITERATIONS = 12  # Gauss-Newton passes at most (three or four suffice)
CONVERGED = 0.1  # a step of the anomalies under this fraction of their σ ends the passes
# (Gauss-Newton converges quadratically: the next would be far below the noise)
JOINT_SAMPLES = 40_000  # the passes run on at most this many samples, then one on all
# with no chart at all (no position or no date: the field-free solve) an anomaly is an unknown
# about the samples' own estimate (estimation/fieldfree.py), under this broad prior
FREE_PRIOR_SIGMA = np.array([np.pi, np.radians(20.0), 0.5])  # rad, rad, fraction


@dataclass(frozen=True)
class FieldAnomaly:
    """Local field minus chart, and how well it is known (zeros and NaN sigmas: not estimated)."""

    declination_deg: float = 0.0
    inclination_deg: float = 0.0
    intensity_pct: float = 0.0
    declination_sigma_deg: float = float("nan")
    inclination_sigma_deg: float = float("nan")
    intensity_sigma_pct: float = float("nan")
    estimated: tuple[str, ...] = ()
    not_estimated: tuple[tuple[str, str], ...] = ()  # (term, why)

    def apply(self, field_ned_mG: ArrayLike) -> Array:
        """The local field (N, 3) NED mG from the chart's."""
        return geomag.apply_anomaly(field_ned_mG, self.declination_deg, self.inclination_deg,
                                    self.intensity_pct)

    @property
    def values(self) -> Array:
        """(δD rad, δI rad, ε fraction): the joint fit's parameters."""
        return np.array([np.radians(self.declination_deg), np.radians(self.inclination_deg),
                         self.intensity_pct / 100.0])


def anomaly_result(values: Array, sigmas: Array, estimated: tuple[str, ...],
             not_estimated: tuple[tuple[str, str], ...]) -> FieldAnomaly:
    d, i, e = values
    sd, si, se = sigmas
    return FieldAnomaly(float(np.degrees(d)), float(np.degrees(i)), float(100.0 * e),
                        float(np.degrees(sd)), float(np.degrees(si)), float(100.0 * se),
                        estimated, not_estimated)


def _chart_angles(chart_ned_mG: Array) -> Array:
    """Declination, inclination (rad) and intensity (mG) of the chart field (N, 3): (3, N)."""
    h = np.hypot(chart_ned_mG[:, 0], chart_ned_mG[:, 1])
    return np.stack([np.arctan2(chart_ned_mG[:, 1], chart_ned_mG[:, 0]),
                     np.arctan2(chart_ned_mG[:, 2], h), np.hypot(h, chart_ned_mG[:, 2])])


def _field_and_derivatives(chart_angles: Array, values: Array, cols: list[int]) -> Array:
    """Local field and its derivatives by the anomalies ``cols`` of (δD, δI, ε), NED mG, as
    (1 + k, 3, N): the field first. ``chart_angles``: (3, N) of :func:`_chart_angles`."""
    d0, i0, f0 = chart_angles
    dd, di, eps = values
    f = f0 * (1.0 + eps)
    cd, sd, ci, si = np.cos(d0 + dd), np.sin(d0 + dd), np.cos(i0 + di), np.sin(i0 + di)
    out = np.empty((1 + len(cols), 3, len(f0)))
    out[0] = ci * cd * f, ci * sd * f, si * f
    for n, c in enumerate(cols, 1):
        if c == 0:  # ∂/∂δD
            out[n] = -ci * sd * f, ci * cd * f, np.zeros_like(f)
        elif c == 1:  # ∂/∂δI
            out[n] = -si * cd * f, -si * sd * f, ci * f
        else:  # ∂/∂ε
            out[n] = out[0] / (1.0 + eps)
    return out


@dataclass(frozen=True, eq=False)
class JointFit:
    fit: PoissonFit  # its covariance the Poisson terms' marginal, anomalies included
    anomaly: FieldAnomaly
    covariance: Array  # (12 + k, 12 + k): TERMS, then the estimated anomalies


def fit_joint(raw_mG: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike, yaw_rad: ArrayLike,
              chart_ned_mG: ArrayLike, *, estimate: tuple[str, ...],
              prior: Prior | None = None, known_scale: bool = False,
              chart_sigma: ArrayLike | None = None,
              not_estimated: tuple[tuple[str, str], ...] = (),
              motion: uncertainty.Motion | None = None) -> JointFit:
    """Poisson model and local-field anomalies ``estimate`` (names of ANOMALY_TERMS) from raw
    samples (N, 3) mG, the reference attitude (N,) rad and the chart field (N, 3) NED mG.
    ``motion``: the samples' times and the reference's errors; with it every covariance, the
    anomalies' whose σ the gate below judges included, is the honest one (uncertainty.py;
    the anomalies' counts a constant tilt bias, which one heading cannot tell from an
    inclination anomaly).

    ``chart_sigma``: the chart's own uncertainty (δD rad, δI rad, ε), the field model's error
    model. An anomaly the motion does not fix ``CHART_RATIO`` times better than that (or ten
    times better than its loose prior) is dropped and the fit repeated without it — the chart
    is then as good — with the reason in ``not_estimated``.
    """
    raw = np.asarray(raw_mG, dtype=float)
    roll, pitch, yaw = (np.asarray(a, dtype=float) for a in (roll_rad, pitch_rad, yaw_rad))
    chart = np.asarray(chart_ned_mG, dtype=float)
    chart_body = frames.earth_to_body(chart, roll, pitch, yaw)
    robust = fit_poisson(chart_body, raw, prior=prior)  # the start, and the weights
    use = robust.weights > 0
    # samples as columns, as in (8): raw (3, N), C^T (3, 3, N) NED -> body (eq. 4-5, once:
    # every pass rotates with it), the chart's angles (3, N), the weights (N,)
    everything = (np.ascontiguousarray(raw[use].T),
                  np.ascontiguousarray(frames.euler_to_dcm(roll[use], pitch[use], yaw[use])
                                       .transpose(2, 1, 0)),
                  _chart_angles(chart[use]), robust.weights[use])
    s_hat = robust.model.matrix.copy()  # (3, 4)
    var = robust.sigma_mG ** 2
    alpha = np.zeros(3)
    trace = np.zeros(12 + len(ANOMALY_TERMS))
    trace[[0, 5, 10]] = 1.0  # a + e + k
    scale_prec = 1.0 / SCALE_PINNED ** 2 if known_scale else 0.0
    trace_mean = float(np.trace(prior.model.soft_iron_F)) if prior is not None else 0.0

    def gauss_newton(samples: tuple[Array, ...], thin: float, cols: list[int]
                     ) -> tuple[Array, Array, Array]:
        """One step on ``samples`` (each standing for ``thin``): (x, cov, residuals (3, N))."""
        r, c_t, angles, w = samples
        k = len(cols)
        fields = _field_and_derivatives(angles, alpha, cols)  # (1 + k, 3, N) NED
        rotated = sum(c_t[:, j] * fields[:, None, j] for j in range(3))  # into the body
        t = rotated[0]  # T_i (3, N), with the local field
        kk = np.tensordot(np.eye(3) + s_hat[:, :3], rotated[1:], axes=(1, 1))  # K (3, k, N)
        delta = r - t  # Δ (6)
        # one Gram matrix of the rows [T; 1; K row 0; K row 1; K row 2] holds every block
        rows = np.concatenate([t, np.ones((1, t.shape[1])), kk.reshape(3 * k, -1)])
        rows_w = rows * (w * thin)
        gram, cross = rows_w @ rows.T, rows_w @ delta.T  # (4 + 3k)², (4 + 3k, 3)
        info, rhs = np.zeros((12 + k, 12 + k)), np.zeros(12 + k)
        for j in range(3):  # per axis j the blocks of [S row j | δα], over its noise
            own = [0, 1, 2, 3, *range(4 + j * k, 4 + (j + 1) * k)]
            m = gram[np.ix_(own, own)] / var[j]
            sl = slice(4 * j, 4 * j + 4)
            info[sl, sl], info[sl, 12:], info[12:, sl] = m[:4, :4], m[:4, 4:], m[4:, :4]
            info[12:, 12:] += m[4:, 4:]
            rhs[sl], rhs[12:] = cross[own[:4], j] / var[j], rhs[12:] + cross[own[4:], j] / var[j]
        # priors: the Poisson terms at the current calibration, the anomalies at the chart
        # (unknowns: S itself and the step δα, so the anomaly prior pulls on α̂ + δα)
        p_prec = np.concatenate([np.zeros(12) if prior is None else 1.0 / prior.sigma ** 2,
                                 1.0 / ANOMALY_PRIOR_SIGMA[cols] ** 2])
        tr = trace[:12 + k]
        info += np.diag(p_prec) + scale_prec * np.outer(tr, tr)
        if prior is not None:
            rhs[:12] += p_prec[:12] * prior.model.matrix.ravel()
        rhs[12:] -= p_prec[12:] * alpha[cols]
        rhs += scale_prec * tr * trace_mean
        cov = stable_inverse(info)
        x = cov @ rhs
        s = x[:12].reshape(3, 4)
        res = delta - s[:, :3] @ t - s[:, 3:] - np.tensordot(x[12:], kk, axes=(0, 1))
        nonlocal last_info
        last_info = info
        return x, cov, res

    last_info = np.zeros((0, 0))

    def honest(cols: list[int]) -> uncertainty.Honest | None:
        """The honest covariance at the solution (uncertainty.linear_fit_honest), on an even
        subsample of the samples used."""
        if motion is None:
            return None
        used = np.flatnonzero(use)
        pick, thin = uncertainty.thin_rows(len(used))
        r, c_t, angles = everything[0][:, pick], everything[1][..., pick], everything[2][:, pick]
        fields = _field_and_derivatives(angles, alpha, cols)
        rotated = sum(c_t[:, j] * fields[:, None, j] for j in range(3))
        t = rotated[0]
        kk = np.tensordot(np.eye(3) + s_hat[:, :3], rotated[1:], axes=(1, 1))  # (3, k, n)
        res = r - t - s_hat[:, :3] @ t - s_hat[:, 3:]
        k = len(cols)
        rows = np.zeros((len(pick), 3, 12 + k))
        for j in range(3):
            rows[:, j, 4 * j:4 * j + 3] = t.T
            rows[:, j, 4 * j + 3] = 1.0
            rows[:, j, 12:] = kk[j].T
        pi = np.concatenate([np.zeros(12) if prior is None else 1.0 / prior.sigma ** 2,
                             1.0 / ANOMALY_PRIOR_SIGMA[cols] ** 2])
        spread = np.concatenate([np.full(12, np.inf) if prior is None else prior.real_spread,
                                 ANOMALY_PRIOR_SIGMA[cols]])
        return uncertainty.linear_fit_honest(motion, rows, used[pick], thin, res.T,
                                             np.eye(3) + s_hat[:, :3], np.sqrt(var), last_info,
                                             pi, spread)

    def advance(samples: tuple[Array, ...], thin: float, cols: list[int]
                ) -> tuple[bool, Array, Array]:
        """Take one step: (settled?, covariance, residuals)."""
        nonlocal s_hat, var
        x, cov, res = gauss_newton(samples, thin, cols)
        s_hat = x[:12].reshape(3, 4)
        alpha[cols] += x[12:]
        w = samples[3]
        var = np.maximum(np.einsum("in,in->i", res * w, res) / max(w.sum() - 4, 1), 1e-6)
        return bool(np.all(np.abs(x[12:]) < CONVERGED * np.sqrt(np.diag(cov)[12:]))), cov, res

    step = max(1, len(everything[3]) // JOINT_SAMPLES)
    subsample = tuple(np.ascontiguousarray(a[..., ::step]) for a in everything)
    while estimate:
        cols = [ANOMALY_TERMS.index(n) for n in estimate]
        for _ in range(ITERATIONS):  # on an even subsample until the anomalies settle
            settled, cov, res = advance(subsample, float(step), cols)
            if settled:
                break
        if step > 1:  # then once on every sample
            _, cov, res = advance(everything, 1.0, cols)
        fair = honest(cols)
        anomaly_cov = cov if fair is None else fair.anomaly_covariance
        if fair is not None:
            cov = fair.covariance
        sigma = np.full(3, np.nan)
        sigma[cols] = np.sqrt(np.diag(anomaly_cov)[12:])
        unseen = unseen_anomalies(estimate, alpha, sigma, chart_sigma)
        if not unseen:
            rms = float(np.sqrt(np.mean(np.sum(res ** 2, axis=0))))
            fit = PoissonFit(PoissonModel.from_matrix(s_hat), cov[:12, :12], np.sqrt(var), rms,
                             robust.weights, robust.outliers, prior, honest=fair)
            return JointFit(fit, anomaly_result(alpha, sigma, estimate, not_estimated), cov)
        # the chart for those, and the rest again from here (a warm start: a pass or two)
        alpha[[ANOMALY_TERMS.index(n) for n in unseen]] = 0.0
        estimate = tuple(n for n in estimate if n not in unseen)
        not_estimated = not_estimated + tuple(unseen.items())
    if motion is not None:  # no anomaly taken: the Poisson fit against the chart, honest
        robust = made_honest(robust, chart_body, raw, motion)
    return JointFit(robust, anomaly_result(np.zeros(3), np.full(3, np.nan), (), not_estimated),
                    robust.covariance)


def vehicle_model(model: PoissonModel, declination_anomaly_deg: float) -> PoissonModel:
    """The model to write to ArduPilot, which turns the compass true with *its* declination
    (COMPASS_DEC, from the chart): the joint fit's corrected field turned about the body's z by
    −δD, so that its heading is the chart's magnetic heading — ``B_v = R_z(−δD) B̂``, i.e.
    ``I + F_v = (I + F) R_z(δD)``, ``M_v = M``. The companion's own outputs keep the local
    model and the local declination; on a level hull both give the same true heading."""
    if declination_anomaly_deg == 0.0:
        return model
    d = np.radians(declination_anomaly_deg)
    rz = np.array([[np.cos(d), -np.sin(d), 0.0], [np.sin(d), np.cos(d), 0.0], [0.0, 0.0, 1.0]])
    return PoissonModel(model.gain @ rz - np.eye(3), model.hard_iron_mG.copy())


def unseen_anomalies(estimate: tuple[str, ...], values: Array, sigma: Array,
                     chart_sigma: ArrayLike | None) -> dict[str, str]:
    """The anomalies of ``estimate`` (values and σ (3,)) not to be taken, and why: the data must
    fix one ten times better than the loose prior and CHART_RATIO times better than the chart's
    own σ, and find it SIGNIFICANT σ away from the chart (else the chart, which the data do not
    contradict, is kept: an anomaly is not invented, and its noise costs nothing)."""
    bar = OBSERVED_RATIO * ANOMALY_PRIOR_SIGMA
    if chart_sigma is not None:
        bar = np.minimum(bar, np.asarray(chart_sigma, float) / CHART_RATIO)
    out = {}
    for n in estimate:
        c = ANOMALY_TERMS.index(n)
        if not sigma[c] < bar[c]:
            out[n] = (f"the motion fixes it no better than the chart (σ {_in_units(c, sigma[c])} "
                      f"against the chart's {_in_units(c, bar[c] * CHART_RATIO)})"
                      if chart_sigma is not None else "the motion does not show it")
        elif abs(values[c]) < SIGNIFICANT * sigma[c]:
            out[n] = (f"consistent with the chart ({_in_units(c, values[c], '+')} ± "
                      f"{_in_units(c, sigma[c])}): the chart is kept")
    return out


def _in_units(col: int, value: float, sign: str = "") -> str:
    return f"{100.0 * value:{sign}.2f} %" if col == 2 else f"{np.degrees(value):{sign}.3f}°"


def combine(anomalies: list[FieldAnomaly]) -> FieldAnomaly:
    """One local field from several compasses' estimates: per term the inverse-variance mean,
    with the smallest single σ (the compasses share the reference heading, so their errors are
    not independent and the √n of independent estimates is not claimed)."""
    if len(anomalies) == 1:
        return anomalies[0]
    out: dict[str, float] = {}
    estimated = tuple(n for n in ANOMALY_TERMS if any(n in a.estimated for a in anomalies))
    for name, unit in zip(ANOMALY_TERMS, ("deg", "deg", "pct")):
        have = [a for a in anomalies if name in a.estimated]
        if not have:
            continue
        v = np.array([getattr(a, f"{name}_{unit}") for a in have])
        sd = np.array([getattr(a, f"{name}_sigma_{unit}") for a in have])
        out[f"{name}_{unit}"] = float(np.sum(v / sd ** 2) / np.sum(1.0 / sd ** 2))
        out[f"{name}_sigma_{unit}"] = float(sd.min())
    why = {n: w for a in anomalies for n, w in a.not_estimated if n not in estimated}
    return FieldAnomaly(**out, estimated=estimated, not_estimated=tuple(why.items()))


def estimable_anomalies(measured_heading: bool, circular: bool, known_scale: bool
                        ) -> tuple[tuple[str, ...], tuple[tuple[str, str], ...]]:
    """Which anomalies a reference allows, and why the others are not estimated."""
    if circular:
        why = "the reference heading is the compass's own"
        return (), tuple((n, why) for n in ANOMALY_TERMS)
    names, why = [], []
    if measured_heading:
        names.append("declination")
    else:
        why.append(("declination", "no true-heading reference: the chart's declination is kept"))
    names.append("inclination")
    if known_scale:
        names.append("intensity")
    else:
        why.append(("intensity", "not separable from the magnetometer's overall gain with the "
                    "ship's iron; give --known-scale to trust that gain"))
    return tuple(names), tuple(why)


@dataclass(frozen=True, eq=False)
class MeasuredField:
    """Heading-errors paper (1)-(3) per sample, after compensation, with predicted 1σ errors."""

    total_mG: Array  # (N,) T (1)
    horizontal_mG: Array  # (N,) H (2)
    vertical_mG: Array  # (N,) η (2), positive down
    inclination_deg: Array  # (N,) θ (2)
    declination_deg: Array  # (N,) true heading of the reference − magnetic heading; NaN without
    total_sigma_mG: Array
    horizontal_sigma_mG: Array
    vertical_sigma_mG: Array
    inclination_sigma_deg: Array
    declination_sigma_deg: Array


def measured_field(body_mG: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike,
                   true_heading_rad: ArrayLike | None, *, sigma_k_mG: float,
                   sigma_B_deg: float, sigma_reference_deg: float = 0.0) -> MeasuredField:
    """T, H, η, θ and the declination of compensated body fields (N, 3) mG at the given roll
    and pitch (N,) rad; ``true_heading_rad`` (N,) the reference's true heading, or None."""
    b = np.atleast_2d(np.asarray(body_mG, dtype=float))
    roll, pitch = np.asarray(roll_rad, float), np.asarray(pitch_rad, float)
    lvl = frames.euler_to_dcm(roll, pitch, np.zeros_like(roll))
    h = np.einsum("nij,nj->ni", lvl, b)  # levelled: x north-ish, z down
    total = np.linalg.norm(b, axis=1)  # (1)
    horizontal = np.hypot(h[:, 0], h[:, 1])
    vertical = h[:, 2]
    theta = np.arctan2(vertical, horizontal)  # (2)
    psi = frames.heading(b, roll, pitch)  # (3)
    sb = np.radians(sigma_B_deg)
    s_theta_k2 = (sigma_k_mG / total) ** 2 * (np.cos(theta) ** 2
                                              + np.sin(theta) ** 2 * np.sin(psi) ** 2)  # (6)
    sigma_psi = np.sqrt((sigma_k_mG / horizontal) ** 2 + (sb * np.tan(theta)) ** 2)  # (17)
    if true_heading_rad is None:
        decl = np.full(len(b), np.nan)
        s_decl = np.full(len(b), np.nan)
    else:
        decl = np.degrees(frames.wrap_pi(np.asarray(true_heading_rad, float) - psi))
        s_decl = np.hypot(np.degrees(sigma_psi), sigma_reference_deg)
    return MeasuredField(
        total, horizontal, vertical, np.degrees(theta), decl,
        np.full(len(b), float(sigma_k_mG)),  # (6): σT = σk
        np.sqrt(sigma_k_mG ** 2 + (vertical * sb) ** 2),  # (6) and (13): σH = η σB
        np.sqrt(sigma_k_mG ** 2 + (horizontal * sb) ** 2),  # (6) and (13): ση = H σB
        np.degrees(np.sqrt(s_theta_k2 + sb ** 2)),  # (6) and (13): σθ = σB
        s_decl)


__all__ = ["ANOMALY_TERMS", "FieldAnomaly", "JointFit", "MeasuredField", "TERMS", "anomaly_result",
           "combine", "estimable_anomalies", "fit_joint", "measured_field", "unseen_anomalies",
           "vehicle_model"]

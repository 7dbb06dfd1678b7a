"""Yaw-free solve of the Poisson model: only the vertical and the World Magnetic Model.

When no heading reference can be trusted (ArduPilot's EKF yaw comes from the compass being
calibrated), roll and pitch still are: per sample the corrected field
``b_i = G (r_i − m)``, ``G = (I + F)⁻¹``, ``m = M`` (vessel paper (5) solved for the field),
levelled by the sample's roll and pitch, ``h_i = L_i b_i``, must show the model's vertical
component and horizontal intensity (heading-errors paper (2)):

    h_iz = Z_i,        sqrt(h_ix² + h_iy²) = H_i

Nonlinear least squares on the 12 terms (scipy ``least_squares``, analytic Jacobian, soft-L1
loss against interference spikes), started from a sphere fit. A rotation of the body field
about the vertical changes ``h_iz`` only through the tilt, so with rolling it is determined, and
on a level hull it is not: the fit's covariance says how well, and :mod:`observability` turns
that into the heading error to expect.

The local field (:mod:`localfield`): with no heading, the declination cannot be seen at all;
the inclination anomaly δI moves the targets, ``Z' = T sin(θ + δI)``, ``H' = T cos(θ + δI)``,
and is told from soft iron only by the tilt (on a level hull ``G = diag(s, s, t)`` absorbs it);
the intensity ε scales both and is the gain itself unless the user vouches for that (the trace
of F = G⁻¹ − I then held at the current calibration's, as in the attitude-referenced fit). Both are extra parameters of the same solve.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.estimation.fit import FitError, PoissonFit, Prior, stable_inverse
from companion.estimation.localfield import (ANOMALY_PRIOR_SIGMA, ANOMALY_TERMS, SCALE_PINNED,
                                             JointFit, anomaly_result, unseen_anomalies)
from companion.model import PoissonModel

Array = NDArray[np.float64]
MAX_SAMPLES = 30_000  # evenly thinned beyond this: the solve is O(N) per iteration


def _sphere_start(raw: Array, total_mG: float) -> tuple[Array, Array]:
    """G = I · |B| / radius and m = centre of the best sphere through the samples."""
    a = np.hstack([2.0 * raw, np.ones((len(raw), 1))])
    sol, *_ = np.linalg.lstsq(a, np.sum(raw ** 2, axis=1), rcond=None)
    m = sol[:3]
    radius = float(np.sqrt(max(sol[3] + m @ m, 1e-9)))
    return np.eye(3) * total_mG / radius, m


def _residuals(p: Array, raw: Array, lvl: Array, z: Array, h: Array, scale: float
               ) -> tuple[Array, Array, Array, Array]:
    """Residuals (2N,) in units of the sample noise, their Jacobian (2N, 12), and the noise
    gains (N,) of the vertical and horizontal residuals.

    Each residual is divided by how much of the sample's magnetometer noise it carries (the
    norm of the row of L G that makes it): otherwise the fit would shrink an axis the motion
    does not excite, since a smaller gain shrinks the noise too (errors in variables), and
    least squares would take that for a better fit.
    """
    g, m = p[:9].reshape(3, 3), p[9:]
    d = raw - m  # (N, 3)
    lg = np.einsum("nij,jk->nik", lvl, g)  # L G (N, 3, 3)
    hv = np.einsum("nik,nk->ni", lg, d)  # levelled corrected field
    hh = np.maximum(np.hypot(hv[:, 0], hv[:, 1]), 1e-9)
    ux, uy = hv[:, 0] / hh, hv[:, 1] / hh
    c = ux[:, None] * lvl[:, 0] + uy[:, None] * lvl[:, 1]  # (N, 3): horizontal direction, L
    vz, vh = lg[:, 2], c @ g
    sz = np.maximum(np.linalg.norm(vz, axis=1), 1e-6)
    sh = np.maximum(np.linalg.norm(vh, axis=1), 1e-6)
    fz, fh = hv[:, 2] - z, hh - h
    res = scale * np.concatenate([fz / sz, fh / sh])
    # d f / dG_kl = L[:, k] d_l ;  d f / dm = −L G   (f the unnormalised residual)
    dg = lvl[:, :, :, None] * d[:, None, None, :]  # (N, 3 out, 3 k, 3 l)
    jz = np.concatenate([dg[:, 2].reshape(-1, 9), -lg[:, 2]], axis=1)
    dgh = ux[:, None, None] * dg[:, 0] + uy[:, None, None] * dg[:, 1]
    jh = np.concatenate([dgh.reshape(-1, 9), -(ux[:, None] * lg[:, 0] + uy[:, None] * lg[:, 1])],
                        axis=1)
    # d σ / dG_kl = v_l a_k / σ with v = a G (a = L_z for the vertical, c for the horizontal)
    dsz = np.concatenate([(lvl[:, 2, :, None] * vz[:, None, :]).reshape(-1, 9) / sz[:, None],
                          np.zeros((len(z), 3))], axis=1)
    dsh = np.concatenate([(c[:, :, None] * vh[:, None, :]).reshape(-1, 9) / sh[:, None],
                          np.zeros((len(h), 3))], axis=1)
    jz = (jz - (fz / sz)[:, None] * dsz) / sz[:, None]
    jh = (jh - (fh / sh)[:, None] * dsh) / sh[:, None]
    return res, scale * np.vstack([jz, jh]), sz, sh


def _to_poisson_covariance(g: Array, cov_p: Array) -> Array:
    """Covariance of S = [F | M] (row-major, 12) from that of (G, m): F = G⁻¹ − I, M = m."""
    gi = np.linalg.inv(g)
    jac = np.zeros((12, 12))
    for k in range(3):
        for l in range(3):
            e = np.zeros((3, 3))
            e[k, l] = 1.0
            df = -gi @ e @ gi
            for r in range(3):
                jac[4 * r:4 * r + 3, 3 * k + l] = df[r]
    for r in range(3):
        jac[4 * r + 3, 9 + r] = 1.0
    return jac @ cov_p @ jac.T


def _targets(z: Array, h: Array, alpha: Array, cols: list[int]) -> tuple[Array, Array, Array]:
    """Vertical and horizontal targets under the anomalies (δI, ε) in ``cols`` of α, and their
    derivatives (2, N, k) by those anomalies."""
    total, incl = np.hypot(z, h), np.arctan2(z, h)
    d_incl, eps = alpha[1], alpha[2]
    zt = total * (1 + eps) * np.sin(incl + d_incl)
    ht = total * (1 + eps) * np.cos(incl + d_incl)
    deriv = {1: (ht, -zt), 2: (zt / (1 + eps), ht / (1 + eps))}  # ∂(Z', H')/∂δI, ∂/∂ε
    d = np.zeros((2, len(z), len(cols)))
    for n, c in enumerate(cols):
        d[0, :, n], d[1, :, n] = deriv[c]
    return zt, ht, d


def fit_yaw_free(raw_mG: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike,
                 field_ned_mG: ArrayLike, *, start: PoissonModel | None = None,
                 noise_mG: float = 2.0, prior: Prior | None = None) -> PoissonFit:
    """Fit the Poisson model from raw samples (N, 3) mG, roll and pitch (N,) rad and the model
    field (N, 3) NED mG at each sample, without any heading."""
    return fit_yaw_free_joint(raw_mG, roll_rad, pitch_rad, field_ned_mG, start=start,
                              noise_mG=noise_mG, prior=prior).fit


def fit_yaw_free_joint(raw_mG: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike,
                       field_ned_mG: ArrayLike, *, start: PoissonModel | None = None,
                       noise_mG: float = 2.0, prior: Prior | None = None,
                       estimate: tuple[str, ...] = (), known_scale: bool = False,
                       chart_sigma: ArrayLike | None = None,
                       not_estimated: tuple[tuple[str, str], ...] = ()) -> JointFit:
    """:func:`fit_yaw_free` with the local field's inclination and intensity anomalies
    ``estimate`` (names of ANOMALY_TERMS, declination excluded: no heading shows it) solved
    together; what the motion does not fix better than the chart is dropped (as
    :func:`localfield.fit_joint`)."""
    if "declination" in estimate:
        raise ValueError("the yaw-free solve cannot see the declination")
    raw = np.asarray(raw_mG, dtype=float)
    roll, pitch = np.asarray(roll_rad, float), np.asarray(pitch_rad, float)
    ned = np.asarray(field_ned_mG, dtype=float)
    good = np.all(np.isfinite(raw), 1) & np.isfinite(roll) & np.isfinite(pitch)
    if np.count_nonzero(good) < 12:
        raise FitError(f"{np.count_nonzero(good)} samples: the yaw-free fit needs at least 12")
    idx = np.flatnonzero(good)
    idx = idx[:: max(1, len(idx) // MAX_SAMPLES)]
    r, lvl = raw[idx], frames.euler_to_dcm(roll[idx], pitch[idx], np.zeros(len(idx)))
    z, h = ned[idx, 2], np.hypot(ned[idx, 0], ned[idx, 1])
    if start is None:
        g0, m0 = _sphere_start(r, float(np.median(np.linalg.norm(ned[idx], axis=1))))
    else:
        g0, m0 = np.linalg.inv(start.gain), start.hard_iron_mG
    cols = [ANOMALY_TERMS.index(n) for n in estimate]
    k = len(cols)
    p0 = np.concatenate([g0.ravel(), m0, np.zeros(k)])
    scale = 1.0 / noise_mG
    if prior is not None:  # the current calibration, in (G, m): loose, for what data miss
        mean = np.concatenate([np.linalg.inv(prior.model.gain).ravel(), prior.model.hard_iron_mG,
                               np.zeros(k)])
        sd = prior.sigma.reshape(3, 4)  # G = (I+F)⁻¹ moves as −F: same spread, to first order
        p_sd = np.concatenate([sd[:, :3].ravel(), sd[:, 3], ANOMALY_PRIOR_SIGMA[cols]])
    else:
        mean = p0
        p_sd = np.concatenate([np.full(12, np.inf), ANOMALY_PRIOR_SIGMA[cols]])
    thin = len(np.flatnonzero(good)) / len(idx)  # every sample kept stands for this many
    p_w = 1.0 / (p_sd * np.sqrt(thin))  # the prior against the thinned data, fairly weighted
    # the overall gain, held when the user vouches for it: trace F = trace G⁻¹ − 3
    trace_w = 1.0 / (SCALE_PINNED * np.sqrt(thin)) if known_scale else 0.0
    trace_mean = float(np.trace(prior.model.soft_iron_F)) if prior is not None else 0.0

    def trace_residual(p: Array) -> tuple[float, Array]:
        gi = np.linalg.inv(p[:9].reshape(3, 3))
        row = np.zeros(12 + k)
        row[:9] = -(gi @ gi).T.ravel()  # d trace(G⁻¹) / dG
        return trace_w * (np.trace(gi) - 3.0 - trace_mean), trace_w * row

    def residuals(p: Array, scale: float) -> tuple[Array, Array]:
        alpha = np.zeros(3)
        alpha[cols] = p[12:]
        zt, ht, d = _targets(z, h, alpha, cols)
        res, j, sz, sh = _residuals(p[:12], r, lvl, zt, ht, scale)
        ja = -scale * np.concatenate([d[0] / sz[:, None], d[1] / sh[:, None]])
        return res, np.hstack([j, ja])

    from scipy.optimize import least_squares  # half a second to import: only when needed

    def fun(p: Array) -> Array:
        return np.concatenate([residuals(p, scale)[0], p_w * (p - mean), [trace_residual(p)[0]]])

    def jac(p: Array) -> Array:
        return np.vstack([residuals(p, scale)[1], np.diag(p_w), trace_residual(p)[1]])

    sol = least_squares(fun, p0, jac=jac, loss="soft_l1", f_scale=3.0, x_scale="jac",
                        max_nfev=100)
    res, j = residuals(sol.x, 1.0)  # in mG of sample noise
    n = len(idx)
    mad = 1.4826 * np.median(np.abs(res.reshape(2, n)), axis=1)
    sig = np.maximum(mad, 1e-3)
    inlier = np.abs(res.reshape(2, n)) <= 6.0 * sig[:, None]
    keep = inlier.all(axis=0)
    jw = np.vstack([j[:n][keep] / sig[0], j[n:][keep] / sig[1]])
    trace_row = trace_residual(sol.x)[1] * np.sqrt(thin)
    cov_p = stable_inverse(jw.T @ jw * thin + np.diag(1.0 / p_sd ** 2)
                           + np.outer(trace_row, trace_row))
    g, m = sol.x[:9].reshape(3, 3), sol.x[9:12]
    if not np.all(np.isfinite(sol.x)) or np.linalg.det(g) <= 0:
        raise FitError("the yaw-free solve did not converge to a usable model")
    model = PoissonModel(np.linalg.inv(g) - np.eye(3), m.copy())
    weights = np.zeros(len(raw))
    weights[idx[keep]] = 1.0
    if thin > 1.0:
        weights[good] = 1.0  # all samples stand behind the thinned fit
    rms = float(np.sqrt(np.mean(np.sum(res.reshape(2, n)[:, keep] ** 2, axis=0))))
    fit = PoissonFit(model, _to_poisson_covariance(g, cov_p[:12, :12]),
                     np.array([sig[1], sig[1], sig[0]]), rms, weights,
                     int(np.count_nonzero(~keep)), prior)
    alpha, sigma = np.zeros(3), np.full(3, np.nan)
    alpha[cols], sigma[cols] = sol.x[12:], np.sqrt(np.diag(cov_p)[12:])
    unseen = unseen_anomalies(estimate, alpha, sigma, chart_sigma)
    if unseen:
        return fit_yaw_free_joint(raw_mG, roll_rad, pitch_rad, field_ned_mG, start=start,
                                  noise_mG=noise_mG, prior=prior, known_scale=known_scale,
                                  estimate=tuple(e for e in estimate if e not in unseen),
                                  chart_sigma=chart_sigma,
                                  not_estimated=not_estimated + tuple(unseen.items()))
    return JointFit(fit, anomaly_result(alpha, sigma, estimate, not_estimated), cov_p)

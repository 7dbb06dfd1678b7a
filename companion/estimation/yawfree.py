"""Yaw-free solve of the Poisson model: only the vertical and the World Magnetic Model.

When no heading reference can be trusted (ArduPilot's EKF yaw comes from the compass being
calibrated), roll and pitch still are: per sample the corrected field
``b_i = G (r_i − m)``, ``G = (I + F)⁻¹``, ``m = M`` (vessel paper (5) solved for the field),
levelled by the sample's roll and pitch, ``h_i = L_i b_i``, must show the model's vertical
component and horizontal intensity (heading-errors paper (2)):

    h_iz = Z_i,        sqrt(h_ix² + h_iy²) = H_i

Nonlinear least squares on the 12 terms p = (G, m), started from a sphere fit (or the caller's
model). Each residual is divided by the noise gain of the row of ``L_i G`` that makes it (errors
in variables, see :func:`_evaluate`). The soft-L1 loss ``ρ(r) = 2f² (√(1 + (r/f)²) − 1)`` is
taken over every row: the samples' (against interference spikes) and the beliefs' (the loose
prior about the current calibration and, when held, the overall gain). Robust Gauss-Newton on
the normal equations, which are only (12 + k)²:

    (Jᵀ W_c J + λ D) δp = −Jᵀ W_g r,        W_g = diag 1 / √(1 + (r/f)²)

with the loss's gradient weights W_g (iteratively reweighted least squares: where the step
vanishes, so does the gradient of Σρ) and curvature weights W_c: on the far part of the way, on
an even subsample, W_g again (a majorizer of the loss: safe from a poor start, a prior far off
included); from near, on every sample, the loss's own ``(1 + (r/f)²)^(−3/2)`` (Newton's: a few
passes). ``λ D`` is Levenberg-Marquardt's damping (D the diagonal of the matrix, λ by
Nielsen's rule); the passes end when the next step would be shorter than CONVERGED standard
errors.

A rotation of the body field about the vertical changes ``h_iz`` only through the tilt, so with
rolling it is determined, and on a level hull it is not: the fit's covariance says how well,
and :mod:`observability` turns that into the heading error to expect.

The local field (:mod:`localfield`): with no heading, the declination cannot be seen at all;
the inclination anomaly δI moves the targets, ``Z' = T sin(θ + δI)``, ``H' = T cos(θ + δI)``,
and is told from soft iron only by the tilt (on a level hull ``G = diag(s, s, t)`` absorbs it);
the intensity ε scales both and is the gain itself unless the user vouches for that (the trace
of F = G⁻¹ − I then held at the current calibration's, as in the attitude-referenced fit).
Both are extra parameters of the same solve; one the motion does not fix is dropped and the
solve continued from where it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.estimation import uncertainty
from companion.estimation.fit import (MAD_TO_SIGMA, FitError, PoissonFit, Prior,
                                      stable_inverse)
from companion.estimation.localfield import (ANOMALY_PRIOR_SIGMA, ANOMALY_TERMS,
                                             FREE_PRIOR_SIGMA, SCALE_PINNED, JointFit,
                                             anomaly_result, unseen_anomalies)
from companion.model import PoissonModel

Array = NDArray[np.float64]
MAX_SAMPLES = 30_000  # evenly thinned beyond this: the solve is O(N) per iteration
LOSS_SCALE = 3.0  # f of the soft-L1 loss, in units of the sample noise
SOLVE_SAMPLES = 5_000  # the passes run on an even subsample of this many first, then on all
ITERATIONS = 100  # damped Gauss-Newton passes at most (most solves take under twenty)
CONVERGED = 1e-2  # a step shorter than this in standard errors, √(δpᵀ Jᵀ W_c J δp), ends them
DAMPING = (1e-3, 1e-6)  # the first λ (relative to the diagonal): from the start, from near
MAX_DAMPING = 1e12  # λ beyond which no step lowers the cost: the solve ends there
REJECT_SIGMA = 6.0  # a residual beyond this many robust σ is an outlier in the covariance


def _sphere_start(raw: Array, total_mG: float) -> tuple[Array, Array]:
    """G = I · |B| / radius and m = centre of the best sphere through the samples."""
    a = np.hstack([2.0 * raw, np.ones((len(raw), 1))])
    sol, *_ = np.linalg.lstsq(a, np.sum(raw ** 2, axis=1), rcond=None)
    m = sol[:3]
    radius = float(np.sqrt(max(sol[3] + m @ m, 1e-9)))
    return np.eye(3) * total_mG / radius, m


@dataclass(frozen=True, eq=False)
class _Samples:
    """The samples of a solve, one contiguous (N,) row per component."""

    raw: Array  # (3, N) raw field, body FRD, mG
    level: Array  # (3, 3, N) levelling rotations L_i (body → level, no yaw), element [j, k]
    z: Array  # (N,) chart vertical, mG
    h: Array  # (N,) chart horizontal intensity, mG

    def __len__(self) -> int:
        return self.raw.shape[1]

    def every(self, step: int) -> "_Samples":
        """An even subsample, contiguous."""
        return _Samples(*(np.ascontiguousarray(a[..., ::step])
                          for a in (self.raw, self.level, self.z, self.h)))


def _targets(s: _Samples, alpha: Array, cols: list[int]) -> tuple[Array, Array, Array]:
    """Vertical and horizontal targets (N,) under the anomalies (δI, ε) in ``cols`` of α,
    ``Z' = (1 + ε) T sin(θ + δI)``, ``H' = (1 + ε) T cos(θ + δI)``, and their derivatives
    (2, k, N) by those anomalies."""
    d_incl, eps = alpha[1], alpha[2]
    cos, sin = (1.0 + eps) * np.cos(d_incl), (1.0 + eps) * np.sin(d_incl)
    zt, ht = cos * s.z + sin * s.h, cos * s.h - sin * s.z
    deriv = np.empty((2, len(cols), len(s)))
    for n, c in enumerate(cols):
        if c == 1:  # ∂(Z', H')/∂δI
            deriv[0, n], deriv[1, n] = ht, -zt
        else:  # ∂(Z', H')/∂ε
            deriv[0, n], deriv[1, n] = zt / (1.0 + eps), ht / (1.0 + eps)
    return zt, ht, deriv


def _evaluate(p: Array, s: _Samples, cols: list[int], scale: float) -> tuple[Array, Array]:
    """Residuals (2N,) [vertical; horizontal] in units of the sample noise (``scale`` = 1 /
    noise mG), and their Jacobian by p (12 + k, 2N), one row per parameter.

    Each residual f is divided by how much of the sample's magnetometer noise it carries, the
    norm σ = |v| of the row v of L G that makes it: otherwise the fit would shrink an axis the
    motion does not excite, since a smaller gain shrinks the noise too (errors in variables),
    and least squares would take that for a better fit. For the vertical ``v = L_z G``; for
    the horizontal ``v = c G``, c = u L the horizontal direction u = (h_x, h_y) / H of the
    sample in the body, which turns with p as ``δc = c⊥ (c⊥ δG d − v⊥ δm) / H`` (c⊥ = u⊥ L,
    v⊥ = c⊥ G). With ``a`` = L_z or c:

        ∂f/∂G_kl = a_k d_l,  ∂f/∂m = −v,  ∂σ/∂G_kl = a_k v_l / σ (+ κ c⊥_k d_l),
        ∂σ/∂m = (−κ v⊥),  κ = v·v⊥ / (σ H)         (the terms in brackets: horizontal only)
    """
    g, m = p[:9].reshape(3, 3), p[9:12]
    alpha = np.zeros(3)
    alpha[cols] = p[12:]
    zt, ht, d_target = _targets(s, alpha, cols)
    lv = s.level
    d = s.raw - m[:, None]  # (3, N)
    b = g @ d  # the corrected field
    hv = lv[:, 0] * b[0] + lv[:, 1] * b[1] + lv[:, 2] * b[2]  # levelled: L b (3, N)
    hh = np.maximum(np.sqrt(hv[0] ** 2 + hv[1] ** 2), 1e-9)
    ux, uy = hv[0] / hh, hv[1] / hh
    c = ux * lv[0] + uy * lv[1]  # (3, N)
    vz, vh = g.T @ lv[2], g.T @ c
    sz = np.maximum(np.sqrt(vz[0] ** 2 + vz[1] ** 2 + vz[2] ** 2), 1e-6)
    sh = np.maximum(np.sqrt(vh[0] ** 2 + vh[1] ** 2 + vh[2] ** 2), 1e-6)
    fz, fh = hv[2] - zt, hh - ht
    n = len(s)
    gz, gh = scale / sz, scale / sh
    res = np.empty(2 * n)
    res[:n], res[n:] = gz * fz, gh * fh
    c_perp = ux * lv[1] - uy * lv[0]
    v_perp = g.T @ c_perp
    beta = -(fh / sh) * (vh[0] * v_perp[0] + vh[1] * v_perp[1] + vh[2] * v_perp[2]) / (sh * hh)
    qz = (d - (fz / sz ** 2) * vz) * gz  # ∂(f/σ)/∂G = a ⊗ q / σ (the vertical's)
    qh = (d - (fh / sh ** 2) * vh) * gh
    jac = np.empty((12 + len(cols), 2 * n))
    jac[:9, :n] = (lv[2][:, None, :] * qz[None, :, :]).reshape(9, n)
    jac[:9, n:] = (c[:, None, :] * qh[None, :, :]
                   + c_perp[:, None, :] * ((beta * gh) * d)[None, :, :]).reshape(9, n)
    jac[9:12, :n] = -vz * gz
    jac[9:12, n:] = -(vh + beta * v_perp) * gh
    jac[12:, :n] = -d_target[0] * gz
    jac[12:, n:] = -d_target[1] * gh
    return res, jac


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


@dataclass(frozen=True, eq=False)
class _Beliefs:
    """What the solve holds besides the samples: the prior's rows ``p_w (p − mean)`` and the
    overall gain's row ``trace_w (trace G⁻¹ − 3 − trace_mean)``."""

    mean: Array  # (12 + k,)
    p_w: Array  # (12 + k,) 1 / σ, 0 for none
    trace_w: float  # 0: the gain is free
    trace_mean: float

    def rows(self, p: Array) -> tuple[Array, Array]:
        """Their residuals (13 + k,) and Jacobian (12 + k, 13 + k), one row per parameter."""
        gi = np.linalg.inv(p[:9].reshape(3, 3))
        jac = np.zeros((len(p), len(p) + 1))
        jac[:, :-1] = np.diag(self.p_w)
        jac[:9, -1] = -self.trace_w * (gi @ gi).T.ravel()  # d trace(G⁻¹) / dG
        res = np.append(self.p_w * (p - self.mean),
                        self.trace_w * (np.trace(gi) - 3.0 - self.trace_mean))
        return res, jac


def _loss(res: Array) -> tuple[float, Array, Array]:
    """The soft-L1 loss Σ ρ(r), ρ(r) = 2f² (√(1 + (r/f)²) − 1) (≈ r² for |r| ≪ f), the
    weights of its gradient, ρ'(r) / 2r = 1/√(1 + (r/f)²) (iteratively reweighted least
    squares'), and those of its curvature along r, ρ''(r) / 2 = (1 + (r/f)²)^(−3/2) (with
    them the step is Newton's for the loss, not a slower reweighting)."""
    z = 1.0 + (res / LOSS_SCALE) ** 2
    root = np.sqrt(z)
    return float(2.0 * LOSS_SCALE ** 2 * np.sum(root - 1.0)), 1.0 / root, 1.0 / (z * root)


@dataclass(frozen=True, eq=False)
class _Point:
    """A point p of the solve: the samples' rows (each standing for ``weight``) and the
    beliefs', the robust cost, and the normal equations there (``newton``: with the loss's
    curvature, else with the reweighting's)."""

    p: Array
    res: Array  # (2N,) and jac (12 + k, 2N): as :func:`_evaluate`
    jac: Array
    cost: float  # Σρ
    normal: Array  # (12 + k, 12 + k) Jᵀ W_c J
    gradient: Array  # (12 + k,) Jᵀ W_g r, half the cost's

    @classmethod
    def at(cls, p: Array, s: _Samples, cols: list[int], scale: float, beliefs: _Beliefs,
           weight: float, newton: bool) -> "_Point":
        res, jac = _evaluate(p, s, cols, scale)
        b_res, b_jac = beliefs.rows(p)
        loss, w_grad, w_curv = _loss(res)
        b_loss, b_grad, b_curv = _loss(b_res)
        if not newton:
            w_curv, b_curv = w_grad, b_grad
        normal = weight * ((jac * w_curv) @ jac.T) + (b_jac * b_curv) @ b_jac.T
        gradient = weight * (jac @ (w_grad * res)) + b_jac @ (b_grad * b_res)
        return cls(p, res, jac, weight * loss + b_loss, normal, gradient)


def _try(p: Array, s: _Samples, cols: list[int], scale: float, beliefs: _Beliefs,
         weight: float, newton: bool) -> _Point | None:
    """The point p, or None where the model is no model (a singular G, overflow)."""
    with np.errstate(all="ignore"):
        try:
            there = _Point.at(p, s, cols, scale, beliefs, weight, newton)
        except np.linalg.LinAlgError:
            return None
    return there if np.isfinite(there.cost) else None


def _descend(p: Array, s: _Samples, cols: list[int], scale: float, beliefs: _Beliefs, *,
             weight: float, newton: bool, damping: float) -> _Point:
    """Robust damped Gauss-Newton (the module's docstring) from p, every sample standing for
    ``weight``, to where the next step would be shorter than CONVERGED standard errors (or none
    lowers the cost). ``damping``: the first λ, then by Nielsen's rule (grown on a failed step,
    shrunk by how well the step's quadratic model predicted the cost)."""
    here = _Point.at(p, s, cols, scale, beliefs, weight, newton)
    if not np.isfinite(here.cost):
        raise FitError("the yaw-free solve's start gives no finite residuals")
    grow = 2.0
    for _ in range(ITERATIONS):
        d = np.sqrt(np.maximum(np.diag(here.normal), 1e-300))  # Marquardt's: λ D = λ diag
        scaled = here.normal / np.outer(d, d)
        while True:
            step = -np.linalg.solve(scaled + damping * np.eye(len(p)), here.gradient / d) / d
            if float(step @ here.normal @ step) < CONVERGED ** 2:
                return here
            there = _try(here.p + step, s, cols, scale, beliefs, weight, newton)
            if there is not None and there.cost <= here.cost:
                sd = step * d
                predicted = float(step @ here.normal @ step + 2.0 * damping * sd @ sd)
                gain = (here.cost - there.cost) / max(predicted, 1e-300)
                damping *= max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3)
                grow, here = 2.0, there
                break
            damping, grow = damping * grow, 2.0 * grow
            if damping > MAX_DAMPING:  # no step lowers the cost: nothing left to gain here
                return here
    return here


def _solve(p: Array, s: _Samples, cols: list[int], scale: float, beliefs: _Beliefs
           ) -> _Point:
    """:func:`_descend` in two stages. The far part of the way on an even subsample of at most
    SOLVE_SAMPLES, with the reweighting's curvature (a majorizer of the loss: safe from a poor
    start, a prior far off included); then on every sample with the loss's own (Newton's:
    a pass or two from there)."""
    step = len(s) // SOLVE_SAMPLES
    part = s.every(step) if step > 1 else s
    p = _descend(p, part, cols, scale, beliefs, weight=len(s) / len(part), newton=False,
                 damping=DAMPING[0]).p
    return _descend(p, s, cols, scale, beliefs, weight=1.0, newton=True, damping=DAMPING[1])


def _spread12(prior: Prior | None, sd12: Array) -> Array:
    """The real spread of the prior in (G, m), as ``sd12`` is its σ (a held term's spread is
    the loose prior's, Prior.spread)."""
    if prior is None:
        return np.full(12, np.inf)
    sd = prior.real_spread.reshape(3, 4)
    return np.concatenate([sd[:, :3].ravel(), sd[:, 3]])


def _honest(motion: uncertainty.Motion, idx: NDArray[np.intp], keep: NDArray[np.bool_],
            p: Array, samples: "_Samples", cols: list[int], scale: float, sig: Array,
            thin: float, info: Array, prior_precision: Array, prior_spread: Array
            ) -> uncertainty.Honest:
    """The honest covariance of the solve in p = (G, m, α) (uncertainty.honest): the residuals
    (vertical, horizontal) of the samples kept, an even subsample of them, and how they move
    with the reference's roll and pitch (central differences of the levelling)."""
    kept = np.flatnonzero(keep)
    pick, more = uncertainty.thin_rows(len(kept))
    at = kept[pick]
    sub = _Samples(*(np.ascontiguousarray(a[..., at])
                     for a in (samples.raw, samples.level, samples.z, samples.h)))
    res, jac = _evaluate(p, sub, cols, scale)
    n = len(sub)
    roll, pitch = motion.roll_rad[idx[at]], motion.pitch_rad[idx[at]]
    unit = 1.0 / (scale * sig)  # to units of each row's robust σ, as the information's

    def rows(j: Array) -> Array:  # (P, 2n) -> (n, 2, P) in those units
        return j.reshape(len(p), 2, n).transpose(2, 1, 0) * unit[None, :, None]

    by_angle, curvature = np.zeros((n, 2, 3)), np.zeros((n, 2, 3))
    jac_by_angle = np.zeros((n, 2, len(p), 3))
    step = 1e-4
    for c in (0, 1):
        moved = []
        for sign in (1.0, -1.0):
            r, q = roll + sign * step * (c == 0), pitch + sign * step * (c == 1)
            lv = frames.euler_to_dcm(r, q, np.zeros(n)).transpose(1, 2, 0)
            moved.append(_evaluate(p, _Samples(sub.raw, np.ascontiguousarray(lv), sub.z, sub.h),
                                   cols, scale))
        (r_up, j_up), (r_dn, j_dn) = moved
        by_angle[:, :, c] = ((r_up - r_dn) / (2 * step)).reshape(2, n).T * unit
        curvature[:, :, c] = ((r_up - 2 * res + r_dn) / step ** 2).reshape(2, n).T * unit
        jac_by_angle[..., c] = rows((j_up - j_dn) / (2 * step))
    jac_rows = rows(jac)
    sens = uncertainty.Sensitivities(
        motion.t_s[idx[at]], motion.boot[idx[at]], jac_rows,
        res.reshape(2, n).T * unit[None, :], by_angle,
        uncertainty.attitude_rate(motion, idx[at]), thin * more,
        uncertainty.eiv_score(jac_rows, by_angle, jac_by_angle, curvature))
    return uncertainty.honest(sens, motion.errors, info, prior_precision, prior_spread)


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
                       not_estimated: tuple[tuple[str, str], ...] = (),
                       motion: uncertainty.Motion | None = None,
                       free: tuple[str, ...] = ()) -> JointFit:
    """:func:`fit_yaw_free` with the local field's inclination and intensity anomalies
    ``estimate`` (names of ANOMALY_TERMS, declination excluded: no heading shows it) solved
    together; what the motion does not fix better than the chart is dropped (as
    :func:`localfield.fit_joint`). ``motion``: the samples' times and the reference's errors;
    with it the covariances are the honest ones (uncertainty.py; roll and pitch errors only:
    no heading is used). ``free``: those of ``estimate`` that no chart gives (the field-free
    solve's, about the samples' own estimate): under the broad FREE_PRIOR_SIGMA and never
    dropped, so that the covariance counts them as the unknowns they are."""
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
    r = raw[idx]
    z, h = ned[idx, 2], np.hypot(ned[idx, 0], ned[idx, 1])
    level = frames.euler_to_dcm(roll[idx], pitch[idx], np.zeros(len(idx)))  # (N, 3, 3)
    samples = _Samples(np.ascontiguousarray(r.T), np.ascontiguousarray(level.transpose(1, 2, 0)),
                       z, h)
    if start is None:
        g0, m0 = _sphere_start(r, float(np.median(np.linalg.norm(ned[idx], axis=1))))
    else:
        g0, m0 = np.linalg.inv(start.gain), start.hard_iron_mG
    scale = 1.0 / noise_mG
    thin = len(np.flatnonzero(good)) / len(idx)  # every sample kept stands for this many
    # the overall gain, held when the user vouches for it: trace F = trace G⁻¹ − 3
    trace_w = 1.0 / (SCALE_PINNED * np.sqrt(thin)) if known_scale else 0.0
    trace_mean = float(np.trace(prior.model.soft_iron_F)) if prior is not None else 0.0
    if prior is not None:  # the current calibration, in (G, m): loose, for what data miss
        sd = prior.sigma.reshape(3, 4)  # G = (I+F)⁻¹ moves as −F: same spread, to first order
        mean12 = np.concatenate([np.linalg.inv(prior.model.gain).ravel(),
                                 prior.model.hard_iron_mG])
        sd12 = np.concatenate([sd[:, :3].ravel(), sd[:, 3]])
    else:
        mean12, sd12 = np.concatenate([g0.ravel(), m0]), np.full(12, np.inf)
    p = np.concatenate([g0.ravel(), m0, np.zeros(len(estimate))])
    while True:
        cols = [ANOMALY_TERMS.index(name) for name in estimate]
        a_sd = np.array([(FREE_PRIOR_SIGMA if n in free else ANOMALY_PRIOR_SIGMA)[c]
                         for n, c in zip(estimate, cols)])
        p_sd = np.concatenate([sd12, a_sd])
        beliefs = _Beliefs(np.concatenate([mean12, np.zeros(len(cols))]),
                           1.0 / (p_sd * np.sqrt(thin)),  # against the thinned data, fairly
                           trace_w, trace_mean)
        end = _solve(p, samples, cols, scale, beliefs)
        p, res, jac = end.p, end.res, end.jac
        g, m = p[:9].reshape(3, 3), p[9:12]
        if not np.all(np.isfinite(p)) or np.linalg.det(g) <= 0:
            raise FitError("the yaw-free solve did not converge to a usable model")
        res, jac = res / scale, jac / scale  # in mG of sample noise
        n = len(samples)
        both = res.reshape(2, n)
        sig = np.maximum(MAD_TO_SIGMA * np.median(np.abs(both), axis=1), 1e-3)
        keep = np.all(np.abs(both) <= REJECT_SIGMA * sig[:, None], axis=0)
        jw = np.hstack([jac[:, :n][:, keep] / sig[0], jac[:, n:][:, keep] / sig[1]])
        trace_row = beliefs.rows(p)[1][:, -1] * np.sqrt(thin)  # d trace row / dp
        info = jw @ jw.T * thin + np.diag(1.0 / p_sd ** 2) + np.outer(trace_row, trace_row)
        cov_p = stable_inverse(info)
        fair = None if motion is None else _honest(
            motion, idx, keep, p, samples, cols, scale, sig, thin, info, 1.0 / p_sd ** 2,
            np.concatenate([_spread12(prior, sd12), a_sd]))
        anomaly_cov = cov_p if fair is None else fair.anomaly_covariance
        if fair is not None:
            cov_p = fair.covariance
        alpha, sigma = np.zeros(3), np.full(3, np.nan)
        alpha[cols], sigma[cols] = p[12:], np.sqrt(np.diag(anomaly_cov)[12:])
        unseen = {n: why for n, why in unseen_anomalies(estimate, alpha, sigma, chart_sigma
                                                        ).items() if n not in free}
        if not unseen:
            break
        # the chart for those, and the rest again from here
        p = np.concatenate([p[:12], [v for e, v in zip(estimate, p[12:]) if e not in unseen]])
        estimate = tuple(e for e in estimate if e not in unseen)
        not_estimated = not_estimated + tuple(unseen.items())
    model = PoissonModel(np.linalg.inv(g) - np.eye(3), m.copy())
    weights = np.zeros(len(raw))
    weights[idx[keep]] = 1.0
    if thin > 1.0:
        weights[good] = 1.0  # all samples stand behind the thinned fit
    rms = float(np.sqrt(np.mean(np.sum(both[:, keep] ** 2, axis=0))))
    fit = PoissonFit(model, _to_poisson_covariance(g, cov_p[:12, :12]),
                     np.array([sig[1], sig[1], sig[0]]), rms, weights,
                     int(np.count_nonzero(~keep)), prior, honest=fair)
    return JointFit(fit, anomaly_result(alpha, sigma, estimate, not_estimated), cov_p)

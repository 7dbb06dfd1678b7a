"""Batch least-squares fit of the Poisson model, robust to interference spikes.

Vessel paper (6)-(8): with the Earth field ``T_i`` rotated into the body by the reference
attitude and the magnetometer reading ``T'_i``, the differences ``Δ_i = T'_i − T_i = F T_i + M``
stack into ``B = S A`` with ``S = [F | M]`` (3×4) and ``A = [T_i; 1]`` (4×N); the batch solution
is ``Ŝ = B Aᵀ (A Aᵀ)⁻¹``. Each row of ``S`` is its own 4-parameter problem, all sharing ``A Aᵀ``.

Robustness: iteratively reweighted least squares with Huber weights on the per-sample residual
norm (a spike hits all three axes of one sample), then samples beyond ``reject_sigma`` robust
standard deviations are dropped outright, so 1 % of samples hit by ±300 mG leave no trace.

The normal equations are also what the live collector accumulates (:class:`NormalEquations`):
memory O(1) in samples, and merging two sets is an addition.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
from typing import Iterable

from numpy.typing import ArrayLike, NDArray

from companion.estimation import uncertainty
from companion.model import PoissonModel

Array = NDArray[np.float64]
TERMS = ("a", "b", "c", "P", "d", "e", "f", "Q", "g", "h", "k", "R")  # row-major S = [F | M]
MAD_TO_SIGMA = 1.4826


class FitError(ValueError):
    """Too few or degenerate samples to fit."""


@dataclass(frozen=True, eq=False)
class NormalEquations:
    """Sufficient statistics of (8): Σ w a aᵀ (4×4), Σ w a Δᵀ (4×3), Σ w ΔΔᵀ (3×3), Σ w, n."""

    ata: Array
    atd: Array
    dtd: Array
    weight: float
    count: int

    @classmethod
    def empty(cls) -> "NormalEquations":
        return cls(np.zeros((4, 4)), np.zeros((4, 3)), np.zeros((3, 3)), 0.0, 0)

    @classmethod
    def from_samples(cls, earth_body_mG: ArrayLike, raw_mG: ArrayLike,
                     weights: ArrayLike | None = None) -> "NormalEquations":
        t = np.asarray(earth_body_mG, dtype=float)
        a = np.hstack([t, np.ones((len(t), 1))])  # columns of A in (8)
        d = np.asarray(raw_mG, dtype=float) - t  # Δ (6)
        w = np.ones(len(t)) if weights is None else np.asarray(weights, dtype=float)
        aw = a * w[:, None]
        return cls(aw.T @ a, aw.T @ d, (d * w[:, None]).T @ d, float(w.sum()), len(t))

    def __add__(self, other: "NormalEquations") -> "NormalEquations":
        return NormalEquations(self.ata + other.ata, self.atd + other.atd, self.dtd + other.dtd,
                               self.weight + other.weight, self.count + other.count)

    def solve(self) -> tuple[PoissonModel, Array, Array]:
        """(model, residual variance per axis (3,), inverse of AᵀWA (4×4))."""
        if self.count < 4:
            raise FitError(f"{self.count} samples: the fit needs at least 4 (vessel paper)")
        inv = stable_inverse(self.ata)
        s_t = inv @ self.atd  # Ŝᵀ = (A Aᵀ)⁻¹ A Bᵀ  (eq. 8)
        sse = np.diag(self.dtd - s_t.T @ self.atd)
        dof = max(self.weight - 4.0, 1.0)
        return PoissonModel.from_matrix(s_t.T), np.maximum(sse, 0.0) / dof, inv


def stable_inverse(m: Array, floor: float = 1e-12) -> Array:
    """Inverse of a symmetric PSD matrix; directions the data never excited get a huge variance
    instead of an exception, so they show up as a huge predicted error. (0×0: no free term.)"""
    if m.size == 0:
        return np.zeros_like(m, dtype=float)
    vals, vecs = np.linalg.eigh(m)
    vals = np.maximum(vals, floor * max(float(vals.max()), 1e-300))
    return (vecs / vals) @ vecs.T


@dataclass(frozen=True, eq=False)
class Prior:
    """What is believed before the data: the current calibration, with a loose spread.

    Directions the motion never excites stay at the prior (flat water cannot show the terms
    that multiply the vertical field; a fixed heading cannot separate F from M along it);
    everything the data do determine is the data's. Well-scaled: F is dimensionless, M in mG.
    """

    model: PoissonModel
    sigma: Array  # (12,) standard deviations of TERMS, as the fit weighs the prior
    spread: Array | None = None  # (12,) how far the current calibration really may be off
    # (None: ``sigma``); a held term is fitted with a tiny σ but is only as good as its spread

    @classmethod
    def loose(cls, model: PoissonModel, sigma_F: float = 0.05,
              sigma_M_mG: float = 1000.0) -> "Prior":
        return cls(model, np.tile([sigma_F] * 3 + [sigma_M_mG], 3).astype(float))

    @property
    def real_spread(self) -> Array:
        return self.sigma if self.spread is None else self.spread

    def pinning(self, terms: Iterable[str]) -> "Prior":
        """The same prior with ``terms`` held at their prior value (their spread kept: the
        honest covariance counts what holding them costs, uncertainty (U6))."""
        sd = self.sigma.copy()
        for name in terms:
            sd[TERMS.index(name)] = PINNED * (1.0 if TERMS.index(name) % 4 < 3 else 100.0)
        return Prior(self.model, sd, self.real_spread.copy())


PINNED = 1e-6  # σ of a term held at its prior value
OBSERVED_RATIO = 0.1  # a term is the data's when they fix it ten times better than the prior


@dataclass(frozen=True, eq=False)
class PoissonFit:
    """Result of :func:`fit_poisson`."""

    model: PoissonModel
    covariance: Array  # (12, 12) of TERMS (rows of S): the honest one (uncertainty.py) when
    # the fit was given the motion, else white independent samples with axes independent
    sigma_mG: Array  # (3,) robust residual standard deviation per axis
    residual_rms_mG: float  # RMS residual norm over the samples kept
    weights: Array  # (N,) final weights (0 = rejected as an outlier)
    outliers: int
    prior: Prior | None = None
    kept: tuple[str, ...] = ()  # terms the motion does not show: held at the prior (the
    # current calibration), or left near it under the loose prior where that predicts better
    honest: uncertainty.Honest | None = None  # how the covariance was made, when honest

    @property
    def samples_used(self) -> int:
        return int(np.count_nonzero(self.weights))

    def term_sigma(self) -> dict[str, float]:
        return {name: float(np.sqrt(v)) for name, v in zip(TERMS, np.diag(self.covariance))}

    def estimated(self, ratio: float = 0.5) -> dict[str, bool]:
        """Per term: did the data determine it (its σ well below the prior's), or is it the
        current calibration kept? All True without a prior."""
        if self.prior is None:
            return {name: name not in self.kept for name in TERMS}
        sd = np.sqrt(np.diag(self.covariance))
        return {name: bool(v < ratio * p) and name not in self.kept
                for name, v, p in zip(TERMS, sd, self.prior.sigma)}


MAD_SAMPLES = 25_000  # the robust scale is estimated on at most this many residuals (±1 %)


IRLS_SAMPLES = 50_000  # larger sets iterate on an even subsample, then refine on all


def _robust_sigma(res: Array, kept: NDArray[np.bool_]) -> Array:
    """MAD-based standard deviation per axis of residuals (3, N) of the samples kept."""
    step = max(1, res.shape[1] // MAD_SAMPLES)
    r = res[:, ::step][:, kept[::step]]
    return np.maximum(MAD_TO_SIGMA * np.median(np.abs(r), axis=1), 1e-3)


def fit_poisson(earth_body_mG: ArrayLike, raw_mG: ArrayLike, *, huber_k: float = 2.0,
                reject_sigma: float = 6.0, iterations: int = 8,
                prior: Prior | None = None,
                motion: uncertainty.Motion | None = None) -> PoissonFit:
    """Fit ``raw = (I + F) T + M`` given ``T`` (N, 3) and ``raw`` (N, 3), both body FRD, mG.

    Internally samples are columns, as in (8): ``A`` (4, N), ``Δ`` (3, N), so every step is
    one matrix product. ``motion``: the samples' times, attitude and the reference's errors;
    with it the covariance is the honest one (uncertainty (U2)-(U6)).
    """
    t = np.asarray(earth_body_mG, dtype=float)
    raw = np.asarray(raw_mG, dtype=float)
    if t.shape != raw.shape or t.ndim != 2 or t.shape[1] != 3:
        raise FitError(f"expected two (N, 3) arrays, got {t.shape} and {raw.shape}")
    good = np.all(np.isfinite(t), axis=1) & np.all(np.isfinite(raw), axis=1)
    a = np.ones((4, len(t)))
    a[:3] = np.where(good[:, None], t, 0.0).T  # A of (8)
    d = np.where(good[:, None], raw - t, 0.0).T  # Δ = T' − T (6), as B of (8)
    w = good.astype(float)

    def solve(a: Array, d: Array, weights: Array) -> tuple[Array, Array, Array]:
        aw = a * weights
        inv = stable_inverse(aw @ a.T)
        s = (d @ aw.T) @ inv  # Ŝ = B W Aᵀ (A W Aᵀ)⁻¹  (eq. 8)
        return s, inv, d - s @ a

    def norm_residual(res: Array, weights: Array) -> Array:
        sigma = _robust_sigma(res, weights > 0)
        return np.sqrt(np.einsum("in,in->n", res, res / sigma[:, None] ** 2) / 3.0)

    def huber(u: Array, ok: NDArray[np.bool_]) -> Array:
        return np.where(ok, np.minimum(1.0, huber_k / np.maximum(u, 1e-12)), 0.0)

    step = max(1, len(t) // IRLS_SAMPLES)
    a_s, d_s, w_s, good_s = a[:, ::step], d[:, ::step], w[::step], good[::step]
    s_prev = None
    for _ in range(iterations):  # IRLS with Huber weights until Ŝ settles (on a subsample)
        s_hat, _, res = solve(a_s, d_s, w_s)
        w_s = huber(norm_residual(res, w_s), good_s)
        if s_prev is not None and np.all(np.abs(s_hat - s_prev) <= 1e-6 * (1 + np.abs(s_hat))):
            break
        s_prev = s_hat
    res = d - s_hat @ a
    if step > 1:  # one Huber pass on every sample
        s_hat, _, res = solve(a, d, huber(norm_residual(res, w), good))
    w = np.where(good & (norm_residual(res, w) <= reject_sigma), 1.0, 0.0)  # hard rejection
    if np.count_nonzero(w) < 4:
        raise FitError(f"{np.count_nonzero(w)} usable samples: the fit needs at least 4 "
                       "(vessel paper)")
    s_hat, inv, res = solve(a, d, w)
    kept = w > 0
    n_kept = int(np.count_nonzero(kept))
    var = np.einsum("in,in->i", res[:, kept], res[:, kept]) / max(n_kept - 4, 1)
    cov = np.kron(np.diag(var), inv)  # block j: σ_j² (A W Aᵀ)⁻¹
    if prior is not None:  # per row: (A W Aᵀ/σ_j² + P) s_j = A W Δ_j/σ_j² + P s0_j
        aw = a * w
        ata, atd = aw @ a.T, d @ aw.T
        s0 = prior.model.matrix
        for j in range(3):
            p_prec = 1.0 / prior.sigma[4 * j:4 * j + 4] ** 2
            info = ata / max(var[j], 1e-12) + np.diag(p_prec)
            block = np.linalg.inv(info)
            s_hat[j] = block @ (atd[j] / max(var[j], 1e-12) + p_prec * s0[j])
            cov[4 * j:4 * j + 4, 4 * j:4 * j + 4] = block
        res = d - s_hat @ a
    rms = float(np.sqrt(np.mean(np.einsum("in,in->n", res[:, kept], res[:, kept]))))
    model = PoissonModel.from_matrix(s_hat)
    honest = None
    if motion is not None:
        honest = poisson_honest(motion, a, res, kept, model, np.sqrt(var), prior,
                                (a * w) @ a.T)
        cov = honest.covariance
    return PoissonFit(model, cov, np.sqrt(var), rms, w, int(np.count_nonzero(good & ~kept)),
                      prior, honest=honest)


def made_honest(fit: PoissonFit, earth_body_mG: ArrayLike, raw_mG: ArrayLike,
                motion: uncertainty.Motion) -> PoissonFit:
    """``fit`` (of these samples) with its honest covariance: as ``fit_poisson(...,
    motion=motion)`` without fitting again."""
    t = np.asarray(earth_body_mG, dtype=float)
    kept = fit.weights > 0
    a = np.ones((4, len(t)))
    a[:3] = np.where(kept[:, None], t, 0.0).T
    res = np.where(kept[:, None], np.asarray(raw_mG, dtype=float) - t, 0.0).T \
        - fit.model.matrix @ a
    honest = poisson_honest(motion, a, res, kept, fit.model, fit.sigma_mG, fit.prior,
                            (a * kept) @ a.T)
    return replace(fit, covariance=honest.covariance, honest=honest)


def poisson_honest(motion: uncertainty.Motion, a: Array, res: Array, kept: NDArray[np.bool_],
                   model: PoissonModel, sigma_mG: Array, prior: Prior | None, ata: Array
                   ) -> uncertainty.Honest:
    """The honest covariance of a Poisson fit (uncertainty.linear_fit_honest): ``a`` (4, N)
    and ``res`` (3, N) as in (8), ``kept`` the samples used (``ata`` their A Aᵀ),
    ``sigma_mG`` the axes' noise."""
    rows_used = np.flatnonzero(kept)
    pick, thin = uncertainty.thin_rows(len(rows_used))
    idx = rows_used[pick]
    rows = np.zeros((len(idx), 3, 12))
    for j in range(3):
        rows[:, j, 4 * j:4 * j + 4] = a[:, idx].T
    info = np.zeros((12, 12))
    for j in range(3):
        info[4 * j:4 * j + 4, 4 * j:4 * j + 4] = ata / sigma_mG[j] ** 2
    pi = spread = None
    if prior is not None:
        pi, spread = 1.0 / prior.sigma ** 2, prior.real_spread
        info = info + np.diag(pi)
    return uncertainty.linear_fit_honest(motion, rows, idx, thin, res[:, idx].T, model.gain,
                                         sigma_mG, info, pi, spread)

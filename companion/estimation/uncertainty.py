"""The honest covariance of a fit: what really limits it, not white magnetometer noise alone.

Every fit of this package (the Poisson fit against a reference heading, the joint fit with the
local field, the yaw-free solve) is a (robust, weighted) least squares on residuals
``r_i(p)`` (R rows per sample i, each already divided by its noise σ) with a Gaussian prior of
precision ``Π`` on the parameters p. Near the solution (Gauss-Newton) its error is

    p̂ − p = −A⁻¹ (g + Π δp₀),   A = Σ_i J_iᵀ J_i + Π,   g = Σ_i J_iᵀ ε_i          (U1)

with ``J_i = ∂r_i/∂p`` (R×P), ``ε_i`` the errors in the residuals at the truth, δp₀ the error of
the prior's mean (the vehicle's current calibration). Its covariance is the sandwich

    Σ_p = A⁻¹ (M + Π Σ₀ Π) A⁻¹,   M = Cov(g),  Σ₀ = Cov(δp₀)                      (U2)

which is ``A⁻¹`` only when the ε_i are independent of unit variance and the prior is right.
They are not; what goes into M:

(a) Residuals correlated in time. Estimated from the fit's own residuals: their correlation time
    τ_r (from the autocorrelation of the residuals on the time axis, per boot), and the long-run
    covariance of the score by batch means (a cluster-robust / Newey-West estimate with batches
    of length ``B ≥ 6 τ_r`` on the time axis):

        M_data = Σ_b G_b G_bᵀ,   G_b = Σ_{i ∈ b} J_iᵀ r̂_i                            (U3)

(b) Errors in the regressors: the reference roll and pitch ``δφ, δθ`` (and (c) its yaw δψ). The
    residual of a sample moves by ``K_i δa_i``, ``K_i = ∂r_i/∂(φ, θ, ψ)`` (R×3), so the score
    carries ``d_i = J_iᵀ K_i`` (P×3) times the reference's error. Each angle's error is a sum of
    Gauss-Markov processes (σ, τ): E δa_i δa_k = σ² exp(−|t_i − t_k|/τ), and

        M_ref = Σ_c Σ_(σ,τ) σ² Σ_i Σ_k d_ic d_kcᵀ exp(−|t_i − t_k| / τ)                 (U4)

    computed by block sums over time: the d_i summed in bins of τ/8 (D_b), then the sum over
    bin lags ℓ up to 6τ, ``Σ_ℓ exp(−ℓΔ/τ) Σ_b (D_b D_{b+ℓ}ᵀ + D_{b+ℓ} D_bᵀ)`` — O(N) and a few
    thousand bins for an hour (a white process, τ = 0, is ``σ² Σ_i d_i d_iᵀ``).
    The reference's *constant* roll/pitch bias is left out of (U4): a compass fitted against a
    biased vertical is right in that vertical's frame, the one the vehicle levels with
    (sitl/evaluate.py scores so); a bias that *moves* between legs and turns is not absorbed,
    and is one of the processes (σ_drift, τ_drift) with its mean over the log removed
    (``D_b − (n_b/N) Σ D``: the mean over the log is the constant, harmless, part).
    The joint fit's local-field anomalies are the exception: a constant pitch bias on one
    heading reads exactly like an inclination anomaly, so for them the constant bias counts
    (``bias_sigma_rad``, (U4) with τ = ∞ and no removal) — the anomaly gate then refuses what a
    bias could have made.
    The same errors also *bias* the fit (errors in variables: a noisy regressor attenuates its
    slope, and the residual's curvature in the angle shifts its mean), at second order,
    ``E g = Σ_i Σ_c v_c [(∂J_i/∂a_c)ᵀ ∂r_i/∂a_c + ½ J_iᵀ ∂²r_i/∂a_c²]`` with v_c the angle's
    random variance; the fit is off by ``β = A⁻¹ E g`` on average, and the covariance is
    taken as the mean square error, ``Σ_p + β βᵀ`` (added to M as ``E g E gᵀ``)          (U7)
    — on a full turn in a moderate sea with the real EKF's errors this is what takes the local
    field's inclination 0.1° off the chart (3σ of the variance alone).
(d) The lag between magnetometer and attitude: its estimate's σ_τ, a constant error, moves the
    residuals by ``−K_i ȧ_i δτ`` (ȧ the attitude's rate): ``M_lag = σ_τ² L Lᵀ``,
    ``L = Σ_i J_iᵀ K_i ȧ_i``.
    The heading reference's own timing error δτ_ψ (HEADING_LAG_SIGMA_S: its latency is
    assumed, not measured) moves the yaw alone, ``δψ_i = ψ̇_i δτ_ψ``: ``M_ψlag = σ_τψ² L_ψ L_ψᵀ``,
    ``L_ψ = Σ_i J_iᵀ K_iψ ψ̇_i``. On a steady turn it is a constant heading error, which the
    estimated lag (from the rolling) cannot see and the soft iron's rotation absorbs.

The model-based part ``M_model = M_white + M_ref + M_lag`` (M_white: the residuals' white part,
whose level σ_w is estimated from successive differences, which the slow errors hardly reach)
and the data's ``M_data`` are each an honest estimate of M; their union is taken direction by
direction,

    M = M_model + [M_data − M_model]₊                                                (U5)

(``[X]₊`` the positive part of a symmetric matrix), which is at least each of them: what the
residuals show beyond the stated reference errors counts, and a stated error the residuals
cannot show (absorbed by the fit) counts too.

(e) Terms held at the prior (the current calibration) are not known to PINNED: they carry that
    calibration's own error δs_h (its spread σ₀, the loose prior's), and the free terms follow
    it, ``δs_f = −A_ff⁻¹ A_fh δs_h``:

        Σ_ff = A_ff⁻¹ (M_ff + Π_f Σ₀f Π_f + A_fh Σ₀h A_hf) A_ff⁻¹,
        Σ_fh = −A_ff⁻¹ A_fh Σ₀h,   Σ_hh = Σ₀h                                         (U6)

(f) The stated reference errors as the residuals show them. The stated σ of the reference's
    slow errors (the processes of (U4) with a correlation time) may be too small for this
    vehicle: an EKF in a rougher sea, a worse IMU. What the residuals vary by beyond their white
    part is compared with what the stated slow errors alone would make them vary by,

        s² = max(1, Σ_i Σ_r (r̂_ir² − σ_w,r²) / Σ_i Σ_r Σ_c K_irc² σ_c²)                 (U8)

    and the slow processes of (U4) and the bias of (U7) are counted at s² times their stated
    variance: the stated, and the excess (s² − 1) correlated at least as long as the residuals
    (τ_r of (a): a slower wander than stated averages out more slowly). Never below the stated
    (the fit absorbs part of the errors, and a quiet residual does not prove a good reference);
    above it whatever makes the residuals vary slowly (the reference, or the magnetometer's own
    drift) is taken to move the fit as a reference error would. ``Honest.reference_scale``
    reports s.

(g) A tilt coupled to the turn. A filter that misses part of the centripetal acceleration
    tilts its vertical towards the outside of a turn, ``δφ_i = κ r̄_i`` (r̄ the turn rate: the
    yaw rate averaged over the reference's correlation time; κ = c·v/g for a fraction c of the
    centripetal acceleration v·r missed). Constant over the log and moving with the motion,
    it is not averaged away as (U4)'s processes are (a steady turn all through the log makes
    it a constant bias, but in the vehicle's later straight running that bias is gone). It is
    estimated from the residuals: with ``u_i = K_i,roll r̄_i`` and ``u⊥`` its part the fit's
    columns J cannot take,

        κ̂ = u⊥·r̂ / u⊥·u⊥,   σ_κ̂² = Σ_b (Σ_{i ∈ b} u⊥_i·r̂_i)² / (u⊥·u⊥)²             (U9)

    (batch means as (U3)), combined with the stated prior κ ~ N(0, σ_κ0²) (``turn_tilt_s``)
    where the motion cannot show it (a steady turn: u⊥ ≈ 0):
    ``κ* = κ̂ σ_κ0² / (σ_κ0² + σ_κ̂²)``, ``σ*² = σ_κ0² σ_κ̂² / (σ_κ0² + σ_κ̂²)``, and
    counted as a constant error of the regressors like the lag's:
    ``M_turn = (κ*² + σ*²) L Lᵀ``, ``L = Σ_i J_iᵀ u_i``.

Sizes are kept small: the sums run on an even subsample of at most HONEST_SAMPLES, each standing
for ``thin`` samples (a correlated process's double sum scales by thin², a white one's by thin;
(U3) is corrected for its white part accordingly).

How far from independent white samples the data are is reported as ``Honest.inflation``, the
mean ratio of the honest variances to ``A⁻¹``'s (the samples count as about N / inflation
independent ones).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.estimation.lag import MAX_STEP_S

Array = NDArray[np.float64]
HONEST_SAMPLES = 12_000  # the sums run on an even subsample of at most this many
BIN_FRACTION = 8  # bins of τ/8 for a process of correlation time τ
LAG_REACH = 6.0  # correlations beyond 6τ (e^-6 = 0.25 %) are left out
BATCH_TAUS = 6.0  # batch means over batches of at least this many residual correlation times
MIN_BATCH_S = 2.0
MIN_BATCHES = 10
ACF_BIN_S = 0.25  # the residuals' autocorrelation is taken on bins of this width
ACF_REACH_S = 120.0
SPARSE_BINS = 32  # the residuals' bins laid out for the FFT at most this many per occupied one
DEG = np.pi / 180.0

# Honest defaults, from real ArduPilot SITL in waves (ATTITUDE against SIMSTATE): roll error
# std 0.15°, pitch 0.26°, correlation time about 8.5 s, means 0.21° / 0.10° (the constant bias).
VERTICAL_ERROR_DEG = 0.25  # σB, roll and pitch
REFERENCE_CORRELATION_S = 8.5
VERTICAL_BIAS_DEG = 0.25  # the constant bias's σ (harmless to S, not to an anomaly)
VERTICAL_DRIFT_DEG = 0.05  # how much that bias moves between legs and turns (σ)
VERTICAL_DRIFT_S = 600.0  # ... on this time scale
# The heading reference: white noise σ (--reference-error-deg) and a slow wander, by kind:
# (its σ as a fraction of the stated σ, its correlation time; --reference-wander-deg/-s state
# them). A dual-antenna GPS's multipath wanders over a minute; a gyrocompass's settling and
# speed errors over ten; an EKF fusing a trusted yaw follows its gyro bias between fixes: it
# holds a GPS yaw as at least 5° accurate (NavEKF3_core::readGpsYawData), so a gyro bias that
# moves is followed late — SITL's gyro drift (SIM_DRIFT_SPEED 0.05°/s per minute, reversing
# every 5 min) puts ATTITUDE.yaw ±0.5° off for minutes (benchmarks/sitl_study.py), a warmed-up
# real gyro's far slower bias much less.
# The tilt coupled to the turn (U9): its prior σ_κ0 = c·v/g for c = 5 % of the centripetal
# acceleration missed at v = 5 m/s (ArduPilot SITL's EKF3, legs and turns: c ≈ 1 %).
TURN_TILT_S = 0.05 * 5.0 / 9.81
NOTHING_STATED_RAD = 0.005 * DEG  # slow reference errors stated below this: none (U8)
YAW_WANDER = {"gps-yaw": (0.5, 60.0), "gyrocompass": (1.0, 600.0), "attitude": (1.0, 30.0),
              "none": (0.0, 0.0)}
# The heading reference's timing: a heading is dated by an assumed latency, not a measured one.
# ArduPilot's EKF dates a GPS yaw by the receipt time less the driver's stated lag
# (AP_GPS::gps_yaw_deg: NMEA 0.2 s, u-blox 0.22 s, SBF 0.08 s, Unicore 0.14 s; GPSn_DELAY_MS
# overrides it), whatever the receiver's true latency (SITL's GPS is 0.1 s late,
# SIM_GPS1_LAG_MS, against NMEA's 0.2 s: ATTITUDE.yaw leads the truth by 0.13 s in a turn,
# benchmarks/sitl_study.py). A GPS_RAW_INT.yaw or gyrocompass heading stamped by its message
# is late by the receiver's whole latency. Its error δτ is constant: the heading is off by
# ψ̇ δτ, a constant rotation on a steady turn, which the fit cannot tell from the soft iron's.
HEADING_LAG_SIGMA_S = 0.1  # σ of δτ; the assumed lags span 0.08-0.22 s


@dataclass(frozen=True)
class GaussMarkov:
    """One error process of an angle: σ (rad), correlation time (s; 0 white, inf constant),
    and whether its mean over the log is taken out (a constant part absorbed harmlessly)."""

    sigma_rad: float
    correlation_s: float
    mean_removed: bool = False


@dataclass(frozen=True)
class ReferenceErrors:
    """What the reference attitude's errors are (stated by the user, honest defaults)."""

    roll: tuple[GaussMarkov, ...] = ()
    pitch: tuple[GaussMarkov, ...] = ()
    yaw: tuple[GaussMarkov, ...] = ()
    bias_sigma_rad: float = 0.0  # constant roll/pitch bias: counted for the anomalies only
    lag_sigma_s: float = 0.0
    turn_tilt_s: float = 0.0  # σ_κ0 of (U9)
    heading_lag_sigma_s: float = 0.0  # the yaw's own timing error (constant), see (d)

    @classmethod
    def stated(cls, *, vertical_error_deg: float = VERTICAL_ERROR_DEG,
               correlation_s: float = REFERENCE_CORRELATION_S,
               vertical_bias_deg: float = VERTICAL_BIAS_DEG,
               vertical_drift_deg: float = VERTICAL_DRIFT_DEG,
               drift_s: float = VERTICAL_DRIFT_S, yaw_source: str = "attitude",
               yaw_error_deg: float = 0.1, lag_sigma_s: float = 0.0,
               turn_tilt_s: float = TURN_TILT_S,
               heading_lag_sigma_s: float = HEADING_LAG_SIGMA_S,
               yaw_wander_deg: float | None = None, yaw_wander_s: float | None = None
               ) -> "ReferenceErrors":
        """From the user's figures; the yaw's wander by the reference's kind (YAW_WANDER)
        unless stated."""
        vertical = (GaussMarkov(vertical_error_deg * DEG, correlation_s),
                    GaussMarkov(vertical_drift_deg * DEG, drift_s, mean_removed=True))
        wander, wander_s = YAW_WANDER.get(yaw_source, YAW_WANDER["attitude"])
        wander_deg = wander * yaw_error_deg if yaw_wander_deg is None else yaw_wander_deg
        yaw = () if yaw_source == "none" else (
            GaussMarkov(yaw_error_deg * DEG, 0.0),
            GaussMarkov(wander_deg * DEG, wander_s if yaw_wander_s is None else yaw_wander_s))
        return cls(vertical, vertical, yaw, vertical_bias_deg * DEG, lag_sigma_s, turn_tilt_s,
                   0.0 if yaw_source == "none" else heading_lag_sigma_s)

    @property
    def vertical_sigma_deg(self) -> float:
        """Per-sample σB of the roll/pitch that is not a constant bias (heading-errors paper
        (13), (17)): the random part and the drift, the larger axis."""
        return float(max(np.sqrt(sum(p.sigma_rad ** 2 for p in axis)) for axis in
                         (self.roll, self.pitch)) / DEG) if self.roll or self.pitch else 0.0


@dataclass(frozen=True, eq=False)
class Sensitivities:
    """A fit at its solution, sample by sample (an even subsample, each standing for ``thin``).

    jac: (n, R, P) ∂r/∂p of the weighted residuals; res: (n, R) weighted residuals;
    by_angle: (n, R, 3) ∂r/∂(roll, pitch, yaw) rad; rate: (n, 3) rad/s of the attitude, or None.
    """

    t_s: Array
    boot: NDArray[np.int64]
    jac: Array
    res: Array
    by_angle: Array
    rate: Array | None = None
    thin: float = 1.0
    eiv_score: Array | None = None  # (P, 3) E g of (U7) per unit variance of each angle


@dataclass(frozen=True, eq=False)
class Honest:
    covariance: Array  # (P, P) of U2/U6
    white_covariance: Array  # (P, P) A⁻¹: what independent white residuals would give
    residual_correlation_s: float  # τ_r from the residuals
    batch_s: float  # the batch length of (U3)
    anomaly_covariance: Array | None = None  # with the constant bias counted (see (b))
    reference_scale: float = 1.0  # s of (U8): the reference's slow errors, over the stated

    @property
    def inflation(self) -> float:
        """How much larger the honest variances are than white noise's, on average (the
        samples count as N / inflation independent ones)."""
        w = np.diag(self.white_covariance)
        ok = w > 0
        return float(np.mean(np.diag(self.covariance)[ok] / w[ok])) if np.any(ok) else 1.0


def time_axis(t_s: ArrayLike, boot: ArrayLike, gap_s: float) -> Array:
    """One time axis for all boots, each after the last with ``gap_s`` between (no error is
    correlated across a reboot: the EKF starts again), and within a boot every pause between
    samples longer than ``gap_s`` shortened to it: no error is correlated across it either, and
    the bins of the sums (:func:`_bin_sums`) then span the samples, not the pauses (hours
    between legs, or a damaged time stamp a year away)."""
    t = np.asarray(t_s, float)
    boot = np.asarray(boot)
    out = np.empty_like(t)
    start = 0.0
    for b in np.unique(boot) if len(boot) else []:
        rows = np.flatnonzero(boot == b)
        order = rows[np.argsort(t[rows], kind="stable")]
        steps = np.minimum(np.diff(t[order]), gap_s)
        out[order] = start + np.r_[0.0, np.cumsum(steps)]
        start = float(out[order[-1]]) + gap_s
    return out


def _bin_sums(axis: Array, width_s: float, values: Array) -> tuple[Array, Array, Array]:
    """The occupied bins of ``width_s`` on ``axis`` (consecutive from its start): their
    numbers (m,), the sums of ``values`` (n, K) in them (m, K) and their counts (m,). Only
    the occupied ones: a sparse axis (long pauses, many boots) costs what its samples do."""
    idx = np.floor((axis - axis.min()) / width_s).astype(np.int64)
    order = np.argsort(idx, kind="stable")
    si = idx[order]
    starts = np.flatnonzero(np.r_[True, si[1:] != si[:-1]])
    sums = np.add.reduceat(values[order], starts, axis=0)
    counts = np.diff(np.r_[starts, len(si)]).astype(float)
    return si[starts], sums, counts


def _pairs_by_lag(idx: Array, reach: int):
    """(k, lag, mask) for the pairs of occupied bins ``idx[i]``, ``idx[i + k]`` at most
    ``reach`` bins apart: ``lag = idx[i + k] − idx[i]`` for the i where ``mask``."""
    for k in range(1, len(idx)):
        lag = idx[k:] - idx[:-k]  # ≥ k, and growing with k for every i
        mask = lag <= reach
        if not mask.any():
            return
        yield k, lag, mask


def _lagged_sum(idx: Array, d: Array, kernel: Array) -> Array:
    """Σ_ℓ k_ℓ Σ_b (D_b D_{b+ℓ}ᵀ + D_{b+ℓ} D_bᵀ) (k_0 once): (K, K) from the sums (m, K) of
    the occupied bins ``idx`` (:func:`_bin_sums`); an empty bin's D is zero."""
    out = kernel[0] * (d.T @ d)
    for k, lag, mask in _pairs_by_lag(idx, len(kernel) - 1):
        c = (d[:-k][mask] * kernel[lag[mask]][:, None]).T @ d[k:][mask]
        out += c + c.T
    return out


def process_meat(axis: Array, d: Array, process: GaussMarkov, thin: float) -> Array:
    """(U4) for one process of one angle: d (n, P) the score's sensitivities to that angle."""
    s2 = process.sigma_rad ** 2
    if s2 == 0.0 or len(d) == 0:
        return np.zeros((d.shape[1], d.shape[1]))
    tau = process.correlation_s
    if not np.isfinite(tau):  # constant: (Σ d)(Σ d)ᵀ
        tot = d.sum(axis=0) * thin
        return s2 * np.outer(tot, tot) * (0.0 if process.mean_removed else 1.0)
    if tau <= 0.0:
        return s2 * thin * (d.T @ d)
    width = tau / BIN_FRACTION
    idx, sums, counts = _bin_sums(axis, width, d)
    if process.mean_removed:
        sums = sums - np.outer(counts / counts.sum(), sums.sum(axis=0))
    kernel = np.exp(-np.arange(int(np.ceil(LAG_REACH * BIN_FRACTION)) + 1) / BIN_FRACTION)
    return s2 * thin ** 2 * _lagged_sum(idx, sums, kernel)


def residual_correlation_s(axis: Array, res: Array) -> float:
    """Correlation time of the residuals (n, R) on the time axis: the lag at which their
    autocorrelation (bins of ACF_BIN_S, beyond the first bin's) has fallen by 1/e; 0 when
    they are white at that resolution. (Over the occupied bins: empty ones count as gaps.)"""
    idx, sums, counts = _bin_sums(axis, ACF_BIN_S, res)
    if len(idx) < 8:
        return 0.0
    mean = sums / counts[:, None]
    mean -= mean.mean(axis=0)
    reach = min(int(ACF_REACH_S / ACF_BIN_S), int(idx[-1] - idx[0]))
    cross, pairs = _lag_products(idx, mean, reach)
    acf = cross / np.maximum(pairs, 1.0)
    if acf[0] <= 0.0:
        return 0.0
    acf = acf / acf[0]
    first = acf[1]
    if first < 0.1:  # white at ACF_BIN_S
        return 0.0
    below = np.flatnonzero(acf[1:] < first / np.e)
    return float((below[0] + 1) * ACF_BIN_S) if len(below) else float(reach * ACF_BIN_S)


def _lag_products(idx: Array, values: Array, reach: int) -> tuple[Array, Array]:
    """For each lag ℓ of 0..``reach`` bins: Σ over the pairs of occupied bins ℓ apart of
    ``values[i]·values[j]`` (summed over the columns), and the number of those pairs. Dense
    bins (most runs) laid out in full, an empty bin zero, and correlated by FFT, a pause
    longer than the reach shortened to it first (no pair spans it either way); sparse ones
    (samples spread over days) pair by pair, a loop of as many steps as bins within reach."""
    step = np.minimum(np.diff(idx), reach + 1)
    at = np.r_[0, np.cumsum(step)]
    size = int(at[-1]) + 1
    if size > SPARSE_BINS * len(idx):
        cross, pairs = np.zeros(reach + 1), np.zeros(reach + 1)
        cross[0], pairs[0] = float(np.sum(values * values)), float(len(idx))
        for k, lag, mask in _pairs_by_lag(idx, reach):
            cross += np.bincount(lag[mask], np.sum(values[:-k][mask] * values[k:][mask], axis=1),
                                 reach + 1)
            pairs += np.bincount(lag[mask], minlength=reach + 1)
        return cross, pairs
    n = 1 << int(np.ceil(np.log2(size + reach + 1)))  # no wrap-around within the reach
    dense = np.zeros((n, values.shape[1]))
    dense[at] = values
    occupied = np.zeros(n)
    occupied[at] = 1.0
    spectrum = np.fft.rfft(dense, axis=0)
    cross = np.fft.irfft(np.sum(spectrum.real ** 2 + spectrum.imag ** 2, axis=1), n)
    occ = np.fft.rfft(occupied)
    pairs = np.rint(np.fft.irfft(occ.real ** 2 + occ.imag ** 2, n))
    return cross[:reach + 1], pairs[:reach + 1]


def white_level(axis: Array, res: Array) -> Array:
    """σ_w² (R,) of the residuals' white part, from successive differences (slow errors
    cancel in them): var(r_i+1 − r_i) / 2 over steps shorter than a second."""
    order = np.argsort(axis, kind="stable")
    r, t = res[order], axis[order]
    close = np.diff(t) < 1.0
    if not np.any(close):
        return np.mean(res ** 2, axis=0)
    diff = np.diff(r, axis=0)[close]
    return np.median(diff ** 2, axis=0) / (2.0 * 0.4549)  # median of χ²₁ is 0.4549


def positive_part(x: Array) -> Array:
    vals, vecs = np.linalg.eigh((x + x.T) / 2.0)
    return (vecs * np.maximum(vals, 0.0)) @ vecs.T


def reference_scale2(s: Sensitivities, errors: ReferenceErrors, white2: Array) -> float:
    """s² of (U8): the residuals' slow variance over what the stated slow errors make."""
    v = np.array([sum(g.sigma_rad ** 2 for g in axis
                      if g.correlation_s > 0 and np.isfinite(g.correlation_s))
                  for axis in (errors.roll, errors.pitch, errors.yaw)])
    if np.sqrt(v.max()) < NOTHING_STATED_RAD:  # stated (near) perfect: an input, kept
        return 1.0
    stated = float(np.sum(s.by_angle ** 2 * v))
    seen = float(np.sum(s.res ** 2) - len(s.res) * np.sum(white2))
    return max(1.0, seen / stated)


def turn_rate(axis: Array, yaw_rate: Array, window_s: float) -> Array:
    """r̄ of (U9): the yaw rate (n,) averaged over ``window_s`` around each sample (on the time
    axis): the waves' yaw oscillations cancel, a turn stays."""
    order = np.argsort(axis, kind="stable")
    t, r = axis[order], yaw_rate[order]
    csum = np.r_[0.0, np.cumsum(r)]
    lo = np.searchsorted(t, t - window_s / 2.0, "left")
    hi = np.searchsorted(t, t + window_s / 2.0, "right")
    out = np.empty_like(r)
    out[order] = (csum[hi] - csum[lo]) / np.maximum(hi - lo, 1)
    return out


def turn_coupling_meat(s: Sensitivities, axis: Array, batch_s: float, window_s: float,
                       prior_s: float = np.inf) -> tuple[Array, float]:
    """M_turn (P, P) of (U9) and κ̂ (s), from the residuals and the prior σ_κ0 ``prior_s``."""
    n, r, p = s.jac.shape
    if s.rate is None or not np.any(s.rate[:, 2]) or prior_s <= 0.0:
        return np.zeros((p, p)), 0.0
    u = s.by_angle[:, :, 0] * turn_rate(axis, s.rate[:, 2], window_s)[:, None]  # (n, R)
    jac = s.jac.reshape(n * r, p)
    coef, *_ = np.linalg.lstsq(jac, u.reshape(-1), rcond=None)
    u_perp = u - (jac @ coef).reshape(n, r)
    uu = float(np.sum(u_perp ** 2))
    if uu <= 0.0:
        return np.zeros((p, p)), 0.0
    kappa = float(np.sum(u_perp * s.res)) / uu
    _, sums, _ = _bin_sums(axis, batch_s, np.sum(u_perp * s.res, axis=1)[:, None])
    var = float(np.sum(sums ** 2)) / uu ** 2
    shrink = 1.0 if not np.isfinite(prior_s) else prior_s ** 2 / (prior_s ** 2 + var)
    lever = (jac.T @ u.reshape(-1)) * s.thin
    return ((shrink * kappa) ** 2 + shrink * var) * np.outer(lever, lever), kappa


def score_covariance(s: Sensitivities, errors: ReferenceErrors
                     ) -> tuple[Array, Array, float, float, float]:
    """M of (U5), and the one with the constant bias counted too (the anomalies'), τ_r, the
    batch length of (U3) and s² of (U8)."""
    p = s.jac.shape[2]
    longest = max([g.correlation_s for axis in (errors.roll, errors.pitch, errors.yaw)
                   for g in axis if np.isfinite(g.correlation_s)] + [ACF_REACH_S])
    axis = time_axis(s.t_s, s.boot, LAG_REACH * longest + 1.0)
    sw2 = white_level(axis, s.res)
    jw = (s.jac * np.sqrt(sw2)[None, :, None]).reshape(-1, p)
    white_thin = jw.T @ jw
    m_model = s.thin * white_thin
    scale2 = reference_scale2(s, errors, sw2)
    d = np.matmul(s.jac.transpose(0, 2, 1), s.by_angle)  # (n, P, 3): J_iᵀ K_i
    groups: dict[tuple[float, bool], list[tuple[int, float]]] = {}
    for c, processes in enumerate((errors.roll, errors.pitch, errors.yaw)):
        for proc in processes:
            if proc.sigma_rad > 0:
                groups.setdefault((proc.correlation_s, proc.mean_removed), []).append(
                    (c, proc.sigma_rad))
    tau_r = residual_correlation_s(axis, s.res)
    for (tau, removed), members in groups.items():  # angles sharing a process: one binning
        cs = sorted({c for c, _ in members})
        sens = d[:, :, cs].reshape(len(d), -1)
        both = process_meat(axis, sens, GaussMarkov(1.0, tau, removed), s.thin)
        if scale2 > 1.0 and 0 < tau < np.inf:  # (U8): the excess, as slow as the residuals
            both = both + (scale2 - 1.0) * (both if removed or tau_r <= tau else process_meat(
                axis, sens, GaussMarkov(1.0, tau_r, removed), s.thin))
        k = len(cs)
        for c, sigma in members:
            at = cs.index(c)
            m_model += sigma ** 2 * both[at::k, at::k]  # angles' errors are independent
    if errors.lag_sigma_s > 0 and s.rate is not None:
        lag = np.matmul(d, s.rate[:, :, None])[:, :, 0].sum(axis=0) * s.thin
        m_model += errors.lag_sigma_s ** 2 * np.outer(lag, lag)
    if errors.heading_lag_sigma_s > 0 and s.rate is not None:  # the yaw alone: d_i ψ̇_i
        lag = (d[:, :, 2] * s.rate[:, 2:3]).sum(axis=0) * s.thin
        m_model += errors.heading_lag_sigma_s ** 2 * np.outer(lag, lag)
    # (U3): batch means of the residuals' score
    span = float(axis.max() - axis.min()) if len(axis) else 0.0
    batch = max(BATCH_TAUS * tau_r, MIN_BATCH_S)
    batch = max(min(batch, span / MIN_BATCHES), 1e-3)
    g = np.matmul(s.jac.transpose(0, 2, 1), s.res[:, :, None])[:, :, 0]
    _, sums, _ = _bin_sums(axis, batch, g)
    m_data = s.thin ** 2 * (sums.T @ sums) - (s.thin ** 2 - s.thin) * white_thin
    turn, _ = turn_coupling_meat(s, axis, batch, max(
        [g.correlation_s for g in errors.roll if 0 < g.correlation_s < VERTICAL_DRIFT_S]
        + [REFERENCE_CORRELATION_S]), errors.turn_tilt_s)
    m_model = m_model + turn  # (U9)
    scale = np.sqrt(np.maximum(np.diag(m_model), 1e-300))
    excess = positive_part((m_data - m_model) / np.outer(scale, scale)) * np.outer(scale, scale)
    meat = m_model + excess  # (U5)
    beta = eiv_bias(s, errors, scale2)
    meat = meat + np.outer(beta, beta)  # (U7): A⁻¹ of it is the bias's β βᵀ
    bias = np.zeros((p, p))
    if errors.bias_sigma_rad > 0:
        for c in (0, 1):
            bias += process_meat(axis, d[:, :, c], GaussMarkov(errors.bias_sigma_rad, np.inf),
                                 s.thin)
    return meat, meat + bias, tau_r, batch, scale2


def eiv_score(jac: Array, by_angle: Array, jac_by_angle: Array, curvature: Array) -> Array:
    """(P, 3): ``Σ_i (∂J_i/∂a_c)ᵀ ∂r_i/∂a_c + ½ J_iᵀ ∂²r_i/∂a_c²`` of (U7), from ``jac`` (n, R, P),
    ``by_angle`` and ``curvature`` (n, R, 3) and ``jac_by_angle`` (n, R, P, 3)."""
    n, r, p = jac.shape
    first = np.einsum("nrpc,nrc->pc", jac_by_angle, by_angle)
    return first + 0.5 * jac.reshape(n * r, p).T @ curvature.reshape(n * r, 3)


def eiv_bias(s: Sensitivities, errors: ReferenceErrors, slow_scale2: float = 1.0) -> Array:
    """E g (P,) of (U7): what the reference's random errors shift the score by on average
    (the slow processes' variance at ``slow_scale2`` times the stated, (U8))."""
    p = s.jac.shape[2]
    if s.eiv_score is None:
        return np.zeros(p)
    v = np.array([sum(g.sigma_rad ** 2 * (slow_scale2 if 0 < g.correlation_s < np.inf else 1.0)
                      for g in axis) for axis in (errors.roll, errors.pitch, errors.yaw)])
    return s.eiv_score @ v * s.thin


def sandwich(info: Array, meat: Array, prior_precision: Array | None = None,
             prior_spread: Array | None = None) -> Array:
    """(U2) with held terms (U6). ``info``: A of (U1), the fit's own normal matrix with its
    prior; ``prior_precision`` (P,) Π as the fit used it; ``prior_spread`` (P,) the σ of the
    prior mean's real error (a held term's Π is huge, its spread the loose prior's)."""
    n = len(info)
    pi = np.zeros(n) if prior_precision is None else np.asarray(prior_precision, float)
    spread = np.full(n, np.inf) if prior_spread is None else np.asarray(prior_spread, float)
    with np.errstate(divide="ignore"):
        held = np.isfinite(spread) & (pi * np.where(np.isfinite(spread), spread, 0.0) ** 2
                                       > 1e6)  # Π σ₀² ≫ 1: pinned
    f, h = ~held, held
    cov = np.zeros((n, n))
    a_ff = info[np.ix_(f, f)]
    inv = _pinv(a_ff)
    s0f = np.where(np.isfinite(spread[f]), spread[f], 0.0)
    pf = np.where(np.isfinite(spread[f]), pi[f], 0.0)  # the prior's own error, free terms
    inner = meat[np.ix_(f, f)] + np.diag((pf * s0f) ** 2)
    if np.any(h):
        a_fh = info[np.ix_(f, h)]
        s0h = np.diag(spread[h] ** 2)
        inner = inner + a_fh @ s0h @ a_fh.T
        cov[np.ix_(f, h)] = -inv @ a_fh @ s0h
        cov[np.ix_(h, f)] = cov[np.ix_(f, h)].T
        cov[np.ix_(h, h)] = s0h
    cov[np.ix_(f, f)] = inv @ inner @ inv
    return (cov + cov.T) / 2.0


def _pinv(m: Array) -> Array:
    from companion.estimation.fit import stable_inverse  # fit builds on this module
    return stable_inverse(m)


def honest(s: Sensitivities, errors: ReferenceErrors, info: Array,
           prior_precision: Array | None = None, prior_spread: Array | None = None) -> Honest:
    """The honest covariance (U2)-(U6) of a fit at its solution."""
    meat, with_bias, tau_r, batch, scale2 = score_covariance(s, errors)
    cov = sandwich(info, meat, prior_precision, prior_spread)
    anomaly = sandwich(info, with_bias, prior_precision, prior_spread) \
        if errors.bias_sigma_rad > 0 else cov
    return Honest(cov, _pinv(info), tau_r, batch, anomaly, float(np.sqrt(scale2)))


@dataclass(frozen=True, eq=False)
class Motion:
    """The samples' times and reference attitude (N,), the chart field (N, 3) NED mG, and the
    reference's stated errors: what a fit needs besides its residuals to be honest."""

    t_s: Array
    boot: NDArray[np.int64]
    roll_rad: Array
    pitch_rad: Array
    yaw_rad: Array
    field_ned_mG: Array
    errors: ReferenceErrors


def linear_fit_honest(motion: Motion, rows: Array, idx: NDArray[np.intp], thin: float,
                      res_mG: Array, gain: Array, sigma_mG: Array, info: Array,
                      prior_precision: Array | None, prior_spread: Array | None) -> Honest:
    """:func:`honest` for a fit whose prediction of sample i's reading is linear in p with
    rows ``rows`` (n, 3, P), ``raw_i ≈ T_i + rows_i p`` (the Poisson fit: ``rows_i[j, 4j:4j+4]
    = [T_i; 1]``; the joint fit adds the anomalies' K_i). ``idx``: the samples (of ``motion``)
    the rows are of, each standing for ``thin``; ``res_mG`` (n, 3) the residuals there;
    ``gain`` I + F; ``sigma_mG`` (3,) the noise the fit weighted the axes by. The residual
    moves with the attitude as ``−(I + F) ∂T/∂a`` (the reading does not)."""
    m = motion
    d_t, d2_t = attitude_derivatives(m.field_ned_mG[idx], m.roll_rad[idx], m.pitch_rad[idx],
                                      m.yaw_rad[idx])  # (n, 3, 3) twice
    inv_s = 1.0 / np.asarray(sigma_mG, float)
    by_angle = -np.matmul(gain, d_t) * inv_s[None, :, None]
    curvature = -np.matmul(gain, d2_t) * inv_s[None, :, None]
    n, _, p = rows.shape
    jac = -rows * inv_s[None, :, None]
    # (U7): the rows' T moves with the attitude, ∂J_i/∂a_c = −∂T_i/∂a_c / σ_j in block j
    score = 0.5 * jac.reshape(3 * n, p).T @ curvature.reshape(3 * n, 3)
    for j in range(3):
        score[4 * j:4 * j + 3] -= np.einsum("nkc,nc->kc", d_t, by_angle[:, j, :]) * inv_s[j]
    rate = attitude_rate(m, idx)
    sens = Sensitivities(m.t_s[idx], m.boot[idx], jac, res_mG * inv_s[None, :], by_angle, rate,
                         thin, score)
    return honest(sens, m.errors, info, prior_precision, prior_spread)


def attitude_derivatives(field_ned_mG: ArrayLike, roll_rad: ArrayLike, pitch_rad: ArrayLike,
                         yaw_rad: ArrayLike, step_rad: float = 1e-4) -> tuple[Array, Array]:
    """∂T/∂(roll, pitch, yaw) and ∂²T/∂a² (n, 3, 3) of the earth field in the body
    (frames.earth_to_body), by central differences: [:, :, c] is the derivative by angle c."""
    ned = np.asarray(field_ned_mG, float)
    angles = [np.nan_to_num(np.asarray(a, float)) for a in (roll_rad, pitch_rad, yaw_rad)]
    first = np.empty(angles[0].shape + (3, 3))
    second = np.empty_like(first)
    mid = frames.earth_to_body(ned, *angles)
    for c in range(3):
        up = frames.earth_to_body(ned, *[a + (step_rad if k == c else 0.0)
                                         for k, a in enumerate(angles)])
        dn = frames.earth_to_body(ned, *[a - (step_rad if k == c else 0.0)
                                         for k, a in enumerate(angles)])
        first[..., c] = (up - dn) / (2.0 * step_rad)
        second[..., c] = (up - 2.0 * mid + dn) / step_rad ** 2
    return first, second


def attitude_rate(motion: Motion, idx: NDArray[np.intp]) -> Array:
    """(n, 3) rad/s of the reference attitude at the samples ``idx``, by central differences
    with their neighbours (0 where there are none: a gap, a reboot, an end)."""
    m = motion
    n = len(m.t_s)
    lo, hi = np.clip(idx - 1, 0, n - 1), np.clip(idx + 1, 0, n - 1)
    dt = m.t_s[hi] - m.t_s[lo]
    ok = (m.boot[hi] == m.boot[lo]) & (dt > 0) & (dt < 2 * MAX_STEP_S) & (hi > lo)
    rpy = np.stack([m.roll_rad, m.pitch_rad, m.yaw_rad], axis=1)
    step = rpy[hi] - rpy[lo]
    step[:, 2] = np.angle(np.exp(1j * step[:, 2]))  # across ±180°: the short way
    rate = np.where(ok[:, None], step / np.where(ok, dt, 1.0)[:, None], 0.0)
    return np.nan_to_num(rate)  # no yaw (the yaw-free solve): no yaw rate


def thin_rows(n: int, limit: int = HONEST_SAMPLES) -> tuple[NDArray[np.intp], float]:
    """An even subsample of ``n`` rows of at most ``limit``, and how many each stands for."""
    step = max(1, int(np.ceil(n / limit)))
    idx = np.arange(0, n, step)
    return idx, n / max(len(idx), 1)


__all__ = ["GaussMarkov", "Honest", "Motion", "ReferenceErrors", "Sensitivities",
           "attitude_derivatives", "attitude_rate", "eiv_score", "honest", "linear_fit_honest",
           "process_meat", "reference_scale2", "residual_correlation_s", "sandwich",
           "score_covariance",
           "thin_rows"]

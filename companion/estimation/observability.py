"""How well the motion seen determines the model, and what heading accuracy to expect.

A bare condition number of ``A Aᵀ`` does not say it: rolling at one fixed heading is as well
conditioned as two-axis rolling and yet leaves headings far from the one sailed undetermined.
So the fit's covariance is propagated to the compensated heading over all headings and the
tilts seen (first order):

    ψ̂ = heading(B̂),  B̂ = (I+F)⁻¹ (T' − M),  δB̂ ≈ −(I+F)⁻¹ (δF T + δM)
    δψ = J δB̂,  J = [h_y, −h_x, 0] L / H²     (L levels the body vector, h = L B)

and σψ² = ∇ᵀ Σ ∇ with ∇ = g ⊗ [T;1], g = J (I+F)⁻¹ and Σ the covariance of S = [F | M] —
the fit's honest one (uncertainty.py: correlated residuals, the reference's roll/pitch/yaw
errors and their bias in the fit, the lag, the terms held at the current calibration), so that
this one number holds at sea, and is the same in every output.

The per-sample budget is the heading-errors paper's (17): σψ² = σk²/H² + σB² tan²θ, with the
component noise σk from the fit's residuals and the vertical (roll/pitch) error σB as stated
(its random part and drift: uncertainty.ReferenceErrors.vertical_sigma_deg).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.estimation.fit import TERMS, PoissonFit

Array = NDArray[np.float64]
GRID_HEADINGS_DEG = np.arange(0.0, 360.0, 10.0)
MAX_TILTS = 24


@dataclass(frozen=True)
class ErrorBudget:
    """Heading-errors paper (17): per-sample heading noise from component and vertical errors."""

    sigma_k_mG: float
    horizontal_mG: float
    sigma_B_deg: float
    inclination_deg: float
    component_term_deg: float  # σk / H  (eq. 6)
    vertical_term_deg: float  # σB tan θ  (eq. 13)
    total_deg: float  # (eq. 17)


def error_budget(sigma_k_mG: float, horizontal_mG: float, inclination_deg: float,
                 sigma_B_deg: float) -> ErrorBudget:
    comp = np.degrees(sigma_k_mG / horizontal_mG)  # (eq. 6)
    vert = sigma_B_deg * abs(np.tan(np.radians(inclination_deg)))  # (eq. 13)
    return ErrorBudget(float(sigma_k_mG), float(horizontal_mG), float(sigma_B_deg),
                       float(inclination_deg), float(comp), float(vert),
                       float(np.hypot(comp, vert)))  # (eq. 17)


@dataclass(frozen=True)
class Observability:
    predicted_heading_error_deg: float  # RMS over headings × tilts seen, 1σ
    predicted_heading_error_max_deg: float
    heading_span_deg: float  # of the headings sailed (360 minus the largest gap)
    roll_range_deg: tuple[float, float]  # 2nd..98th percentile
    pitch_range_deg: tuple[float, float]
    condition_number: float
    term_sigma: dict[str, float]
    missing_motion: tuple[str, ...]  # words for what the data lacks (empty when sufficient)


def heading_sigma_deg(fit: PoissonFit, field_ned_mG: ArrayLike, heading_rad: ArrayLike,
                      roll_rad: ArrayLike, pitch_rad: ArrayLike) -> Array:
    """1σ error (deg) of the compensated heading at the given attitudes, from the fit."""
    psi, roll, pitch = np.broadcast_arrays(*(np.asarray(a, float)
                                             for a in (heading_rad, roll_rad, pitch_rad)))
    t = frames.earth_to_body(field_ned_mG, roll, pitch, psi).reshape(-1, 3)
    lvl = frames.euler_to_dcm(roll, pitch, np.zeros_like(roll)).reshape(-1, 3, 3)
    h = np.einsum("nij,nj->ni", lvl, t)
    h2 = h[:, 0] ** 2 + h[:, 1] ** 2
    j = np.einsum("ni,nij->nj", np.stack([h[:, 1], -h[:, 0], np.zeros_like(h2)], 1), lvl)
    g = (j / h2[:, None]) @ np.linalg.inv(fit.model.gain)  # (N, 3)
    a = np.hstack([t, np.ones((len(t), 1))])  # (N, 4)
    grad = (g[:, :, None] * a[:, None, :]).reshape(len(t), 12)  # dψ/dS, S row-major
    var = np.einsum("ni,ij,nj->n", grad, fit.covariance, grad)
    return np.degrees(np.sqrt(np.maximum(var, 0.0))).reshape(psi.shape)


def heading_span_deg(heading_rad: ArrayLike) -> float:
    """Span of headings covered: 360° minus the largest gap between headings seen."""
    h = np.sort(np.mod(np.degrees(np.asarray(heading_rad, float)), 360.0))
    if h.size < 2:
        return 0.0
    gaps = np.diff(np.concatenate([h, [h[0] + 360.0]]))
    return float(360.0 - gaps.max())


def observability(fit: PoissonFit, field_ned_mG: ArrayLike, heading_rad: ArrayLike,
                  roll_rad: ArrayLike, pitch_rad: ArrayLike, limit_deg: float,
                  seed: int = 0) -> Observability:
    """Predicted accuracy over all headings and the tilts seen, and the motion that is missing.

    ``heading_rad``, ``roll_rad``, ``pitch_rad``: (N,) reference attitude of the samples used.
    """
    roll, pitch = np.asarray(roll_rad, float), np.asarray(pitch_rad, float)
    pick = np.random.default_rng(seed).choice(len(roll), size=min(MAX_TILTS, len(roll)),
                                              replace=False)
    tilts_r = np.concatenate([[0.0], roll[pick]])
    tilts_p = np.concatenate([[0.0], pitch[pick]])
    psi = np.radians(GRID_HEADINGS_DEG)[:, None]
    sig = heading_sigma_deg(fit, field_ned_mG, psi, tilts_r[None, :], tilts_p[None, :])
    rms, worst = float(np.sqrt(np.mean(sig ** 2))), float(np.max(sig))
    span = heading_span_deg(heading_rad)
    rr = tuple(float(x) for x in np.degrees(np.percentile(roll, [2, 98])))
    pr = tuple(float(x) for x in np.degrees(np.percentile(pitch, [2, 98])))
    block = fit.covariance[:4, :4]
    d = np.sqrt(np.maximum(np.diag(block), 1e-300))
    cond = float(np.linalg.cond(block / np.outer(d, d)))  # of the correlation: scale-free
    missing = () if rms <= limit_deg else _missing_motion(span, rr, pr, len(roll))
    return Observability(rms, worst, span, rr, pr, cond, fit.term_sigma(), missing)  # type: ignore[arg-type]


def _missing_motion(span: float, roll_range: tuple[float, float],
                    pitch_range: tuple[float, float], n: int) -> tuple[str, ...]:
    """The motion missing in words; where none is, more of it (``n`` samples so far)."""
    return _motion_words(span, roll_range, pitch_range) or (
        f"collect for longer or in livelier sea ({n} samples so far)",)


def _motion_words(span: float, roll_range: tuple[float, float],
                  pitch_range: tuple[float, float]) -> tuple[str, ...]:
    """The turning and tilting missing from what was seen, in words: none when it is all
    there."""
    roll_pp = roll_range[1] - roll_range[0]
    pitch_pp = pitch_range[1] - pitch_range[0]
    words = []
    if span < 90.0 and (pitch_pp < 3.0 or roll_pp < 3.0):
        words.append(f"turn through at least 90° (headings seen span {span:.0f}°)")
        axis = "pitch as well as roll" if pitch_pp < roll_pp else "roll as well as pitch"
        words.append(f"needs {axis} (roll {roll_pp:.1f}°, pitch {pitch_pp:.1f}° peak to peak)")
    elif span < 90.0:
        words.append(f"turn through at least 90° (headings seen span {span:.0f}°)")
    elif span < 270.0:
        words.append(f"turn further, through more headings (headings seen span {span:.0f}°)")
    if roll_pp < 3.0 and pitch_pp < 3.0:
        words.append(f"needs rolling or pitching of a few degrees: the vertical terms cannot be "
                     f"seen on a level hull (roll {roll_pp:.1f}°, pitch {pitch_pp:.1f}°)")
    return tuple(words)


__all__ = ["ErrorBudget", "Observability", "TERMS", "error_budget", "heading_sigma_deg",
           "heading_span_deg", "observability"]

"""The field as the samples show it, where no chart can give it (no position or no date).

A heading-only calibration does not need the field's declination (no heading reference can be
had without it: the yaw-free solve, :mod:`yawfree`) and sees its intensity only as an overall
gain; what it needs are the targets of the yaw-free residuals, the vertical ``Z = T sin θ`` and
horizontal ``H = T cos θ`` (heading-errors paper (1)-(2)). Here they come from the samples:

1. moments of the samples as the vehicle corrects them, per sample T, η, H, ψ (paper (1)-(3)):
   ``T₀`` the median T, ``θ₀ = atan(η̃ / H̃)`` of the median levelled vertical and horizontal;
2. the yaw-free solve from there with the inclination δI and the intensity ε both free (broad
   prior, never dropped) and the overall gain held at the current calibration's (the trace of
   F, as with ``--known-scale``: a pure scale, which no heading sees, so holding it costs the
   heading nothing and makes the intensity estimable):
   ``T = (1 + ε) T₀``, ``θ = θ₀ + δI``.

The calibration's own solve then frees δI (and ε) again about this field, so its predicted
error counts the inclination as the unknown it is. The yaw offset is the circular mean of the
vehicle's yaw minus the samples' magnetic heading (step 2's model): the frame the vehicle's yaw
is in, for the starts of the solves; it is not a declination (the vehicle's compass made both).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from companion import frames
from companion.estimation.fit import Prior
from companion.estimation.localfield import measured_field
from companion.estimation.yawfree import fit_yaw_free_joint

FIRST_SAMPLES = 2_000  # step 2 runs on an even subsample of at most this many


@dataclass(frozen=True)
class SampleField:
    """The field of :func:`sample_field`: intensity (the current gain's scale), inclination,
    and the vehicle's yaw frame (NaN without a yaw)."""

    total_mG: float
    inclination_deg: float
    yaw_offset_deg: float


def _moments(body: np.ndarray, roll: np.ndarray, pitch: np.ndarray) -> tuple[float, float]:
    m = measured_field(body, roll, pitch, None, sigma_k_mG=0.0, sigma_B_deg=0.0)
    ok = np.isfinite(m.total_mG) & (m.total_mG > 0)
    if not ok.any():
        raise ValueError("no finite magnetometer sample to estimate the field from")
    return float(np.median(m.total_mG[ok])), float(np.degrees(np.arctan2(
        np.median(m.vertical_mG[ok]), np.median(m.horizontal_mG[ok]))))


def sample_field(published_mG: ArrayLike, raw_mG: ArrayLike, roll_rad: ArrayLike,
                 pitch_rad: ArrayLike, yaw_rad: ArrayLike, prior: Prior) -> SampleField:
    """The field (module docstring) of samples (N, 3) mG as the vehicle published them and raw
    (its correction undone, body FRD), at roll, pitch, yaw (N,) rad; ``prior``: the current
    calibration, whose overall gain sets the scale."""
    pub, raw = np.asarray(published_mG, float), np.asarray(raw_mG, float)
    roll, pitch, yaw = (np.asarray(a, float) for a in (roll_rad, pitch_rad, yaw_rad))
    total, incl = _moments(pub, roll, pitch)
    k = slice(None, None, max(1, len(raw) // FIRST_SAMPLES))
    inc = np.radians(incl)
    ned = np.array([total * np.cos(inc), 0.0, total * np.sin(inc)])
    try:
        joint = fit_yaw_free_joint(raw[k], roll[k], pitch[k], np.tile(ned, (len(raw[k]), 1)),
                                   prior=prior, estimate=("inclination", "intensity"),
                                   known_scale=True, free=("inclination", "intensity"))
        total *= 1.0 + joint.anomaly.intensity_pct / 100.0
        incl += joint.anomaly.inclination_deg
        corrected = joint.fit.model.correct(raw)
    except (ArithmeticError, ValueError):  # no solve from so little: the moments stand
        corrected = pub
    d = frames.wrap_pi(yaw - frames.heading(corrected, roll, pitch))
    d = d[np.isfinite(d)]
    offset = float(np.degrees(np.arctan2(np.mean(np.sin(d)), np.mean(np.cos(d))))) if len(d) \
        else float("nan")
    return SampleField(total, incl, offset)

"""Time lag between the magnetometer and attitude streams (they come from different filters).

If the magnetometer is late by τ, a sample stamped t saw the field of t − τ:
``raw(t) = P(T(t − τ)) ≈ P(T(t)) − τ dP(T)/dt`` with ``P`` the Poisson model; so the fit's
residual ``e = raw − P(T)`` is ``−τ Ṗ`` plus noise, and one least-squares step gives
``τ = −Σ e·Ṗ / Σ Ṗ·Ṗ`` with ``σ_τ = σ_e / sqrt(Σ Ṗ·Ṗ)``. The rolling makes ``Ṗ`` large, which
is also what makes the lag matter.

Without a trusted heading (the yaw-free solve) the predicted field ``P(T)`` needs the yaw, and a
yaw the EKF pulls towards the compass moves with the rolling: the lag would come out wrong
(0.1 s for none on a moderate sea). The vertical alone needs no yaw: the corrected field
``b`` levelled by roll and pitch must show the model's vertical ``Z`` (heading-errors paper
(2)), and a late ``b`` misses by ``e = (L b)_z − Z = −τ (L ḃ)_z = τ (L̇ b)_z`` (since ``L b`` is
fixed in the levelled frame, ``L ḃ = −L̇ b``; ``L̇`` from the attitude, which is far less noisy
than differencing the magnetometer).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.model import PoissonModel

Array = NDArray[np.float64]
MAX_STEP_S = 0.5  # no derivative across gaps longer than this


@dataclass(frozen=True)
class LagEstimate:
    lag_s: float  # > 0: the magnetometer is late
    sigma_s: float
    samples: int


def _rate(t: Array, boot: Array, x: Array) -> tuple[Array, NDArray[np.bool_]]:
    """Central differences d x / dt (N, ...) and where they exist (both neighbours close)."""
    dt = np.diff(t)
    same = (np.diff(boot) == 0) & (dt > 0) & (dt < MAX_STEP_S)
    rate = np.zeros_like(x)
    ok = np.zeros(len(t), dtype=bool)
    idx = np.flatnonzero(same[:-1] & same[1:]) + 1
    step = (t[idx + 1] - t[idx - 1]).reshape((-1,) + (1,) * (x.ndim - 1))
    rate[idx] = (x[idx + 1] - x[idx - 1]) / step
    ok[idx] = True
    return rate, ok


def estimate_lag(t_s: ArrayLike, boot: ArrayLike, earth_body_mG: ArrayLike, raw_mG: ArrayLike,
                 model: PoissonModel, weights: ArrayLike | None = None) -> LagEstimate:
    """Lag of raw (N, 3) behind the attitude that gave T (N, 3), from a fitted ``model``."""
    t = np.asarray(t_s, dtype=float)
    pred = model.distort(np.asarray(earth_body_mG, dtype=float))
    e = np.asarray(raw_mG, dtype=float) - pred
    w = np.ones(len(t)) if weights is None else np.asarray(weights, dtype=float)
    rate, ok = _rate(t, np.asarray(boot), pred)
    return _solve(e, rate, ok & (w > 0))


def estimate_lag_vertical(t_s: ArrayLike, boot: ArrayLike, roll_rad: ArrayLike,
                          pitch_rad: ArrayLike, raw_mG: ArrayLike, model: PoissonModel,
                          vertical_mG: ArrayLike, weights: ArrayLike | None = None
                          ) -> LagEstimate:
    """Lag of raw (N, 3) behind roll and pitch (N,) rad, from the vertical alone: no yaw."""
    t = np.asarray(t_s, dtype=float)
    roll, pitch = np.asarray(roll_rad, float), np.asarray(pitch_rad, float)
    b = model.correct(np.asarray(raw_mG, dtype=float))
    lvl = frames.euler_to_dcm(roll, pitch, np.zeros_like(roll))  # L (N, 3, 3)
    lvl_rate, ok = _rate(t, np.asarray(boot), lvl)
    e = np.einsum("nj,nj->n", lvl[:, 2], b) - np.asarray(vertical_mG, float)  # (L b)_z − Z
    rate = -np.einsum("nj,nj->n", lvl_rate[:, 2], b)  # (L ḃ)_z = −(L̇ b)_z
    w = np.ones(len(t)) if weights is None else np.asarray(weights, dtype=float)
    return _solve(e[:, None], rate[:, None], ok & (w > 0))


def _solve(e: Array, rate: Array, ok: NDArray[np.bool_]) -> LagEstimate:
    """τ = −Σ e·ṙ / Σ ṙ·ṙ over the samples ``ok``, and its σ."""
    num = float(np.sum(e[ok] * rate[ok]))
    den = float(np.sum(rate[ok] ** 2))
    if den <= 0 or np.count_nonzero(ok) < 10:
        return LagEstimate(0.0, float("inf"), int(np.count_nonzero(ok)))
    tau = -num / den
    resid = e[ok] + tau * rate[ok]
    sigma_e = float(np.sqrt(np.mean(resid ** 2)))
    return LagEstimate(tau, sigma_e / np.sqrt(den), int(np.count_nonzero(ok)))

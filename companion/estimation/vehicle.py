"""What the vehicle gets: ArduPilot's own correction fitted to the ship, and the heading error
ArduPilot will show with it.

ArduPilot (AP_Compass_Backend::rotate_field, then ::correct_field) publishes, for a sensor
sample ``r``, the int16 (truncated toward zero) of::

    c = W · SCALE · (O r + OFS)                                               (V1)

``O`` is COMPASS_ORIENTn for an external compass and AHRS_ORIENTATION for an internal one (never
both); ``W`` the symmetric DIA/ODI matrix. With the fitted Poisson model in the body-aligned
frame of the current orientation, ``r_b = O_now r = (I + F) B + M`` (vessel paper (1)), the
vehicle's magnetic heading error at an attitude (ψ, φ, θ) is::

    δψ = heading(trunc(W SCALE (O O_nowᵀ r_b + OFS)), φ, θ) − (ψ + δD)        (V2)

with ``δD`` the local declination's anomaly against ArduPilot's chart (its COMPASS_DEC).
When the orientation cannot change (an internal compass, no free custom rotation, no reboot),
``A = W·SCALE`` (symmetric) and ``OFS`` are fitted directly by minimising (V2) over every
heading and the tilts seen (:func:`fit_symmetric`): the part of a soft-iron rotation that turns
the vertical field into the horizontal is, at small tilt, largely an offset, which OFS holds.

The vehicle's predicted error (:func:`predict`) is the RMS over that grid of (V2) evaluated on
the fitted model (what the written parameters cannot hold), combined with the fit's own heading
uncertainty (``observability.predicted_heading_error_deg``, which the written correction
inherits to first order); ArduPilot's EKF and DCM use the float field, so its own heading has
no truncation, while a heading read from its int16 messages has (``published_deg``)::

    σ_vehicle² = mean(δψ²) + σ_fit²                                           (V3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import ardupilot, frames
from companion.estimation.fit import TERMS
from companion.estimation.observability import GRID_HEADINGS_DEG
from companion.model import PoissonModel

Array = NDArray[np.float64]
GRID_TILTS = 32  # tilts drawn from those seen (plus level), for every grid heading
GAUGE_WEIGHT = 0.1  # weight of |c| = |B| (heading alone cannot fix the overall gain)


@dataclass(frozen=True, eq=False)
class Grid:
    """Attitudes the vehicle's heading is judged at: every GRID_HEADINGS_DEG × tilts seen."""

    heading_rad: Array  # (N,)
    roll_rad: Array  # (N,)
    pitch_rad: Array  # (N,)

    @classmethod
    def of(cls, roll_rad: ArrayLike, pitch_rad: ArrayLike, seed: int = 0) -> "Grid":
        roll, pitch = np.asarray(roll_rad, float), np.asarray(pitch_rad, float)
        pick = np.random.default_rng(seed).choice(len(roll), size=min(GRID_TILTS, len(roll)),
                                                  replace=False)
        tr, tp = np.concatenate([[0.0], roll[pick]]), np.concatenate([[0.0], pitch[pick]])
        psi = np.radians(GRID_HEADINGS_DEG)
        return cls(np.repeat(psi, len(tr)), np.tile(tr, len(psi)), np.tile(tp, len(psi)))


def _target(model: PoissonModel, field_ned_mG: ArrayLike, grid: Grid
            ) -> tuple[Array, Array, Array]:
    """(B (N, 3) earth field in the body, r_b (N, 3) what the magnetometer sees, heading (N,))."""
    b = frames.earth_to_body(np.asarray(field_ned_mG, float), grid.roll_rad, grid.pitch_rad,
                             grid.heading_rad)
    return b, model.distort(b), frames.heading(b, grid.roll_rad, grid.pitch_rad)


def heading_errors_deg(correction: ardupilot.CompassCorrection, model: PoissonModel,
                       now_orientation: ArrayLike, field_ned_mG: ArrayLike, grid: Grid,
                       declination_anomaly_deg: float = 0.0, truncate: bool = True) -> Array:
    """(V2): the vehicle's magnetic heading error (N,) deg with ``correction`` in effect, for a
    ship whose body-aligned raw field (frame of ``now_orientation``) is ``model``."""
    b, r_b, psi = _target(model, field_ned_mG, grid)
    published = correction.apply(r_b @ np.asarray(now_orientation, float))  # r_s = O_nowᵀ r_b
    if truncate:
        published = ardupilot.truncate_int16(published)
    seen = frames.heading(published, grid.roll_rad, grid.pitch_rad)
    return np.degrees(frames.wrap_pi(seen - psi - np.radians(declination_anomaly_deg)))


@dataclass(frozen=True, eq=False)
class SymmetricFit:
    """``A = SCALE·W`` (3, 3) symmetric and ``OFS`` (3,) mG minimising (V2) at fixed O."""

    matrix: Array
    offsets_mG: Array
    rms_deg: float  # (V2) RMS over the grid, before int16 truncation


def fit_symmetric(model: PoissonModel, field_ned_mG: ArrayLike, grid: Grid,
                  declination_anomaly_deg: float = 0.0, iterations: int = 50) -> SymmetricFit:
    """Offsets and a symmetric matrix that make heading(A (r_b + OFS)) the ship's heading over
    the grid (Levenberg-Marquardt on (V2), float, with a weak |c| = |B| gauge; analytic
    Jacobian, as in :mod:`observability`: dψ/dc = [h_y, −h_x, 0] L / H²), started from the polar
    split ``(I + F)⁻¹ = S R`` with R dropped."""
    b, r_b, psi = _target(model, field_ned_mG, grid)
    psi = psi + np.radians(declination_anomaly_deg)
    b_norm = np.linalg.norm(b, axis=1)
    lvl = frames.euler_to_dcm(grid.roll_rad, grid.pitch_rad, np.zeros_like(grid.roll_rad))
    iu = np.triu_indices(3)
    n = len(psi)

    def unpack(p: Array) -> tuple[Array, Array]:
        a = np.zeros((3, 3))
        a[iu] = p[:6]
        return a + np.triu(a, 1).T, p[6:]

    def residual(p: Array) -> tuple[Array, Array, Array]:
        a, ofs = unpack(p)
        u = r_b + ofs
        c = u @ a.T
        h = np.einsum("nij,nj->ni", lvl, c)
        dpsi = frames.wrap_pi(np.arctan2(-h[:, 1], h[:, 0]) - psi)
        c_norm = np.linalg.norm(c, axis=1)
        return np.concatenate([dpsi, GAUGE_WEIGHT * (c_norm / b_norm - 1.0)]), u, c

    def jacobian(p: Array, u: Array, c: Array) -> Array:
        a, _ = unpack(p)
        h = np.einsum("nij,nj->ni", lvl, c)
        h2 = h[:, 0] ** 2 + h[:, 1] ** 2
        g = np.einsum("ni,nij->nj", np.stack([h[:, 1], -h[:, 0], np.zeros(n)], 1), lvl)
        g /= h2[:, None]  # dψ/dc (N, 3), sign as heading = atan2(−h_y, h_x)
        gn = GAUGE_WEIGHT * c / (np.linalg.norm(c, axis=1) * b_norm)[:, None]
        jac = np.empty((2 * n, 9))
        for k, (i, j) in enumerate(zip(*iu)):  # dc/dA_ij = e_i u_j + e_j u_i (i ≠ j)
            for rows, d in ((slice(0, n), g), (slice(n, 2 * n), gn)):
                jac[rows, k] = d[:, i] * u[:, j] + (d[:, j] * u[:, i] if i != j else 0.0)
        jac[:n, 6:], jac[n:, 6:] = g @ a, gn @ a  # dc/dOFS = A
        return jac

    s, _ = ardupilot.polar_split(model)
    p = np.concatenate([s[iu], -model.hard_iron_mG])
    scale = np.concatenate([np.ones(6), np.full(3, 100.0)])  # A ~ 1, OFS ~ 100 mG
    res, u, c = residual(p)
    cost, lam = float(res @ res), 1e-4
    for _ in range(iterations):
        jac = jacobian(p, u, c)
        jtj, jtr = jac.T @ jac, jac.T @ res
        while lam <= 1e8:
            step = np.linalg.solve(jtj + lam * np.diag(np.diag(jtj) + 1e-12), -jtr)
            trial, tu, tc = residual(p + step)
            if float(trial @ trial) < cost:
                break
            lam *= 10.0
        else:
            break
        gained = cost - float(trial @ trial)
        p, res, u, c, cost, lam = p + step, trial, tu, tc, float(trial @ trial), lam / 10.0
        if gained <= 1e-9 * cost or np.max(np.abs(step) / scale) < 1e-9:
            break
    a, ofs = unpack(p)
    return SymmetricFit(a, ofs, float(np.degrees(np.sqrt(np.mean(res[:n] ** 2)))))


def vertical_rotation_sigma_rad(covariance: ArrayLike) -> float:
    """1σ of the soft iron's rotation about the body's vertical, ``(d − b)/2`` (vessel paper
    (3): the circular deviation A), from the fit's covariance (12×12 of TERMS)."""
    c = np.asarray(covariance, float)
    g = np.zeros(12)
    g[TERMS.index("d")], g[TERMS.index("b")] = 0.5, -0.5
    return float(np.sqrt(max(g @ c @ g, 0.0)))


def without_vertical_rotation(model: PoissonModel, held: PoissonModel) -> PoissonModel:
    """``model`` with its rotation about the body's vertical relative to ``held`` taken out:
    ``I + F' = (I + F) R_z(−α)``, α the angle of ``(I + F_held)⁻¹ (I + F)`` about z. Without a
    true-heading reference that rotation (the circular deviation A) is barely seen: it stays as
    the vehicle has it."""
    rel = np.linalg.solve(held.gain, model.gain)
    alpha = float(np.arctan2(rel[1, 0] - rel[0, 1], rel[0, 0] + rel[1, 1]))
    c, s = np.cos(alpha), np.sin(alpha)
    rz_back = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])  # R_z(−α)
    return PoissonModel(model.gain @ rz_back - np.eye(3), model.hard_iron_mG.copy())


@dataclass(frozen=True)
class VehicleError:
    """(V3) for one set of parameters on the vehicle: of ArduPilot's own heading (its EKF and
    DCM use the float field) and of the heading read from the int16 messages it publishes."""

    predicted_deg: float  # σ_vehicle (V3), float field: what ArduPilot's heading shows
    published_deg: float  # (V3) with int16 truncation: a heading read from RAW_IMU/SCALED_IMUn
    written_deg: float  # RMS of (V2) on the fitted model, float: what the parameters cannot hold
    max_deg: float  # max |(V2)| over the grid, float
    fit_sigma_deg: float  # σ_fit


def predict(correction: ardupilot.CompassCorrection, model: PoissonModel,
            now_orientation: ArrayLike, field_ned_mG: ArrayLike, grid: Grid,
            fit_sigma_deg: float, declination_anomaly_deg: float = 0.0) -> VehicleError:
    """(V3): the heading error ArduPilot will show with ``correction``, and from its messages."""
    err, err16 = (heading_errors_deg(correction, model, now_orientation, field_ned_mG, grid,
                                     declination_anomaly_deg, truncate) for truncate in (False, True))
    rms, rms16 = (float(np.sqrt(np.mean(e ** 2))) for e in (err, err16))
    return VehicleError(float(np.hypot(rms, fit_sigma_deg)), float(np.hypot(rms16, fit_sigma_deg)),
                        rms, float(np.max(np.abs(err))), float(fit_sigma_deg))


HARM_SIGMAS = 2.0  # a change must gain this many σ of vehicle heading, else keep


def bias_heading_sigma_deg(vertical_bias_deg: float, field_ned_mG: ArrayLike) -> float:
    """The heading error a constant roll/pitch bias of the reference (σ ``vertical_bias_deg``
    per axis) makes: heading-errors paper (17)'s ``σB tan θ``, θ the field's inclination. The
    fit takes such a bias into the soft iron (it is right in the biased vertical's frame), so
    a change of calibration this small may be the bias of this voyage's reference, not the
    compass: real EKFs' biases change from run to run."""
    n, e, d = np.asarray(field_ned_mG, float)
    return float(vertical_bias_deg * abs(d) / max(np.hypot(n, e), 1e-9))


def decide(current: VehicleError, new: VehicleError, bias_deg: float = 0.0) -> tuple[str, str]:
    """Do no harm: ("change" | "keep", why). The current calibration is judged on the same fit
    (its (V2) on the fitted model); the new set must be better by more than HARM_SIGMAS of
    σ_fit and of what the reference's constant bias can make (``bias_deg``,
    :func:`bias_heading_sigma_deg`), in quadrature."""
    gain = current.written_deg - new.written_deg
    margin = HARM_SIGMAS * float(np.hypot(new.fit_sigma_deg, bias_deg))
    if gain > margin:
        return "change", (f"{current.written_deg:.3f}° now, {new.predicted_deg:.3f}° with the new "
                          f"parameters")
    return "keep", (f"keep the current calibration: it shows {current.written_deg:.3f}° on this "
                    f"fit, the new parameters {new.written_deg:.3f}°, not better by more than "
                    f"{margin:.3f}° ({HARM_SIGMAS:.0f}σ of the fit and of the reference's bias)")


__all__ = ["Grid", "SymmetricFit", "VehicleError", "bias_heading_sigma_deg", "decide",
           "fit_symmetric", "heading_errors_deg", "predict", "without_vertical_rotation"]

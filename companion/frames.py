"""Rotations and headings: Euler ZYX <-> DCM (body FRD, earth NED), tilt-compensated heading.

All functions are pure and vectorised: angles in radians, arrays shaped (N,) or (N, 3) / (N, 3, 3).
The DCM ``C`` maps body to earth: ``v_ned = C @ v_body``, ``C = Rz(yaw) @ Ry(pitch) @ Rx(roll)``
(the convention of ArduPilot's ``Matrix3f::from_euler`` and of the vessel paper (4)).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]


def euler_to_dcm(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """Body->NED rotation matrices, shape (..., 3, 3), from ZYX Euler angles in radians."""
    r, p, y = np.broadcast_arrays(*(np.asarray(a, dtype=float) for a in (roll, pitch, yaw)))
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    c = np.empty(r.shape + (3, 3))
    c[..., 0, 0] = cp * cy
    c[..., 0, 1] = sr * sp * cy - cr * sy
    c[..., 0, 2] = cr * sp * cy + sr * sy
    c[..., 1, 0] = cp * sy
    c[..., 1, 1] = sr * sp * sy + cr * cy
    c[..., 1, 2] = cr * sp * sy - sr * cy
    c[..., 2, 0] = -sp
    c[..., 2, 1] = sr * cp
    c[..., 2, 2] = cr * cp
    return c


def dcm_to_euler(c: ArrayLike) -> tuple[Array, Array, Array]:
    """ZYX Euler angles (roll, pitch, yaw) in radians from body->NED matrices (..., 3, 3)."""
    m = np.asarray(c, dtype=float)
    roll = np.arctan2(m[..., 2, 1], m[..., 2, 2])
    pitch = -np.arcsin(np.clip(m[..., 2, 0], -1.0, 1.0))
    yaw = np.arctan2(m[..., 1, 0], m[..., 0, 0])
    return roll, pitch, yaw


def earth_to_body(field_ned: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """Rotate an earth-frame vector (N, 3) or (3,) into the body (FRD): ``C.T @ v``, i.e.
    ``Rx(roll).T @ Ry(pitch).T @ Rz(yaw).T @ v``, one axis at a time (no (N, 3, 3) built)."""
    v = np.asarray(field_ned, dtype=float)
    r, p, y = (np.asarray(a, dtype=float) for a in (roll, pitch, yaw))
    cy, sy = np.cos(y), np.sin(y)
    u0, u1 = cy * v[..., 0] + sy * v[..., 1], cy * v[..., 1] - sy * v[..., 0]  # Rz.T
    cp, sp = np.cos(p), np.sin(p)
    w0, w2 = cp * u0 - sp * v[..., 2], sp * u0 + cp * v[..., 2]  # Ry.T
    cr, sr = np.cos(r), np.sin(r)
    return np.stack(np.broadcast_arrays(w0, cr * u1 + sr * w2, cr * w2 - sr * u1), axis=-1)


def level(field_body: ArrayLike, roll: ArrayLike, pitch: ArrayLike) -> Array:
    """Body vector (N, 3) rotated into the heading frame (yaw left out): ``Ry(p) @ Rx(r) @ v``."""
    v = np.asarray(field_body, dtype=float)
    r, p = (np.asarray(a, dtype=float) for a in (roll, pitch))
    cr, sr = np.cos(r), np.sin(r)
    x1, x2 = cr * v[..., 1] - sr * v[..., 2], sr * v[..., 1] + cr * v[..., 2]  # Rx
    cp, sp = np.cos(p), np.sin(p)
    return np.stack(np.broadcast_arrays(cp * v[..., 0] + sp * x2, x1,
                                        cp * x2 - sp * v[..., 0]), axis=-1)  # Ry


def heading(field_body: ArrayLike, roll: ArrayLike, pitch: ArrayLike) -> Array:
    """Tilt-compensated magnetic heading in radians [0, 2π) of the body-frame field (N, 3)."""
    h = level(field_body, roll, pitch)
    return np.mod(np.arctan2(-h[..., 1], h[..., 0]), 2.0 * np.pi)


def wrap_pi(angle: ArrayLike) -> Array:
    """Angle(s) wrapped to [-π, π)."""
    return np.mod(np.asarray(angle, dtype=float) + np.pi, 2.0 * np.pi) - np.pi


def wrap_180(angle_deg: ArrayLike) -> Array:
    """Angle(s) in degrees wrapped to [-180, 180)."""
    return np.mod(np.asarray(angle_deg, dtype=float) + 180.0, 360.0) - 180.0


def wrap_360(angle_deg: ArrayLike) -> Array:
    """Angle(s) in degrees wrapped to [0, 360)."""
    return np.mod(np.asarray(angle_deg, dtype=float), 360.0)


def rotation_angle(r: ArrayLike) -> float:
    """Angle in radians of a rotation matrix (3, 3)."""
    m = np.asarray(r, dtype=float)
    return float(np.arccos(np.clip((np.trace(m) - 1.0) / 2.0, -1.0, 1.0)))

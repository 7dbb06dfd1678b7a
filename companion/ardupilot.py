"""ArduPilot's COMPASS_* semantics: apply and undo the vehicle's correction, split a Poisson
model into parameters, read and write parameter files.

AP_Compass (AP_Compass_Backend::rotate_field then ::correct_field) turns a sensor-frame sample
``r`` into the field it publishes (RAW_IMU / SCALED_IMU2 / SCALED_IMU3 x/y/zmag, mG)::

    c = W @ (SCALE * (O @ r + OFS))          (+ motor term, not modelled: COMPASS_MOT* = 0)

``O`` is the orientation: COMPASS_ORIENTn alone for an external compass, AHRS_ORIENTATION alone
for an internal one, never composed (AP_Compass_Backend::rotate_field; the drivers set
COMPASS_EXTERNn at boot unless it is 2, "forced external", so an internal compass takes
COMPASS_ORIENTn only with 2, and then no longer follows AHRS_ORIENTATION); 101/102 are the
custom rotations CUST_ROT1/2_ROLL/PITCH/YAW, read at boot,
``SCALE`` is ignored outside [1/1.5, 1.5] (the default 0 included), and ``W`` is the symmetric
matrix of COMPASS_DIAn_* (diagonal; all zero means 1) and COMPASS_ODIn_* (XY, XZ, YZ).

The Poisson model is fitted in the body-aligned raw frame ``r_b = O @ r`` (the frame the vehicle
already believes is the body). A fitted model ``r_b = (I + F) B + M`` is realised by the polar
split ``(I + F)^-1 = S @ R`` (S symmetric positive definite, R a rotation):
SCALE = trace(S)/3, W = S / SCALE, and the orientation becomes the custom rotation ``R @ O``
with OFS = -R @ M; where R cannot be written, :mod:`companion.estimation.vehicle` fits OFS and
SCALE·W directly to the heading the vehicle will show (:mod:`companion.vehicle_params`).
"""

from __future__ import annotations

import math
import os
import re
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import frames
from companion.model import PoissonModel

Array = NDArray[np.float64]

MIN_SCALE = 1.0 / 1.5  # COMPASS_MIN_SCALE_FACTOR
MAX_SCALE = 1.5  # COMPASS_MAX_SCALE_FACTOR
OFFSETS_MAX_DEFAULT = 1800.0  # COMPASS_OFFS_MAX default (AP_COMPASS_OFFSETS_MAX_DEFAULT)
CUSTOM_ROTATIONS = (101, 102)  # ROTATION_CUSTOM_1/2 -> CUST_ROT1_*, CUST_ROT2_*

# enum Rotation (AP_Math/rotations.h) as (roll, pitch, yaw) in degrees: v' = C(roll,pitch,yaw) v
ROTATIONS_DEG: dict[int, tuple[float, float, float]] = {
    0: (0, 0, 0), 1: (0, 0, 45), 2: (0, 0, 90), 3: (0, 0, 135), 4: (0, 0, 180), 5: (0, 0, 225),
    6: (0, 0, 270), 7: (0, 0, 315), 8: (180, 0, 0), 9: (180, 0, 45), 10: (180, 0, 90),
    11: (180, 0, 135), 12: (0, 180, 0), 13: (180, 0, 225), 14: (180, 0, 270), 15: (180, 0, 315),
    16: (90, 0, 0), 17: (90, 0, 45), 18: (90, 0, 90), 19: (90, 0, 135), 20: (270, 0, 0),
    21: (270, 0, 45), 22: (270, 0, 90), 23: (270, 0, 135), 24: (0, 90, 0), 25: (0, 270, 0),
    26: (0, 180, 90), 27: (0, 180, 270), 28: (90, 90, 0), 29: (180, 90, 0), 30: (270, 90, 0),
    31: (90, 180, 0), 32: (270, 180, 0), 33: (90, 270, 0), 34: (180, 270, 0), 35: (270, 270, 0),
    36: (90, 180, 90), 37: (90, 0, 270), 38: (90, 68.8, 293.3), 39: (0, 315, 0),
    40: (90, 315, 0), 41: (0, 7, 0), 42: (45, 0, 0), 43: (315, 0, 0),
}


def dequantise(published_mG: ArrayLike) -> Array:
    """Best estimate of the float field behind ArduPilot's int16 (truncated toward zero):
    the middle of the interval, ``v + 0.5 sign(v)`` (0 stays 0), removing a ±0.5 mG bias."""
    v = np.asarray(published_mG, dtype=float)
    return v + 0.5 * np.sign(v)


class ParamError(ValueError):
    """Parameters that ArduPilot would not accept, or a parameter file that cannot be read."""


def names(index: int) -> dict[str, str]:
    """Parameter names of compass ``index`` (1, 2 or 3)."""
    if index not in (1, 2, 3):
        raise ParamError(f"ArduPilot has compasses 1..3, not {index}")
    n = "" if index == 1 else str(index)
    return {"ofs": f"COMPASS_OFS{n}_", "dia": f"COMPASS_DIA{n}_", "odi": f"COMPASS_ODI{n}_",
            "scale": f"COMPASS_SCALE{n}", "orient": f"COMPASS_ORIENT{n}",
            "external": "COMPASS_EXTERNAL" if index == 1 else f"COMPASS_EXTERN{n}",
            "dev_id": f"COMPASS_DEV_ID{n}"}


def rotation_matrix(rotation: int, params: Mapping[str, float]) -> Array:
    """Matrix of an ArduPilot ``enum Rotation`` value; 101/102 read CUST_ROT1/2_* (degrees)."""
    rotation = int(rotation)
    if rotation in CUSTOM_ROTATIONS:
        k = rotation - 100
        rpy = [params.get(f"CUST_ROT{k}_{a}", 0.0) for a in ("ROLL", "PITCH", "YAW")]
    elif rotation in ROTATIONS_DEG:
        rpy = list(ROTATIONS_DEG[rotation])
    else:
        raise ParamError(f"orientation {rotation} is not an ArduPilot rotation")
    return frames.euler_to_dcm(*np.radians(rpy))


def orientation_param(index: int, params: Mapping[str, float]) -> tuple[str, int]:
    """Which orientation parameter applies to a compass, and its value."""
    n = names(index)
    external = int(params.get(n["external"], 1)) != 0
    name = n["orient"] if external else "AHRS_ORIENTATION"
    return name, int(params.get(name, 0))


@dataclass(frozen=True, eq=False)
class CompassCorrection:
    """The correction a vehicle applies to compass ``index``: ``c = W @ (scale * (O r + ofs))``."""

    index: int
    orientation: Array  # O (3, 3)
    offsets_mG: Array  # OFS (3,)
    scale: float  # effective SCALE (1 when ArduPilot ignores it)
    matrix: Array  # W (3, 3), symmetric
    defaults_used: tuple[str, ...] = ()

    @classmethod
    def identity(cls, index: int = 1) -> "CompassCorrection":
        return cls(index, np.eye(3), np.zeros(3), 1.0, np.eye(3))

    @classmethod
    def from_params(cls, index: int, params: Mapping[str, float]) -> "CompassCorrection":
        """Correction in effect given the vehicle's parameters (missing ones take defaults)."""
        n = names(index)
        wanted = [n["ofs"] + a for a in "XYZ"] + [n["dia"] + a for a in "XYZ"] + \
                 [n["odi"] + a for a in "XYZ"] + [n["scale"], n["orient"]]
        missing = tuple(k for k in wanted if k not in params)
        ofs = np.array([params.get(n["ofs"] + a, 0.0) for a in "XYZ"], dtype=float)
        dia = np.array([params.get(n["dia"] + a, 0.0) for a in "XYZ"], dtype=float)
        odi = np.array([params.get(n["odi"] + a, 0.0) for a in "XYZ"], dtype=float)
        if not dia.any():
            dia = np.ones(3)  # AP_Compass_Backend::correct_field: all-zero DIA means 1
        w = np.array([[dia[0], odi[0], odi[1]], [odi[0], dia[1], odi[2]], [odi[1], odi[2], dia[2]]])
        s = float(params.get(n["scale"], 0.0))
        scale = s if MIN_SCALE <= s <= MAX_SCALE else 1.0  # Compass::have_scale_factor
        _, rot = orientation_param(index, params)
        corr = cls(index, rotation_matrix(rot, params), ofs, scale, w, missing)
        if abs(np.linalg.det(w)) < 1e-6:
            raise ParamError(f"compass {index}: COMPASS_DIA/ODI matrix is singular")
        return corr

    def apply(self, sensor_mG: ArrayLike) -> Array:
        """What the vehicle publishes (N, 3) mG for sensor-frame samples (N, 3) mG."""
        r = np.asarray(sensor_mG, dtype=float)
        return self.scale * (r @ self.orientation.T + self.offsets_mG) @ self.matrix.T

    def undo_to_body(self, published_mG: ArrayLike) -> Array:
        """Body-aligned raw field ``O r`` (N, 3) mG from what the vehicle published (N, 3) mG."""
        c = np.asarray(published_mG, dtype=float)
        return np.linalg.solve(self.scale * self.matrix, c.T).T - self.offsets_mG

    def implied_model(self) -> PoissonModel:
        """The Poisson model this correction undoes exactly, in the body-aligned raw frame:
        ``(I + F) = (SCALE W)⁻¹``, ``M = −OFS`` (the current calibration, as a prior)."""
        gain = np.linalg.inv(self.scale * self.matrix)
        return PoissonModel(gain - np.eye(3), -self.offsets_mG.copy())

    def undo(self, published_mG: ArrayLike) -> Array:
        """Sensor-frame raw field (N, 3) mG from what the vehicle published."""
        return self.undo_to_body(published_mG) @ self.orientation


@dataclass(frozen=True)
class ParamSolution:
    """ArduPilot parameters realising a Poisson model, with what the realisation costs."""

    index: int
    params: dict[str, float]
    rotation_deg: float  # angle of the polar factor R
    rotation_kept: bool  # written as a custom orientation (needs a reboot)
    dropped_rotation_heading_deg: float  # max heading error from dropping R (0 if kept)
    needs_reboot: bool
    warnings: tuple[str, ...] = field(default_factory=tuple)


def polar_split(model: PoissonModel) -> tuple[Array, Array]:
    """(I + F)^-1 = S @ R with S symmetric positive definite and R a proper rotation."""
    u, s, vt = np.linalg.svd(np.linalg.inv(model.gain))
    if np.linalg.det(u @ vt) < 0:
        raise ParamError("soft-iron matrix flips the field (det(I+F) < 0): check the orientation")
    return u @ np.diag(s) @ u.T, u @ vt


def dropped_rotation_cost_deg(s: Array, model: PoissonModel, field_ned_mG: Array) -> float:
    """Max heading error, level and at ±20° tilt, of S (r_b - M) instead of S R (r_b - M)."""
    psi = np.radians(np.arange(0.0, 360.0, 5.0))
    worst = 0.0
    for roll, pitch in ((0, 0), (20, 0), (-20, 0), (0, 20), (0, -20)):
        rr, pp = np.radians(roll) * np.ones_like(psi), np.radians(pitch) * np.ones_like(psi)
        b = frames.earth_to_body(field_ned_mG, rr, pp, psi)
        seen = (model.distort(b) - model.hard_iron_mG) @ s.T
        err = frames.wrap_pi(frames.heading(seen, rr, pp) - frames.heading(b, rr, pp))
        worst = max(worst, float(np.degrees(np.max(np.abs(err)))))
    return worst


def correction_params(index: int, matrix: Array, offsets_mG: Array) -> dict[str, float]:
    """COMPASS_SCALE/DIA/ODI/OFS of compass ``index`` realising ``c = A (O r + OFS)`` with the
    symmetric ``A = SCALE·W``: SCALE = trace(A)/3 (within ArduPilot's bounds), W = A/SCALE."""
    n = names(index)
    scale = float(np.clip(np.trace(matrix) / 3.0, MIN_SCALE, MAX_SCALE))
    w = np.asarray(matrix, float) / scale
    params: dict[str, float] = {n["scale"]: scale}
    for i, a in enumerate("XYZ"):
        params[n["ofs"] + a] = float(offsets_mG[i])
        params[n["dia"] + a] = float(w[i, i])
    params[n["odi"] + "X"], params[n["odi"] + "Y"], params[n["odi"] + "Z"] = (
        float(w[0, 1]), float(w[0, 2]), float(w[1, 2]))
    return params


def offsets_warning(index: int, offsets_mG: Array, current: Mapping[str, float],
                    offsets_max_mG: float | None = None) -> str | None:
    """AP_Arming compares the length of the offset vector with COMPASS_OFFS_MAX."""
    limit = offsets_max_mG if offsets_max_mG is not None else float(
        current.get("COMPASS_OFFS_MAX", OFFSETS_MAX_DEFAULT))
    size = float(np.linalg.norm(offsets_mG))
    if size > limit:
        return (f"compass {index}: offsets |{size:.0f}| mG exceed COMPASS_OFFS_MAX {limit:.0f}: "
                "ArduPilot would refuse to arm")
    return None


def free_custom_rotation(index: int, current: Mapping[str, float]) -> int | None:
    """The custom rotation compass ``index`` may take: its own, else one no other uses."""
    rot = int(current.get(names(index)["orient"], 0))
    if rot in CUSTOM_ROTATIONS and int(current.get(names(index)["external"], 1)) != 0:
        return rot
    used = {int(current.get(names(i)["orient"], 0)) for i in (1, 2, 3) if i != index}
    used |= {int(current.get("AHRS_ORIENTATION", 0))}
    return next((c for c in CUSTOM_ROTATIONS if c not in used), None)


def split_params(model: PoissonModel, index: int, current: Mapping[str, float],
                 field_ned_mG: ArrayLike, max_dropped_heading_deg: float = 0.05,
                 offsets_max_mG: float | None = None, write_rotation: bool | None = None,
                 force_external: bool = False) -> ParamSolution:
    """Total COMPASS_* values that make the vehicle publish ``B`` given ``r_b = (I+F) B + M``.

    ``model`` lives in the body-aligned frame of the *current* orientation (as recovered by
    :meth:`CompassCorrection.undo_to_body`); ``current`` are the vehicle's parameters now.
    ``write_rotation``: write R as a custom orientation (None: when dropping it costs more than
    ``max_dropped_heading_deg``); ``force_external``: an internal compass may be made external
    (COMPASS_EXTERNn = 2), whose COMPASS_ORIENTn then replaces AHRS_ORIENTATION for it.
    COMPASS_DEV_ID is never part of the result.
    """
    n = names(index)
    s, r = polar_split(model)
    angle = math.degrees(frames.rotation_angle(r))
    cost = dropped_rotation_cost_deg(s, model, np.asarray(field_ned_mG, float))
    keep = cost > max_dropped_heading_deg if write_rotation is None else write_rotation
    warnings: list[str] = []
    orient_name, rot = orientation_param(index, current)
    slot = free_custom_rotation(index, current)
    internal = orient_name == "AHRS_ORIENTATION"
    if keep and internal and not force_external:
        keep = False  # it would rotate the whole board, IMU included
        warnings.append(f"compass {index} is internal (orientation from AHRS_ORIENTATION): "
                        f"its {angle:.2f}° soft-iron rotation is dropped (costs {cost:.2f}°)")
    elif keep and slot is None:
        keep = False
        warnings.append(f"compass {index}: both custom rotations are taken by other compasses: "
                        f"its {angle:.2f}° soft-iron rotation is dropped (costs {cost:.2f}°)")
    ofs = -r @ model.hard_iron_mG if keep else -model.hard_iron_mG
    params = correction_params(index, s, ofs)
    if keep:
        assert slot is not None
        total = r @ rotation_matrix(rot, current)  # O_new = R O_now (external: no board term)
        roll, pitch, yaw = (math.degrees(float(a)) for a in frames.dcm_to_euler(total))
        k = slot - 100
        params.update({n["orient"]: float(slot), "CUST_ROT_ENABLE": 1.0,
                       f"CUST_ROT{k}_ROLL": roll, f"CUST_ROT{k}_PITCH": pitch,
                       f"CUST_ROT{k}_YAW": yaw})
        if internal:
            params[n["external"]] = 2.0  # forced external: auto-detection leaves it alone
            warnings.append(f"compass {index} is made external (COMPASS_EXTERN"
                            f"{'AL' if index == 1 else index} = 2) so that COMPASS_ORIENT"
                            f"{'' if index == 1 else index} can hold its rotation: a later "
                            "AHRS_ORIENTATION change no longer turns this compass")
    too_big = offsets_warning(index, ofs, current, offsets_max_mG)
    if too_big:
        warnings.append(too_big)
    if keep:
        warnings.append(f"compass {index}: soft iron includes a {angle:.2f}° rotation; written "
                        f"as custom orientation, which takes effect after a reboot")
    return ParamSolution(index, params, angle, keep, 0.0 if keep else cost, keep, tuple(warnings))


def truncate_int16(values_mG: ArrayLike) -> Array:
    """What a RAW_IMU / SCALED_IMU2/3 field carries: the float truncated toward zero (the C
    conversion to int16_t in GCS_MAVLINK::send_raw_imu), saturated to the int16 range."""
    return np.clip(np.trunc(np.asarray(values_mG, dtype=float)), -32768.0, 32767.0)


# --- parameter files -------------------------------------------------------------------------

_LINE = re.compile(r"^\s*([A-Z][A-Z0-9_]{0,15})\s*[, \t]\s*([-+0-9.eE]+|nan|inf)\s*$", re.I)


def read_param_file(path: str | os.PathLike[str]) -> dict[str, float]:
    """Read a Mission Planner (``NAME,VALUE``) or MAVProxy (``NAME VALUE``) parameter file."""
    out: dict[str, float] = {}
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ParamError(f"cannot read parameter file {path}: {exc}") from exc
    for num, line in enumerate(text.splitlines(), 1):
        stripped = line.split("#", 1)[0].strip()
        if not stripped:
            continue
        m = _LINE.match(stripped)
        if not m:
            raise ParamError(f"{path}:{num}: not a parameter line: {line.strip()!r}")
        value = float(m.group(2))
        if not math.isfinite(value):
            raise ParamError(f"{path}:{num}: {m.group(1)} is not a finite number")
        out[m.group(1).upper()] = value
    return out


def format_param_value(value: float) -> str:
    """Shortest text that reads back to the same float32, as ArduPilot stores it."""
    f32 = float(np.float32(value))
    for digits in range(6, 10):
        text = f"{f32:.{digits}g}"
        if float(np.float32(float(text))) == f32:
            return text
    return repr(f32)


def write_param_file(path: str | os.PathLike[str], params: Mapping[str, float],
                     header: Iterable[str] = ()) -> None:
    """Write ``NAME,VALUE`` lines atomically (loads with MAVProxy ``param load``)."""
    lines = [f"# {h}" for h in header] + [f"{k},{format_param_value(v)}"
                                          for k, v in sorted(params.items())]
    atomic_write_text(path, "\n".join(lines) + "\n")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write a file so that a reader sees the old or the new content, never a part."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise

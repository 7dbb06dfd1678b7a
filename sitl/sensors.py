"""Sensors: the Poisson truth of each compass, noise, spikes, int16 quantisation, attitude errors.

A magnetometer sample in its own (sensor) frame, mG — vessel paper (1), (5)::

    r_s = O_mount^T · ((I + F) · B_body + M) + n,     B_body = C^T · B_ned

with ``C = companion.frames.euler_to_dcm(roll, pitch, yaw_true)`` and ``B_ned`` the local field:
the WMM (:mod:`companion.geomag`) at the ship's position and date, rotated and scaled by the
scenario's anomaly. ``n`` is white Gaussian noise; a fraction of samples also gets a spike of
fixed magnitude in a random direction. The vehicle publishes
``int16(trunc(CompassCorrection.apply(r_s)))`` (:mod:`companion.ardupilot`).

Pure functions: arrays in, arrays out; the random generator is an argument.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion import geomag
from companion.ardupilot import CompassCorrection, rotation_matrix
from companion.model import PoissonModel
from sitl.scenario import AnomalyConfig, AttitudeErrorConfig, CompassConfig

Array = NDArray[np.float64]
INT16_MIN, INT16_MAX = -32768, 32767
MESSAGES = {1: "RAW_IMU", 2: "SCALED_IMU2", 3: "SCALED_IMU3"}  # compass index -> carrier


def apply_anomaly(field_ned_mG: ArrayLike, anomaly: AnomalyConfig) -> Array:
    """Field (N, 3) NED mG with declination and inclination shifted and intensity scaled."""
    return geomag.apply_anomaly(field_ned_mG, anomaly.declination_deg, anomaly.inclination_deg,
                                anomaly.intensity_pct)


def local_field_ned_mG(lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: float,
                       decimal_year: float, anomaly: AnomalyConfig, model: str = "wmm") -> Array:
    """The sim's local field (N, 3) NED mG: WMM at the positions, then the anomaly."""
    wmm = geomag.field_ned_mG(lat_deg, lon_deg, alt_m, decimal_year, model)
    return apply_anomaly(wmm, anomaly)


@dataclass(frozen=True, eq=False)
class CompassTruth:
    """One simulated compass: Poisson model (vessel paper (1)), mounting and sensor errors."""

    index: int  # 1, 2, 3
    model: PoissonModel
    mount_rotation: int  # ArduPilot enum Rotation: body-aligned = O_mount @ sensor
    noise_mG: float
    spike_fraction: float
    spike_amplitude_mG: float

    @classmethod
    def from_config(cls, index: int, cfg: CompassConfig) -> CompassTruth:
        return cls(index, PoissonModel(cfg.F, cfg.M_mG), cfg.mount_rotation, cfg.noise_mG,
                   cfg.spike_fraction, cfg.spike_amplitude_mG)

    @property
    def message(self) -> str:
        return MESSAGES[self.index]

    @property
    def mount(self) -> Array:
        """O_mount (3, 3)."""
        return rotation_matrix(self.mount_rotation, {})

    def sensor_field_mG(self, field_body_mG: ArrayLike) -> Array:
        """Noise-free sensor-frame reading (N, 3) mG: O_mount^T ((I + F) B + M)  (eq. 1, 5)."""
        return self.model.distort(field_body_mG) @ self.mount  # row-vector form of O^T x

    def sample_mG(self, field_body_mG: ArrayLike, rng: np.random.Generator) -> Array:
        """Sensor-frame samples (N, 3) mG with noise and spikes."""
        r = self.sensor_field_mG(field_body_mG)
        if self.noise_mG > 0.0:
            r = r + rng.normal(0.0, self.noise_mG, r.shape)
        if self.spike_fraction > 0.0:
            hit = rng.random(len(r)) < self.spike_fraction
            if hit.any():
                u = rng.normal(size=(int(hit.sum()), 3))
                r[hit] += self.spike_amplitude_mG * u / np.linalg.norm(u, axis=1, keepdims=True)
        return r


def quantise_int16(values: ArrayLike) -> NDArray[np.int16]:
    """To int16 as ArduPilot does it: the C conversion of the float field truncates toward zero
    (GCS_MAVLINK::send_raw_imu passes ``mag.x`` to an int16_t argument); saturated here."""
    return np.clip(np.trunc(np.asarray(values, dtype=float)), INT16_MIN, INT16_MAX).astype(np.int16)


def publish_mag(correction: CompassCorrection, sensor_mG: ArrayLike) -> NDArray[np.int16]:
    """What the vehicle publishes (N, 3) int16 mG for sensor-frame samples (N, 3) mG."""
    return quantise_int16(correction.apply(sensor_mG))


def tilt_reference(roll_rad: ArrayLike, pitch_rad: ArrayLike, err: AttitudeErrorConfig
                   ) -> tuple[Array, Array]:
    """Roll and pitch (N,) rad as the attitude reference holds them: truth + bias."""
    return (np.asarray(roll_rad, dtype=float) + np.radians(err.roll_bias_deg),
            np.asarray(pitch_rad, dtype=float) + np.radians(err.pitch_bias_deg))


def attitude_noise_rad(n: int, err: AttitudeErrorConfig, rng: np.random.Generator) -> Array:
    """White noise (n, 3) rad of the reported roll, pitch, yaw."""
    sigma = np.radians([err.roll_noise_deg, err.pitch_noise_deg, err.yaw_noise_deg])
    if not sigma.any():
        return np.zeros((n, 3))
    return rng.normal(size=(n, 3)) * sigma


def specific_force_mG(roll_rad: ArrayLike, pitch_rad: ArrayLike) -> Array:
    """Accelerometer reading (N, 3) in milli-g, body FRD, of a ship without surge or heave."""
    r, p = np.asarray(roll_rad, dtype=float), np.asarray(pitch_rad, dtype=float)
    return 1000.0 * np.stack([np.sin(p), -np.sin(r) * np.cos(p), -np.cos(r) * np.cos(p)], axis=1)

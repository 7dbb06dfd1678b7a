"""Sensors: the Poisson truth of each compass, noise, spikes, int16 quantisation, and the
attitude reference's errors as an EKF has them (:class:`ReferenceErrors`).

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
from sitl.ship import ShipModel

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


GRAVITY_M_S2 = 9.80665
GAUSS_MARKOV_COMPONENTS = 48
GAUSS_MARKOV_MAX_OMEGA_RAD_S = 2.0 * np.pi * 5.0  # faster wander is the white noise's part


@dataclass(frozen=True, eq=False)
class GaussMarkov:
    """A stationary error with exponential autocorrelation ``σ² exp(−|Δt|/τ)`` (first-order
    Gauss-Markov), as a pure function of time so that every message and the truth agree on it.

    Random-frequency method: ``x(t) = σ √(2/K) Σ_k cos(ω_k t + φ_k)`` with ``ω_k = |c_k|/τ``,
    ``c_k`` standard Cauchy and ``φ_k`` uniform: ``E[x(t) x(t+Δ)] = σ² E[cos ωΔ] = σ² e^{−|Δ|/τ}``.
    """

    sigma_rad: float
    omega_rad_s: Array  # (K,)
    phase_rad: Array  # (K,)

    @classmethod
    def random(cls, sigma_deg: float, tau_s: float, rng: np.random.Generator) -> GaussMarkov:
        k = GAUSS_MARKOV_COMPONENTS
        omega = np.minimum(np.abs(rng.standard_cauchy(k)) / tau_s, GAUSS_MARKOV_MAX_OMEGA_RAD_S)
        return cls(float(np.radians(sigma_deg)), omega, rng.uniform(0.0, 2.0 * np.pi, k))

    def at(self, t_s: ArrayLike) -> Array:
        """The error (N,) rad at times (N,) s."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        if self.sigma_rad == 0.0:
            return np.zeros(len(t))
        amp = self.sigma_rad * np.sqrt(2.0 / len(self.omega_rad_s))
        return amp * np.cos(np.outer(t, self.omega_rad_s) + self.phase_rad).sum(axis=1)


@dataclass(frozen=True, eq=False)
class ReferenceErrors:
    """What the attitude reference (the autopilot's EKF) gets wrong, as functions of time.

    Roll and pitch, per axis: ``bias + wander(t) + (h/g)·LPF_τ[α(t)] (+ c·v·r/g for roll)``;
    the vertical is tilted by the horizontal acceleration the filter does not model — the waves'
    angular acceleration ``α`` at the lever arm ``h`` of the IMU above the roll centre, seen
    through the filter's time constant ``τ``, and in a turn at rate ``r`` a fraction ``c`` of the
    centripetal ``v·r``. Yaw (a trusted EKF yaw, GPS-yaw fused): ``wander(t)``. The white noise
    of each angle is added by the autopilot from its own generator.
    """

    config: AttitudeErrorConfig
    roll: GaussMarkov
    pitch: GaussMarkov
    yaw: GaussMarkov

    @classmethod
    def from_config(cls, err: AttitudeErrorConfig, rng: np.random.Generator) -> ReferenceErrors:
        tau = err.correlation_time_s
        return cls(err, GaussMarkov.random(err.roll_wander_deg, tau, rng),
                   GaussMarkov.random(err.pitch_wander_deg, tau, rng),
                   GaussMarkov.random(err.yaw_wander_deg, err.yaw_correlation_time_s, rng))

    def tilt_error_rad(self, t_s: ArrayLike, ship: ShipModel) -> tuple[Array, Array]:
        """Roll and pitch errors (N,) rad of the reference at times (N,) s."""
        err, t = self.config, np.atleast_1d(np.asarray(t_s, dtype=float))
        lever = err.wave_lever_m / GRAVITY_M_S2
        tau = err.correlation_time_s
        _, turn_rate = ship.programme.heading(t)
        roll = (np.radians(err.roll_bias_deg) + self.roll.at(t)
                + lever * ship.roll.filtered_acceleration(t, tau)
                + err.turn_coupling * ship.config.speed_m_s * turn_rate / GRAVITY_M_S2)
        pitch = (np.radians(err.pitch_bias_deg) + self.pitch.at(t)
                 + lever * ship.pitch.filtered_acceleration(t, tau))
        return roll, pitch

    def yaw_error_rad(self, t_s: ArrayLike) -> Array:
        """Slow yaw error (N,) rad of a trusted (not compass-fused) EKF yaw."""
        return self.yaw.at(t_s)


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

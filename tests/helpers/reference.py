"""Synthetic ship samples whose reference attitude errs like a real EKF's, scored against truth.

Independent of the built-in simulator: the motion, the Gauss-Markov reference errors (the
figures of real ArduPilot SITL in waves: roll σ 0.15°, pitch 0.26°, τ ≈ 8.5 s, means 0.21° /
0.10° with a slowly varying part) and the truth scoring are all written here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from companion import frames, geomag
from companion.model import PoissonModel
from companion.samples import CompassSamples

TRUTH = PoissonModel(np.array([[0.05, 0.03, -0.04], [-0.02, 0.06, 0.05], [0.01, -0.03, 0.08]]),
                     np.array([120.0, -80.0, 150.0]))


def gauss_markov(rng: np.random.Generator, t_s: np.ndarray, sigma_deg: float,
                 tau_s: float) -> np.ndarray:
    """A stationary first-order Gauss-Markov process (rad) sampled at ``t_s``."""
    x = np.empty(len(t_s))
    x[0] = rng.normal(0.0, sigma_deg)
    dt = np.diff(t_s, prepend=t_s[0])
    phi = np.exp(-dt / tau_s)
    w = rng.normal(0.0, 1.0, len(t_s)) * sigma_deg * np.sqrt(1.0 - phi ** 2)
    for i in range(1, len(t_s)):
        x[i] = phi[i] * x[i - 1] + w[i]
    return np.radians(x)


@dataclass(frozen=True)
class Errors:
    roll_sigma_deg: float = 0.15
    pitch_sigma_deg: float = 0.26
    tau_s: float = 8.5
    roll_bias_deg: float = 0.21
    pitch_bias_deg: float = 0.10
    drift_deg: float = 0.03  # the bias's slow variation, σ
    drift_tau_s: float = 600.0
    yaw_noise_deg: float = 0.1
    yaw_wander_deg: float = 0.05
    yaw_wander_tau_s: float = 60.0
    turn_coupling_s: float = 0.0  # roll error per rad/s of turn (a missed centripetal share)

    def scaled(self, k: float) -> "Errors":
        """The random errors (not the biases) ``k`` times larger."""
        return Errors(self.roll_sigma_deg * k, self.pitch_sigma_deg * k, self.tau_s,
                      self.roll_bias_deg, self.pitch_bias_deg, self.drift_deg * k,
                      self.drift_tau_s, self.yaw_noise_deg * k, self.yaw_wander_deg * k,
                      self.yaw_wander_tau_s, self.turn_coupling_s)


def ship(n: int = 36000, hz: float = 20.0, roll_deg: float = 6.7, pitch_deg: float = 3.0,
         turn_deg: float = 360.0, yaw0_deg: float = 30.0, lat_deg: float = 47.0,
         noise_mG: float = 1.5, errors: Errors = Errors(), seed: int = 0,
         truth: PoissonModel = TRUTH, yaw_wander_true_deg: float = 0.0,
         index: int = 1, inclination_anomaly_deg: float = 0.0,
         straight_fraction: float = 0.0) -> tuple[CompassSamples, dict]:
    """Aligned samples (the reference attitude carrying ``errors``) and the truth; the ship
    sails in the chart's field turned by ``inclination_anomaly_deg`` (the samples carry the
    chart's). The turn at a steady rate, after and before straight legs of
    ``straight_fraction`` of the time each."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / hz
    ph = rng.uniform(0, 2 * np.pi, 4)
    roll = np.radians(roll_deg) * np.sin(2 * np.pi * t / 8.0 + ph[0]) * (
        0.65 + 0.35 * np.sin(2 * np.pi * t / 47.0 + ph[1]))
    pitch = np.radians(pitch_deg) * np.sin(2 * np.pi * t / 5.3 + ph[2]) * (
        0.7 + 0.3 * np.sin(2 * np.pi * t / 31.0 + ph[3]))
    leg = straight_fraction * t[-1]
    turned = np.clip((t - leg) / (t[-1] - 2 * leg), 0.0, 1.0)
    turn_rate = np.where((t > leg) & (t < t[-1] - leg), np.radians(turn_deg) / (t[-1] - 2 * leg),
                         0.0)
    yaw = np.radians(yaw0_deg + turn_deg * turned
                     + yaw_wander_true_deg * np.sin(2 * np.pi * t / 90.0))
    ned = geomag.earth_field(lat_deg, 10.0, 0.0, 2026.5).ned_mG
    local = geomag.apply_anomaly(ned[None, :], 0.0, inclination_anomaly_deg, 0.0)[0]
    raw = truth.distort(frames.earth_to_body(local, roll, pitch, yaw)) + rng.normal(
        0.0, noise_mG, (n, 3))
    e = errors
    ref_roll = roll + np.radians(e.roll_bias_deg) + gauss_markov(rng, t, e.roll_sigma_deg,
                                                                 e.tau_s) \
        + gauss_markov(rng, t, e.drift_deg, e.drift_tau_s) + e.turn_coupling_s * turn_rate
    ref_pitch = pitch + np.radians(e.pitch_bias_deg) + gauss_markov(rng, t, e.pitch_sigma_deg,
                                                                    e.tau_s) \
        + gauss_markov(rng, t, e.drift_deg, e.drift_tau_s)
    ref_yaw = yaw + rng.normal(0.0, np.radians(e.yaw_noise_deg), n) + gauss_markov(
        rng, t, e.yaw_wander_deg, e.yaw_wander_tau_s)
    s = CompassSamples(index, "RAW_IMU", t, np.zeros(n, dtype=np.int64), raw.copy(), raw,
                       ref_roll, ref_pitch, ref_yaw, np.full(n, lat_deg), np.full(n, 10.0),
                       np.tile(ned, (n, 1)))
    return s, {"model": truth, "ned": local, "roll_bias_deg": e.roll_bias_deg,
               "pitch_bias_deg": e.pitch_bias_deg, "roll_deg": roll_deg,
               "pitch_deg": pitch_deg}


def delivered_deg(model: PoissonModel, truth: dict, n: int = 4000, seed: int = 99) -> float:
    """RMS magnetic heading error of ``model`` on fresh headings and tilts within those sailed,
    levelled with the vehicle's own (biased) roll and pitch: sitl.evaluate's scoring."""
    from sitl.evaluate import heading_error_deg, rms
    read = lambda b: model.correct(truth["model"].distort(b))  # noqa: E731
    return rms(heading_error_deg(read, truth["ned"], n=n, max_roll_deg=truth["roll_deg"],
                                 max_pitch_deg=max(truth["pitch_deg"], 0.1),
                                 attitude_bias_deg=(truth["roll_bias_deg"],
                                                    truth["pitch_bias_deg"]), seed=seed))

"""The ship: sea-state motion, heading programme, heel in turns, course and position.

Everything here is a pure function of the time since the scenario started, ``t_s`` (N,) —
except the position, which :func:`integrate_track` dead-reckons from one instant to the next.
Angles are radians inside; the true attitude is ZYX Euler (roll, pitch, yaw) of body FRD in
NED, the convention of :mod:`companion.frames` and of the vessel paper (4).

Sea state, per angle (roll, pitch, yaw)::

    angle(t) = m(t) · Σ_k a_k sin(2π t / T_k + φ_k),   m(t) = 1 + depth · sin(2π t / T_m + φ_m)

with K components of equal amplitude a_k = A / √K (so the RMS is that of one sinusoid of
amplitude A), periods spread evenly over T·(1 ± spread) and random phases φ_k.
A turn at rate r heels the ship outwards: roll += −heel_deg_per_deg_s · r.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.scenario import SeaConfig, ShipConfig

Array = NDArray[np.float64]
EARTH_RADIUS_M = 6378137.0
TRACK_STEP_S = 0.5  # dead-reckoning step
_KINDS = {"straight": 0, "turn": 1, "zigzag": 2}


@dataclass(frozen=True, eq=False)
class Waves:
    """One angle of the sea state: amplitudes (K,) rad, periods (K,) s, phases (K,) rad."""

    amplitude_rad: Array
    period_s: Array
    phase_rad: Array
    modulation_period_s: float
    modulation_depth: float
    modulation_phase_rad: float

    @classmethod
    def random(cls, amplitude_deg: float, period_s: float, sea: SeaConfig,
               rng: np.random.Generator) -> Waves:
        k = sea.components
        spread = np.linspace(-1.0, 1.0, k) if k > 1 else np.zeros(1)
        return cls(np.full(k, np.radians(amplitude_deg) / np.sqrt(k)),
                   period_s * (1.0 + sea.period_spread * spread),
                   rng.uniform(0.0, 2.0 * np.pi, k), sea.modulation_period_s,
                   sea.modulation_depth, float(rng.uniform(0.0, 2.0 * np.pi)))

    def angle(self, t_s: ArrayLike) -> tuple[Array, Array]:
        """Angle (N,) rad and its rate (N,) rad/s at times (N,) s."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        w = 2.0 * np.pi / self.period_s
        arg = np.outer(t, w) + self.phase_rad
        s = np.sin(arg) @ self.amplitude_rad
        ds = np.cos(arg) @ (self.amplitude_rad * w)
        wm = 2.0 * np.pi / self.modulation_period_s
        m = 1.0 + self.modulation_depth * np.sin(wm * t + self.modulation_phase_rad)
        dm = self.modulation_depth * wm * np.cos(wm * t + self.modulation_phase_rad)
        return m * s, dm * s + m * ds

    def filtered_acceleration(self, t_s: ArrayLike, tau_s: float) -> Array:
        """Angular acceleration (N,) rad/s² seen through a first-order low-pass of time constant
        ``tau_s``: each component ``−a ω² sin(ωt + φ)`` gains ``1/√(1 + (ωτ)²)`` and lags by
        ``atan(ωτ)``; the slow modulation multiplies the result."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        w = 2.0 * np.pi / self.period_s
        gain = self.amplitude_rad * w ** 2 / np.sqrt(1.0 + (w * tau_s) ** 2)
        acc = -np.sin(np.outer(t, w) + self.phase_rad - np.arctan(w * tau_s)) @ gain
        wm = 2.0 * np.pi / self.modulation_period_s
        return (1.0 + self.modulation_depth * np.sin(wm * t + self.modulation_phase_rad)) * acc


@dataclass(frozen=True, eq=False)
class HeadingProgramme:
    """Straight legs, turns at a rate and zig-zags, repeated: true heading as a function of t."""

    heading0_rad: float
    start_s: Array  # (S,) segment starts within one cycle
    duration_s: Array
    kind: NDArray[np.int64]  # 0 straight, 1 turn, 2 zigzag
    rate_rad_s: Array
    amplitude_rad: Array
    period_s: Array
    base_rad: Array  # (S,) heading change accumulated before each segment
    cycle_s: float
    cycle_delta_rad: float

    @classmethod
    def from_config(cls, ship: ShipConfig) -> HeadingProgramme:
        seg = ship.programme
        dur = np.array([s.duration_s for s in seg])
        kind = np.array([_KINDS[s.kind] for s in seg])
        rate = np.radians([s.rate_deg_s for s in seg])
        amp = np.radians([s.amplitude_deg for s in seg])
        per = np.array([s.period_s for s in seg])
        zigzag_end = amp * np.sin(2 * np.pi * dur / per)
        end = np.where(kind == 1, rate * dur, np.where(kind == 2, zigzag_end, 0.0))
        base = np.concatenate([[0.0], np.cumsum(end)[:-1]])
        start = np.concatenate([[0.0], np.cumsum(dur)[:-1]])
        return cls(float(np.radians(ship.heading_deg)), start, dur, kind, rate, amp, per, base,
                   float(dur.sum()), float(end.sum()))

    def heading(self, t_s: ArrayLike) -> tuple[Array, Array]:
        """Unwrapped true heading (N,) rad and rate of turn (N,) rad/s."""
        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        cycle = np.floor(t / self.cycle_s)
        tc = t - cycle * self.cycle_s
        i = np.clip(np.searchsorted(self.start_s, tc, side="right") - 1, 0, len(self.start_s) - 1)
        tau = tc - self.start_s[i]
        kind, rate, amp, w = self.kind[i], self.rate_rad_s[i], self.amplitude_rad[i], \
            2.0 * np.pi / self.period_s[i]
        delta = np.where(kind == 1, rate * tau, np.where(kind == 2, amp * np.sin(w * tau), 0.0))
        d_rate = np.where(kind == 1, rate, np.where(kind == 2, amp * w * np.cos(w * tau), 0.0))
        return self.heading0_rad + cycle * self.cycle_delta_rad + self.base_rad[i] + delta, d_rate


@dataclass(frozen=True)
class ShipAttitude:
    """True attitude (N,) rad and Euler angle rates (N,) rad/s."""

    roll_rad: Array
    pitch_rad: Array
    yaw_rad: Array  # unwrapped
    roll_rate_rad_s: Array
    pitch_rate_rad_s: Array
    yaw_rate_rad_s: Array


@dataclass(frozen=True, eq=False)
class ShipModel:
    """Sea state and heading programme of one voyage (random phases drawn once)."""

    config: ShipConfig
    roll: Waves
    pitch: Waves
    yaw: Waves
    programme: HeadingProgramme

    @classmethod
    def from_config(cls, ship: ShipConfig, sea: SeaConfig, rng: np.random.Generator) -> ShipModel:
        return cls(ship, Waves.random(sea.roll_amplitude_deg, sea.roll_period_s, sea, rng),
                   Waves.random(sea.pitch_amplitude_deg, sea.pitch_period_s, sea, rng),
                   Waves.random(sea.yaw_amplitude_deg, sea.yaw_period_s, sea, rng),
                   HeadingProgramme.from_config(ship))

    def attitude(self, t_s: ArrayLike) -> ShipAttitude:
        """True attitude at times (N,) s since the start."""
        roll, droll = self.roll.angle(t_s)
        pitch, dpitch = self.pitch.angle(t_s)
        yaw_sea, dyaw_sea = self.yaw.angle(t_s)
        heading, turn_rate = self.programme.heading(t_s)
        heel = -self.config.heel_deg_per_deg_s * turn_rate  # outward in a turn (rad per rad/s)
        return ShipAttitude(roll + heel, pitch, heading + yaw_sea, droll, dpitch,
                            turn_rate + dyaw_sea)

    def velocity_ned_m_s(self, t_s: ArrayLike) -> Array:
        """Velocity over ground (N, 3) m/s NED: speed along heading + drift (no sea yaw)."""
        heading, _ = self.programme.heading(t_s)
        course = heading + np.radians(self.config.drift_deg)
        v = self.config.speed_m_s
        return np.stack([v * np.cos(course), v * np.sin(course), np.zeros_like(course)], axis=1)

    def course_deg(self, t_s: ArrayLike) -> Array:
        heading, _ = self.programme.heading(t_s)
        return np.mod(np.degrees(heading) + self.config.drift_deg, 360.0)


def body_rates(att: ShipAttitude) -> Array:
    """Body angular rates (N, 3) rad/s FRD from Euler angles and their rates (ZYX)."""
    r, p = att.roll_rad, att.pitch_rad
    dr, dp, dy = att.roll_rate_rad_s, att.pitch_rate_rad_s, att.yaw_rate_rad_s
    return np.stack([dr - np.sin(p) * dy,
                     np.cos(r) * dp + np.sin(r) * np.cos(p) * dy,
                     -np.sin(r) * dp + np.cos(r) * np.cos(p) * dy], axis=1)


def offset_position(lat_deg: float, lon_deg: float, north_m: ArrayLike, east_m: ArrayLike
                    ) -> tuple[Array, Array]:
    """Positions (N,) deg a small NE offset (N,) m from a start (spherical Earth)."""
    n, e = np.asarray(north_m, dtype=float), np.asarray(east_m, dtype=float)
    lat = lat_deg + np.degrees(n / EARTH_RADIUS_M)
    lon = lon_deg + np.degrees(e / (EARTH_RADIUS_M * np.cos(np.radians(lat_deg))))
    return lat, lon


def integrate_track(ship: ShipModel, t0_s: float, t1_s: float, lat_deg: float, lon_deg: float
                    ) -> tuple[Array, Array, Array]:
    """Dead-reckon from (lat, lon) at t0 to t1: grid times (G,) s and positions (G,) deg.

    Trapezoidal integration of :meth:`ShipModel.velocity_ned_m_s` on steps <= TRACK_STEP_S;
    the grid includes both ends, so positions in between are found with ``np.interp``.
    """
    steps = max(1, int(np.ceil((t1_s - t0_s) / TRACK_STEP_S)))
    t = np.linspace(t0_s, t1_s, steps + 1)
    v = ship.velocity_ned_m_s(t)
    dt = np.diff(t)[:, None]
    ne = np.vstack([np.zeros((1, 2)), np.cumsum(0.5 * (v[1:, :2] + v[:-1, :2]) * dt, axis=0)])
    lat, lon = offset_position(lat_deg, lon_deg, ne[:, 0], ne[:, 1])
    return t, lat, lon

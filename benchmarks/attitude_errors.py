"""How the simulator's attitude reference errs, beside a real ArduPilot EKF.

Roll and pitch error (reported minus true) of the reference: mean, standard deviation and
correlation time (the lag at which the autocorrelation of the error, less its mean, falls to
1/e). The simulator's figures come from its own reference against its truth, for every
scenario in configs/; a real ArduPilot SITL telemetry log (ATTITUDE against SIMSTATE, the
simulator's truth, in the same log; tests/data/sitl holds some) is measured the same way when
one is given.

    .venv/bin/python benchmarks/attitude_errors.py [REAL_SITL.tlog ...]
"""

from __future__ import annotations

import sys

import numpy as np

from sitl.scenario import load_scenario, scenario_names
from sitl.autopilot import Simulator

SAMPLE_S = 0.1
DURATION_S = 1200.0
TURN_WINDOW_S = 10.0
GRAVITY_M_S2 = 9.80665


def stats(t_s: np.ndarray, err_deg: np.ndarray) -> tuple[float, float, float]:
    """(mean, std, correlation time) of an error series on a (nearly) even time grid."""
    grid = np.arange(t_s[0], t_s[-1], SAMPLE_S)
    e = np.interp(grid, t_s, err_deg)
    x = e - e.mean()
    n = len(x)
    spec = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spec * np.conj(spec))[:n] / (x @ x)
    below = np.nonzero(acf < np.exp(-1.0))[0]
    tau = below[0] * SAMPLE_S if len(below) else float("nan")
    return float(e.mean()), float(e.std()), float(tau)


def simulated(name: str) -> list[tuple[float, float, float]]:
    sim = Simulator(load_scenario(name), seed=1)
    t_s = np.arange(0.0, DURATION_S, SAMPLE_S)
    t_us = sim._start_us + np.round(t_s * 1e6).astype(np.int64)
    roll, pitch, _, _ = sim._reported_attitude(t_us)
    att = sim.ship.attitude(t_s)
    return [stats(t_s, np.degrees(roll - att.roll_rad)),
            stats(t_s, np.degrees(pitch - att.pitch_rad))]


def real(path: str) -> list[tuple[float, float, float]]:
    """ATTITUDE against SIMSTATE of a real SITL tlog: each SIMSTATE is paired with the ATTITUDE
    sent just before it (the same scheduler tick; SIMSTATE has no time of its own)."""
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(path)
    pairs, last = [], None
    while (m := log.recv_match(type=["ATTITUDE", "SIMSTATE"])) is not None:
        if m.get_type() == "ATTITUDE":
            last = m
        elif last is not None:
            pairs.append((last.time_boot_ms / 1000.0, last.roll - m.roll, last.pitch - m.pitch))
            last = None
    p = np.array(pairs)
    p = p[np.argsort(p[:, 0], kind="stable")]
    return [stats(p[:, 0], np.degrees(np.arctan2(np.sin(p[:, 1]), np.cos(p[:, 1])))),
            stats(p[:, 0], np.degrees(np.arctan2(np.sin(p[:, 2]), np.cos(p[:, 2]))))]


def coupling(t_s: np.ndarray, roll_err_rad: np.ndarray, centripetal_g: np.ndarray
             ) -> tuple[float, float]:
    """c (and its σ) of ``roll error = bias + c · v·r/g``, both averaged over TURN_WINDOW_S:
    the share of the centripetal acceleration the filter misses (uncertainty (U9)); nan where
    the log does not turn and run straight both."""
    grid = np.arange(t_s[0], t_s[-1], SAMPLE_S)
    k = max(1, int(TURN_WINDOW_S / SAMPLE_S))
    avg = lambda x: np.convolve(np.interp(grid, t_s, x), np.ones(k) / k, "valid")  # noqa: E731
    a, e = avg(centripetal_g), avg(roll_err_rad)
    big = np.abs(a) > 0.5 * np.abs(a).max() if len(a) else a
    if len(a) < 4 * k or np.abs(a).max() < 0.005 or not 0.2 <= np.mean(big) <= 0.8:
        # (turning at 0.005 g or more, and straight, a fifth of the time each)
        return float("nan"), float("nan")
    x = np.c_[np.ones_like(a), a]
    coef, *_ = np.linalg.lstsq(x, e, rcond=None)
    res = e - x @ coef
    dof_per = max(1.0, len(a) / k)  # about one independent value per window
    sigma = float(np.std(res) / (np.std(a) * np.sqrt(dof_per)))
    return float(coef[1]), sigma


def real_coupling(path: str) -> tuple[float, float]:
    from pymavlink import mavutil
    log = mavutil.mavlink_connection(path)
    pairs, last, speed = [], None, 0.0
    while (m := log.recv_match(type=["ATTITUDE", "SIMSTATE", "GPS_RAW_INT"])) is not None:
        if m.get_type() == "GPS_RAW_INT":
            speed = m.vel / 100.0
        elif m.get_type() == "ATTITUDE":
            last = m
        elif last is not None:
            pairs.append((last.time_boot_ms / 1000.0, last.roll - m.roll,
                          speed * last.yawspeed / GRAVITY_M_S2))
            last = None
    p = np.array(pairs)
    p = p[np.argsort(p[:, 0], kind="stable")]
    return coupling(p[:, 0], np.arctan2(np.sin(p[:, 1]), np.cos(p[:, 1])), p[:, 2])


def simulated_coupling(name: str) -> tuple[float, float]:
    sim = Simulator(load_scenario(name), seed=1)
    t_s = np.arange(0.0, DURATION_S, SAMPLE_S)
    t_us = sim._start_us + np.round(t_s * 1e6).astype(np.int64)
    roll, _, _, _ = sim._reported_attitude(t_us)
    _, turn_rate = sim.ship.programme.heading(t_s)
    centripetal = sim.ship.config.speed_m_s * turn_rate / GRAVITY_M_S2
    return coupling(t_s, roll - sim.ship.attitude(t_s).roll_rad, centripetal)


def row(name: str, r: list[tuple[float, float, float]]) -> str:
    (rm, rs, rt), (pm, ps, pt) = r
    return (f"| {name} | {rm:+.2f} | {rs:.2f} | {rt:.1f} | {pm:+.2f} | {ps:.2f} | {pt:.1f} |")


def main(argv: list[str]) -> int:
    print("| source | roll mean ° | roll σ ° | roll τ s | pitch mean ° | pitch σ ° | pitch τ s |")
    print("|---|---|---|---|---|---|---|")
    print("| real SITL (README of shared/ardupilot-sitl) | +0.21 | 0.15 | 8.5 | +0.10 | 0.26 | 8.5 |")
    for path in argv:
        print(row(f"real SITL {path.rsplit('/', 1)[-1]}", real(path)))
    for name in scenario_names():
        print(row(f"simulator {name}", simulated(name)))
    print()
    print(f"Roll error per unit of centripetal acceleration (v·r/g; both averaged over "
          f"{TURN_WINDOW_S:.0f} s): c, the share the filter misses (uncertainty (U9)); "
          "only logs that turn and run straight:")
    print()
    print("| source | c | σ |")
    print("|---|---|---|")
    for name, (c, sigma) in [(f"real SITL {p.rsplit('/', 1)[-1]}", real_coupling(p))
                             for p in argv] + [(f"simulator {n}", simulated_coupling(n))
                                               for n in scenario_names()]:
        if np.isfinite(c):
            print(f"| {name} | {c:+.3f} | {sigma:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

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
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))

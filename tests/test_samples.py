"""Alignment of streams and undoing the vehicle's correction, on hand-made LogData."""

import numpy as np
import pytest

from companion import ardupilot, frames
from companion.model import PoissonModel
from companion.samples import ParamTimeline, align, interpolate
from companion.sources import AttitudeStream, GpsStream, LogData, MagStream, ParamEvent

BOOT0 = np.zeros(0, dtype=np.int64)


def att_stream(t, roll, pitch, yaw, boot=None):
    b = np.zeros(len(t), dtype=np.int64) if boot is None else boot
    return AttitudeStream(np.asarray(t, float), b, np.asarray(roll, float),
                          np.asarray(pitch, float), np.asarray(yaw, float))


def gps_stream(t, lat=59.9, lon=30.3):
    n = len(t)
    return GpsStream(np.asarray(t, float), np.zeros(n, dtype=np.int64), np.full(n, lat),
                     np.full(n, lon), np.zeros(n), np.full(n, 3, dtype=np.int64), np.zeros(n),
                     np.zeros(n), np.full(n, np.nan))


def test_interpolate_rejects_gaps_and_outside():
    ts = np.array([0.0, 0.1, 0.2, 1.0, 1.1])
    vals = ts[:, None] * 10.0
    t = np.array([-0.05, 0.05, 0.15, 0.5, 1.05, 1.2])
    out, ok = interpolate(ts, np.zeros(5, dtype=np.int64), vals, t, np.zeros(6, dtype=np.int64),
                          max_gap_s=0.25)
    assert ok.tolist() == [False, True, True, False, True, False]
    assert out[ok, 0] == pytest.approx([0.5, 1.5, 10.5])


def test_yaw_unwrapped_across_north():
    t = np.array([0.0, 0.1, 0.2])
    yaw = np.radians([359.0, 1.0, 3.0])
    att = att_stream(t, [0, 0, 0], [0, 0, 0], frames.wrap_pi(yaw))
    mag = MagStream(1, "RAW_IMU", np.array([0.05, 0.15]), np.zeros(2, dtype=np.int64),
                    np.array([[150.0, 0, 480], [150.0, 0, 480]]))
    log = LogData("x", "tlog", (mag,), att, gps_stream(t), (), 1.78e9, "SYSTEM_TIME")
    s = align(log, mag)
    assert np.degrees(s.yaw_rad) % 360 == pytest.approx([0.0, 2.0], abs=1e-9)


def test_param_change_mid_log_is_undone_piecewise():
    # the vehicle's OFS_X changes at t = 5 s: raw must be continuous across the change
    rng = np.random.default_rng(0)
    n = 100
    t = np.linspace(0.0, 9.9, n)
    roll, pitch, yaw = rng.normal(0, 0.1, n), rng.normal(0, 0.05, n), np.linspace(0, 3, n)
    truth = PoissonModel(np.diag([0.05, -0.03, 0.02]), np.array([30.0, -10.0, 5.0]))
    ned = np.array([150.0, 20.0, 480.0])
    raw = truth.distort(frames.earth_to_body(ned, roll, pitch, yaw))
    p0 = {"COMPASS_OFS_X": 0.0, "COMPASS_DIA_X": 1.1, "COMPASS_DIA_Y": 1.0, "COMPASS_DIA_Z": 0.9,
          "COMPASS_SCALE": 1.0}
    p1 = {**p0, "COMPASS_OFS_X": -30.0}
    pub = np.trunc(np.where((t < 5.0)[:, None],  # int16 as ArduPilot truncates it
                            ardupilot.CompassCorrection.from_params(1, p0).apply(raw),
                            ardupilot.CompassCorrection.from_params(1, p1).apply(raw)))
    events = tuple(ParamEvent(0.5, 0, k, v) for k, v in p0.items()) + (
        ParamEvent(5.0 - 1e-6, 0, "COMPASS_OFS_X", -30.0),)
    mag = MagStream(1, "RAW_IMU", t, np.zeros(n, dtype=np.int64), pub)
    log = LogData("x", "tlog", (mag,), att_stream(t, roll, pitch, yaw), gps_stream(t), events,
                  1.78e9, "SYSTEM_TIME")
    s = align(log, mag, max_gap_s=1.0)
    err = s.raw_mG - raw[np.isin(t, s.t_s)]  # the random attitude jumps: some are dropped
    assert np.abs(err).max() <= 1.0 / 0.9  # a count at most (0 covers -1..1), through DIA_Z
    assert np.abs(err.mean(axis=0)).max() < 0.1  # and no bias: dequantised to the middle
    assert ParamTimeline.from_log(log).final["COMPASS_OFS_X"] == -30.0


def test_custom_rotation_waits_for_reboot_but_orient_does_not():
    # ORIENT -> 101 at t=2 s applies at once (AP_Compass reads it every sample) with the custom
    # rotation ArduPilot loaded at boot (yaw 0); new CUST_ROT1_YAW = 180 only after the reboot
    events = (ParamEvent(1.0, 0, "COMPASS_ORIENT", 0.0), ParamEvent(1.0, 0, "CUST_ROT1_YAW", 0.0),
              ParamEvent(2.0, 0, "COMPASS_ORIENT", 101.0),
              ParamEvent(2.5, 0, "CUST_ROT1_YAW", 180.0))
    t = np.array([1.5, 3.0, 0.5])
    boot = np.array([0, 0, 1])
    pub = np.array([[100.5, 20.5, 400.5]] * 3)  # the middle of int16 intervals, as dequantised
    mag = MagStream(1, "RAW_IMU", t, boot, pub - 0.5)
    att = att_stream([0.0, 5.0, 0.0, 5.0], [0] * 4, [0] * 4, [0] * 4, np.array([0, 0, 1, 1]))
    log = LogData("x", "tlog", (mag,), att, gps_stream([0.0]), events, 1.78e9, "SYSTEM_TIME")
    s = align(log, mag, max_gap_s=10.0)
    # raw is given in the frame of the final parameters (ORIENT 101, yaw 180): before the
    # reboot the vehicle applied yaw 0, after it yaw 180
    assert s.raw_mG[0] == pytest.approx([-100.5, -20.5, 400.5])
    assert s.raw_mG[1] == pytest.approx([-100.5, -20.5, 400.5])
    assert s.raw_mG[2] == pytest.approx([100.5, 20.5, 400.5])


def test_reservoir_keeps_the_turn_when_full():
    from companion.samples import CompassSamples, SampleReservoir

    def chunk(yaw_deg, n):
        z = np.zeros(n)
        return CompassSamples(1, "RAW_IMU", np.arange(n, dtype=float), np.zeros(n, np.int64),
                              np.ones((n, 3)), np.ones((n, 3)), z, z, np.radians(yaw_deg) + z,
                              z, z, np.ones((n, 3)))

    res = SampleReservoir(capacity=1000)
    for yaw in range(5, 360, 30):  # a turn: 12 headings, 50 samples each
        res.add(chunk(yaw, 50), np.eye(3))
    for _ in range(20):  # then a long straight leg at 110° (a cell of its own)
        res.add(chunk(110.0, 500), np.eye(3))
    s = res.samples(np.eye(3))
    assert len(s) <= 1000 and res.added == 600 + 10000
    seen = np.round(np.degrees(s.yaw_rad)).astype(int)
    for yaw in range(5, 360, 30):
        assert np.count_nonzero(seen == yaw) == 50  # every heading of the turn kept whole


def test_reservoir_survives_an_orientation_change():
    from companion.samples import CompassSamples, SampleReservoir

    n = 5
    z = np.zeros(n)
    raw = np.tile([100.0, 20.0, 400.0], (n, 1))
    c = CompassSamples(1, "RAW_IMU", z, z.astype(np.int64), raw, raw, z, z, z, z, z, raw)
    o = ardupilot.rotation_matrix(4, {})  # yaw 180
    res = SampleReservoir()
    res.add(c, np.eye(3))
    assert res.samples(o).raw_mG[0] == pytest.approx([-100.0, -20.0, 400.0])

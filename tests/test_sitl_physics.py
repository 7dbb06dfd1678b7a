"""Ship, field and sensor models against closed-form truth (no sockets)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from companion import frames, geomag
from companion.ardupilot import CompassCorrection, rotation_matrix
from sitl import Simulator, load_scenario
from sitl.scenario import (
    AnomalyConfig,
    AttitudeErrorConfig,
    CompassConfig,
    Scenario,
    SeaConfig,
    SegmentConfig,
    ShipConfig,
)
from sitl.sensors import CompassTruth, apply_anomaly, local_field_ned_mG, quantise_int16
from sitl.ship import HeadingProgramme, ShipModel, Waves, integrate_track

F = ((0.062, -0.031, 0.044), (0.027, -0.048, -0.019), (-0.036, 0.015, 0.085))
M = (48.0, -35.0, 165.0)


def decode(packets: list[tuple[int, bytes]]) -> list:
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return mav.parse_buffer(b"".join(p for _, p in packets)) or []


def quiet(s: Scenario, **ship: object) -> Scenario:
    """The scenario without noise, spikes or sea (a static truth to compare against)."""
    return dataclasses.replace(
        s, sea=SeaConfig(), attitude_error=AttitudeErrorConfig.perfect(),
        compasses=tuple(dataclasses.replace(c, noise_mG=0.0, spike_fraction=0.0)
                        for c in s.compasses),
        ship=dataclasses.replace(s.ship, **ship))  # type: ignore[arg-type]


def test_sea_rms_equals_amplitude_over_root_two() -> None:
    sea = SeaConfig(components=5, period_spread=0.2, modulation_depth=0.0)
    w = Waves.random(10.0, 8.0, sea, np.random.default_rng(1))
    t = np.arange(0.0, 4000.0, 0.05)
    angle, rate = w.angle(t)
    assert np.degrees(np.sqrt(np.mean(angle**2))) == pytest.approx(10.0 / np.sqrt(2), rel=0.04)
    numeric = np.gradient(angle, t)
    assert np.max(np.abs(numeric - rate)[1:-1]) < 1e-3 * np.max(np.abs(rate))


def test_heading_programme_turn_zigzag_and_repeat() -> None:
    ship = ShipConfig(heading_deg=30.0, programme=(
        SegmentConfig("straight", 100.0), SegmentConfig("turn", 360.0, rate_deg_s=1.0),
        SegmentConfig("zigzag", 200.0, amplitude_deg=20.0, period_s=100.0)))
    prog = HeadingProgramme.from_config(ship)
    t = np.array([50.0, 100.0, 280.0, 460.0, 485.0, 660.0, 660.0 + 280.0])
    heading, rate = prog.heading(t)
    expect = np.array([30.0, 30.0, 210.0, 390.0, 410.0, 390.0, 390.0 + 180.0])
    np.testing.assert_allclose(np.degrees(heading), expect, atol=1e-9)
    np.testing.assert_allclose(np.degrees(rate), [0, 1, 1, 20 * 2 * np.pi / 100, 0, 0,
                                                  1], atol=1e-9)


def test_heel_is_outward_in_a_turn() -> None:
    ship = ShipConfig(heel_deg_per_deg_s=2.0, programme=(SegmentConfig("turn", 100.0, 1.0),))
    model = ShipModel.from_config(ship, SeaConfig(), np.random.default_rng(0))
    att = model.attitude(np.linspace(0.0, 90.0, 10))
    np.testing.assert_allclose(np.degrees(att.roll_rad), -2.0, atol=1e-12)  # to port


def test_dead_reckoning_with_drift() -> None:
    ship = ShipConfig(lat_deg=57.0, lon_deg=19.0, speed_m_s=5.0, heading_deg=0.0,
                      drift_deg=10.0)
    model = ShipModel.from_config(ship, SeaConfig(), np.random.default_rng(0))
    _, lat, lon = integrate_track(model, 0.0, 1000.0, 57.0, 19.0)
    north, east = 5000.0 * np.cos(np.radians(10.0)), 5000.0 * np.sin(np.radians(10.0))
    assert lat[-1] - 57.0 == pytest.approx(np.degrees(north / 6378137.0), rel=1e-9)
    assert lon[-1] - 19.0 == pytest.approx(
        np.degrees(east / (6378137.0 * np.cos(np.radians(57.0)))), rel=1e-9)
    assert model.course_deg([0.0])[0] == pytest.approx(10.0)


def test_anomaly_rotates_and_scales_the_field() -> None:
    wmm = geomag.earth_field(57.0, 19.0, 0.0, 2026.4)
    local = apply_anomaly(wmm.ned_mG, AnomalyConfig(2.0, -1.5, 5.0))[0]
    h = np.hypot(local[0], local[1])
    assert np.degrees(np.arctan2(local[1], local[0])) == pytest.approx(
        wmm.declination_deg + 2.0, abs=1e-9)
    assert np.degrees(np.arctan2(local[2], h)) == pytest.approx(wmm.inclination_deg - 1.5,
                                                                abs=1e-9)
    assert np.linalg.norm(local) == pytest.approx(1.05 * wmm.total_nT / 100.0, rel=1e-12)
    same = local_field_ned_mG([57.0], [19.0], 0.0, 2026.4, AnomalyConfig())
    np.testing.assert_allclose(same[0], wmm.ned_mG, atol=1e-9)


@pytest.mark.parametrize("mount", [0, 4, 8, 38])
def test_sensor_sample_is_the_poisson_truth(mount: int) -> None:
    c = CompassTruth.from_config(1, CompassConfig(F, M, mount_rotation=mount, noise_mG=0.0))
    b = np.random.default_rng(2).normal(0.0, 300.0, (50, 3))
    r_s = c.sample_mG(b, np.random.default_rng(3))
    o = rotation_matrix(mount, {})
    np.testing.assert_allclose(r_s @ o.T, b @ (np.eye(3) + np.array(F)).T + M, atol=1e-9)
    np.testing.assert_allclose(c.model.correct(r_s @ o.T), b, atol=1e-9)  # (eq. 1) inverted


def test_noise_and_spikes_statistics() -> None:
    cfg = CompassConfig(F, M, noise_mG=2.0, spike_fraction=0.01, spike_amplitude_mG=300.0)
    c = CompassTruth.from_config(1, cfg)
    b = np.tile([150.0, 20.0, 480.0], (100_000, 1))
    err = c.sample_mG(b, np.random.default_rng(4)) - c.sensor_field_mG(b)
    size = np.linalg.norm(err, axis=1)
    hit = size > 100.0
    assert hit.mean() == pytest.approx(0.01, abs=0.0015)
    assert np.all(np.abs(size[hit] - 300.0) < 6 * 2.0 * np.sqrt(3))
    assert err[~hit].std(axis=0) == pytest.approx([2.0, 2.0, 2.0], rel=0.02)


def test_quantise_truncates_toward_zero_and_saturates() -> None:
    # ArduPilot passes the float field to an int16_t argument: C truncates toward zero
    q = quantise_int16([0.99, 1.01, -1.99, 40000.0, -40000.0])
    assert q.dtype == np.int16 and q.tolist() == [0, 1, -1, 32767, -32768]


def test_published_mag_and_lag_match_truth() -> None:
    s = dataclasses.replace(load_scenario("moderate_turn"), lag_s=0.2)
    s = dataclasses.replace(s, compasses=tuple(dataclasses.replace(c, noise_mG=0.0)
                                               for c in s.compasses))
    sim = Simulator(s, seed=5)
    sim.set_message_interval(mavlink2.MAVLINK_MSG_ID_RAW_IMU, 100_000)
    sim.set_message_interval(mavlink2.MAVLINK_MSG_ID_SCALED_IMU2, 100_000)
    msgs = decode(sim.advance(30.0))
    raw = [m for m in msgs if m.get_type() == "RAW_IMU"][-50:]
    imu2 = [m for m in msgs if m.get_type() == "SCALED_IMU2"][-50:]
    assert len(raw) == len(imu2) == 50
    for m in raw:
        truth = sim.truth_at(sim.boot_to_unix_us(m.time_usec))
        np.testing.assert_array_equal([m.xmag, m.ymag, m.zmag], np.trunc(truth.published_mG[0]))
        # the sensor saw the field 0.2 s earlier: (I+F) B(t - lag) + M, rotated by its mount
        lagged = sim.truth_at(sim.boot_to_unix_us(m.time_usec) - 200_000).field_body_mG
        np.testing.assert_allclose(truth.sensor_mG[0],
                                   sim.compasses[0].model.distort(lagged[None])[0], atol=1e-6)
    for m in imu2:  # mounted yaw 180 and COMPASS_ORIENT2 = 4: published in the body frame
        truth = sim.truth_at(sim.boot_to_unix_us(m.time_boot_ms * 1000))
        assert rotation_matrix(4, {}) @ truth.sensor_mG[1] == pytest.approx(
            sim.compasses[1].model.distort(
                sim.truth_at(sim.boot_to_unix_us(m.time_boot_ms * 1000) - 200_000)
                .field_body_mG[None])[0], abs=1e-6)
        np.testing.assert_array_equal([m.xmag, m.ymag, m.zmag], np.trunc(truth.published_mG[1]))


def test_orient_applies_at_once_custom_rotation_at_boot() -> None:
    # AP_Compass reads COMPASS_ORIENT every sample; AP_CustomRotations loads CUST_ROT* at boot
    sim = Simulator(quiet(load_scenario("calm_turn"), speed_m_s=0.0))
    sim.set_param("COMPASS_ORIENT", 2)
    sim.set_param("COMPASS_OFS_X", 5.0)
    after = sim.correction(1)
    np.testing.assert_allclose(after.orientation @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-12)
    np.testing.assert_array_equal(after.offsets_mG, [5.0, 0.0, 0.0])
    assert isinstance(after, CompassCorrection)


def test_gps_and_position_messages() -> None:
    s = quiet(load_scenario("moderate_turn"))
    sim = Simulator(s, seed=1)
    sim.set_message_interval(mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, 200_000)
    sim.set_message_interval(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 200_000)
    msgs = decode(sim.advance(20.0))
    gps = [m for m in msgs if m.get_type() == "GPS_RAW_INT"]
    gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT"]
    assert len(gps) == len(gpi) == 100
    for m in gps[::10]:
        truth = sim.truth_at(sim.boot_to_unix_us(m.time_usec))
        heading_cd = np.mod(np.degrees(truth.yaw_rad), 360.0) * 100
        assert abs(frames.wrap_180((m.yaw - heading_cd) / 100.0)) < 1.0  # dual antenna, σ 0.2°
        assert m.fix_type == 3 and m.vel == 600
        assert frames.wrap_180(m.cog / 100 - (np.degrees(truth.yaw_rad) - 2.0)) == \
            pytest.approx(0.0, abs=0.01)  # course = heading + drift (−2°)
        assert m.lat / 1e7 == pytest.approx(truth.lat_deg, abs=2e-7)
    assert all(abs(frames.wrap_180(m.hdg / 100 - g.yaw / 100)) < 1.0 for m, g in zip(gpi, gps))
    single = Simulator(quiet(load_scenario("calm_turn")))
    single.set_message_interval(mavlink2.MAVLINK_MSG_ID_GPS_RAW_INT, 200_000)
    assert {m.yaw for m in decode(single.advance(5.0)) if m.get_type() == "GPS_RAW_INT"} == {0}

"""The simulator over real sockets, with pymavlink as the ground station.

Each test starts a :class:`BackgroundServer` (own event loop, own thread, free port) at a high
speedup and talks to it with ``mavutil.mavlink_connection``. Times are counted on the vehicle's
clock (``time_usec`` / ``time_boot_ms``), never on the wall clock.
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from companion import frames, model
from companion.ardupilot import split_params
from sitl import BackgroundServer, Simulator, load_scenario
from sitl.scenario import AttitudeErrorConfig, Scenario, SeaConfig, SegmentConfig

os.environ["MAVLINK20"] = "1"  # MAVLink 2 framing, as the simulator speaks it
mavutil.set_dialect("ardupilotmega")
MAV = mavutil.mavlink
SPEEDUP = 50.0
TIMEOUT_S = 10.0


def quiet(s: Scenario, *, sea: bool = False, **ship: Any) -> Scenario:
    """No noise or spikes (and no sea unless asked): the truth is exactly what is published."""
    return dataclasses.replace(
        s, sea=s.sea if sea else SeaConfig(), attitude_error=AttitudeErrorConfig.perfect(),
        compasses=tuple(dataclasses.replace(c, noise_mG=0.0, spike_fraction=0.0)
                        for c in s.compasses),
        ship=dataclasses.replace(s.ship, **ship))


@contextmanager
def served(scenario: Scenario, **kw: Any) -> Iterator[tuple[BackgroundServer, Any]]:
    sim = Simulator(scenario, seed=kw.pop("seed", 0))
    with BackgroundServer(sim, speedup=kw.pop("speedup", SPEEDUP), **kw) as srv:
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{srv.port}", source_system=255)
        try:
            yield srv, conn
        finally:
            conn.close()


def wait(conn: Any, kind: str | list[str], cond: Callable[[Any], bool] = lambda m: True,
         timeout_s: float = TIMEOUT_S) -> Any:
    """Next message of ``kind`` satisfying ``cond`` (fails the test on timeout)."""
    deadline = time.monotonic() + timeout_s
    while (left := deadline - time.monotonic()) > 0:
        msg = conn.recv_match(type=kind, blocking=True, timeout=left)
        if msg is not None and cond(msg):
            return msg
    raise AssertionError(f"no matching {kind} within {timeout_s} s (wall)")


def collect(conn: Any, kind: str, n: int) -> list[Any]:
    return [wait(conn, kind) for _ in range(n)]


def command(conn: Any, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    conn.mav.command_long_send(1, 1, cmd, 0, *p)
    return wait(conn, "COMMAND_ACK", lambda m: m.command == cmd).result


def set_param(conn: Any, name: str, value: float) -> Any:
    conn.mav.param_set_send(1, 1, name.encode(), value, MAV.MAV_PARAM_TYPE_REAL32)
    return wait(conn, "PARAM_VALUE", lambda m: m.param_id == name)


def truth_at_boot(srv: BackgroundServer, boot_us: float) -> Any:
    """The simulator's truth at a time on the vehicle's boot clock (read on its thread)."""
    return srv.call(lambda: srv.sim.truth_at(srv.sim.boot_to_unix_us(boot_us)))


def rate_hz(times_s: list[float]) -> float:
    return (len(times_s) - 1) / (times_s[-1] - times_s[0])


def mag(m: Any) -> np.ndarray:
    return np.array([m.xmag, m.ymag, m.zmag], dtype=float)


def reboot(conn: Any) -> Any:
    """Reboot; returns the first RAW_IMU of the new boot (after the boot banner)."""
    assert command(conn, MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == MAV.MAV_RESULT_ACCEPTED
    wait(conn, "STATUSTEXT", lambda m: m.text.startswith("ArduRover"))
    return wait(conn, "RAW_IMU")


# --- streams ---------------------------------------------------------------------------------

def test_set_message_interval_rates() -> None:
    with served(load_scenario("calm_turn")) as (_, conn):
        default = [m.time_usec / 1e6 for m in collect(conn, "RAW_IMU", 4)]
        assert rate_hz(default) == pytest.approx(1.0, rel=0.01)  # Rover streams: 1 Hz
        raw_imu, attitude = MAV.MAVLINK_MSG_ID_RAW_IMU, MAV.MAVLINK_MSG_ID_ATTITUDE
        assert command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, raw_imu, 50_000) == \
            MAV.MAV_RESULT_ACCEPTED
        assert command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, attitude, 100_000) == \
            MAV.MAV_RESULT_ACCEPTED
        wait(conn, "RAW_IMU")
        raw = [m.time_usec / 1e6 for m in collect(conn, "RAW_IMU", 200)]
        att = [m.time_boot_ms / 1e3 for m in collect(conn, "ATTITUDE", 60)]
        assert rate_hz(raw) == pytest.approx(20.0, rel=0.10)
        assert rate_hz(att) == pytest.approx(10.0, rel=0.10)
        conn.mav.command_long_send(1, 1, MAV.MAV_CMD_GET_MESSAGE_INTERVAL, 0, raw_imu,
                                   0, 0, 0, 0, 0, 0)
        assert wait(conn, "MESSAGE_INTERVAL").interval_us == 50_000
        assert command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, 999_999, 1000) == \
            MAV.MAV_RESULT_DENIED  # no such message
        assert command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, raw_imu, -1) == \
            MAV.MAV_RESULT_ACCEPTED
        t_off = wait(conn, "SYSTEM_TIME").time_boot_ms
        late = []
        while wait(conn, ["SYSTEM_TIME", "RAW_IMU"], lambda m: late.append(m) or True) and \
                not (late[-1].get_type() == "SYSTEM_TIME"
                     and late[-1].time_boot_ms > t_off + 3000):
            pass
        assert [m for m in late if m.get_type() == "RAW_IMU"
                and m.time_usec / 1000 > t_off + 100] == []  # disabled for 3 s
        assert command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, raw_imu, 0) == \
            MAV.MAV_RESULT_ACCEPTED
        back = [m.time_usec / 1e6 for m in collect(conn, "RAW_IMU", 4)]
        assert rate_hz(back) == pytest.approx(1.0, rel=0.01)  # default again


def test_request_data_stream() -> None:
    with served(load_scenario("calm_turn")) as (_, conn):
        conn.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_EXTRA1, 10, 1)
        conn.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_RAW_SENSORS, 0, 0)
        first = wait(conn, "ATTITUDE")
        att = [m.time_boot_ms / 1e3 for m in collect(conn, "ATTITUDE", 80)]
        assert rate_hz(att) == pytest.approx(10.0, rel=0.10)
        seen = []
        end = wait(conn, ["RAW_IMU", "HEARTBEAT"],
                   lambda m: seen.append(m) or (m.get_type() == "HEARTBEAT" and len(seen) > 4))
        assert end is not None
        stale = [m for m in seen if m.get_type() == "RAW_IMU"
                 and m.time_usec / 1000 > first.time_boot_ms + 50]
        assert stale == []  # RAW_SENSORS stopped (SCALED_IMU2 with it)
        conn.mav.request_data_stream_send(1, 1, MAV.MAV_DATA_STREAM_ALL, 4, 1)
        imu2 = [m.time_boot_ms / 1e3 for m in collect(conn, "SCALED_IMU2", 20)]
        assert rate_hz(imu2) == pytest.approx(4.0, rel=0.10)


# --- parameters ------------------------------------------------------------------------------

def test_param_set_echo_types_and_unknown_names() -> None:
    with served(load_scenario("calm_turn")) as (srv, conn):
        echo = set_param(conn, "COMPASS_OFS_X", 12.3456789)
        assert echo.param_value == float(np.float32(12.3456789))
        assert echo.param_type == MAV.MAV_PARAM_TYPE_REAL32 and echo.param_index == 65535
        orient = set_param(conn, "COMPASS_ORIENT", 4.3)
        assert (orient.param_value, orient.param_type) == (4.0, MAV.MAV_PARAM_TYPE_INT8)
        assert set_param(conn, "COMPASS_OFFS_MAX", 1234.99).param_type == \
            MAV.MAV_PARAM_TYPE_INT16
        old = srv.call(lambda: srv.sim.params["COMPASS_DEV_ID"])
        conn.mav.param_set_send(1, 1, b"COMPASS_DEV_ID", 12345, MAV.MAV_PARAM_TYPE_INT32)
        text = wait(conn, "STATUSTEXT")  # ArduPilot says so first, then echoes the old value
        dev = wait(conn, "PARAM_VALUE")
        assert text.text == "Param write denied (COMPASS_DEV_ID)"
        assert dev.param_value == old == 97539.0 and dev.param_type == MAV.MAV_PARAM_TYPE_INT32
        # unknown and hidden names get no answer: the next (known) reply comes first
        conn.mav.param_set_send(1, 1, b"COMPASS_NOPE", 1.0, MAV.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_set_send(1, 1, b"CUST_ROT1_ROLL", 1.0, MAV.MAV_PARAM_TYPE_REAL32)
        conn.mav.param_request_read_send(1, 1, b"COMPASS_OFS_Y", -1)
        reply = wait(conn, "PARAM_VALUE")
        assert reply.param_id == "COMPASS_OFS_Y" and reply.param_value == 0.0
        assert srv.call(lambda: srv.sim.params["CUST_ROT1_ROLL"]) == 0.0
        assert set_param(conn, "CUST_ROT_ENABLE", 1).param_value == 1.0
        assert set_param(conn, "CUST_ROT1_ROLL", 1.5).param_value == 1.5  # now visible
        names = srv.call(lambda: srv.sim.params.names())
        i = names.index("COMPASS_OFS_X")
        conn.mav.param_request_read_send(1, 1, b"", i)
        by_index = wait(conn, "PARAM_VALUE")
        assert (by_index.param_id, by_index.param_index) == ("COMPASS_OFS_X", i)
        assert by_index.param_count == len(names)


def test_param_request_list_is_complete() -> None:
    with served(load_scenario("existing_calibration")) as (srv, conn):
        conn.mav.param_request_list_send(1, 1)
        got: dict[int, Any] = {}
        while True:
            m = wait(conn, "PARAM_VALUE")
            got[m.param_index] = m
            if len(got) == m.param_count:
                break
        count = next(iter(got.values())).param_count
        assert sorted(got) == list(range(count))
        values = {m.param_id: m.param_value for m in got.values()}
        assert len(values) == count
        assert values["COMPASS_OFS_X"] == float(np.float32(-31.5))
        assert values["COMPASS_DIA_X"] == float(np.float32(1.031))
        assert values["COMPASS_DIA3_X"] == 1.0  # all-zero DIA reads 1 after boot
        assert values["COMPASS_OFFS_MAX"] == 1800.0 and values["FRAME_CLASS"] == 2.0
        assert values["EK3_SRC1_YAW"] == 2.0 and values["AHRS_EKF_TYPE"] == 3.0
        assert "CUST_ROT1_ROLL" not in values  # hidden while CUST_ROT_ENABLE = 0
        assert values["COMPASS_DEC"] == pytest.approx(
            math.radians(srv.sim.truth()["earth_field"]["declination_deg"]), abs=2e-4)


def test_offset_change_moves_published_field() -> None:
    s = quiet(load_scenario("existing_calibration"), speed_m_s=0.0)
    with served(s) as (srv, conn):
        command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_RAW_IMU, 50_000)
        before = [mag(m) for m in collect(conn, "RAW_IMU", 5)]
        assert np.ptp(before, axis=0).max() == 0.0  # static, noise-free
        ofs = srv.call(lambda: srv.sim.params["COMPASS_OFS_X"])
        set_param(conn, "COMPASS_OFS_X", ofs + 10.0)
        wait(conn, "RAW_IMU")
        after = mag(wait(conn, "RAW_IMU"))
        p = srv.call(lambda: srv.sim.params.snapshot())
        scale, dia, odi_x, odi_y = (p["COMPASS_SCALE"], p["COMPASS_DIA_X"], p["COMPASS_ODI_X"],
                                    p["COMPASS_ODI_Y"])
        expected = 10.0 * scale * np.array([dia, odi_x, odi_y])  # W @ SCALE (10, 0, 0)
        assert expected[0] == pytest.approx(10.51, abs=0.01)
        np.testing.assert_allclose(after - before[0], expected, atol=1.0)


def test_params_set_to_the_inverse_of_the_truth_give_the_body_field() -> None:
    s = quiet(load_scenario("calm_turn"), sea=True, speed_m_s=0.0)
    with served(s) as (srv, conn):
        sim = srv.sim
        current = srv.call(sim.params.snapshot)
        field_ned = np.array([sim.truth()["earth_field"][k] for k in
                              ("north_nT", "east_nT", "down_nT")]) / 100.0
        for c in sim.compasses:  # body-aligned raw frame = truth frame (mount 0, ORIENT 0)
            sol = split_params(c.model, c.index, current, field_ned, max_dropped_heading_deg=0.0)
            assert sol.rotation_kept and sol.needs_reboot
            for name, value in sol.params.items():
                set_param(conn, name, value)
            current.update(sol.params)
        wait(conn, "RAW_IMU", lambda m: m.time_usec > 4e6)
        first = reboot(conn)
        assert first.time_usec < 4e6  # boot clock restarted
        command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_RAW_IMU, 50_000)
        command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_SCALED_IMU2, 50_000)
        worst = 0.0
        for kind, us in (("RAW_IMU", lambda m: m.time_usec),
                         ("SCALED_IMU2", lambda m: m.time_boot_ms * 1000)):
            for m in collect(conn, kind, 40):
                b = truth_at_boot(srv, us(m)).field_body_mG
                worst = max(worst, float(np.max(np.abs(mag(m) - b))))
        # int16 truncation (< 1 mG), plus the stamps' resolution against a rolling field
        # (SCALED_IMU2's is 1 ms) and float32 parameters: a CI run once saw 1.0018 mG
        assert worst <= 1.05
        # and before the calibration the compass was far off
        raw = srv.call(lambda: sim.compasses[0].sensor_field_mG(
            sim.truth_at(sim.unix_us).field_body_mG[None])[0])
        assert np.max(np.abs(raw - srv.call(lambda: sim.truth_at(sim.unix_us)).field_body_mG)) \
            > 30.0


def test_custom_rotation_takes_effect_only_after_reboot() -> None:
    s = quiet(load_scenario("calm_turn"), speed_m_s=0.0)
    with served(s) as (srv, conn):
        command(conn, MAV.MAV_CMD_SET_MESSAGE_INTERVAL, MAV.MAVLINK_MSG_ID_RAW_IMU, 100_000)
        wait(conn, "RAW_IMU", lambda m: m.time_usec > 5e6)
        m0 = mag(wait(conn, "RAW_IMU"))
        for name, value in (("CUST_ROT_ENABLE", 1), ("CUST_ROT1_YAW", 90.0),
                            ("COMPASS_ORIENT", 101)):
            assert set_param(conn, name, value).param_value == value
        wait(conn, "RAW_IMU")
        np.testing.assert_array_equal(mag(wait(conn, "RAW_IMU")), m0)  # not yet
        boots = srv.call(lambda: srv.sim.params["STAT_BOOTCNT"])
        first = reboot(conn)
        assert first.time_usec < 4e6
        m2 = mag(first)
        np.testing.assert_allclose(m2, [-m0[1], m0[0], m0[2]], atol=1.5)  # Rz(90°) m0
        assert srv.call(lambda: srv.sim.params["STAT_BOOTCNT"]) == boots + 1
        later = [m.time_usec / 1e6 for m in collect(conn, "RAW_IMU", 3)]
        assert rate_hz(later) == pytest.approx(1.0, rel=0.01)  # streams back to default


# --- yaw, arming, version, transports --------------------------------------------------------

@pytest.mark.parametrize("heading_deg", [40.0, 150.0, 300.0])
def test_compass_yaw_source_carries_the_deviation(heading_deg: float) -> None:
    s = quiet(load_scenario("compass_yaw"), speed_m_s=0.0, heading_deg=heading_deg,
              programme=(SegmentConfig("straight", 1000.0),))
    with served(s) as (srv, conn):
        sim = srv.sim
        att = wait(conn, "ATTITUDE", lambda m: m.time_boot_ms > 25_000)  # > 6 τ
        truth = truth_at_boot(srv, att.time_boot_ms * 1000)
        seen_deg = math.degrees(frames.wrap_pi(att.yaw - truth.yaw_rad))
        b = truth.field_ned_mG
        h, z = float(np.hypot(b[0], b[1])), float(b[2])
        declination = math.degrees(math.atan2(b[1], b[0]))
        corr = srv.call(lambda: sim.correction(1))
        delta = float(model.deviation_deg(
            lambda field: corr.apply(sim.compasses[0].sensor_field_mG(field)), h, z,
            heading_deg - declination))
        assert abs(delta) > 2.5  # a real deviation, so the check means something
        assert seen_deg == pytest.approx(-delta, abs=0.05)  # yaw = compass heading = ψ − δ
        gpi = wait(conn, "GLOBAL_POSITION_INT")
        assert frames.wrap_180(gpi.hdg / 100.0 - (heading_deg - delta)) == \
            pytest.approx(0.0, abs=0.05)
        assert srv.call(lambda: sim.params["EK3_SRC1_YAW"]) == 1.0


def test_true_yaw_source_reports_the_true_heading() -> None:
    s = quiet(load_scenario("calm_turn"), sea=True)
    with served(s) as (srv, conn):
        for att in collect(conn, "ATTITUDE", 3):
            truth = truth_at_boot(srv, att.time_boot_ms * 1000)
            assert att.yaw == pytest.approx(truth.yaw_rad, abs=1e-6)
            assert att.roll == pytest.approx(truth.roll_rad, abs=1e-6)
            assert -math.pi <= att.yaw < math.pi


def test_arm_disarm_in_heartbeat_and_offsets_check() -> None:
    with served(load_scenario("calm_turn")) as (_, conn):
        armed = MAV.MAV_MODE_FLAG_SAFETY_ARMED
        hb = wait(conn, "HEARTBEAT")
        assert hb.type == MAV.MAV_TYPE_SURFACE_BOAT and hb.autopilot == 3
        assert not hb.base_mode & armed and hb.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1) == MAV.MAV_RESULT_ACCEPTED
        assert wait(conn, "HEARTBEAT").base_mode & armed
        assert command(conn, MAV.MAV_CMD_PREFLIGHT_REBOOT_SHUTDOWN, 1) == MAV.MAV_RESULT_FAILED
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0) == MAV.MAV_RESULT_ACCEPTED
        assert not wait(conn, "HEARTBEAT").base_mode & armed
        set_param(conn, "COMPASS_OFS_X", 1900.0)  # above COMPASS_OFFS_MAX 1800
        conn.mav.command_long_send(1, 1, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
        text = wait(conn, "STATUSTEXT")  # the reason comes first, then the refusal
        assert text.text == "PreArm: Compass offsets too high"
        assert wait(conn, "COMMAND_ACK").result == MAV.MAV_RESULT_FAILED
        assert not wait(conn, "HEARTBEAT").base_mode & armed
        assert command(conn, MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, 21196) == \
            MAV.MAV_RESULT_ACCEPTED  # forced
        assert wait(conn, "HEARTBEAT").base_mode & armed


def test_autopilot_version_on_request() -> None:
    with served(load_scenario("calm_turn")) as (_, conn):
        conn.mav.command_long_send(1, 1, MAV.MAV_CMD_REQUEST_MESSAGE, 0,
                                   MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
        first = wait(conn, ["COMMAND_ACK", "AUTOPILOT_VERSION"])
        assert first.get_type() == "COMMAND_ACK" and first.result == MAV.MAV_RESULT_ACCEPTED
        v = wait(conn, "AUTOPILOT_VERSION")
        for bit in (MAV.MAV_PROTOCOL_CAPABILITY_MAVLINK2, MAV.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT,
                    MAV.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET):
            assert v.capabilities & bit
        assert v.flight_sw_version >> 24 == 4
        assert command(conn, MAV.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == \
            MAV.MAV_RESULT_ACCEPTED
        assert wait(conn, "AUTOPILOT_VERSION").capabilities == v.capabilities


def test_several_tcp_clients_get_everything() -> None:
    with served(load_scenario("calm_turn")) as (srv, a):
        b = mavutil.mavlink_connection(f"tcp:127.0.0.1:{srv.port}", source_system=254)
        try:
            assert wait(b, "HEARTBEAT").type == MAV.MAV_TYPE_SURFACE_BOAT
            set_param(a, "COMPASS_OFS_Z", -7.25)
            seen_by_b = wait(b, "PARAM_VALUE", lambda m: m.param_id == "COMPASS_OFS_Z")
            assert seen_by_b.param_value == -7.25
            ta = wait(a, "SYSTEM_TIME").time_boot_ms
            tb = wait(b, "SYSTEM_TIME", lambda m: m.time_boot_ms >= ta).time_boot_ms
            assert tb - ta < 5000
        finally:
            b.close()


def test_udpout_sends_and_accepts_commands() -> None:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    try:
        sim = Simulator(load_scenario("calm_turn"))
        with BackgroundServer(sim, connect=f"udpout:127.0.0.1:{port}", speedup=SPEEDUP):
            hb = wait(gcs, "HEARTBEAT")
            assert hb.get_srcSystem() == 1 and hb.type == MAV.MAV_TYPE_SURFACE_BOAT
            gcs.mav.param_request_read_send(1, 1, b"FRAME_CLASS", -1)
            assert wait(gcs, "PARAM_VALUE", lambda m: m.param_id == "FRAME_CLASS"
                        ).param_value == 2.0
    finally:
        gcs.close()

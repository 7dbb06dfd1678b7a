"""DataFlash reader against .bin files in ArduPilot's layouts (tests/helpers/dataflash.py)."""

from __future__ import annotations

import datetime as dt
import math
import random
from pathlib import Path

import numpy as np
import pytest
from helpers.dataflash import ATT, MAG, DataFlashWriter, gps_week_ms, write_ship_bin
from helpers.tlog import write_ship_tlog
from hypothesis import given
from hypothesis import strategies as hs

from companion import frames
from companion.geomag import decimal_year
from companion.sources import LogError
from companion.sources._streams import gps_unix_s
from companion.sources.read import read_log

DATE = dt.datetime(2025, 6, 15, 12, 0, 0, tzinfo=dt.UTC)
TIME_TOL_S = 1e-9


def test_reads_mag_att_gps_parm(tmp_path: Path) -> None:
    truth = write_ship_bin(tmp_path / "ship.bin", date=DATE, boot0_us=30_000_000)
    d = read_log(tmp_path / "ship.bin")
    assert d.kind == "bin"
    assert d.counts == dict(truth.counts)
    assert d.counts == {"PARM": 3, "MAG": 120, "ATT": 60, "GPS": 60}

    # MAG instances 0 and 1 are compasses 1 and 2; int16 mG come back exactly
    assert [(m.index, m.message) for m in d.mags] == [(1, "MAG[0]"), (2, "MAG[1]")]
    for m in d.mags:
        np.testing.assert_array_equal(m.field_mG, truth.mag_mG[m.index])
        np.testing.assert_allclose(m.t_s, truth.mag_t_s[m.index], rtol=0, atol=TIME_TOL_S)
        assert np.all(m.boot == 0)

    # ATT centidegrees -> radians; yaw 0..360 wrapped to [-pi, pi)
    att = d.attitude
    deg = np.array(truth.att_deg)
    np.testing.assert_allclose(att.t_s, truth.att_t_s, rtol=0, atol=TIME_TOL_S)
    np.testing.assert_allclose(att.roll_rad, np.radians(deg[:, 0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(att.pitch_rad, np.radians(deg[:, 1]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(att.yaw_rad, frames.wrap_pi(np.radians(deg[:, 2])), rtol=0,
                               atol=1e-12)
    assert np.all((att.yaw_rad >= -math.pi) & (att.yaw_rad < math.pi))
    assert np.any(deg[:, 2] > 180.0)  # the wrap was exercised

    # GPS 1 only (the GPS 2 records are ignored); Lat/Lng degE7, Alt cm, floats as written
    gps = d.gps
    assert len(gps.t_s) == 30
    np.testing.assert_allclose(gps.t_s, truth.gps_t_s, rtol=0, atol=TIME_TOL_S)
    for key in ("lat_deg", "lon_deg", "alt_m", "speed_m_s", "course_deg"):
        np.testing.assert_allclose(getattr(gps, key), [g[key] for g in truth.gps], rtol=0,
                                   atol=1e-9, err_msg=key)
    assert np.all(gps.fix_type == 3)
    np.testing.assert_array_equal(gps.yaw_deg, [g["yaw_deg"] for g in truth.gps])  # NaN = none

    # PARM: the dump at the start and the change mid-log, each at its own TimeUS
    events = [(e.t_s, e.boot, e.name, e.value) for e in d.param_events]
    assert [e[2:] for e in events] == [e[2:] for e in truth.params]
    np.testing.assert_allclose([e[0] for e in events], [e[0] for e in truth.params], atol=1e-9)
    assert d.params == {"COMPASS_USE": 1.0, "COMPASS_OFS_X": 20.25}


def test_unix_offset_from_gps_week_and_ms(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "ship.bin", date=DATE, boot0_us=30_000_000)
    d = read_log(tmp_path / "ship.bin")
    assert d.unix_offset_source == "GPS"
    # boot time 30 s was 2025-06-15 12:00:00 UTC
    assert abs(d.unix_offset_s - (DATE.timestamp() - 30.0)) < 1e-3
    first = dt.datetime.fromtimestamp(d.unix_offset_s + d.attitude.t_s[0], tz=dt.UTC)
    assert abs((first - DATE).total_seconds() - 0.0005) < 1e-3  # first ATT at boot 30.0005 s
    assert decimal_year(d.unix_offset_s + 30.0) == pytest.approx(2025 + 165.5 / 365, abs=1e-6)


def test_old_logs_with_mag_mag2_names(tmp_path: Path) -> None:
    truth = write_ship_bin(tmp_path / "old.bin", old_mags=True)
    d = read_log(tmp_path / "old.bin")
    assert d.counts["MAG"] == 60 and d.counts["MAG2"] == 60
    assert [m.index for m in d.mags] == [1, 2]
    for m in d.mags:
        np.testing.assert_array_equal(m.field_mG, truth.mag_mG[m.index])


def test_without_unit_records(tmp_path: Path) -> None:
    # no FMTU: DFReader knows no instance field, the I column is read all the same
    truth = write_ship_bin(tmp_path / "bare.bin", units=False)
    d = read_log(tmp_path / "bare.bin")
    assert [m.index for m in d.mags] == [1, 2]
    np.testing.assert_array_equal(d.mags[1].field_mG, truth.mag_mG[2])
    assert len(d.gps.t_s) == 30


def test_reboot_mid_log_starts_a_new_boot(tmp_path: Path) -> None:
    truth = write_ship_bin(tmp_path / "reboot.bin", reboot_at=40, param_change_at=50)
    d = read_log(tmp_path / "reboot.bin")
    np.testing.assert_array_equal(d.attitude.boot, truth.att_boot)
    np.testing.assert_array_equal(d.attitude.boot, [0] * 40 + [1] * 20)
    np.testing.assert_array_equal(d.mags[0].boot, truth.mag_boot[1])
    assert d.param_events[-1].boot == 1
    assert abs(d.unix_offset_s - truth.unix_offset_s) < 1e-3  # GPS time only in boot 0


def test_content_decides_the_kind(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "really_bin.tlog")
    write_ship_tlog(tmp_path / "really_tlog.bin")
    assert read_log(tmp_path / "really_bin.tlog").kind == "bin"
    assert read_log(tmp_path / "really_tlog.bin").kind == "tlog"


def test_truncated_last_record_is_tolerated(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "cut.bin")
    data = (tmp_path / "cut.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:-7])
    d = read_log(tmp_path / "cut.bin")
    assert len(d.attitude.t_s) == 59 and len(d.mags[1].t_s) == 60  # the last record was ATT


def test_no_mag_records(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "nomag.bin", compasses=0)
    with pytest.raises(LogError, match=r"nomag\.bin: no magnetometer messages \(MAG/MAG2/MAG3\)$"):
        read_log(tmp_path / "nomag.bin")


def test_no_att_records(tmp_path: Path) -> None:
    with DataFlashWriter(tmp_path / "noatt.bin", (MAG, ATT)) as w:
        for k in range(10):
            w.write("MAG", TimeUS=1_000_000 + 100_000 * k, I=0, MagX=100, MagY=-50, MagZ=400)
    with pytest.raises(LogError, match=r"noatt\.bin: no attitude messages \(ATT\)$"):
        read_log(tmp_path / "noatt.bin")


def test_bin_that_is_not_dataflash(tmp_path: Path) -> None:
    (tmp_path / "noise.bin").write_bytes(bytes(random.Random(3).randrange(256)
                                               for _ in range(5000)))
    with pytest.raises(LogError, match="not a MAVLink telemetry log or DataFlash log"):
        read_log(tmp_path / "noise.bin")


@pytest.mark.parametrize("reader", ["fast", "pymavlink"])
@pytest.mark.parametrize("seed", range(4))
def test_garbage_after_a_dataflash_header_raises_log_error_only(tmp_path: Path, seed: int,
                                                               reader: str) -> None:
    rng = random.Random(seed)
    path = tmp_path / "junk.bin"
    path.write_bytes(b"\xa3\x95\x80" + bytes(rng.randrange(256) for _ in range(3000)))
    with pytest.raises(LogError) as err:
        read_log(path, reader=reader)
    assert "\n" not in str(err.value)


@given(hs.floats(min_value=1.2e9, max_value=4.1e9))
def test_gps_week_ms_round_trip(unix_s: float) -> None:
    week, week_ms = gps_week_ms(unix_s)
    assert abs(gps_unix_s(week, week_ms) - unix_s) <= 0.5e-3 + 1e-6


def test_gps_epoch() -> None:
    assert gps_unix_s(0, 18_000) == dt.datetime(1980, 1, 6, tzinfo=dt.UTC).timestamp()

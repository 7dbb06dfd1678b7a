"""Every kind of log people have (issue 13), against the simulator's truth: DataFlash of the
TimeUS era (ArduPilot 3.3 and later) and of the TimeMS era (before), binary and text dumps, a
telemetry log with its attitude at 1 Hz, logs without GPS; the field model of the log's date and
``--date``; exit 3 (not 2) for a usable log that lacks motion; the field-free solve for one
without a position or a date (scored in tests/test_fieldfree.py).

One simulator session (moderate_turn, a full turn in a moderate sea, 20 Hz, with its truth) is
written in each format by tests/helpers; each must calibrate within the same 0.05° of the truth
as the tlog (the heading error with the written parameters, on independent headings and tilts).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from helpers.dataflash import write_like
from test_quality import records
from test_replay import after_rms

import sitl
from companion import cli, geomag, quality
from companion.samples import align
from companion.sources.read import read_log
from sitl.scenario import AttitudeErrorConfig

SCENARIO, DURATION_S, SEED = "moderate_turn", 700.0, 11  # 180 s straight, then the full turn
POSITION = "56.5,3.0"  # the scenario's
ATTITUDE_ID, GPS_RAW_INT_ID, GLOBAL_POSITION_INT_ID = 30, 24, 33


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The readers' test: a perfect attitude reference (as tests/test_replay.py's format
    tests), so that what is measured is what each format keeps of the session."""
    d = tmp_path_factory.mktemp("eras")
    tlog = d / "ship.tlog"
    sc = dataclasses.replace(sitl.load_scenario(SCENARIO),
                             attitude_error=AttitudeErrorConfig.perfect())
    truth = sitl.generate_tlog(sc, tlog, DURATION_S, seed=SEED)
    return d, tlog, truth


def session_date(tlog: Path) -> str:
    """The simulator session's date, YYYY-MM-DD (for --date where a format has no clock)."""
    import datetime as dt

    log = read_log(tlog)
    unix = float(np.median(log.attitude.t_s)) + log.unix_offset_s
    return dt.datetime.fromtimestamp(unix, tz=dt.timezone.utc).strftime("%Y-%m-%d")


def replay(path: Path, out: Path, *extra: str) -> int:
    return cli.main(["replay", str(path), "--out", str(out), "-q", *extra])


def calibration(out: Path) -> dict:
    return json.loads((out / "calibration.json").read_text())


def thin_tlog(src: Path, dst: Path, *, drop: set[int] = frozenset(), attitude_every_ms: int = 0):
    """A copy of a simulator tlog without the packets of ``drop`` (message ids), and with only
    one ATTITUDE per ``attitude_every_ms`` (the first of each period) when given."""
    out = []
    for stamp, packet in records(src.read_bytes()):
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16
        if msgid in drop:
            continue
        if msgid == ATTITUDE_ID and attitude_every_ms:
            if int.from_bytes(packet[10:14], "little") % attitude_every_ms >= 50:  # 20 Hz
                continue
        out.append(stamp + packet)
    dst.write_bytes(b"".join(out))


@pytest.mark.parametrize("era,text,name,words", [
    ("TimeUS", False, "00000001.BIN", "DataFlash .bin, TimeUS era"),
    ("TimeMS", False, "2014-10-18 20-44-05.bin", "DataFlash .bin, TimeMS era"),
    ("TimeMS", True, "2014-01-26 12-00-00.log", "DataFlash text dump, TimeMS era"),
    ("TimeUS", True, "2019-05-01 10-00-00.log", "DataFlash text dump, TimeUS era"),
])
def test_each_dataflash_era_calibrates_like_the_tlog(session, tmp_path, era, text, name, words):
    d, tlog, truth = session
    log = read_log(tlog)
    path = tmp_path / name
    write_like(log, path, era=era, text=text)
    got = read_log(path)
    assert got.log_format.startswith(words), got.log_format
    assert [len(m.t_s) for m in got.mags] == [len(m.t_s) for m in log.mags]
    assert got.unix_offset_s == pytest.approx(log.unix_offset_s, abs=1e-3)
    if era == "TimeMS":  # 1 ms stamps and centidegrees: what the era's records hold
        assert np.max(np.abs(got.attitude.t_s - log.attitude.t_s)) <= 0.5e-3 + 1e-9
        assert all(np.isnan(e.t_s) or e.t_s >= 0 for e in got.param_events)
    assert replay(path, tmp_path / "o") == 0
    assert [c["index"] for c in calibration(tmp_path / "o")["compasses"]] == [1, 2]
    for index, value in after_rms(truth, tmp_path / "o").items():
        assert value <= 0.05, (era, text, index, value)


def test_tlog_with_attitude_at_1_hz(session, tmp_path):
    """ATTITUDE at 1 Hz (SRn_EXTRA1 = 1), the magnetometer at 20 Hz: aligned by the attitude's
    own rates (cubic Hermite over the 1 s gaps) within 0.2° RMS of the 20 Hz alignment; what is
    left out is said with the parameter that would give more; and it still calibrates near the
    truth."""
    d, tlog, truth = session
    sparse = tmp_path / "1hz.tlog"
    thin_tlog(tlog, sparse, attitude_every_ms=1000)
    full, thin = read_log(tlog), read_log(sparse)
    assert 0.9 <= len(thin.attitude.t_s) / (DURATION_S * 1.0) <= 1.1
    assert thin.attitude.rates_rad_s is not None
    for m_full, m_thin in zip(full.mags, thin.mags):
        s_full, s_thin = align(full, m_full), align(thin, m_thin, sparse=True)
        assert len(s_thin) >= 0.8 * len(s_full)  # most are close enough to align
        k = np.isin(s_full.t_s, s_thin.t_s)
        for got, want in ((s_thin.roll_rad, s_full.roll_rad[k]),
                          (s_thin.pitch_rad, s_full.pitch_rad[k])):
            assert np.degrees(np.sqrt(np.mean((got - want) ** 2))) <= 0.2
    code = cli.main(["replay", str(sparse), "--out", str(tmp_path / "o")])
    assert code == 0
    cal = calibration(tmp_path / "o")
    notes = [w for w in cal["warnings"] if "SRn_EXTRA1" in w]
    assert all("ATTITUDE at 1.0 Hz" in w for w in notes)
    for index, value in after_rms(truth, tmp_path / "o").items():
        assert value <= 0.15, (index, value)


def test_the_fixed_025_s_gap_would_have_left_nothing(session, tmp_path):
    """Without the rates (a DataFlash ATT at 1 Hz), a gap is judged by the curvature of the
    attitude: a rolling ship's 1 s steps are too curved to interpolate linearly within 0.2°,
    and those samples are left out and said, not aligned wrongly."""
    d, tlog, _ = session
    sparse = tmp_path / "1hz.tlog"
    thin_tlog(tlog, sparse, attitude_every_ms=1000)
    thin = read_log(sparse)
    path = tmp_path / "1hz.bin"
    write_like(thin, path)  # DataFlash: no rates
    log = read_log(path)
    assert log.attitude.rates_rad_s is None
    s = align(log, log.mags[0], sparse=True)
    full = read_log(tlog)
    s_full = align(full, full.mags[0])
    k = np.isin(s_full.t_s, s.t_s)
    if len(s):
        err = np.degrees(np.abs(s.roll_rad - s_full.roll_rad[k]))
        assert np.sqrt(np.mean(err ** 2)) <= 0.25
    assert s.rejected["attitude_gap"] >= 0.5 * len(log.mags[0].t_s)


def test_no_gps_is_field_free_and_position_overrides(session, tmp_path, capsys):
    """No position: the field-free solve (tests/test_fieldfree.py scores it), which the
    position given overrides; a heading reference asked for by name still needs it."""
    d, tlog, truth = session
    blind = tmp_path / "no-gps.tlog"
    thin_tlog(tlog, blind, drop={GPS_RAW_INT_ID, GLOBAL_POSITION_INT_ID})
    assert read_log(blind).position is None
    assert replay(blind, tmp_path / "a") in (0, 3)
    assert calibration(tmp_path / "a")["earth_field"]["model"] == \
        "estimated from the samples, no position"
    assert replay(blind, tmp_path / "r", "--reference", "attitude") == 3
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no position" in err and "--position LAT,LON" in err
    assert replay(blind, tmp_path / "b", "--position", POSITION) == 0
    assert calibration(tmp_path / "b")["earth_field"]["estimated"] is False
    cal = calibration(tmp_path / "b")
    assert cal["earth_field"]["lat_deg"] == pytest.approx(56.5, abs=0.02)
    for index, value in after_rms(truth, tmp_path / "b").items():
        assert value <= 0.05, (index, value)
    # --position overrides the log's own GPS too (half a degree away: the field barely moves)
    assert replay(tlog, tmp_path / "c", "--position", "57.0,3.5") == 0
    ef = calibration(tmp_path / "c")["earth_field"]
    assert (ef["lat_deg"], ef["lon_deg"]) == (pytest.approx(57.0, abs=0.02),
                                              pytest.approx(3.5, abs=0.02))


def test_a_bin_without_gps_takes_the_ekf_origin(session, tmp_path):
    d, tlog, truth = session
    path = tmp_path / "indoor.bin"
    write_like(read_log(tlog), path, gps=False, origin=(56.5, 3.0))
    log = read_log(path)
    assert len(log.gps.t_s) == 0 and log.position[:2] == pytest.approx((56.5, 3.0))
    assert log.position[2] == "ORGN"
    assert replay(path, tmp_path / "o", "--date", session_date(tlog)) == 0
    for index, value in after_rms(truth, tmp_path / "o").items():
        assert value <= 0.05, (index, value)


def test_a_drifting_ekf_estimate_is_no_position():
    """Without GPS, AHR2/POS dead-reckon from anywhere: taken only when they hold still."""
    from companion.sources._streams import fallback_position

    rng = np.random.default_rng(1)
    drifting = (rng.uniform(-200, 200, 50), rng.uniform(-200, 200, 50))
    steady = (np.full(50, 42.8457) + rng.normal(0, 1e-4, 50), np.full(50, -2.6885))
    assert fallback_position({"AHR2": drifting}) is None
    lat, lon, src = fallback_position({"AHR2": steady, "POS": drifting})
    assert (lat, lon, src) == (pytest.approx(42.8457, abs=1e-3), pytest.approx(-2.6885), "AHR2")
    assert fallback_position({"AHR2": steady, "ORGN": (np.array([0.0, 1.5]),
                                                       np.array([0.0, 2.5]))})[2] == "ORGN"


def test_date_overrides_and_picks_that_years_chart(session, tmp_path):
    d, tlog, _ = session
    assert replay(tlog, tmp_path / "o", "--date", "2016-07-01") == 0
    ef = calibration(tmp_path / "o")["earth_field"]
    assert ef["decimal_year"] == pytest.approx(2016.5, abs=0.01)
    assert ef["model"] == "WMM2015v2"
    want = geomag.earth_field(ef["lat_deg"], ef["lon_deg"], 0.0, 2016.5)
    assert ef["declination_deg"] == pytest.approx(want.declination_deg, abs=0.01)


@pytest.mark.parametrize("year,chart", [
    (2012.3, "WMM2010"), (2015.0, "WMM2015v2"), (2019.99, "WMM2015v2"), (2021.9, "WMM2020"),
    (2024.5, "WMM2020"), (2026.9, "WMM2025"),
])
def test_chart_of_the_date(year, chart):
    assert geomag.earth_field(56.5, 3.0, 0.0, year).chart == chart


@pytest.mark.parametrize("year", [2009.5, 2030.5])
def test_a_date_outside_the_charts_says_the_span_and_date(year):
    with pytest.raises(geomag.GeomagError, match=r"2010-2030.*--date YYYY-MM-DD"):
        geomag.earth_field(56.5, 3.0, 0.0, year)


def first_seconds(log, seconds: float):
    """The first ``seconds`` of a LogData's streams (parameters and clock kept)."""
    from dataclasses import fields, replace

    def cut(stream):
        k = stream.t_s < stream.t_s[0] + seconds
        return replace(stream, **{f.name: getattr(stream, f.name)[k] for f in fields(stream)
                                  if isinstance(getattr(stream, f.name), np.ndarray)})

    return replace(log, mags=tuple(cut(m) for m in log.mags), attitude=cut(log.attitude),
                   gps=cut(log.gps))


def test_too_few_samples_is_exit_3_naming_the_compass(session, tmp_path, capsys):
    d, tlog, _ = session
    path = tmp_path / "short.bin"
    write_like(first_seconds(read_log(tlog), 0.5), path)  # 10 samples, the yaw-free fit needs 12
    assert replay(path, tmp_path / "o", "--reference", "none") == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("companion: not calibrated: compass 1:")
    assert "samples" in err and "turn through" in err


def test_no_clock_is_field_free_or_asks_for_the_date(session, tmp_path, capsys):
    """A .bin without GPS has no clock (DataFlash keeps the date in the GPS records only): no
    chart without a date, so the field-free solve, said so; a heading reference asked for by
    name needs the chart, and is exit 3 asking for the date."""
    d, tlog, _ = session
    path = tmp_path / "no-clock.bin"
    write_like(read_log(tlog), path, gps=False, origin=(56.5, 3.0))
    assert np.isnan(read_log(path).unix_offset_s)
    assert replay(path, tmp_path / "o") in (0, 3)
    cal = calibration(tmp_path / "o")
    assert cal["earth_field"]["model"] == "estimated from the samples, no date"
    assert any("--date YYYY-MM-DD" in w for w in cal["warnings"])
    assert replay(path, tmp_path / "r", "--reference", "attitude") == 3
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "no date" in err and "--date YYYY-MM-DD" in err


@pytest.mark.parametrize("params,absent", [
    # ArduCopter 3.1 (nan.log): offsets and COMPASS_ORIENT, no DIA/ODI, no ORIENT2
    ({"COMPASS_OFS_X": 1.0, "COMPASS_OFS_Y": 2.0, "COMPASS_OFS_Z": 3.0, "COMPASS_ORIENT": 0.0,
      "COMPASS_EXTERNAL": 0.0, "COMPASS_OFS2_X": 1.0, "COMPASS_OFS2_Y": 1.0,
      "COMPASS_OFS2_Z": 1.0},
     {1: tuple(f"COMPASS_{k}_{a}" for k in ("DIA", "ODI") for a in "XYZ"),
      2: (*(f"COMPASS_{k}2_{a}" for k in ("DIA", "ODI") for a in "XYZ"), "COMPASS_ORIENT2")}),
    # ArduPilot 4.x: everything there
    ({f"COMPASS_{k}_{a}": 0.0 for k in ("OFS", "DIA", "ODI") for a in "XYZ"}
     | {"COMPASS_ORIENT": 0.0}, {1: ()}),
])
def test_firmware_without_dia_odi_is_the_identity(params, absent):
    for index, names in absent.items():
        assert quality.firmware_without(index, params) == names
        assert quality.missing_compass_params(index, params) == ()

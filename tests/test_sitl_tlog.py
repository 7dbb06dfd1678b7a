"""Offline tlogs: read back through pymavlink with the right counts, clock and truth."""

from __future__ import annotations

import collections
import dataclasses
import json
import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink import mavutil

from companion import frames, geomag
from companion.ardupilot import CompassCorrection, dequantise
from companion.model import PoissonModel
from sitl import generate_tlog, load_scenario
from sitl.autopilot import PARAM_DEFS
from sitl.scenario import AttitudeErrorConfig
from sitl.cli import main
from sitl.server import truth_path

os.environ["MAVLINK20"] = "1"  # MAVLink 2 framing, as the simulator speaks it
mavutil.set_dialect("ardupilotmega")
DURATION_S = 120.0


def read(path: Path) -> list[Any]:
    log = mavutil.mavlink_connection(str(path))
    out = []
    while (msg := log.recv_match()) is not None:
        if msg.get_type() != "BAD_DATA":
            out.append(msg)
    return out


@pytest.fixture(scope="module")
def calm(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict[str, Any], list[Any], Path]:
    path = tmp_path_factory.mktemp("tlog") / "calm.tlog"
    truth = generate_tlog("calm_turn", path, DURATION_S, seed=3, rate_hz=20.0)
    return truth, read(path), path


def test_counts_and_clock(calm: tuple[dict[str, Any], list[Any], Path]) -> None:
    truth, msgs, _ = calm
    counts = collections.Counter(m.get_type() for m in msgs)
    for kind, hz in (("RAW_IMU", 20), ("SCALED_IMU2", 20), ("ATTITUDE", 20), ("GPS_RAW_INT", 5),
                     ("GLOBAL_POSITION_INT", 5), ("HEARTBEAT", 1), ("SYSTEM_TIME", 1)):
        assert counts[kind] == pytest.approx(hz * DURATION_S, rel=0.02), kind
    assert counts["SCALED_IMU3"] == 0  # two compasses
    stamps = np.array([m._timestamp for m in msgs])
    assert np.all(np.diff(stamps) >= 0)
    start = truth["start_unix_s"]
    assert stamps[0] == pytest.approx(start, abs=1e-3)
    assert stamps[-1] - stamps[0] == pytest.approx(DURATION_S, abs=0.1)
    for m in (m for m in msgs if m.get_type() == "SYSTEM_TIME"):
        assert m.time_unix_usec / 1e6 == pytest.approx(m._timestamp, abs=1e-3)
        assert m.time_boot_ms / 1e3 == pytest.approx(m._timestamp - start, abs=1e-3)


def test_all_params_near_the_start(calm: tuple[dict[str, Any], list[Any], Path]) -> None:
    truth, msgs, _ = calm
    params = [m for m in msgs if m.get_type() == "PARAM_VALUE"]
    count = params[0].param_count
    assert sorted(m.param_index for m in params) == list(range(count))
    assert count == sum(1 for d in PARAM_DEFS.values() if d.enabled_by is None)
    assert max(m._timestamp for m in params) - truth["start_unix_s"] < 2.0
    values = {m.param_id: m.param_value for m in params}
    for name, value in truth["params"].items():
        if name in values:
            assert values[name] == value


def test_truth_json(calm: tuple[dict[str, Any], list[Any], Path]) -> None:
    truth, _, path = calm
    on_disk = json.loads(truth_path(path).read_text())
    assert truth_path(path).name == "calm.truth.json"
    assert on_disk == json.loads(json.dumps(truth))
    s = load_scenario("calm_turn")
    assert (on_disk["scenario"], on_disk["seed"], on_disk["duration_s"]) == ("calm_turn", 3, 120.0)
    assert on_disk["yaw_source"] == "true" and on_disk["lag_s"] == 0.0
    assert on_disk["anomaly"] == {"declination_deg": 0.0, "inclination_deg": 0.0,
                                  "intensity_pct": 0.0}
    for c, cfg in zip(on_disk["compasses"], s.compasses):
        np.testing.assert_array_equal(c["soft_iron_F"], cfg.F)
        np.testing.assert_array_equal(c["hard_iron_mG"], cfg.M_mG)
        assert c["mount_rotation"] == 0 and c["noise_mG"] == cfg.noise_mG
    assert [c["message"] for c in on_disk["compasses"]] == ["RAW_IMU", "SCALED_IMU2"]
    field = on_disk["earth_field"]
    wmm = geomag.earth_field(57.0, 19.0, 0.0, geomag.decimal_year(s.start_unix_s))
    assert field["north_nT"] == pytest.approx(wmm.north_nT, abs=1e-6)
    assert field["inclination_deg"] == pytest.approx(wmm.inclination_deg, abs=1e-9)
    assert on_disk["params"]["EK3_SRC1_YAW"] == 2.0 and "COMPASS_OFS_X" in on_disk["params"]
    assert on_disk["motion"]["sea"]["roll_amplitude_deg"] == 2.5
    assert {"roll_bias_deg", "pitch_noise_deg"} <= set(on_disk["attitude_error"])


def test_truth_explains_the_log(tmp_path: Path) -> None:
    """Undo the vehicle's correction and the Poisson truth, rotate by the logged attitude (of a
    reference without error): the mean field in NED is the WMM field of the truth file (vessel
    paper (1), (4))."""
    sc = dataclasses.replace(load_scenario("calm_turn"),
                             attitude_error=AttitudeErrorConfig.perfect())
    truth = generate_tlog(sc, tmp_path / "perfect.tlog", DURATION_S, seed=3, rate_hz=20.0)
    msgs = read(tmp_path / "perfect.tlog")
    att = {m.time_boot_ms: m for m in msgs if m.get_type() == "ATTITUDE"}
    raw = [m for m in msgs if m.get_type() == "RAW_IMU" and m.time_usec // 1000 in att]
    published = np.array([[m.xmag, m.ymag, m.zmag] for m in raw], dtype=float)
    c = truth["compasses"][0]
    corr = CompassCorrection.from_params(1, truth["params"])
    body = PoissonModel(np.array(c["soft_iron_F"]), np.array(c["hard_iron_mG"])).correct(
        corr.undo_to_body(dequantise(published)))  # int16 truncated toward zero, as ArduPilot
    a = [att[m.time_usec // 1000] for m in raw]
    ned = np.einsum("nij,nj->ni", frames.euler_to_dcm([x.roll for x in a], [x.pitch for x in a],
                                                      [x.yaw for x in a]), body)
    f = truth["earth_field"]
    expected = np.array([f["north_nT"], f["east_nT"], f["down_nT"]]) / 100.0
    np.testing.assert_allclose(ned.mean(axis=0), expected, atol=0.5)
    assert ned.std(axis=0).max() < 3.0  # noise 1.5 mG


def test_spikes_in_the_log(tmp_path: Path) -> None:
    truth = generate_tlog("spikes", tmp_path / "s.tlog", 300.0, seed=1, rate_hz=20.0)
    raw = [m for m in read(tmp_path / "s.tlog") if m.get_type() == "RAW_IMU"]
    c = truth["compasses"][0]
    body = PoissonModel(np.array(c["soft_iron_F"]), np.array(c["hard_iron_mG"])).correct(
        np.array([[m.xmag, m.ymag, m.zmag] for m in raw], dtype=float))
    f = truth["earth_field"]
    total = np.linalg.norm([f["north_nT"], f["east_nT"], f["down_nT"]]) / 100.0
    outliers = np.abs(np.linalg.norm(body, axis=1) - total) > 60.0
    assert len(raw) == pytest.approx(6000, rel=0.02)
    assert outliers.mean() == pytest.approx(0.01, abs=0.004)  # 1 % hit by 300 mG


def test_deterministic_per_seed(tmp_path: Path) -> None:
    a, b, c = (tmp_path / f"{n}.tlog" for n in "abc")
    generate_tlog("moderate_turn", a, 15.0, seed=7)
    generate_tlog("moderate_turn", b, 15.0, seed=7)
    generate_tlog("moderate_turn", c, 15.0, seed=8)
    assert a.read_bytes() == b.read_bytes()
    assert a.read_bytes() != c.read_bytes()


def test_cli_writes_tlog_at_requested_rate(tmp_path: Path,
                                           capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run.tlog"
    assert main(["--scenario", "existing_calibration", "--tlog", str(out), "--duration", "20",
                 "--rate-hz", "50", "--seed", "2"]) == 0
    assert "run.truth.json" in capsys.readouterr().out
    counts = collections.Counter(m.get_type() for m in read(out))
    for kind in ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE"):
        assert counts[kind] == pytest.approx(50 * 20, rel=0.02), kind
    truth = json.loads((tmp_path / "run.truth.json").read_text())
    assert truth["rate_hz"] == 50.0 and truth["seed"] == 2 and len(truth["compasses"]) == 3
    assert truth["params"]["COMPASS_SCALE"] == pytest.approx(1.02, abs=1e-6)

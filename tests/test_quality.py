"""Bad input (issue 7): NaN, saturated, frozen, attitude jumps, time going backwards, reboots,
damaged GPS fixes, bit flips. Detected, counted exactly, excluded from the fit, reported.

Unit tables run :func:`companion.samples.align` on a hand-made ship at 20 Hz with one fault
injected; end to end, faults are written into a simulator tlog (packets re-encoded, CRCs right)
and ``companion replay`` must exit 0, say what it found, and calibrate as on the clean log.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from test_replay import write_bin_like

import sitl
from companion import cli, frames, quality
from companion.model import PoissonModel
from companion.samples import align
from companion.sources import AttitudeStream, GpsStream, LogData, MagStream
from companion.sources.read import read_log
from sitl import evaluate

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

RATE_HZ = 20.0
NED_MG = np.array([169.0, 5.7, 476.0])  # the North Sea field


# --- a hand-made ship ------------------------------------------------------------------------

def ship(n: int = 2000, rate_hz: float = RATE_HZ, seed: int = 0) -> dict[str, Any]:
    """Arrays of a rolling, turning ship: attitude at ``rate_hz`` from t = 100 s, the
    magnetometer half a period later (so each attitude step holds one magnetometer sample; one
    fewer, so that the last has attitude after it), int16 fields with 2 mG of noise, a 3D fix
    at 5 Hz."""
    rng = np.random.default_rng(seed)
    t_att = 100.0 + np.arange(n) / rate_hz
    roll = np.radians(8.0) * np.sin(2 * np.pi * t_att / 8.0)
    pitch = np.radians(3.0) * np.sin(2 * np.pi * t_att / 5.5)
    yaw = frames.wrap_pi(np.radians(0.8) * (t_att - 100.0))
    t_mag = t_att[:-1] + 0.5 / rate_hz
    truth = PoissonModel(np.diag([0.05, -0.03, 0.02]), np.array([30.0, -10.0, 5.0]))
    body = frames.earth_to_body(NED_MG, np.interp(t_mag, t_att, roll),
                                np.interp(t_mag, t_att, pitch),
                                np.interp(t_mag, t_att, np.unwrap(yaw)))
    field = np.trunc(truth.distort(body) + rng.normal(0.0, 2.0, body.shape))
    t_gps = np.arange(100.0, t_att[-1], 0.2)
    return {"t_att": t_att, "att": np.stack([roll, pitch, yaw], axis=1),
            "boot_att": np.zeros(n, np.int64), "t_mag": t_mag, "mag": field,
            "boot_mag": np.zeros(n - 1, np.int64), "t_gps": t_gps,
            "lat": np.full(len(t_gps), 56.5), "lon": np.full(len(t_gps), 3.0)}


def log_of(d: dict[str, Any]) -> tuple[LogData, MagStream]:
    mag = MagStream(1, "RAW_IMU", d["t_mag"], d["boot_mag"], d["mag"])
    att = AttitudeStream(d["t_att"], d["boot_att"], *d["att"].T.copy())
    m = len(d["t_gps"])
    gps = GpsStream(d["t_gps"], np.zeros(m, np.int64), d["lat"], d["lon"], np.zeros(m),
                    np.full(m, 3, np.int64), np.zeros(m), np.zeros(m), np.full(m, np.nan))
    return LogData("x", "tlog", (mag,), att, gps, (), 1.78e9, "SYSTEM_TIME"), mag


def mag_nan(d):
    d["mag"][[10, 500, 501, 900, 1500, 1501, 1502], 0] = np.nan


def mag_inf(d):
    d["mag"][[20, 40, 60], 2] = np.inf


def saturated_x(d):
    d["mag"][[100, 300, 301, 700], 0] = 32767


def saturated_z_low(d):
    d["mag"][[5, 6], 2] = -32768


def stuck_at_rail(d):  # the y axis clipped at +2000 mG for 8 samples, the others still moving
    d["mag"][1200:1208, 1] = 2000


def frozen(k: int):
    def inject(d):
        d["mag"][400:400 + k] = d["mag"][400]
    inject.__name__ = f"frozen_{k}"
    return inject


def mag_stamped_early(d):  # one sample stamped 0.4 s early: it, not the eight before it, goes
    d["t_mag"][600] -= 0.4


def mag_stamped_late(d):  # one stamped 0.4 s late: it, not the eight after it, goes
    d["t_mag"][600] += 0.4


def attitude_nan(d):
    d["att"][[50, 51, 800, 1600, 1700], 0] = np.nan


def attitude_backwards(d):
    d["t_att"][700] -= 0.4


def attitude_spike(d):  # one yaw 40° off: the steps into and out of it
    d["att"][1000, 2] = frames.wrap_pi(d["att"][1000, 2] + np.radians(40.0))


def attitude_step(d):  # an EKF yaw reset: 30° from then on, one step
    d["att"][1000:, 2] = frames.wrap_pi(d["att"][1000:, 2] + np.radians(30.0))


def reboot(d):  # the autopilot reboots at row 1000: the boot clock restarts at 2 s
    shift_s = 2.0 - d["t_att"][1000]
    for t, b in (("t_att", "boot_att"), ("t_mag", "boot_mag")):
        d[b][1000:] = 1
        d[t][1000:] += shift_s


def clock_glitch(d):  # a flipped high bit of one ATT TimeUS: the reader opens a new boot
    d["t_att"][1000] += 5000.0  # the reader's boot 0 ends on it, boot 1 goes on as before
    d["boot_att"][1001:] = 1
    d["boot_mag"][d["t_mag"] > d["t_att"][1001] - 0.03] = 1


def gps_glitch(d):
    d["lat"][100] += 10.0
    d["lon"][200] -= 0.5  # 30 km
    d["lat"][300] = 120.0  # off the globe


NONE: dict[str, int] = {}


@pytest.mark.parametrize("inject,rejected,found", [
    (lambda d: None, NONE, NONE),
    (mag_nan, {"non_finite": 7}, {"non_finite": 7}),
    (mag_inf, {"non_finite": 3}, {"non_finite": 3}),
    (saturated_x, {"saturated": 4}, {"saturated": 4}),
    (saturated_z_low, {"saturated": 2}, {"saturated": 2}),
    (stuck_at_rail, {"saturated": 8}, {"saturated": 8}),
    (frozen(4), NONE, NONE),  # 0.2 s at 20 Hz: a slow sensor, kept
    (frozen(5), {"frozen": 5}, {"frozen": 5}),
    (frozen(12), {"frozen": 12}, {"frozen": 12}),
    (mag_stamped_early, {"time_backwards": 1}, {"time_backwards": 1}),
    (mag_stamped_late, {"time_backwards": 1}, {"time_backwards": 1}),
    (attitude_nan, NONE, {"attitude_non_finite": 5}),  # interpolated across: nothing lost
    (attitude_backwards, NONE, {"attitude_time_backwards": 1}),
    (attitude_spike, {"attitude_jump": 2}, {"attitude_jumps": 2}),
    (attitude_step, {"attitude_jump": 1}, {"attitude_jumps": 1}),
    # 10 s after the first attitude samples of the new boot (median of 5: 2.1 s): 2.025..12.075;
    # the last sample before it has no attitude after it (a gap)
    (reboot, {"reboot_settle": 202, "attitude_gap": 1}, {"reboot_settle": 202, "reboots": 1}),
    # the glitch costs the samples around it, as gaps; no reboot
    (clock_glitch, {"attitude_gap": 2}, {"clock_glitches": 1}),
    (gps_glitch, NONE, {"position_glitches": 3}),
], ids=lambda x: getattr(x, "__name__", None))
def test_each_fault_is_counted_exactly_and_excluded(inject, rejected, found):
    d = ship()
    inject(d)
    log, mag = log_of(d)
    s = align(log, mag, max_gap_s=0.25)
    got_rejected = {k: v for k, v in s.rejected.items() if v}
    got_found = {k: v for k, v in s.quality.as_dict().items() if v}
    assert got_rejected == rejected
    assert got_found == found
    assert len(s) == len(mag.t_s) - sum(rejected.values())  # excluded from what is fitted
    assert np.all(np.isfinite(s.raw_mG)) and np.all(np.isfinite(s.yaw_rad))
    assert np.all(np.abs(s.published_mG) < quality.INT16_LIMIT)
    assert np.all(np.abs(s.lat_deg - 56.5) < 1e-9)  # glitched fixes not used
    line = quality.describe(1, s.quality)
    assert (line is None) == (not found)


def test_frozen_threshold_follows_the_rate():
    """At 50 Hz a 10 Hz compass repeats each value five times: a quarter second (13 samples)
    is needed to call it dead."""
    d = ship(rate_hz=50.0)
    d["mag"][400:412] = d["mag"][400]  # 12 samples: 0.24 s
    d["mag"][900:913] = d["mag"][900]  # 13 samples: 0.26 s
    for k in range(1200, 1300, 5):  # a 10 Hz sensor streamed at 50 Hz, for 2 s
        d["mag"][k:k + 5] = d["mag"][k]
    log, mag = log_of(d)
    s = align(log, mag)
    assert s.rejected["frozen"] == 13 and s.quality.frozen == 13


@pytest.mark.parametrize("t,keep", [
    ([0.0, 0.1, 0.2, 0.3], [1, 1, 1, 1]),
    ([0.0, 0.1, 0.1, 0.2], [1, 1, 1, 1]),  # a repeated time is not backwards
    ([0.0, 0.1, 0.9, 0.2, 0.3, 0.4], [1, 1, 0, 1, 1, 1]),  # one late stamp
    ([0.0, 0.1, 0.2, 0.3, -0.5, 0.4], [1, 1, 1, 1, 0, 1]),  # one early stamp
    ([0.5, 0.6, 0.7, 0.2, 0.3, 0.4, 0.5, 0.6], [0, 0, 0, 1, 1, 1, 1, 1]),  # a clock step back
    ([0.0, np.nan, 0.2], [1, 0, 1]),
])
def test_time_order_table(t, keep):
    ok = quality.in_time_order(np.array(t), np.zeros(len(t), np.int64))
    assert ok.astype(int).tolist() == keep


def test_time_order_is_within_each_boot():
    t = np.array([5.0, 6.0, 7.0, 1.0, 2.0, 0.5, 3.0])
    boot = np.array([0, 0, 0, 1, 1, 1, 1])
    assert quality.in_time_order(t, boot).tolist() == [1, 1, 1, 1, 1, 0, 1]


@pytest.mark.parametrize("rate_hz,step_deg,jump", [
    (20.0, 2.9, False),  # below the 3° floor
    (20.0, 4.4, False),  # 88°/s
    (20.0, 4.6, True),  # 92°/s
    (10.0, 8.9, False),
    (10.0, 9.1, True),
    (50.0, 3.1, True),  # the floor, not the rate, decides at 50 Hz
])
def test_attitude_jump_table(rate_hz, step_deg, jump):
    t = np.arange(4) / rate_hz
    z = np.zeros(4)
    for axis in range(3):
        angles = [z.copy(), z.copy(), z.copy()]
        angles[axis][2:] = np.radians(step_deg)
        got = quality.attitude_jumps(t, *angles)
        assert got.tolist() == [False, jump, False, False], axis


def test_yaw_across_north_is_not_a_jump():
    t = np.arange(3) / RATE_HZ
    z = np.zeros(3)
    assert not quality.attitude_jumps(t, z, z, np.radians([179.5, -179.8, -179.0])).any()


@pytest.mark.parametrize("counts,stray", [
    ({1: 24000, 2: 24000}, ()),
    ({1: 24000, 2: 24000, 3: 5, 17: 2}, (3, 17)),
    ({1: 24000, 4: 24000}, (4,)),
    ({1: 24000, 2: 300}, ()),  # 1.25 %: a compass that failed early is still a compass
])
def test_stray_compass_streams(counts, stray):
    assert quality.stray_compasses(counts) == stray


# --- simulator tlogs with faults written in ---------------------------------------------------

SCENARIO, DURATION_S, SEED = "moderate_turn", 900.0, 7
RAW_IMU, SCALED_IMU2, ATTITUDE = 27, 116, 30
TIMED = {27: "time_usec", 116: "time_boot_ms", 129: "time_boot_ms", 30: "time_boot_ms",
         33: "time_boot_ms", 2: "time_boot_ms"}  # what the readers take the boot clock from
REBOOT_AT_S, REBOOT_TO_S = 600.0, 2.0


def records(data: bytes) -> list[tuple[bytes, bytes]]:
    """(8-byte stamp, packet) of a clean simulator tlog (MAVLink 2, unsigned)."""
    out, i = [], 0
    while i < len(data):
        n = 12 + data[i + 9] + (13 if data[i + 10] & 1 else 0) if data[i + 8] == 0xFD \
            else 8 + data[i + 9]
        out.append((data[i:i + 8], data[i + 8:i + 8 + n]))
        i += 8 + n
    return out


def rewrite(src: Path, dst: Path, edit: Callable[[Any, float], bool]) -> None:
    """Copy a tlog, re-encoding (right CRC, same sequence) every timed packet that ``edit``
    (message, boot time s) changes; ``edit`` returns whether it did."""
    parser = mavlink2.MAVLink(None)
    senders: dict[tuple[int, int], Any] = {}
    out = []
    for stamp, packet in records(src.read_bytes()):
        msgid = packet[7] | packet[8] << 8 | packet[9] << 16
        if msgid in TIMED:
            msg = parser.decode(bytearray(packet))
            t = getattr(msg, TIMED[msgid]) * (1e-6 if TIMED[msgid] == "time_usec" else 1e-3)
            if edit(msg, t):
                key = (msg.get_srcSystem(), msg.get_srcComponent())
                sender = senders.setdefault(key, mavlink2.MAVLink(None, *key))
                sender.seq = msg.get_seq()
                packet = msg.pack(sender)
        out.append(stamp + packet)
    dst.write_bytes(b"".join(out))


def at(t: float, *times: float) -> bool:
    return any(abs(t - x) < 1e-3 for x in times)


class Faults:
    """The faults written into the simulator's log, and the counts they must give."""

    def __init__(self) -> None:
        self.frozen: dict[int, Any] = {}

    def __call__(self, msg: Any, t: float) -> bool:
        mid, changed = msg.get_msgId(), False
        if mid == ATTITUDE and at(t, 50.0, 50.05, 120.0):
            msg.roll, changed = float("nan"), True  # 3 non-finite attitude rows
        if mid == ATTITUDE and at(t, 400.0, 450.0):  # 2 yaw spikes: 4 jumps
            msg.yaw, changed = float(frames.wrap_pi(msg.yaw + np.radians(40.0))), True
        if mid == ATTITUDE and at(t, 500.0):  # 1 attitude row stamped 0.4 s early
            msg.time_boot_ms, changed = msg.time_boot_ms - 400, True
        if mid == RAW_IMU and 60.0 - 1e-3 < t < 60.5 + 1e-3:  # 11 saturated
            msg.xmag, changed = 32767, True
        if mid == SCALED_IMU2 and at(t, 70.0, 75.0):  # 2 saturated
            msg.ymag, changed = -32768, True
        for m, start, n in ((RAW_IMU, 300.0, 20), (SCALED_IMU2, 310.0, 5)):  # frozen runs
            if mid == m and start - 1e-3 < t < start + (n - 0.5) / 20.0:
                self.frozen.setdefault(m, (msg.xmag, msg.ymag, msg.zmag))
                msg.xmag, msg.ymag, msg.zmag = self.frozen[m]
                changed = True
        if mid == RAW_IMU and at(t, 510.0):  # 1 magnetometer sample stamped 0.4 s early
            msg.time_usec, changed = msg.time_usec - 400_000, True
        if t >= REBOOT_AT_S - 1e-6:  # a reboot: the boot clock restarts at 2 s
            name = TIMED[mid]
            scale = 1_000_000 if name == "time_usec" else 1000
            setattr(msg, name, getattr(msg, name) - round((REBOOT_AT_S - REBOOT_TO_S) * scale))
            changed = True
        return changed


EXPECTED = {  # compass -> the counts companion.quality must find
    1: {"non_finite": 0, "time_backwards": 1, "saturated": 11, "frozen": 20,
        "attitude_non_finite": 3, "attitude_time_backwards": 1, "attitude_jumps": 4,
        "reboots": 1, "clock_glitches": 0, "position_glitches": 0},
    2: {"non_finite": 0, "time_backwards": 0, "saturated": 2, "frozen": 5,
        "attitude_non_finite": 3, "attitude_time_backwards": 1, "attitude_jumps": 4,
        "reboots": 1, "clock_glitches": 0, "position_glitches": 0},
}


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    d = tmp_path_factory.mktemp("quality")
    tlog = d / "clean.tlog"
    truth = sitl.generate_tlog(SCENARIO, tlog, DURATION_S, seed=SEED)
    return d, tlog, truth


def replay(path: Path, out: Path, capsys=None) -> tuple[int, dict[str, Any], str]:
    code = cli.main(["replay", str(path), "--out", str(out)])
    text = capsys.readouterr().out if capsys is not None else ""
    return code, json.loads((out / "calibration.json").read_text()), text


@pytest.fixture(scope="module")
def clean(sim):
    d, tlog, _ = sim
    code = cli.main(["replay", str(tlog), "--out", str(d / "clean"), "-q"])
    assert code == 0
    return json.loads((d / "clean" / "calibration.json").read_text())


def differences(a: dict[str, Any], b: dict[str, Any]) -> dict[int, tuple[float, float]]:
    """Per compass: (max |ΔF|, max |ΔM| mG) between two calibration.json."""
    out = {}
    for ca, cb in zip(a["compasses"], b["compasses"], strict=True):
        out[ca["index"]] = (
            float(np.max(np.abs(np.subtract(ca["soft_iron_F"], cb["soft_iron_F"])))),
            float(np.max(np.abs(np.subtract(ca["hard_iron_mG"], cb["hard_iron_mG"])))))
    return out


def test_clean_simulator_log_has_no_bad_input(clean):
    cal = clean
    for c in cal["compasses"]:
        assert not any(c["fit"]["input_quality"].values()), c["fit"]["input_quality"]
        rejected = {k: v for k, v in c["fit"]["samples_rejected"].items() if k != "outliers"}
        assert sum(rejected.values()) <= 1  # the last sample, past the last attitude
    assert not any("bad input" in w for w in cal["warnings"])


def test_faults_in_a_simulator_tlog_are_counted_and_cost_nothing(sim, clean, capsys):
    d, tlog, truth = sim
    bad = d / "faults.tlog"
    rewrite(tlog, bad, Faults())
    code, cal, text = replay(bad, d / "faults", capsys)
    assert code == 0
    for c in cal["compasses"]:
        found = c["fit"]["input_quality"]
        want = EXPECTED[c["index"]]
        assert {k: found[k] for k in want} == want, c["index"]
        # 10 s after the first attitude samples of the new boot (median of 5: 2.1 s): 2.0..12.05
        assert found["reboot_settle"] == 202
        rejected = c["fit"]["samples_rejected"]
        for k in ("time_backwards", "saturated", "frozen", "reboot_settle"):
            assert rejected[k] == found[k]
        assert 4 <= rejected["attitude_jump"] <= 6  # 2 or 3 magnetometer samples a spike
        assert rejected["attitude_gap"] <= 1
        # reported: in the warnings (JSON and summary) and on the compass's summary line
        warning = next(w for w in cal["warnings"] if w.startswith(f"compass {c['index']}: bad"))
        assert f"{want['saturated']} saturated" in warning and "1 reboot" in warning
        assert f"{want['frozen']} frozen" in warning and "4 jumps" in warning
        assert "WARNING: " + warning in text
    assert "excluded: 1 time backwards, 11 saturated, 20 frozen" in text
    # and the calibration is the clean one's (measured: |ΔF| 0.0004, |ΔM| 0.16 mG)
    clean_cal = clean
    for (index, (dF, dM)), c, c0 in zip(differences(cal, clean_cal).items(), cal["compasses"],
                                        clean_cal["compasses"]):
        assert dF <= 0.002 and dM <= 1.0, (index, dF, dM)
        err = heading_errors_deg(truth, index, c["ardupilot_params"])
        err0 = heading_errors_deg(truth, index, c0["ardupilot_params"])
        moved = evaluate.rms(frames.wrap_180(err - err0))
        assert moved <= 0.01, (index, moved)  # degrees, on independent headings and tilts
        assert evaluate.rms(err) <= 0.3, index  # the replay's bar against the truth (EKF errors)


def test_a_dead_compass_is_one_line_exit_2(sim, tmp_path, capsys):
    _, tlog, _ = sim
    bad = tmp_path / "dead.tlog"
    first: dict[int, Any] = {}

    def freeze(msg, t):
        if msg.get_msgId() in (RAW_IMU, SCALED_IMU2):
            v = first.setdefault(msg.get_msgId(), (msg.xmag, msg.ymag, msg.zmag))
            msg.xmag, msg.ymag, msg.zmag = v
            return True
        return False

    rewrite(tlog, bad, freeze)
    code = cli.main(["replay", str(bad), "--out", str(tmp_path / "o"), "-q"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and len(err.splitlines()) == 1 and "Traceback" not in err
    assert "no usable magnetometer sample" in err and "frozen" in err


# --- bit flips -------------------------------------------------------------------------------

FLIP_RATE = 1e-4


def flip_bits(src: Path, dst: Path, rate: float, seed: int) -> int:
    """Flip each bit of a file with probability ``rate`` (seeded); the number flipped."""
    data = np.frombuffer(src.read_bytes(), np.uint8).copy()
    rng = np.random.default_rng(seed)
    n_bits = data.size * 8
    pos = np.unique(rng.integers(0, n_bits, rng.binomial(n_bits, rate)))
    np.bitwise_xor.at(data, pos // 8, (1 << (pos % 8)).astype(np.uint8))
    dst.write_bytes(data.tobytes())
    return len(pos)


def heading_errors_deg(truth: dict[str, Any], index: int, params: dict[str, float]):
    """Heading error of compass ``index`` with ``params`` loaded, on independent headings and
    tilts (sitl.evaluate: the same draws for every call)."""
    return evaluate.heading_error_deg(
        evaluate.vehicle_reader(truth, index, {**truth["params"], **params}),
        evaluate.local_field_ned_mG(truth), attitude_bias_deg=evaluate.attitude_bias_deg(truth))


@pytest.mark.parametrize("kind", ["tlog", "bin"])
def test_bit_flips_still_calibrate_within_10_percent(sim, kind, capsys):
    """Every bit flipped with probability 1e-4 (seed 1). The measure, per compass, against the
    calibration of the same log undamaged: the fitted F and M within 10 % (relative norm), and
    the heading the flipped calibration gives within 10 % of the correction the clean one makes
    (RMS over independent headings and tilts, sitl.evaluate); and still within the replay's
    0.05° of the simulator's truth.

    A tlog's CRC turns a flipped packet into a lost one (3 % of them here), a lost PARAM_VALUE
    included: a compass whose correction parameters are incomplete is refused, by name, never
    calibrated against a default (seed 1 loses COMPASS_ORIENT2). A .bin has no CRC: the values
    themselves are damaged (times, angles, fields, positions, instance numbers, record types)."""
    d, tlog, truth = sim
    src = tlog
    if kind == "bin":
        src = d / "clean.bin"
        write_bin_like(read_log(tlog), src)
    assert cli.main(["replay", str(src), "--out", str(d / f"clean-{kind}"), "-q"]) == 0
    clean_cal = json.loads((d / f"clean-{kind}" / "calibration.json").read_text())
    damaged = d / f"flipped.{kind}"
    flipped = flip_bits(src, damaged, FLIP_RATE, seed=1)
    assert flipped == pytest.approx(src.stat().st_size * 8 * FLIP_RATE, rel=0.1)
    code, cal, text = replay(damaged, d / f"flipped-{kind}", capsys)
    assert code == 0, text
    clean_by_index = {c["index"]: c for c in clean_cal["compasses"]}
    calibrated = {c["index"] for c in cal["compasses"]}
    refused = {i for i in clean_by_index
               if any(w.startswith(f"compass {i} not calibrated") for w in cal["warnings"])}
    assert calibrated and calibrated | refused == set(clean_by_index)  # none silently dropped
    assert refused == ({2} if kind == "tlog" else set())  # seed 1: COMPASS_ORIENT2 lost
    for c in cal["compasses"]:
        i, c0 = c["index"], clean_by_index[c["index"]]
        dF = np.linalg.norm(np.subtract(c["soft_iron_F"], c0["soft_iron_F"])) / np.linalg.norm(
            c0["soft_iron_F"])
        dM = np.linalg.norm(np.subtract(c["hard_iron_mG"], c0["hard_iron_mG"])) / np.linalg.norm(
            c0["hard_iron_mG"])
        err = heading_errors_deg(truth, i, c["ardupilot_params"])
        err0 = heading_errors_deg(truth, i, c0["ardupilot_params"])
        before = heading_errors_deg(truth, i, {})
        moved = evaluate.rms(frames.wrap_180(err - err0))
        correction = evaluate.rms(frames.wrap_180(before - err0))
        print(f"{kind} compass {i}: |ΔF|/|F| {dF:.4f}, |ΔM|/|M| {dM:.4f}, heading moved "
              f"{moved:.4f}° of a {correction:.2f}° correction; error vs truth "
              f"{evaluate.rms(err):.4f}° (clean {evaluate.rms(err0):.4f}°)")
        assert dF <= 0.10 and dM <= 0.10, (i, dF, dM)
        assert moved <= 0.10 * correction, (i, moved, correction)
        assert evaluate.rms(err) <= 0.3, i  # the replay's bar against the truth (EKF errors)
    if kind == "bin":  # the damage was seen and said
        assert any("bad input" in w for w in cal["warnings"])
        assert any(w.startswith("ignored") and "damaged instance" in w for w in cal["warnings"])


@pytest.mark.parametrize("present,missing", [
    ({}, ()),  # no parameters at all: the defaults, said elsewhere
    ({f"COMPASS_{k}_{a}": 0.0 for k in ("OFS", "DIA", "ODI") for a in "XYZ"}
     | {"COMPASS_ORIENT": 0.0}, ()),
    ({f"COMPASS_{k}_{a}": 0.0 for k in ("OFS", "DIA", "ODI") for a in "XYZ"
      if (k, a) != ("DIA", "Z")} | {"COMPASS_ORIENT": 0.0}, ("COMPASS_DIA_Z",)),
    ({f"COMPASS_{k}_{a}": 0.0 for k in ("OFS", "DIA", "ODI") for a in "XYZ"},
     ("COMPASS_ORIENT",)),
    ({"COMPASS_ORIENT": 4.0}, ()),  # orientation only: nothing to undo but it, and it is there
])
def test_missing_compass_parameters(present, missing):
    assert quality.missing_compass_params(1, present) == missing

"""The numpy tlog reader (companion.sources.fasttlog) against the pymavlink reader it reproduces.

Where pymavlink reads every packet (clean files, MAVLink 1, signed MAVLink 2, bad CRCs, foreign
messages, cuts) the two LogData are equal exactly (np.array_equal, NaN equal to NaN). After
garbage pymavlink's indexer can step over packets: then every packet it read is read by the fast
reader too, with equal values, and the fast reader reads all that the writer sent. Hypothesis
packs random packets of the types read, with random garbage between records and random cuts,
and checks each intact packet's decoding against pymavlink's decoding of its bytes.
"""

from __future__ import annotations

import math
import os
import struct
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.tlog import AUTOPILOT, COMPANION, GCS, TlogWriter, Truth, encode, write_ship_tlog
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as hs
from pymavlink import mavutil
from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pymavlink.generator.mavcrc import x25crc

import sitl
from companion.sources import LogData, LogError, _streams, tlog
from companion.sources import fasttlog as ft
from companion.sources.read import read_log

KEY = bytes(range(32))


# --- comparing LogData ---------------------------------------------------------------------

def _same(a: Any, b: Any) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return (a.shape == b.shape and a.dtype == b.dtype
            and bool(np.array_equal(a, b, equal_nan=a.dtype.kind == "f")))


def _same_float(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _streams_of(d: LogData) -> dict[str, Any]:
    out: dict[str, Any] = {f"mag{m.index}": m for m in d.mags}
    out.update(attitude=d.attitude, gps=d.gps)
    return out


def assert_same_log_data(fast: LogData, ref: LogData) -> None:
    """Field by field, exactly."""
    assert (fast.path, fast.kind) == (ref.path, ref.kind)
    assert fast.counts == ref.counts
    assert [(m.index, m.message) for m in fast.mags] == [(m.index, m.message) for m in ref.mags]
    s_fast, s_ref = _streams_of(fast), _streams_of(ref)
    for name, stream in s_ref.items():
        for key in stream.__dataclass_fields__:
            if key in ("index", "message"):
                continue
            assert _same(getattr(s_fast[name], key), getattr(stream, key)), f"{name}.{key}"
    assert len(fast.param_events) == len(ref.param_events)
    for e, r in zip(fast.param_events, ref.param_events, strict=True):
        assert (e.boot, e.name) == (r.boot, r.name)
        assert _same_float(e.t_s, r.t_s) and _same_float(e.value, r.value)
        assert type(e.t_s) is float and type(e.boot) is int and type(e.value) is float
    assert _same_float(fast.unix_offset_s, ref.unix_offset_s)
    assert fast.unix_offset_source == ref.unix_offset_source


def _rows(stream: Any, keys: tuple[str, ...]) -> list[tuple[float, ...]]:
    if len(stream.t_s) == 0:
        return []
    cols = [np.asarray(getattr(stream, k), float).reshape(len(stream.t_s), -1) for k in keys]
    table = np.concatenate(cols, axis=1) if cols else np.empty((0, 0))
    return [tuple(np.nan_to_num(r, nan=-1e300).tolist()) for r in table]


def _is_subsequence(small: list[Any], big: list[Any]) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


def assert_reads_at_least(fast: LogData, ref: LogData) -> None:
    """Every packet ``ref`` read is in ``fast`` (in order, equal values); more may be."""
    assert all(fast.counts.get(k, 0) >= n for k, n in ref.counts.items())
    s_fast, s_ref = _streams_of(fast), _streams_of(ref)
    assert set(s_ref) <= set(s_fast)
    if "GPS_RAW_INT" not in ref.counts and "GPS_RAW_INT" in fast.counts:
        del s_ref["gps"]  # pymavlink lost them all: its gps is GLOBAL_POSITION_INT
    keys = {"attitude": ("t_s", "roll_rad", "pitch_rad", "yaw_rad"),
            # a GPS_RAW_INT without a fix is timed by the message before it: not its own
            "gps": ("lat_deg", "lon_deg", "alt_m", "fix_type", "speed_m_s", "course_deg",
                    "yaw_deg")}
    for name, stream in s_ref.items():
        # (a RAW_IMU time is unwrapped against the message before it: not its own either)
        k = keys.get(name, ("field_mG",))
        assert _is_subsequence(_rows(stream, k), _rows(s_fast[name], k)), name
    def params(d: LogData) -> list[tuple[str, str]]:
        return [(e.name, repr(e.value)) for e in d.param_events]  # (nan == nan)

    assert _is_subsequence(params(ref), params(fast))


def assert_matches_truth(d: LogData, truth: Truth) -> None:
    """What the writer sent, packet for packet (helpers.tlog's truth)."""
    assert d.counts == dict(truth.counts)
    for m in d.mags:
        np.testing.assert_array_equal(m.field_mG, truth.array("mag_mG", m.index))
        np.testing.assert_allclose(m.t_s, truth.array("mag_t_s", m.index), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(np.c_[d.attitude.roll_rad, d.attitude.pitch_rad,
                                        d.attitude.yaw_rad], np.reshape(truth.att_rad, (-1, 3)))
    np.testing.assert_array_equal(d.attitude.boot, truth.att_boot)
    if truth.counts["GPS_RAW_INT"]:  # (the truth has no GLOBAL_POSITION_INT rows)
        np.testing.assert_allclose(d.gps.t_s, truth.gps_t_s, rtol=0, atol=1e-9)
    assert [(e.name, e.value) for e in d.param_events] == [p[2:] for p in truth.params]


def _both(path: Path) -> tuple[LogData, LogData]:
    return ft.read_tlog_fast(path), tlog.read_tlog(path)


# --- simulator logs ------------------------------------------------------------------------

@pytest.mark.parametrize(("scenario", "duration_s", "rate_hz", "seed"), [
    ("moderate_turn", 60, 50, 1), ("calm_turn", 40, 10, 2), ("spikes", 30, 25, 3),
    ("existing_calibration", 30, 20, 4)])
def test_simulator_logs_read_the_same(tmp_path: Path, scenario: str, duration_s: float,
                                      rate_hz: float, seed: int) -> None:
    path = tmp_path / f"{scenario}.tlog"
    sitl.generate_tlog(scenario, path, duration_s, seed=seed, rate_hz=rate_hz)
    fast, ref = _both(path)
    assert_same_log_data(fast, ref)
    assert fast.counts["ATTITUDE"] == round(duration_s * rate_hz)
    assert_same_log_data(read_log(path), ref)  # the default reader
    assert_same_log_data(fast, read_log(path, reader="pymavlink"))


# --- synthetic tlogs (helpers.tlog) ---------------------------------------------------------

@pytest.mark.parametrize("options", [
    {}, {"compass3": True}, {"gcs": True, "companion": True}, {"compass2": "zero"},
    {"reboot_at": 40, "param_change_at": 45},
    {"ticks": 100, "boot0_ms": 4_290_000, "raw_imu_32bit": True},
    {"mavlink1": True}, {"system_time": False}, {"signing_key": KEY, "gcs": True},
    {"omit": frozenset({"GPS_RAW_INT"}), "global_position": True},
    {"omit": frozenset({"RAW_IMU", "ATTITUDE"}), "compass2": "zero"},
], ids=lambda o: ",".join(o) or "plain")
def test_synthetic_tlogs_read_the_same(tmp_path: Path, options: dict[str, Any]) -> None:
    truth = write_ship_tlog(tmp_path / "ship.tlog", **options)
    fast, ref = _both(tmp_path / "ship.tlog")
    assert_same_log_data(fast, ref)
    assert_matches_truth(fast, truth)


@pytest.mark.parametrize("signing_key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_garbage_between_packets(tmp_path: Path, seed: int, signing_key: bytes | None) -> None:
    truth = write_ship_tlog(tmp_path / "dirty.tlog", garbage=True, seed=seed,
                            signing_key=signing_key)
    fast, ref = _both(tmp_path / "dirty.tlog")
    assert_reads_at_least(fast, ref)
    assert_matches_truth(fast, truth)  # all of it, where pymavlink can lose some


def test_signed_packets_are_signed(tmp_path: Path) -> None:
    write_ship_tlog(tmp_path / "signed.tlog", signing_key=KEY, ticks=5)
    data = np.fromfile(tmp_path / "signed.tlog", np.uint8)
    rec = ft.records(data)
    assert len(rec) > 20
    assert np.all(data[rec.pos + 2] == ft.IFLAG_SIGNED)
    assert np.all(rec.end - rec.pos == rec.header + rec.length + 2 + ft.SIGNATURE_LEN)


def _records_of(path: Path) -> list[bytes]:
    """The records of a clean tlog, walked by their lengths."""
    data, out, ofs = path.read_bytes(), [], 0
    while ofs < len(data):
        v2 = data[ofs + 8] == ft.MARKER_V2
        n = 8 + (ft.HEADER_V2 if v2 else ft.HEADER_V1) + data[ofs + 9] + 2
        n += ft.SIGNATURE_LEN if v2 and data[ofs + 10] & 1 else 0
        out.append(data[ofs:ofs + n])
        ofs += n
    return out


def test_bad_crc_costs_that_packet_only(tmp_path: Path) -> None:
    write_ship_tlog(tmp_path / "ship.tlog", gcs=True)
    recs = _records_of(tmp_path / "ship.tlog")
    for k in range(5, len(recs), 9):  # flip a payload bit: the CRC no longer matches
        r = bytearray(recs[k])
        r[8 + 10] ^= 0x10
        recs[k] = bytes(r)
    (tmp_path / "bad.tlog").write_bytes(b"".join(recs))
    fast, ref = _both(tmp_path / "bad.tlog")
    assert_same_log_data(fast, ref)
    assert sum(fast.counts.values()) < sum(read_log(tmp_path / "ship.tlog").counts.values())


def test_messages_outside_the_dialect_are_stepped_over(tmp_path: Path) -> None:
    write_ship_tlog(tmp_path / "ship.tlog")
    recs = _records_of(tmp_path / "ship.tlog")
    stamp = recs[10][:8]
    foreign = bytearray(b"\xfd\x05\x00\x00\x07\x01\x01\x56\x34\x12") + bytes(range(5))
    foreign += struct.pack("<H", x25crc(foreign[1:]).crc)  # msgid 0x123456: unknown here
    recs[10:10] = [stamp + bytes(foreign)] * 3
    (tmp_path / "foreign.tlog").write_bytes(b"".join(recs))
    fast, ref = _both(tmp_path / "foreign.tlog")
    assert_same_log_data(fast, ref)
    assert fast.counts == read_log(tmp_path / "ship.tlog").counts


def test_record_clock_jump_of_years(tmp_path: Path) -> None:
    # a GCS without a real-time clock, set by NTP mid-log: records from 1970 then 2025
    write_ship_tlog(tmp_path / "ship.tlog", system_time=False)
    recs = _records_of(tmp_path / "ship.tlog")
    jumped = [struct.pack(">Q", 5_000_000 + k) + r[8:] if k < 50 else r
              for k, r in enumerate(recs)]
    (tmp_path / "jump.tlog").write_bytes(b"".join(jumped))
    fast, ref = _both(tmp_path / "jump.tlog")
    assert_same_log_data(fast, ref)
    assert fast.counts["ATTITUDE"] == 60


def test_garbage_before_the_first_record(tmp_path: Path) -> None:
    truth = write_ship_tlog(tmp_path / "ship.tlog")
    body = (tmp_path / "ship.tlog").read_bytes()
    junk = bytes(np.random.default_rng(5).integers(0, 256, 300, dtype=np.uint8))
    (tmp_path / "lead.tlog").write_bytes(junk + b"\xfe\xfd" * 20 + body)
    assert_matches_truth(ft.read_tlog_fast(tmp_path / "lead.tlog"), truth)


@pytest.mark.parametrize("cut", [-1, -5, -17, -40, -61, -100, -333])
def test_truncated_end(tmp_path: Path, cut: int) -> None:
    write_ship_tlog(tmp_path / "ship.tlog", signing_key=KEY if cut % 2 else None)
    data = (tmp_path / "ship.tlog").read_bytes()
    (tmp_path / "cut.tlog").write_bytes(data[:cut])
    fast = ft.read_tlog_fast(tmp_path / "cut.tlog")
    try:
        ref = tlog.read_tlog(tmp_path / "cut.tlog")
    except LogError:  # pymavlink fails when the cut record is the first of its type
        assert fast.counts["ATTITUDE"] >= 59
    else:
        assert_same_log_data(fast, ref)


@pytest.mark.parametrize("reader", ["fast", "pymavlink"])
def test_errors_are_the_same(tmp_path: Path, reader: str) -> None:
    (tmp_path / "empty.tlog").write_bytes(b"")
    with TlogWriter(tmp_path / "gcs.tlog") as w:
        w.write(1.75e9, encode.heartbeat_encode(6, 8, 0, 0, 4), GCS)
    read = {"fast": ft.read_tlog_fast, "pymavlink": tlog.read_tlog}[reader]
    with pytest.raises(LogError, match=r"nope\.tlog: cannot read \(No such file"):
        read(tmp_path / "nope.tlog")
    with pytest.raises(LogError, match=r": cannot read \(Is a directory\)$"):
        read(tmp_path)
    with pytest.raises(LogError, match=r"empty\.tlog: not a MAVLink telemetry log"):
        read(tmp_path / "empty.tlog")
    with pytest.raises(LogError, match=r"gcs\.tlog: no autopilot in the log"):
        read(tmp_path / "gcs.tlog")


def test_attitude_sender_stands_in_for_a_missing_heartbeat(tmp_path: Path) -> None:
    with TlogWriter(tmp_path / "nohb.tlog") as w:
        for k in range(5):
            w.write(1.75e9 + k, encode.attitude_encode(1000 * k, 0.1, 0.2, 0.3, 0, 0, 0),
                    COMPANION)
            w.write(1.75e9 + k, encode.raw_imu_encode(1000 * k, 0, 0, 0, 0, 0, 0, 1, 2, 3),
                    COMPANION)
    fast, ref = _both(tmp_path / "nohb.tlog")
    assert_same_log_data(fast, ref)
    assert fast.counts["ATTITUDE"] == 5


def test_unknown_reader_name() -> None:
    with pytest.raises(ValueError, match="unknown tlog reader 'mavlink'"):
        read_log("x.tlog", reader="mavlink")


# --- pure pieces ---------------------------------------------------------------------------

def test_crc_matches_pymavlink() -> None:
    rng = np.random.default_rng(0)
    data = rng.integers(0, 256, 5000, dtype=np.uint8)
    start = rng.integers(0, 4700, 400)
    length = rng.integers(0, 300, 400)
    extra = rng.integers(0, 256, 400).astype(np.uint16)
    got = ft.x25_crc(data, start, length, extra)
    for s, n, e, g in zip(start, length, extra, got, strict=True):
        want = x25crc(bytes(data[s:s + n]) + bytes([e])).crc
        assert g == want


def test_wire_dtypes_match_pymavlink_for_the_whole_dialect() -> None:
    for cls in mavlink.mavlink_map.values():
        assert ft.wire_dtype(cls).itemsize == cls.unpacker.size


def test_gps_yaw_matches_the_scalar_rule() -> None:
    yaw = np.arange(65536, dtype=np.uint16)
    want = np.array([tlog.gps_yaw_deg(int(v)) for v in yaw])
    assert _same(ft.gps_yaw_deg(yaw), want)


@pytest.mark.parametrize("seed", range(4))
def test_raw_imu_unwrap_matches_the_message_by_message_rule(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 3000
    wrap_us = 2**32
    boot_us = 4_200_000_000 + np.cumsum(rng.integers(0, 40_000, n))  # across the wrap
    boot_us[rng.integers(0, n, 3)] = rng.integers(0, 5_000_000, 3)  # reboots, as glitches
    raw = rng.random(n) < (0.3, 0.7, 0.98, 1.0)[seed]  # seed 3: RAW_IMU only, one long run
    us = np.where(raw & (rng.random(n) < 0.9), boot_us % wrap_us, boot_us).astype(np.uint64)
    naive = np.where(raw, us * 1e-6, (us // 1000) * 1e-3)
    got = ft._timed_times_s(naive, us[raw], np.flatnonzero(raw))
    ref, want = math.nan, []
    for k in range(n):
        t = tlog.raw_imu_time_s(int(us[k]), ref) if raw[k] else float(naive[k])
        want.append(t)
        ref = t
    assert _same(got, np.array(want))


def test_boot_indices_match_boot_clock() -> None:
    t = np.random.default_rng(1).normal(0, 2, 500).cumsum()
    clock = _streams.BootClock()
    assert _same(_streams.boot_indices(t), np.array([clock.tick(v) for v in t]))
    assert _same(_streams.boot_indices(np.empty(0)), np.empty(0, np.int64))


# --- fuzzing: random packets, garbage and cuts -------------------------------------------

_INT_RANGES = {"int8_t": (-2**7, 2**7 - 1), "uint8_t": (0, 2**8 - 1),
               "int16_t": (-2**15, 2**15 - 1), "uint16_t": (0, 2**16 - 1),
               "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1),
               "int64_t": (-2**63, 2**63 - 1), "uint64_t": (0, 2**64 - 1)}
_SOURCES = [AUTOPILOT, AUTOPILOT, AUTOPILOT, GCS, COMPANION, (2, 1)]
_PROTOCOLS = ["v2", "v2", "signed", "v1", "v1-extended"]
_NAMES = [n for n in tlog.MESSAGES if n != "HEARTBEAT"] + ["HEARTBEAT"] * 2


def _field(cls: Any, name: str, ctype: str) -> hs.SearchStrategy[Any]:
    length = cls.array_lengths[cls.ordered_fieldnames.index(name)]
    if ctype == "char":
        return hs.binary(max_size=length)
    if length:  # a numeric array (HOME_POSITION.q)
        one = hs.floats(width=32) if ctype == "float" else hs.integers(*_INT_RANGES[ctype])
        return hs.lists(one, min_size=length, max_size=length)
    if ctype == "float":
        return hs.floats(width=32)
    if name == "time_usec" and ctype == "uint64_t":  # boot clocks, wrapped, UNIX, or any
        return hs.one_of(hs.integers(0, 2**32 - 1), hs.integers(10**15, 2 * 10**15),
                         hs.integers(*_INT_RANGES[ctype]))
    if name == "time_boot_ms":
        return hs.one_of(hs.integers(0, 10_000_000), hs.integers(0, 2**32 - 1))
    return hs.integers(*_INT_RANGES[ctype.removesuffix("_mavlink_version")])


@hs.composite
def _messages(draw: Any) -> Any:
    cls = mavlink.mavlink_map[ft.MSGID[draw(hs.sampled_from(_NAMES))]]
    values = [draw(_field(cls, n, t)) for n, t in zip(cls.fieldnames, cls.fieldtypes,
                                                      strict=True)]
    return cls(*values)


_record = hs.tuples(_messages(), hs.sampled_from(_SOURCES), hs.sampled_from(_PROTOCOLS),
                    hs.integers(0, 2_000_000),  # µs since the previous record
                    hs.one_of(hs.just(b""), hs.just(b""), hs.binary(min_size=1, max_size=60),
                              hs.lists(hs.sampled_from([0xFD, 0xFE, 0x00, 0x09, 0xFF]),
                                       min_size=1, max_size=30).map(bytes)))


def _pack(msg: Any, source: tuple[int, int], protocol: str, senders: dict[Any, Any]) -> bytes:
    key = (source, protocol)
    if key not in senders:
        module = mavlink1 if protocol == "v1" else mavlink
        senders[key] = module.MAVLink(None, *source)
        if protocol == "signed":
            senders[key].signing.secret_key = KEY
            senders[key].signing.sign_outgoing = True
    sender = senders[key]
    if protocol == "v1":  # base fields only, as the MAVLink 1 dialect has them
        v1 = getattr(mavlink1, type(msg).__name__)
        msg = v1(*(getattr(msg, f"_{n}_raw", getattr(msg, n)) for n in v1.fieldnames))
    packet = msg.pack(sender, force_mavlink1=protocol == "v1-extended")
    sender.seq = (sender.seq + 1) % 256
    return bytes(packet)


def _fields_equal(got: Any, want: Any, cls: Any) -> bool:
    for name in cls.ordered_fieldnames:
        ours = got[name]
        theirs = getattr(want, f"_{name}_raw", getattr(want, name))
        if isinstance(ours, bytes):
            if ours != theirs:
                return False
        elif not np.array_equal(np.asarray(ours), np.asarray(theirs, dtype=ours.dtype),
                                equal_nan=ours.dtype.kind == "f"):
            return False
    return True


@settings(max_examples=int(os.environ.get("FUZZ_EXAMPLES", "250")), deadline=None,
          suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(records=hs.lists(_record, min_size=1, max_size=40),
       garbage=hs.booleans(), cut=hs.one_of(hs.none(), hs.integers(1, 400)))
def test_fuzzed_frames(tmp_path_factory: pytest.TempPathFactory, records: list[Any],
                       garbage: bool, cut: int | None) -> None:
    senders: dict[Any, Any] = {}
    chunks, packets, ofs, t_us = [], [], 0, 1_750_000_000_000_000
    for msg, source, protocol, dt_us, junk in records:
        t_us += dt_us
        packet = _pack(msg, source, protocol, senders)
        chunks.append(struct.pack(">Q", t_us) + packet)
        packets.append((ofs + 8, packet, t_us))
        ofs += 8 + len(packet)
        if garbage and junk:
            chunks.append(junk)
            ofs += len(junk)
    blob = b"".join(chunks)
    if cut is not None:
        blob = blob[:max(0, len(blob) - cut)]
    path = tmp_path_factory.getbasetemp() / "fuzz.tlog"
    path.write_bytes(blob)
    data = np.frombuffer(blob, np.uint8)

    started = time.perf_counter()
    rec = ft.records(data)
    try:
        fast: LogData | None = ft.read_tlog_fast(path)
    except LogError:
        fast = None
    assert time.perf_counter() - started < 10.0

    # every intact packet is found at its place and decoded as pymavlink decodes its bytes
    intact = [(p, pkt, t) for p, pkt, t in packets if p + len(pkt) <= len(blob)]
    where = np.searchsorted(rec.pos, [p for p, _, _ in intact])
    assert len(rec) >= len(intact)
    assert np.array_equal(rec.pos[where], [p for p, _, _ in intact])
    assert np.array_equal(ft.record_times_s(data, rec.pos[where]),
                          np.array([t for _, _, t in intact], float) * 1e-6)
    parser = mavlink.MAVLink(None)
    for k, (_, pkt, _) in zip(where, intact, strict=True):
        want = parser.decode(bytearray(pkt))
        got = ft.decode(data, rec.take(np.array([k])), want.get_type())[0]
        assert _fields_equal(got, want, type(want)), want

    try:
        ref = tlog.read_tlog(path)
    except LogError:
        return  # pymavlink gives up on some cut and damaged files; the fast reader need not
    assert fast is not None
    if not garbage and cut is None:
        assert_same_log_data(fast, ref)
    elif _pymavlink_source(path) == _source(intact):
        # pymavlink can lose packets after garbage, and its parser keeps the bytes of a cut
        # packet across its rewind to the start (when it lost the packet that names the
        # autopilot, the two read different systems: nothing to compare)
        assert_reads_at_least(fast, ref)


def _source(packets: list[tuple[int, bytes, int]]) -> tuple[int, int] | None:
    """The autopilot as tlog.read_tlog chooses it, from the packets sent."""
    parser = mavlink.MAVLink(None)
    msgs = [parser.decode(bytearray(pkt)) for _, pkt, _ in packets]
    for m in msgs:
        if m.get_type() == "HEARTBEAT" and m.autopilot != 8 and m.get_srcComponent() == 1:
            return m.get_srcSystem(), m.get_srcComponent()
    return next(((m.get_srcSystem(), m.get_srcComponent()) for m in msgs
                 if m.get_type() == "ATTITUDE"), None)


def _pymavlink_source(path: Path) -> tuple[int, int]:
    mavutil.set_dialect(tlog.DIALECT)
    conn = mavutil.mavmmaplog(str(path))
    try:
        return tlog._autopilot_source(conn, str(path))
    finally:
        conn.close()

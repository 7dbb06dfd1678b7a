"""The numpy DataFlash reader against DFReader (companion.sources.dataflash): the same LogData."""

from __future__ import annotations

import contextlib
import io
import random
import struct
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers.dataflash import ATT, MAG, PARM, DataFlashWriter, write_ship_bin
from pymavlink import dfindexer

import sitl
from companion.sources import LogData, LogError, dataflash, fastbin, read
from companion.sources.read import read_log

HEAD = b"\xa3\x95"
FALLBACK_OK = {"test_garbage_after_a_header_raises_log_error_only", "test_errors_are_dfreaders"}


@pytest.fixture(autouse=True)
def _no_fallback(monkeypatch: pytest.MonkeyPatch, request: pytest.FixtureRequest) -> None:
    """The fast reader must not hand these logs to DFReader (the tests compare the two)."""
    if request.node.originalname in FALLBACK_OK:
        return

    def refuse(path: str) -> LogData:
        raise AssertionError(f"{path}: fell back to DFReader")

    monkeypatch.setattr(fastbin, "_fallback", refuse)


def _reference(path: Path) -> LogData:
    return dataflash.read_dataflash(path)


def _arrays(d: LogData) -> list[np.ndarray]:
    out = [np.asarray(getattr(s, k)) for s in (d.attitude, d.gps) for k in s.__dataclass_fields__]
    return out + [np.asarray(x) for m in d.mags for x in (m.index, m.message, m.t_s, m.boot,
                                                         m.field_mG)]


def assert_same(fast: LogData, ref: LogData, *, same_path: bool = True) -> None:
    assert fast.counts == ref.counts
    assert list(fast.counts) == list(ref.counts)
    assert [(m.index, m.message) for m in fast.mags] == [(m.index, m.message) for m in ref.mags]
    a, b = _arrays(fast), _arrays(ref)
    assert len(a) == len(b)
    for x, y in zip(a, b, strict=True):
        assert x.dtype == y.dtype
        assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f")
    assert fast.param_events == ref.param_events
    assert np.array_equal(fast.unix_offset_s, ref.unix_offset_s, equal_nan=True)
    assert (fast.kind, fast.unix_offset_source) == (ref.kind, ref.unix_offset_source)
    assert fast.path == ref.path or not same_path


def _both(path: Path) -> tuple[LogData, LogData]:
    return fastbin.read_dataflash_fast(path), _reference(path)


@pytest.mark.parametrize("options", [
    {}, {"old_mags": True}, {"reboot_at": 40, "param_change_at": 50}, {"units": False},
    {"compasses": 3}, {"compasses": 1, "ticks": 200}, {"old_mags": True, "compasses": 3},
    {"compasses": 0},
])
def test_ship_bins_read_the_same(tmp_path: Path, options: dict[str, Any]) -> None:
    truth = write_ship_bin(tmp_path / "ship.bin", **options)
    fast, ref = _both(tmp_path / "ship.bin")
    assert_same(fast, ref)
    assert fast.counts == dict(truth.counts)


def test_simulator_log_as_bin_reads_the_same(tmp_path: Path) -> None:
    from test_replay import write_bin_like

    tlog = tmp_path / "sim.tlog"
    sitl.generate_tlog("moderate_turn", tlog, 60.0, seed=3)
    write_bin_like(read_log(tlog), tmp_path / "sim.bin")
    fast, ref = _both(tmp_path / "sim.bin")
    assert_same(fast, ref)
    assert fast.counts["ATT"] > 1000 and len(fast.mags) == 2
    assert np.isfinite(fast.unix_offset_s)


def test_read_log_uses_the_fast_reader(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    write_ship_bin(tmp_path / "ship.bin")
    calls: list[str] = []
    real = fastbin.read_dataflash_fast
    monkeypatch.setitem(read.BIN_READERS, "fast", lambda p: calls.append(p) or real(p))
    assert_same(read_log(tmp_path / "ship.bin"), _reference(tmp_path / "ship.bin"))
    assert calls == [str(tmp_path / "ship.bin")]


def _records(path: Path) -> list[bytes]:
    """The records of a clean writer's file (every A3 95 at a record boundary)."""
    data = path.read_bytes()
    lengths = {0x80: 89}
    out, i = [], 0
    while i < len(data):
        assert data[i:i + 2] == HEAD
        if data[i + 2] == 0x80:
            lengths[data[i + 3]] = data[i + 4]
        n = lengths[data[i + 2]]
        out.append(data[i:i + n])
        i += n
    return out


@pytest.mark.parametrize("seed", range(12))
def test_garbage_between_records(tmp_path: Path, seed: int) -> None:
    rng = random.Random(seed)
    write_ship_bin(tmp_path / "clean.bin", seed=seed, compasses=2)
    recs = _records(tmp_path / "clean.bin")
    n_meta = sum(r[2] in (0x80, 177, 178, 179) for r in recs)
    out = bytearray()
    for k, r in enumerate(recs):
        out += r
        if k >= n_meta and rng.random() < 0.05:
            junk = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 40)))
            if rng.random() < 0.5:  # look like a header: A3 95 with a known or unknown type
                junk = HEAD + bytes([rng.choice([61, 65, 35, 32, 7, 200])]) + junk
            out += junk
    path = tmp_path / "junk.bin"
    path.write_bytes(bytes(out))
    try:
        ref = _reference(path)
    except LogError:
        with pytest.raises(LogError):
            fastbin.read_dataflash_fast(path)
        return
    assert_same(fastbin.read_dataflash_fast(path), ref)


@pytest.mark.parametrize("seed", range(12))
def test_truncation_at_random_points(tmp_path: Path, seed: int) -> None:
    write_ship_bin(tmp_path / "ship.bin", seed=seed)
    data = (tmp_path / "ship.bin").read_bytes()
    rng = random.Random(seed)
    for cut in (rng.randrange(1, len(data)) for _ in range(4)):
        path = tmp_path / f"cut{cut}.bin"
        path.write_bytes(data[:cut])
        try:
            ref = _reference(path)
        except LogError as exc:
            with pytest.raises(LogError) as err:
                fastbin.read_dataflash_fast(path)
            assert str(err.value) == str(exc)
            continue
        assert_same(fastbin.read_dataflash_fast(path), ref)


def test_truncated_last_record_is_dropped(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "cut.bin")
    data = (tmp_path / "cut.bin").read_bytes()
    (tmp_path / "cut.bin").write_bytes(data[:-7])
    fast, ref = _both(tmp_path / "cut.bin")
    assert_same(fast, ref)
    assert len(fast.attitude.t_s) == 59


def test_fmt_records_later_in_the_log(tmp_path: Path) -> None:
    """FMT of ATT written only before its first record (as ArduPilot writes FMT on demand)."""
    path = tmp_path / "late.bin"
    with DataFlashWriter(path, (MAG, PARM)) as w:
        for k in range(20):
            w.write("MAG", TimeUS=1_000_000 + k * 100_000, I=0, MagX=k + 1, MagY=-k, MagZ=400)
        w.formats["ATT"] = ATT
        w.write("FMT", Type=ATT.type, Length=ATT.length, Name=ATT.name, Format=ATT.format,
                Columns=ATT.columns)
        for k in range(20):
            w.write("ATT", TimeUS=3_000_000 + k * 100_000, Roll=1.5, Pitch=-2.25, Yaw=359.5)
            w.write("MAG", TimeUS=3_000_010 + k * 100_000, I=1, MagX=k + 1, MagY=-k, MagZ=400)
    fast, ref = _both(path)
    assert_same(fast, ref)
    assert fast.counts == {"MAG": 40, "ATT": 20}


def test_records_before_their_fmt_are_skipped_like_dfreader(tmp_path: Path) -> None:
    path = tmp_path / "early.bin"
    with DataFlashWriter(path, (MAG,), units=False) as w:
        att = HEAD + bytes([ATT.type]) + struct.pack(ATT.struct, 5, *([0] * 8), 0)
        w.write_bytes(att * 3)  # before ATT's FMT: unknown type, byte by byte
        w.formats["ATT"] = ATT
        w.write("FMT", Type=ATT.type, Length=ATT.length, Name=ATT.name, Format=ATT.format,
                Columns=ATT.columns)
        for k in range(5):
            w.write("ATT", TimeUS=k, Roll=1.0)
            w.write("MAG", TimeUS=k, I=0, MagX=1, MagY=2, MagZ=3)
    fast, ref = _both(path)
    assert_same(fast, ref)


def test_a3_95_inside_record_bodies(tmp_path: Path) -> None:
    """MagX = 0x95A3 (-27229) puts a false header inside every MAG body."""
    path = tmp_path / "false.bin"
    with DataFlashWriter(path, (MAG, ATT)) as w:
        for k in range(50):
            w.write("MAG", TimeUS=1000 * k, I=0, MagX=-27229, MagY=(0xA3 | 0x95 << 8) - 65536,
                    MagZ=-27229)
            w.write("ATT", TimeUS=1000 * k + 1, Roll=-272.29, Yaw=123.0)
    fast, ref = _both(path)
    assert_same(fast, ref)
    assert fast.counts == {"MAG": 50, "ATT": 50}


def _dfindexer(data: np.ndarray) -> list[tuple[int, int]]:
    offsets = dfindexer.build_offsets(data.tobytes(), 0x80, 89, 3, 4, 0xA3, 0x95)
    return sorted((o, t) for t in range(256) for o in offsets[t])


def test_index_matches_dfindexer_and_the_plain_walk(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    write_ship_bin(tmp_path / "ship.bin")
    clean = np.fromfile(tmp_path / "ship.bin", np.uint8)
    for k in range(30):
        data = clean.copy()
        hit = rng.integers(0, data.size, 30)
        data[hit] = rng.integers(0, 256, 30)  # corrupt bytes anywhere, FMT records included
        if k % 2:
            data[rng.integers(0, data.size, 10)] = 0xA3
        cand = fastbin.candidates(data)
        for resync in (False, True):
            pos, mtype = fastbin.index(data, resync=resync)
            assert np.array_equal(pos, cand[fastbin._walk_exact(data, cand, resync=resync)])
        pos, mtype = fastbin.index(data)
        with contextlib.redirect_stderr(io.StringIO()):
            assert list(zip(pos.tolist(), mtype.tolist(), strict=True)) == _dfindexer(data)


def test_resync_reads_on_past_an_undefined_type(tmp_path: Path) -> None:
    write_ship_bin(tmp_path / "ship.bin")
    recs = _records(tmp_path / "ship.bin")
    half = len(recs) // 2
    path = tmp_path / "undefined.bin"
    path.write_bytes(b"".join(recs[:half]) + HEAD + b"\x07junk" + b"".join(recs[half:]))
    stopped, ref = _both(path)
    assert_same(stopped, ref)  # DFReader stops at the undefined type 7
    on = fastbin.read_dataflash_fast(path, resync=True)
    assert_same(on, fastbin.read_dataflash_fast(tmp_path / "ship.bin"), same_path=False)
    assert sum(stopped.counts.values()) < sum(on.counts.values())




def test_errors_are_dfreaders(tmp_path: Path) -> None:
    for name, data in (("none.bin", None), ("empty.bin", b""), ("nofmt.bin", b"\xa3\x95\x01" * 9)):
        path = tmp_path / name
        if data is not None:
            path.write_bytes(data)
        with pytest.raises(LogError) as ref:
            dataflash.read_dataflash(path)
        with pytest.raises(LogError) as fast:
            fastbin.read_dataflash_fast(path)
        assert str(fast.value) == str(ref.value)

"""MAVLink telemetry logs (.tlog) -> :class:`LogData`, vectorised with numpy.

The same :class:`LogData` as :func:`companion.sources.tlog.read_tlog`, the pymavlink reader whose
semantics are the specification (autopilot source, the timed messages' boot clock, RAW_IMU
32-bit unwrap, GPS_RAW_INT times, UNIX offset, parameter events), from whole-file array passes
instead of one Python object per packet: some 60 times faster on an hour of simulator
telemetry (benchmarks/bench_readers.py: 28 MB, 580k messages in about 0.5 s).

Framing (mavlink.io/en/guide/serialization.html). A record is an 8-byte big-endian UNIX time in
µs, then one packet:

- MAVLink 1: ``FE len seq sys comp msgid payload[len] crc[2]`` (6-byte header);
- MAVLink 2: ``FD len incompat compat seq sys comp msgid[3] payload[len] crc[2]`` and a 13-byte
  signature when ``incompat & 1`` (10-byte header). Trailing zero bytes of a MAVLink 2 payload
  are cut on the wire, so every payload is zero-padded to its full length, extensions included,
  and cut to it when longer (as pymavlink decodes).

``crc`` is CRC-16/MCRF4XX (X.25) over the bytes after the marker up to the end of the payload,
then the message's CRC_EXTRA (pymavlink's dialect: ``mavlink_map[msgid].crc_extra``).

Finding the records (pymavlink's mmap reader walks the lengths and decodes what it lands on; here
every CRC is checked, so a damaged packet costs itself only):

1. Candidates: every FD/FE byte at offset >= 8 whose frame fits in the file, whose msgid is in
   the dialect and (MAVLink 2) whose incompat flags are at most "signed". A candidate is
   *linked* when the byte 8 past its end is a marker too, or it ends the file.
2. The CRCs of all linked candidates are checked at once: frames of one length together, two
   bytes a step through a 65536-entry table. The valid ones are what the walk steps on.
3. The walk: after a record comes the record that starts 8 bytes after its end. Where there is
   none (garbage, a bad CRC, a message outside the dialect, a cut) it resynchronises a byte at a
   time, like pymavlink: the next record further on that is linked, or whose time is within
   3 days of the last record's (pymavlink's plausible step after bad data), so a frame that
   garbage only imitates is passed over. A clean file is one run; Python loops once per break.
4. The unlinked candidates in the gaps the walk left are CRC-checked and the walk redone, until
   no unchecked candidate lies in a gap.

Then the autopilot's packets of the types read are decoded through numpy structured dtypes built
from pymavlink's message classes, and the rows of :mod:`companion.sources.tlog` are computed for
all packets of a type at once.
"""

from __future__ import annotations

import bisect
import logging
import math
import os
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink, as everywhere in the project

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.sources import Array, IntArray, LogData, LogError, ParamEvent, tlog
from companion.sources import _streams as st

logger = logging.getLogger(__name__)

Bytes = NDArray[np.uint8]
Mask = NDArray[np.bool_]

MARKER_V1, MARKER_V2 = 0xFE, 0xFD
HEADER_V1, HEADER_V2 = 6, 10
CRC_LEN = 2
SIGNATURE_LEN = 13
STAMP_LEN = 8  # the tlog record's UNIX time
IFLAG_SIGNED = 1
RESYNC_WINDOW_S = 3 * 24 * 60 * 60  # pymavlink's plausible record-time step after bad data
CRC_BLOCK = 1 << 15  # frames per vectorised CRC step (keeps the working set in cache)
UNWRAP_PASSES = 64  # vectorised RAW_IMU unwrap passes before the per-message loop
TIMED = ("RAW_IMU", "SCALED_IMU2", "SCALED_IMU3", "ATTITUDE", "GLOBAL_POSITION_INT",
         "SYSTEM_TIME")

# --- the dialect: wire layouts and CRC_EXTRA, from pymavlink's message classes -------------

_NUMPY_CODE = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4",
               "q": "<i8", "Q": "<u8", "f": "<f4", "d": "<f8"}


def wire_dtype(msg_class: Any) -> np.dtype[Any]:
    """The little-endian payload layout of a pymavlink message class as a numpy dtype: fields in
    ``ordered_fieldnames`` (wire) order, char arrays as bytes, numeric arrays as subarrays."""
    tokens = re.findall(r"(\d*)([a-zA-Z])", msg_class.unpacker.format)
    fields: list[tuple[Any, ...]] = []
    for name, (count, code) in zip(msg_class.ordered_fieldnames, tokens, strict=True):
        n = int(count or 1)
        if code in ("s", "c"):
            fields.append((name, f"S{n}"))
        elif n == 1:
            fields.append((name, _NUMPY_CODE[code]))
        else:
            fields.append((name, _NUMPY_CODE[code], (n,)))
    dtype = np.dtype(fields)
    if dtype.itemsize != msg_class.unpacker.size:
        raise AssertionError(f"{msg_class.msgname}: dtype {dtype} is not {msg_class.unpacker}")
    return dtype


_CLASSES = {cls.msgname: cls for cls in mavlink.mavlink_map.values()}
MSGID = {name: int(_CLASSES[name].id) for name in tlog.MESSAGES}
DTYPES = {name: wire_dtype(_CLASSES[name]) for name in tlog.MESSAGES}
CRC_EXTRA = np.full(max(mavlink.mavlink_map) + 1, -1, np.int16)  # -1: not in the dialect
CRC_EXTRA[list(mavlink.mavlink_map)] = [cls.crc_extra for cls in mavlink.mavlink_map.values()]


def _crc_tables() -> tuple[NDArray[np.uint16], NDArray[np.uint16]]:
    """X.25 steps: ``crc = (crc >> 8) ^ BYTE[(crc ^ b) & 0xFF]`` for one byte ``b`` (MAVLink's
    crc_accumulate), and ``crc = WORD[crc ^ (b0 | b1 << 8)]`` for two: after the XOR the 16-bit
    register alone decides the two byte steps."""
    x = np.arange(256, dtype=np.uint16)
    tmp = (x ^ (x << 4)) & 0xFF
    byte = ((tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)).astype(np.uint16)
    w = np.arange(65536, dtype=np.uint16)
    for _ in range(2):
        w = (w >> 8) ^ byte[w & 0xFF]
    return byte, w


CRC_BYTE, CRC_WORD = _crc_tables()


def x25_crc(data: Bytes, start: IntArray, length: IntArray, extra: NDArray[np.uint16]) -> (
        NDArray[np.uint16]):
    """MAVLink's CRC of ``data[start:start + length]`` followed by the byte ``extra``, per row."""
    out = np.empty(len(start), np.uint16)
    if len(start) == 0:
        return out
    # words[i] = data[i] | data[i + 1] << 8 (an unaligned view, no copy)
    words = np.ndarray((data.size - 1,), dtype="<u2", buffer=data, strides=(1,))
    order = np.argsort(length, kind="stable")
    bounds = np.flatnonzero(np.diff(length[order])) + 1
    for group in np.split(order, bounds):
        n_bytes = int(length[group[0]])
        steps = 2 * np.arange(n_bytes // 2)[:, None]
        for block in range(0, len(group), CRC_BLOCK):
            rows = group[block:block + CRC_BLOCK]
            s = start[rows]
            crc = np.full(len(rows), 0xFFFF, np.uint16)
            w = words[s + steps]  # (n_bytes // 2, rows)
            for k in range(len(w)):
                crc = CRC_WORD[crc ^ w[k]]
            if n_bytes % 2:
                crc = (crc >> 8) ^ CRC_BYTE[(crc ^ data[s + n_bytes - 1]) & 0xFF]
            out[rows] = (crc >> 8) ^ CRC_BYTE[(crc ^ extra[rows]) & 0xFF]
    return out


# --- framing ---------------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class Frames:
    """MAVLink frames in a tlog, by file offset: arrays of one length, sorted by ``pos``."""

    pos: IntArray  # offset of the marker
    end: IntArray  # offset after the frame (CRC and signature included)
    header: IntArray  # 6 (MAVLink 1) or 10 (MAVLink 2)
    length: IntArray  # payload length on the wire
    msgid: IntArray
    linked: Mask  # the byte 8 past the end is a marker, or the frame ends the file

    def __len__(self) -> int:
        return len(self.pos)

    def take(self, index: IntArray | Mask) -> Frames:
        return Frames(self.pos[index], self.end[index], self.header[index], self.length[index],
                      self.msgid[index], self.linked[index])


def _is_marker(b: Bytes) -> Mask:
    return (b + np.uint8(3)) < 2  # 0xFD, 0xFE (uint8 wraps)


def candidates(data: Bytes) -> Frames:
    """Every marker byte that could start a frame of the dialect (step 1 of the module doc)."""
    n = data.size
    pos = np.flatnonzero(_is_marker(data[STAMP_LEN:])) + STAMP_LEN
    v2 = data[pos] == MARKER_V2
    header = np.where(v2, HEADER_V2, HEADER_V1)
    fits = pos + header + CRC_LEN <= n
    pos, v2, header = pos[fits], v2[fits], header[fits]

    def at(k: int) -> IntArray:
        return data[np.minimum(pos + k, n - 1)].astype(np.int64)

    length = at(1)
    flags = np.where(v2, at(2), 0)
    msgid = np.where(v2, at(7) | at(8) << 8 | at(9) << 16, at(5))
    end = pos + header + length + CRC_LEN + np.where(flags & IFLAG_SIGNED, SIGNATURE_LEN, 0)
    known = msgid < len(CRC_EXTRA)
    known[known] = CRC_EXTRA[msgid[known]] >= 0
    keep = known & (end <= n) & ((flags & ~IFLAG_SIGNED) == 0)
    pos, end, header, length, msgid = pos[keep], end[keep], header[keep], length[keep], msgid[keep]
    after = end + STAMP_LEN
    linked = (end == n) | ((after < n) & _is_marker(data[np.minimum(after, n - 1)]))
    return Frames(pos, end, header, length, msgid, linked)


def crc_ok(data: Bytes, f: Frames) -> Mask:
    """Whether each frame's CRC (with its message's CRC_EXTRA) is right."""
    crc_at = f.pos + f.header + f.length
    wire = data[crc_at].astype(np.uint16) | data[crc_at + 1].astype(np.uint16) << 8
    crc = x25_crc(data, f.pos + 1, f.header - 1 + f.length, CRC_EXTRA[f.msgid].astype(np.uint16))
    ok: Mask = crc == wire
    return ok


def record_times_s(data: Bytes, pos: IntArray) -> Array:
    """UNIX time (s) of the tlog records whose packets start at ``pos`` (as pymavlink: µs * 1e-6)."""
    if data.size < STAMP_LEN:
        return np.empty(0)
    stamps = np.ndarray((data.size - STAMP_LEN + 1,), dtype=">u8", buffer=data, strides=(1,))
    return stamps[pos - STAMP_LEN].astype(np.float64) * 1e-6


def _walk(f: Frames, time_s: Array) -> IntArray:
    """Indices of the records in file order (step 3 of the module doc), among valid frames."""
    m = len(f)
    if m == 0:
        return np.empty(0, np.int64)
    want = f.end + STAMP_LEN  # where the next record's packet starts
    nxt = np.searchsorted(f.pos, want)
    exact = (nxt < m) & (f.pos[np.minimum(nxt, m - 1)] == want)
    breaks = np.flatnonzero(~exact | (nxt != np.arange(1, m + 1))).tolist()  # m - 1 is one

    def good(j: int, ref_s: float) -> bool:
        return bool(f.linked[j]) or abs(float(time_s[j]) - ref_s) <= RESYNC_WINDOW_S

    linked = np.flatnonzero(f.linked)
    i = 0
    if len(linked):  # the first record: linked, or in time with the first linked one
        t0 = float(time_s[linked[0]])
        i = next(j for j in range(int(linked[0]) + 1) if good(j, t0))
    on = np.zeros(m + 1, np.int64)
    while True:
        b = breaks[bisect.bisect_left(breaks, i)]  # records i..b follow each other
        on[i] += 1
        on[b + 1] -= 1
        j = int(nxt[b])
        if not exact[b]:  # resynchronise
            ref_s = float(time_s[b])
            while j < m and not good(j, ref_s):
                j += 1
        if j >= m:
            break
        i = j
    return np.flatnonzero(np.cumsum(on[:m]) > 0)


def records(data: Bytes) -> Frames:
    """The valid MAVLink frames of a tlog, in file order (steps 1 to 4 of the module doc)."""
    data = np.ascontiguousarray(data, dtype=np.uint8)
    cand = candidates(data)
    time_s = record_times_s(data, cand.pos)
    checked = cand.linked.copy()
    valid = np.zeros(len(cand), bool)
    valid[checked] = crc_ok(data, cand.take(checked))
    while True:
        v = np.flatnonzero(valid)
        chain = v[_walk(cand.take(v), time_s[v])]
        unchecked = np.flatnonzero(~checked)
        if len(chain) and len(unchecked):
            q = cand.pos[unchecked]
            before = np.searchsorted(cand.pos[chain], q, side="right") - 1  # last record <= q
            in_gap = (before < 0) | (q >= cand.end[chain[np.maximum(before, 0)]] + STAMP_LEN)
            unchecked = unchecked[in_gap]
        if len(unchecked) == 0:
            return cand.take(chain)
        checked[unchecked] = True
        valid[unchecked] = crc_ok(data, cand.take(unchecked))


def decode(data: Bytes, f: Frames, name: str) -> NDArray[Any]:
    """Payloads of frames of message ``name`` as a structured array (fields by name, wire
    types); short payloads zero-padded, long ones cut, as pymavlink decodes them."""
    dtype = DTYPES[name] if name in DTYPES else wire_dtype(_CLASSES[name])
    size = dtype.itemsize
    col = np.arange(size)
    index = (f.pos + f.header)[:, None] + col
    if np.all(f.length >= size):
        raw = data[index]
    else:
        raw = np.where(col < f.length[:, None], data[np.minimum(index, data.size - 1)],
                       np.uint8(0))
    return np.ascontiguousarray(raw, dtype=np.uint8).view(dtype).reshape(len(f))


# --- LogData ---------------------------------------------------------------------------------

def read_tlog_fast(path: str | os.PathLike[str]) -> LogData:
    """Read the autopilot's streams from a tlog, as :func:`tlog.read_tlog` does (same LogData).
    Streams may be empty; errors are LogError."""
    name = str(path)
    try:
        data = np.fromfile(name, dtype=np.uint8)
    except OSError as exc:
        raise LogError(f"{name}: cannot read ({exc.strerror or exc})") from exc
    return log_data(data, name)


@dataclass(frozen=True, eq=False)
class _Packets:
    """The autopilot's packets of one type: index among the records (file order), fields."""

    index: IntArray
    fields: NDArray[Any]


def log_data(data: Bytes, name: str) -> LogData:
    """:class:`LogData` of a tlog's bytes (``name``: the path, for LogData and messages)."""
    data = np.ascontiguousarray(data, dtype=np.uint8)
    rec = records(data)
    v2 = rec.header == HEADER_V2
    system = data[rec.pos + np.where(v2, 5, 3)]
    component = data[rec.pos + np.where(v2, 6, 4)]
    source = _autopilot_source(data, rec, system, component, name)
    logger.debug("%s: autopilot is system %d component %d", name, *source)
    ours = (system == source[0]) & (component == source[1])
    packets: dict[str, _Packets] = {}
    for mtype in tlog.MESSAGES:
        index = np.flatnonzero(ours & (rec.msgid == MSGID[mtype]))
        packets[mtype] = _Packets(index, decode(data, rec.take(index), mtype))
    return _rows_to_log_data(packets, record_times_s(data, rec.pos), name)


def _autopilot_source(data: Bytes, rec: Frames, system: Bytes, component: Bytes,
                      name: str) -> tuple[int, int]:
    """(system, component) of the autopilot; else the sender of the first ATTITUDE."""
    hb = np.flatnonzero(rec.msgid == MSGID["HEARTBEAT"])
    autopilot = decode(data, rec.take(hb), "HEARTBEAT")["autopilot"]
    found = hb[(autopilot != tlog.MAV_AUTOPILOT_INVALID)
               & (component[hb] == tlog.MAV_COMP_ID_AUTOPILOT1)]
    if len(found):
        return int(system[found[0]]), int(component[found[0]])
    att = np.flatnonzero(rec.msgid == MSGID["ATTITUDE"])
    if len(att):
        fallback = int(system[att[0]]), int(component[att[0]])
        logger.warning("%s: no autopilot HEARTBEAT; reading system %d component %d", name,
                       *fallback)
        return fallback
    if len(hb):
        raise LogError(f"{name}: no autopilot in the log (HEARTBEATs only from GCS or "
                       "companion components, and no ATTITUDE)")
    raise LogError(f"{name}: not a MAVLink telemetry log or DataFlash log "
                   "(no HEARTBEAT or ATTITUDE found)")


def raw_imu_times_s(time_usec: NDArray[np.uint64], ref_s: Array) -> Array:
    """:func:`tlog.raw_imu_time_s` over arrays (``ref_s``: previous timed message's time)."""
    t = time_usec.astype(np.float64) * 1e-6
    wrap = (time_usec < 2**32) & (ref_s - t > tlog.US32_WRAP_S / 2)
    if np.any(wrap):
        i = np.flatnonzero(wrap)
        unwrapped = t[i] + np.rint((ref_s[i] - t[i]) / tlog.US32_WRAP_S) * tlog.US32_WRAP_S
        ok = np.abs(unwrapped - ref_s[i]) < st.BOOT_JUMP_S
        t[i[ok]] = unwrapped[ok]
    return t


def _timed_times_s(t_naive: Array, raw_us: NDArray[np.uint64], raw: IntArray) -> Array:
    """Boot times of the timed messages in file order, RAW_IMU (rows ``raw``, ``raw_us``)
    unwrapped against the previous timed message as :class:`tlog._Collector` does one by one.

    Each RAW_IMU time depends on the time before it, so the vectorised step is repeated until
    nothing changes (the recurrence has one solution); once, unless a 32-bit clock wrapped."""
    t = t_naive
    for _ in range(UNWRAP_PASSES):
        ref = np.concatenate([[math.nan], t[:-1]])
        new = t_naive.copy()
        new[raw] = raw_imu_times_s(raw_us, ref[raw])
        if np.array_equal(new, t):
            return t
        t = new
    t = t_naive.copy()  # long runs of RAW_IMU alone: one by one
    is_raw = np.zeros(len(t), bool)
    is_raw[raw] = True
    us = np.zeros(len(t), np.uint64)
    us[raw] = raw_us
    ref_s = math.nan
    for k in range(len(t)):
        if is_raw[k]:
            t[k] = tlog.raw_imu_time_s(int(us[k]), ref_s)
        ref_s = float(t[k])
    return t


def gps_yaw_deg(yaw_cdeg: NDArray[Any]) -> Array:
    """:func:`tlog.gps_yaw_deg` over an array."""
    yaw = yaw_cdeg.astype(np.int64)
    deg = (yaw % 36000).astype(np.float64) / 100.0
    return np.where((yaw == 0) | (yaw == tlog.UINT16_MAX), math.nan, deg)


def _or_nan(value: NDArray[Any], scale: float) -> Array:
    return np.where(value == tlog.UINT16_MAX, math.nan, value.astype(np.float64) * scale)


def _rows_to_log_data(p: dict[str, _Packets], record_s: Array, name: str) -> LogData:
    """The rows :class:`tlog._Collector` builds message by message, for whole types at once."""
    f64 = np.float64
    # the timed messages in file order: boot time, boot index
    index = np.concatenate([p[m].index for m in TIMED])
    naive = np.concatenate([
        p[m].fields["time_usec"].astype(f64) * 1e-6 if m == "RAW_IMU"
        else p[m].fields["time_boot_ms"].astype(f64) * 1e-3 for m in TIMED])
    order = np.argsort(index, kind="stable")
    index, naive = index[order], naive[order]
    raw = np.searchsorted(index, p["RAW_IMU"].index)
    t_s = _timed_times_s(naive, p["RAW_IMU"].fields["time_usec"], raw)
    boot = st.boot_indices(t_s)

    def timed(m: str) -> tuple[Array, IntArray]:
        k = np.searchsorted(index, p[m].index)
        return t_s[k], boot[k]

    def clock(m: str) -> tuple[Array, IntArray]:  # the last timed message before each packet
        k = np.searchsorted(index, p[m].index)  # into [nothing timed yet, *timed]
        return (np.concatenate([[math.nan], t_s])[k],
                np.concatenate([np.zeros(1, np.int64), boot])[k])

    mag = {}
    for m in tlog.MAG_MESSAGES:
        t, b = timed(m)
        x = p[m].fields
        mag[m] = np.column_stack([t, b, x["xmag"], x["ymag"], x["zmag"]]).astype(f64)
    t, b = timed("ATTITUDE")
    x = p["ATTITUDE"].fields
    attitude = np.column_stack([t, b, x["roll"], x["pitch"], x["yaw"], x["rollspeed"],
                                x["pitchspeed"], x["yawspeed"]]).astype(f64)

    x = p["GPS_RAW_INT"].fields
    clock_t, clock_boot = clock("GPS_RAW_INT")
    us = x["time_usec"]
    us_s = us.astype(f64) * 1e-6
    unix = us >= tlog.UNIX_US_MIN  # not ArduPilot: a UNIX time; placed by file order
    t = np.where(unix | (us == 0), clock_t, us_s)
    has_clock = unix & np.isfinite(clock_t)
    gps_unix = np.column_stack([clock_boot[has_clock], us_s[has_clock] - clock_t[has_clock]])
    gps = np.column_stack([
        t, clock_boot, x["lat"] * 1e-7, x["lon"] * 1e-7, x["alt"] * 1e-3, x["fix_type"],
        _or_nan(x["vel"], 1e-2), _or_nan(x["cog"], 1e-2), gps_yaw_deg(x["yaw"])]).astype(f64)

    global_position = np.empty((0, 9))
    if len(gps) == 0:  # only read when there is no GPS_RAW_INT
        x = p["GLOBAL_POSITION_INT"].fields
        t, b = timed("GLOBAL_POSITION_INT")
        velocity = np.array([tlog.ground_velocity(vx, vy)
                             for vx, vy in zip(x["vx"].tolist(), x["vy"].tolist(), strict=True)],
                            dtype=f64).reshape(-1, 2)
        fix = np.where((x["lat"] != 0) | (x["lon"] != 0), 3, 0)
        global_position = np.column_stack([
            t, b, x["lat"] * 1e-7, x["lon"] * 1e-7, x["alt"] * 1e-3, fix, velocity,
            np.full(len(t), math.nan)]).astype(f64)

    x = p["SYSTEM_TIME"].fields
    t, b = timed("SYSTEM_TIME")
    set_ = x["time_unix_usec"] != 0
    system_time = np.column_stack([b[set_], x["time_unix_usec"][set_] * 1e-6 - t[set_]])

    record_time = np.column_stack([boot, record_s[index] - t_s])

    x = p["PARAM_VALUE"].fields
    clock_t, clock_boot = clock("PARAM_VALUE")
    params = [ParamEvent(t_s=t_, boot=b_, name=pid.split(b"\0", 1)[0].decode("ascii", "replace"),
                         value=v)
              for t_, b_, pid, v in zip(clock_t.tolist(), clock_boot.tolist(),
                                        x["param_id"].tolist(),
                                        x["param_value"].astype(f64).tolist(), strict=True)]

    seen = [m for m in tlog.MESSAGES if len(p[m].index)]
    counts = {m: len(p[m].index) for m in sorted(seen, key=lambda m: p[m].index[0])}
    return tlog.log_data(name, mag=mag, attitude=attitude, gps=gps,
                         global_position=global_position, params=params,
                         system_time=system_time, gps_unix=gps_unix, record_time=record_time,
                         counts=counts, positions={
                             m: (p[m].fields[la].astype(f64) * 1e-7, p[m].fields[lo].astype(f64)
                                 * 1e-7) for m, (la, lo) in tlog.POSITION_FIELDS.items()
                             if len(p[m].index)})

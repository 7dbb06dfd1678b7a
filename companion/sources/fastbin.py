"""ArduPilot DataFlash logs (.bin) -> :class:`LogData`, vectorised with numpy.

The same :class:`LogData` as :func:`companion.sources.dataflash.read_dataflash`, the DFReader
reader whose semantics are the specification, from whole-file array passes instead of one Python
object per record (benchmarks/bench_readers.py).

What DFReader_binary does, and what is reproduced here:

1. The index (pymavlink's ``dfindexer.scan_offsets``, the C indexer DFReader_binary uses): a
   walk from offset 0 with a table of record lengths per type (FMT, type 128, starts at 89).
   Bytes that are not ``A3 95`` are stepped over one at a time. At ``A3 95 <type>``: an FMT
   record whose Length byte is 3 or more sets the length of the type it defines (before its own
   length is looked up, so an FMT redefining FMT applies to itself); a type of known length is a
   record (a cut last record too) and the walk jumps its length. An FMT with Length < 3 or a
   type without FMT *ends the index* (pymavlink 2.4.50: "unknown msg type ... at"): DFReader
   reads nothing after garbage that holds ``A3 95`` and an undefined type, and neither does this
   reader by default (``resync=True`` steps over it a byte at a time instead).
2. FMT records of the index, in order, become pymavlink ``DFFormat`` objects (the very class,
   so the same format errors); ``name_to_id`` maps a name to the type last defined with it.
3. ``recv_match(type=[MAG, MAG2, MAG3, ATT, GPS, PARM], strict=True)`` visits the indexed records
   of those types' ids in file order, and stops at the first one cut by the end of the file.

Step 1 vectorised: every ``A3 95`` pair is a candidate; the lengths table is guessed from all
well-formed FMT candidates (each candidate's length is the one its type had at the last of them
before it), the walk is followed through runs of adjacent candidates (a Python step per jump over
a false candidate inside a body or per garbage gap), and the guess is corrected to the FMT records
the walk actually stepped on until it is consistent (normally at once). A guess that does not
settle falls back to the plain walk.

Anything DFReader handles through side paths this reader does not reproduce (a type defined
twice differently, a format whose struct size is not its Length - 3, columns of the read
messages missing or of another kind, FMTU's TimeUS naming a type) is handed to
:func:`read_dataflash` itself, so the answer stays the specification's. Not reproduced: when a
log has no GPS record with a week, DFReader's clock set-up parses the whole file record by record
and an FMT that garbage imitates there could redefine a type; here the index's FMT records alone
define the types.
"""

from __future__ import annotations

import bisect
import copy
import logging
import math
import os
import struct
from typing import Any

import numpy as np
from numpy.typing import NDArray

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink, as everywhere in the project

from pymavlink.DFReader import DFFormat, null_term

from companion.sources import Array, IntArray, LogData, LogError, ParamEvent, dataflash
from companion.sources import _streams as st

logger = logging.getLogger(__name__)

Bytes = NDArray[np.uint8]

HEAD1, HEAD2 = 0xA3, 0x95
FMT_TYPE = 0x80
FMT_LENGTH = 89  # DFReader's a-priori FMT length
FMT_TYPE_AT, FMT_LENGTH_AT = 3, 4  # FMT.Type, FMT.Length in a record (header included)
GUESS_ROUNDS = 8

# DFReader's FORMAT_TO_STRUCT as numpy (M is "b" there); 'a' (int16[32]) is not read here
NUMPY = {"b": "i1", "B": "u1", "h": "<i2", "H": "<u2", "i": "<i4", "I": "<u4", "f": "<f4",
         "d": "<f8", "g": "<f2", "c": "<i2", "C": "<u2", "e": "<i4", "E": "<u4", "L": "<i4",
         "M": "i1", "q": "<i8", "Q": "<u8", "n": "S4", "N": "S16", "Z": "S64", "a": "S64"}
NUMERIC = set("bBhHiIfdgcCeELMqQ")
INTEGER = set("bBhHiIMqQ")
STRING = set("nNZ")

# columns read per message: name -> kind ("num", "int", "str"); optional ones with a "?"
_TIME = {"TimeUS?": "num", "TimeMS?": "num"}  # one of them, or none (dataflash.time_column)
_MAG = {**_TIME, "MagX": "num", "MagY": "num", "MagZ": "num", "I?": "num"}
COLUMNS = {
    **{m: _MAG for m in dataflash.MAG_MESSAGES},
    "ATT": {**_TIME, "Roll": "num", "Pitch": "num", "Yaw": "num"},
    "GPS": {**_TIME, "T?": "num", "I?": "num", "Status": "num", "Lat": "num", "Lng": "num",
            "Alt": "num", "Spd": "num", "GCrs": "num", "Yaw?": "num", "GWk?": "int",
            "GMS?": "int", "Week?": "int"},
    "PARM": {**_TIME, "Name": "str", "Value": "num"},
    "MSG": {"Message": "str"},
    **{m: {"Lat": "num", "Lng": "num"} for m in dataflash.POSITION_MESSAGES},
}


class _Fallback(Exception):
    """The log takes a side path of DFReader: read it with DFReader."""


def read_dataflash_fast(path: str | os.PathLike[str], *, resync: bool = False) -> LogData:
    """Read MAG/ATT/GPS/PARM from a DataFlash log, as :func:`dataflash.read_dataflash` does
    (same LogData). Streams may be empty; errors are LogError. ``resync``: read on past an
    undefined record type (see :func:`index`), where DFReader stops."""
    name = str(path)
    try:
        with open(name, "rb") as f:
            raw = f.read()
    except OSError as exc:
        raise LogError(f"{name}: cannot read ({exc.strerror or exc})") from exc
    if not raw:
        return _fallback(name)  # DFReader's own error
    try:
        return log_data(raw, name, resync=resync)
    except _Fallback as why:
        logger.debug("%s: read by DFReader (%s)", name, why)
        return _fallback(name)


def _fallback(name: str) -> LogData:
    return dataflash.read_dataflash(name)


# --- step 1: the index ------------------------------------------------------------------------

def candidates(data: Bytes) -> IntArray:
    """Offsets of every ``A3 95`` where the index loop looks at a record (offset + 3 < size)."""
    n = data.size
    if n < 4:
        return np.empty(0, np.int64)
    pos = np.flatnonzero((data[:n - 3] == HEAD1) & (data[1:n - 2] == HEAD2))
    return pos.astype(np.int64)


def _lengths(data: Bytes, pos: IntArray, mtype: IntArray, fmts: IntArray) -> IntArray:
    """Record length of each candidate (0: not a record) when the FMT candidates ``fmts``
    (indices into ``pos``) are the FMT records of the walk."""
    n_key = int(data.size) + 1
    def_type = data[pos[fmts] + FMT_TYPE_AT].astype(np.int64)
    def_len = data[pos[fmts] + FMT_LENGTH_AT].astype(np.int64)
    keys = def_type * n_key + pos[fmts]
    order = np.argsort(keys, kind="stable")
    keys, def_type, def_len = keys[order], def_type[order], def_len[order]
    k = np.searchsorted(keys, mtype * n_key + pos, side="right") - 1
    kk = np.maximum(k, 0)
    defined = (k >= 0) & (def_type[kk] == mtype) if len(keys) else np.zeros(len(pos), bool)
    length = np.where(defined, def_len[kk] if len(keys) else 0,
                      np.where(mtype == FMT_TYPE, FMT_LENGTH, 0))
    bad_fmt = (mtype == FMT_TYPE) & (_fmt_length_byte(data, pos) < 3)
    return np.where(bad_fmt, 0, length)


def _fmt_length_byte(data: Bytes, pos: IntArray) -> IntArray:
    at = pos + FMT_LENGTH_AT
    return np.where(at < data.size, data[np.minimum(at, data.size - 1)], 0).astype(np.int64)


def _walk(pos: IntArray, length: IntArray, *, resync: bool = False) -> NDArray[np.bool_]:
    """Which candidates the index walk steps on, for fixed lengths (0: not a record, where the
    walk stops, or with ``resync`` moves on one byte)."""
    m = len(pos)
    on = np.zeros(m + 1, np.int64)
    if m == 0:
        return on[:0] > 0
    step = np.arange(1, m + 1)
    nxt = np.where(length > 0, np.searchsorted(pos, pos + length), step if resync else m)
    breaks = np.flatnonzero(nxt != step).tolist()
    breaks.append(m - 1)
    i = 0
    while i < m:
        b = breaks[bisect.bisect_left(breaks, i)]
        on[i] += 1
        on[b + 1] -= 1
        i = int(nxt[b])
    return np.cumsum(on[:m]) > 0


def _walk_exact(data: Bytes, pos: IntArray, *, resync: bool = False) -> IntArray:
    """The index walk one record at a time (the fallback when the guess does not settle)."""
    lengths = [0] * 256
    lengths[FMT_TYPE] = FMT_LENGTH
    b = data.tobytes()
    n = len(b)
    rec: list[int] = []
    cand = pos.tolist()
    j = 0
    i = 0
    while j < len(cand):
        i = cand[j]
        t = b[i + 2]
        if t == FMT_TYPE:
            ln = b[i + FMT_LENGTH_AT] if i + FMT_LENGTH_AT < n else 0
            if ln < 3:
                if not resync:
                    break
                j += 1
                continue
            lengths[b[i + FMT_TYPE_AT]] = ln
        ln = lengths[t]
        if ln == 0:
            if not resync:
                break
            j += 1
            continue
        rec.append(j)
        j = bisect.bisect_left(cand, i + ln, lo=j + 1)
    return np.array(rec, dtype=np.int64)


def index(data: Bytes, *, resync: bool = False) -> tuple[IntArray, IntArray]:
    """Offsets and types of the records dfindexer finds, in file order (``resync``: step over an
    unknown type or a bad FMT a byte at a time instead of ending there, as dfindexer does)."""
    pos = candidates(data)
    mtype = data[pos + 2].astype(np.int64)
    is_fmt = (mtype == FMT_TYPE) & (_fmt_length_byte(data, pos) >= 3)
    fmts = np.flatnonzero(is_fmt)
    for _ in range(GUESS_ROUNDS):
        length = _lengths(data, pos, mtype, fmts)
        on = _walk(pos, length, resync=resync) & (length > 0)
        stepped = np.flatnonzero(on & is_fmt)
        if np.array_equal(stepped, fmts):
            rec = np.flatnonzero(on)
            return pos[rec], mtype[rec]
        fmts = stepped
    rec = _walk_exact(data, pos, resync=resync)
    return pos[rec], mtype[rec]


# --- step 2: formats, as init_arrays_fast builds them -------------------------------------

def formats(raw: bytes, pos: IntArray, mtype: IntArray) -> tuple[dict[int, Any], dict[str, int]]:
    """DFFormat per type and name_to_id from the indexed FMT records (DFReader's errors)."""
    fmt_fmt = DFFormat(FMT_TYPE, "FMT", FMT_LENGTH, "BBnNZ", "Type,Length,Name,Format,Columns")
    fmts: dict[int, Any] = {FMT_TYPE: fmt_fmt}
    name_to_id: dict[str, int] = {}
    seen: dict[int, tuple[Any, ...]] = {}
    unpack = struct.Struct(fmt_fmt.msg_struct).unpack_from
    for ofs in pos[mtype == FMT_TYPE].tolist():
        if ofs + FMT_LENGTH > len(raw):
            break
        e = unpack(raw, ofs + 3)
        key = (e[0], e[1], e[2], e[3], e[4])
        if seen.setdefault(e[0], key) != key:
            raise _Fallback(f"type {e[0]} defined twice")
        mfmt = DFFormat(e[0], null_term(e[2]), e[1], null_term(e[3]), null_term(e[4]),
                        oldfmt=fmts.get(e[0]))
        fmts[e[0]] = mfmt
        name_to_id[mfmt.name] = mfmt.type
    for f in fmts.values():
        if struct.calcsize(f.msg_struct) != f.len - 3:
            raise _Fallback(f"{f.name}: struct size is not Length - 3")
    if "FMTU" in name_to_id:  # DFReader takes FMTU's first field (TimeUS) for the type
        t = name_to_id["FMTU"]
        f = fmts[t]
        for ofs in pos[mtype == t].tolist():
            if ofs + f.len > len(raw):
                break
            first = struct.unpack_from(f.msg_struct, raw, ofs + 3)[0]
            if isinstance(first, int) and first in fmts:
                raise _Fallback("FMTU TimeUS names a type")
    _check_units(raw, pos, mtype, fmts, name_to_id)
    return fmts, name_to_id


def _check_units(raw: bytes, pos: IntArray, mtype: IntArray, fmts: dict[int, Any],
                 name_to_id: dict[str, int]) -> None:
    """UNIT, MULT then FMTU through DFFormat as init_arrays_fast does, for its errors (units
    do not change values; the formats are copied, not changed)."""
    units: dict[str, str] = {}
    mults: dict[str, float] = {}
    for key in ("UNIT", "MULT", "FMTU"):
        if key not in name_to_id:
            continue
        t = name_to_id[key]
        f = fmts[t]
        for ofs in pos[mtype == t].tolist():
            if ofs + f.len > len(raw):
                break
            e = list(struct.unpack_from(f.msg_struct, raw, ofs + 3))
            if key == "UNIT":
                units[chr(e[1])] = null_term(e[2])
            elif key == "MULT":
                mults[chr(e[1])] = float(f"{e[2]:.7g}")  # as DFReader rounds MULT
            elif int(e[1]) in fmts:
                fmt2 = copy.copy(fmts[int(e[1])])
                if "UnitIds" in f.colhash:
                    fmt2.set_unit_ids(null_term(e[f.colhash["UnitIds"]]), units)
                if "MultIds" in f.colhash:
                    fmt2.set_mult_ids(null_term(e[f.colhash["MultIds"]]), mults)


# --- step 3: the records read -----------------------------------------------------------------

def _dtype(fmt: Any) -> np.dtype[Any]:
    return np.dtype([(f"f{k}", NUMPY[c]) for k, c in enumerate(fmt.msg_fmts)])


class _Records:
    """Records of one type (file order), decoded with DFMessage's scaling."""

    def __init__(self, raw: Bytes, fmt: Any, ofs: IntArray) -> None:
        self.fmt = fmt
        dtype = _dtype(fmt)
        body = raw[(ofs + 3)[:, None] + np.arange(dtype.itemsize)]
        self.rows = np.ascontiguousarray(body).view(dtype).reshape(len(ofs))
        for col, kind in COLUMNS[fmt.name].items():
            optional = col.endswith("?")
            col = col.rstrip("?")
            i = fmt.colhash.get(col)
            if i is None:
                if optional:
                    continue
                raise _Fallback(f"{fmt.name} has no {col}")
            if i >= len(fmt.msg_fmts):
                raise _Fallback(f"{fmt.name}.{col} has no format")
            c = fmt.msg_fmts[i]
            ok = {"num": NUMERIC, "int": INTEGER, "str": STRING}[kind]
            if c not in ok:
                raise _Fallback(f"{fmt.name}.{col} is {c!r}")

    def has(self, col: str) -> bool:
        return col in self.fmt.colhash

    def raw(self, col: str) -> NDArray[Any]:
        return self.rows[f"f{self.fmt.colhash[col]}"]

    def value(self, col: str) -> Array:
        """The column as DFMessage gives it, as float64 (what the rows' tuples become)."""
        i = self.fmt.colhash[col]
        v = self.raw(col).astype(np.float64)
        mult = self.fmt.msg_mults[i]
        if mult is not None:
            v = v / (1 / mult) if 0.0 < mult < 1.0 else v * mult
        return v


def log_data(raw: bytes, name: str, *, resync: bool = False) -> LogData:
    """:class:`LogData` of a DataFlash log's bytes (``name``: the path)."""
    data = np.frombuffer(raw, dtype=np.uint8)
    pos, mtype = index(data, resync=resync)
    try:
        fmts, name_to_id = formats(raw, pos, mtype)
    except _Fallback:
        raise
    except Exception as exc:  # DFFormat on a damaged FMT, as in DFReader's constructor
        raise LogError(f"{name}: unreadable DataFlash log ({st.describe(exc)})") from exc
    if not name_to_id:
        raise LogError(f"{name}: not a MAVLink telemetry log or DataFlash log "
                       "(no FMT records)")

    firmware = _firmware(data, fmts, name_to_id, pos, mtype)
    positions = _positions(data, fmts, name_to_id, pos, mtype)
    aside = {"MSG", *dataflash.POSITION_MESSAGES}  # not on the clock, not counted
    ids = sorted({name_to_id[m] for m in dataflash.MESSAGES if m in name_to_id and m not in aside})
    sel = np.flatnonzero(np.isin(mtype, ids))
    if len(sel):
        flen = np.zeros(256, np.int64)
        for t in ids:
            flen[t] = fmts[t].len
        cut = np.flatnonzero(pos[sel] + flen[mtype[sel]] > data.size)
        if len(cut):
            sel = sel[:cut[0]]
    sel_pos, sel_type = pos[sel], mtype[sel]

    # file order over all read records: the boot clock ticks at each timed one
    recs: dict[int, _Records] = {}
    rank: dict[int, IntArray] = {}
    times = np.full(len(sel), np.nan)
    for t in ids:
        k = np.flatnonzero(sel_type == t)
        if len(k) == 0:
            continue
        rank[t] = k
    first = sorted(rank, key=lambda t: rank[t][0])
    time_col = ""
    for t in first:
        recs[t] = _Records(data, fmts[t], sel_pos[rank[t]])
        col = dataflash.time_column(fmts[t].name, fmts[t].columns)
        if col is not None:
            times[rank[t]] = recs[t].value(col[0]) * col[1]
            if fmts[t].name != "PARM" and fmts[t].name != "GPS":
                time_col = time_col or col[0]
        elif fmts[t].name != "PARM":  # ArduPilot 3.0: DFReader's path says what is missing
            raise _Fallback(f"{fmts[t].name} records have no time")
    timed = np.isfinite(times)
    boot_timed = st.boot_indices(times[timed])
    # an untimed record (PARM before 3.3) takes the last timed record's time and boot
    last = np.maximum.accumulate(np.where(timed, np.arange(len(times)), -1))
    times = np.where(last >= 0, times[np.maximum(last, 0)], np.nan)
    boot_all = np.zeros(len(times), np.int64)
    boot_all[timed] = boot_timed
    boot_all = np.where(last >= 0, boot_all[np.maximum(last, 0)], 0)
    counts = {fmts[t].name: len(rank[t]) for t in first}

    mag: dict[int, list[Array]] = {}
    att: list[Array] = []
    gps: list[Array] = []
    gps_unix: list[Array] = []
    events: list[tuple[int, ParamEvent]] = []
    f64 = np.float64
    for t in first:
        r, k = recs[t], rank[t]
        tt, bb = times[k], boot_all[k].astype(f64)
        nm = r.fmt.name
        if nm == "ATT":
            att.append(np.column_stack([k, tt, bb, r.value("Roll"), r.value("Pitch"),
                                        r.value("Yaw")]))
        elif nm == "GPS":
            keep = r.value("I") == 0 if r.has("I") else np.ones(len(k), bool)
            yaw = r.value("Yaw") if r.has("Yaw") else np.zeros(len(k))
            yaw = np.where(yaw == 0.0, math.nan, yaw)
            gps.append(np.column_stack([
                k, tt, bb, r.value("Lat"), r.value("Lng"), r.value("Alt"), r.value("Status"),
                r.value("Spd"), r.value("GCrs"), yaw])[keep])
            wcols = dataflash.gps_week_columns(r.fmt.columns)
            if wcols is not None:
                week = r.raw(wcols[0]).astype(np.int64)
                good = keep & (week > 0)
                unix = ((st.GPS_EPOCH_UNIX_S + week[good] * st.WEEK_S).astype(f64)
                        + r.raw(wcols[1])[good].astype(np.int64).astype(f64) * 1e-3
                        - st.GPS_LEAP_S)
                gps_unix.append(np.column_stack([k[good], bb[good], unix - tt[good]]))
        elif nm == "PARM":
            col = r.fmt.colhash["Name"]
            for kk, t_s, b, pid, v in zip(k.tolist(), tt.tolist(), boot_all[k].tolist(),
                                          r.raw("Name").tolist(), r.value("Value").tolist(),
                                          strict=True):
                t_s = t_s if math.isfinite(t_s) else math.nan  # one NaN, as DFReader's path
                events.append((kk, ParamEvent(t_s=t_s, boot=b, name=_string(pid, r.fmt, col),
                                              value=float(v))))
        else:
            if r.has("I"):
                inst = r.raw("I").astype(np.int64) + 1
            else:
                inst = np.full(len(k), dataflash.OLD_MAG_INDEX[nm], np.int64)
            rows = np.column_stack([k, tt, bb, r.value("MagX"), r.value("MagY"),
                                    r.value("MagZ")])
            for i in np.unique(inst).tolist():
                mag.setdefault(i, []).append(rows[inst == i])

    def ordered(parts: list[Array], width: int) -> Array:
        if not parts:
            return np.empty((0, width))
        a = np.concatenate(parts)
        return a[np.argsort(a[:, 0], kind="stable"), 1:]

    mags = (st.mag_stream(i, f"MAG[{i - 1}]", ordered(p, 6)) for i, p in sorted(mag.items()))
    offsets = ordered(gps_unix, 3)
    events.sort(key=lambda e: e[0])
    return LogData(
        path=name, kind="bin",
        mags=tuple(m for m in mags if m is not None),
        attitude=st.attitude_stream(ordered(att, 6), degrees=True),
        gps=st.gps_stream(ordered(gps, 10)),
        param_events=tuple(e for _, e in events),
        unix_offset_s=st.unix_offset_s(offsets), unix_offset_source="GPS" if len(offsets)
        else "none",
        counts=counts, position=positions,
        log_format=dataflash.log_format(".bin", time_col), firmware=firmware,
    )


def _positions(data: Bytes, fmts: dict[int, Any], name_to_id: dict[str, int], pos: IntArray,
               mtype: IntArray) -> tuple[float, float, str] | None:
    """The fallback position of a log without GPS fix, from ORGN/POS/AHR2, as DFReader's path
    (:func:`_streams.fallback_position`)."""
    found: dict[str, tuple[Array, Array]] = {}
    for name in dataflash.POSITION_MESSAGES:
        t = name_to_id.get(name)
        if t is None:
            continue
        ofs = pos[mtype == t]
        ofs = ofs[ofs + fmts[t].len <= data.size]
        if len(ofs):
            r = _Records(data, fmts[t], ofs)
            found[name] = (r.value("Lat"), r.value("Lng"))
    return st.fallback_position(found)


MSG_SCAN = 200  # MSG records looked at for the firmware's name (it is among the first)


def _firmware(data: Bytes, fmts: dict[int, Any], name_to_id: dict[str, int], pos: IntArray,
              mtype: IntArray) -> str:
    """The firmware named by the log's first MSG records, as :func:`dataflash.firmware_of`."""
    t = name_to_id.get("MSG")
    if t is None:
        return ""
    f = fmts[t]
    col = f.colhash.get("Message")
    if col is None or f.msg_fmts[col] not in STRING:
        return ""
    for ofs in pos[mtype == t][:MSG_SCAN].tolist():
        if ofs + f.len > data.size:
            break
        e = struct.unpack_from(f.msg_struct, data, ofs + 3)
        found = dataflash.firmware_of(_string(e[col], f, col))
        if found:
            return found
    return ""


def _string(b: bytes, fmt: Any, col: int) -> str:
    """A char[] column as DFMessage gives it (S dtypes drop trailing NULs, which null_term
    would cut anyway)."""
    try:
        v = b.decode("utf-8")
    except UnicodeDecodeError:
        v = b.decode("ISO-8859-1")
    return null_term(str(v))

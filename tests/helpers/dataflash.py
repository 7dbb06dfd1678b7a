"""DataFlash .bin files written record by record as ArduPilot's AP_Logger writes them.

A record is ``A3 95 <type> <packed little-endian body>``. The log opens with the FMT record
that describes FMT itself (type 128), then one FMT per message type, UNIT and MULT records,
and one FMTU per type (units and multipliers; a '#' unit marks the instance field). Formats,
columns, units and multipliers are ArduPilot's (libraries/AP_Logger/LogStructure.h,
libraries/AP_Compass/LogStructure.h, libraries/AP_AHRS/LogStructure.h,
libraries/AP_GPS/LogStructure.h). Values are given in the units a reader sees after the
format's scaling (degrees for 'c'/'C' centidegrees, degrees for 'L', metres for 'e' cm).

``write_ship_bin`` writes a small boat session and returns what it wrote, as a reader should
give it back. ``write_like`` writes a LogData's session (a simulator log's, with its truth) in
either era of DataFlash (TimeUS from ArduPilot 3.3, TimeMS before), binary or as a text dump.
"""

from __future__ import annotations

import datetime as dt
import math
import os
import struct
from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

import numpy as np

HEAD = b"\xa3\x95"
FMT_TYPE = 128

# C type of each format character (AP_Logger/LogStructure.h) as a struct code
STRUCT = {"a": "32h", "b": "b", "B": "B", "h": "h", "H": "H", "i": "i", "I": "I", "f": "f",
          "d": "d", "n": "4s", "N": "16s", "Z": "64s", "c": "h", "C": "H", "e": "i", "E": "I",
          "L": "i", "M": "B", "q": "q", "Q": "Q"}
SCALE = {"c": 100, "C": 100, "e": 100, "E": 100, "L": 10_000_000}  # stored = value * scale
UNITS = {"-": "", "#": "instance", "s": "s", "G": "Gauss", "d": "deg", "h": "degheading",
         "D": "deglatitude", "U": "deglongitude", "m": "m", "n": "m/s", "S": "satellites"}
MULTS = {"-": 0.0, "?": 1.0, "0": 1e0, "B": 1e-2, "C": 1e-3, "F": 1e-6, "G": 1e-7}


@dataclass(frozen=True)
class Format:
    type: int
    name: str
    format: str
    columns: str
    units: str = ""
    mults: str = ""

    @property
    def struct(self) -> str:
        return "<" + "".join(STRUCT[c] for c in self.format)

    @property
    def length(self) -> int:  # record length, header included (FMT.Length)
        return 3 + struct.calcsize(self.struct)


FMT = Format(FMT_TYPE, "FMT", "BBnNZ", "Type,Length,Name,Format,Columns", "-b---", "-----")
UNIT = Format(177, "UNIT", "QbZ", "TimeUS,Id,Label", "s--", "F--")
FMTU = Format(178, "FMTU", "QBNN", "TimeUS,FmtType,UnitIds,MultIds", "s---", "F---")
MULT = Format(179, "MULT", "Qbd", "TimeUS,Id,Mult", "s--", "F--")
PARM = Format(32, "PARM", "QNff", "TimeUS,Name,Value,Default", "s---", "F---")
GPS = Format(35, "GPS", "QBBIHBcLLeffffB",
             "TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U",
             "s#-s-S-DUmnhnh-", "F--C-0BGGB000--")
MAG = Format(61, "MAG", "QBhhhhhhhhhBI",
             "TimeUS,I,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOX,MOY,MOZ,Health,S",
             "s#GGGGGGGGG-s", "F-CCCCCCCCC-F")
ATT = Format(65, "ATT", "QccccCCCCB",
             "TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw,AEKF",
             "sddddhhdh-", "FBBBBBBBB-")
# before ArduPilot 4.0: one message per compass, no instance field
_OLD_MAG_COLUMNS = "TimeUS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ,Health,S"
OLD_MAGS = tuple(Format(t, n, "QhhhhhhhhhBI", _OLD_MAG_COLUMNS)
                 for t, n in ((62, "MAG"), (63, "MAG2"), (64, "MAG3")))
CURRENT = (PARM, GPS, MAG, ATT)


def _field(char: str, value: float | str | bytes) -> int | float | bytes:
    """A value as stored: strings as bytes, scaled formats as integers."""
    if isinstance(value, str):
        return value.encode()
    if isinstance(value, bytes):
        return value
    if char in SCALE:
        return round(value * SCALE[char])
    return float(value) if char in "fd" else int(value)


class DataFlashWriter:
    """Writes FMT/UNIT/MULT/FMTU for ``formats`` on open, then records by name."""

    def __init__(self, path: str | os.PathLike[str], formats: Iterable[Format] = CURRENT, *,
                 units: bool = True) -> None:
        self.path = Path(path)
        self._file: BinaryIO = self.path.open("wb")
        meta = (UNIT, MULT, FMTU) if units else ()
        self.formats = {f.name: f for f in (FMT, *meta, *formats)}
        for f in self.formats.values():
            self.write("FMT", Type=f.type, Length=f.length, Name=f.name, Format=f.format,
                       Columns=f.columns)
        if units:
            for uid, label in UNITS.items():
                self.write("UNIT", Id=ord(uid), Label=label)
            for mid, mult in MULTS.items():
                self.write("MULT", Id=ord(mid), Mult=mult)
            for f in self.formats.values():
                if f.units:
                    self.write("FMTU", FmtType=f.type, UnitIds=f.units, MultIds=f.mults)

    def write(self, name: str, **values: float | str | bytes) -> None:
        """One record; columns not given are 0 (or empty)."""
        f = self.formats[name]
        columns = f.columns.split(",")
        unknown = set(values) - set(columns)
        if unknown:
            raise KeyError(f"{name} has no column {sorted(unknown)}")
        body = [_field(c, values.get(col, b"" if c in "nNZ" else 0))
                for c, col in zip(f.format, columns, strict=True)]
        self._file.write(HEAD + bytes([f.type]) + struct.pack(f.struct, *body))

    def write_bytes(self, data: bytes) -> None:
        self._file.write(data)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def gps_week_ms(unix_s: float) -> tuple[int, int]:
    """GPS week and ms of week of a UNIX time (GPS = UTC + 18 s since 2017)."""
    gps_ms = round((unix_s - 315_964_800 + 18) * 1000)
    return gps_ms // 604_800_000, gps_ms % 604_800_000


@dataclass
class BinTruth:
    path: Path
    unix_offset_s: float  # unix time - boot time, from the GPS clock written
    mag_t_s: dict[int, list[float]] = field(default_factory=dict)
    mag_boot: dict[int, list[int]] = field(default_factory=dict)
    mag_mG: dict[int, list[tuple[int, int, int]]] = field(default_factory=dict)
    att_t_s: list[float] = field(default_factory=list)
    att_boot: list[int] = field(default_factory=list)
    att_deg: list[tuple[float, float, float]] = field(default_factory=list)  # as stored (cdeg)
    gps_t_s: list[float] = field(default_factory=list)
    gps: list[dict[str, float]] = field(default_factory=list)
    params: list[tuple[float, int, str, float]] = field(default_factory=list)
    counts: Counter[str] = field(default_factory=Counter)


def write_ship_bin(
    path: str | os.PathLike[str], *,
    ticks: int = 60,
    boot0_us: int = 30_000_000,
    date: dt.datetime = dt.datetime(2025, 6, 15, 12, 0, 0, tzinfo=dt.UTC),
    old_mags: bool = False,
    compasses: int = 2,
    units: bool = True,
    reboot_at: int | None = None,
    reboot_boot0_us: int = 2_000_000,
    param_change_at: int = 30,
    seed: int = 2,
) -> BinTruth:
    """A 10 Hz session: MAG per compass, ATT, GPS at 5 Hz (plus an ignored GPS 2), PARM."""
    rng = np.random.default_rng(seed)
    unix0 = date.timestamp()
    truth = BinTruth(Path(path), unix_offset_s=unix0 - boot0_us * 1e-6)
    formats = (PARM, GPS, *(OLD_MAGS if old_mags else (MAG,)), ATT)
    boot, boot_tick, boot_t0_us = 0, 0, boot0_us  # the boot clock restarts at a reboot
    with DataFlashWriter(path, formats, units=units) as w:

        def record(name: str, t_us: int, **values: float | str) -> None:
            w.write(name, TimeUS=t_us, **values)
            truth.counts[name] += 1

        def param(t_us: int, name: str, value: float) -> None:
            record("PARM", t_us, Name=name, Value=value, Default=0.0)
            truth.params.append((t_us * 1e-6, boot, name, float(np.float32(value))))

        param(boot0_us - 5_000, "COMPASS_USE", 1)
        param(boot0_us - 4_000, "COMPASS_OFS_X", 10.5)
        for k in range(ticks):
            if k == reboot_at:
                boot, boot_tick, boot_t0_us = boot + 1, k, reboot_boot0_us
            t_us = boot_t0_us + 100_000 * (k - boot_tick)
            for i in range(compasses):
                x, y, z = (int(v) for v in rng.integers(-600, 600, 3))
                xyz = (x, y, z)
                ts = t_us + 10 * i
                if old_mags:
                    record(OLD_MAGS[i].name, ts, MagX=xyz[0], MagY=xyz[1], MagZ=xyz[2],
                           Health=1, S=ts)
                else:
                    record("MAG", ts, I=i, MagX=xyz[0], MagY=xyz[1], MagZ=xyz[2], Health=1, S=ts)
                truth.mag_t_s.setdefault(i + 1, []).append(ts * 1e-6)
                truth.mag_boot.setdefault(i + 1, []).append(boot)
                truth.mag_mG.setdefault(i + 1, []).append(xyz)
            roll, pitch = 17.0 * math.sin(0.4 * k), 6.0 * math.cos(0.3 * k)
            yaw = (11.3 * k + 150.0) % 360.0  # crosses 180 and 360
            stored = (round(roll * 100) / 100, round(pitch * 100) / 100, round(yaw * 100) / 100)
            record("ATT", t_us + 500, DesRoll=roll, Roll=roll, DesPitch=pitch, Pitch=pitch,
                   DesYaw=yaw, Yaw=yaw)
            truth.att_t_s.append((t_us + 500) * 1e-6)
            truth.att_boot.append(boot)
            truth.att_deg.append(stored)
            if k % 2 == 0 and boot == 0:
                t_gps = t_us + 1_000
                week, week_ms = gps_week_ms(unix0 + (t_gps - boot0_us) * 1e-6)
                lat, lon = 59.9 + 3.7e-6 * k, 10.7 - 1.1e-6 * k
                yaw_gps = 0.0 if k % 4 == 0 else 123.5  # 0: no GPS yaw
                record("GPS", t_gps, I=0, Status=3, GMS=week_ms, GWk=week, NSats=14, HDop=0.8,
                       Lat=lat, Lng=lon, Alt=12.34 + 0.01 * k, Spd=5.25, GCrs=45.5, VZ=0.0,
                       Yaw=yaw_gps, U=1)
                record("GPS", t_gps + 5, I=1, Status=6, GMS=week_ms, GWk=week, NSats=20,
                       Lat=lat + 1, Lng=lon + 1, Alt=99.0, Spd=1.0, GCrs=1.0, U=0)
                truth.gps_t_s.append(t_gps * 1e-6)
                truth.gps.append({
                    "lat_deg": round(lat * 1e7) / 1e7, "lon_deg": round(lon * 1e7) / 1e7,
                    "alt_m": round((12.34 + 0.01 * k) * 100) / 100, "fix_type": 3,
                    "speed_m_s": 5.25, "course_deg": 45.5,
                    "yaw_deg": math.nan if yaw_gps == 0 else yaw_gps})
            if k == param_change_at:
                param(t_us + 700, "COMPASS_OFS_X", 20.25)
    return truth


# --- the TimeMS era (ArduPilot before 3.3: ArduCopter 3.1/3.2 DataFlash.h) and text dumps -----
# boot clock in ms (TimeMS); GPS's TimeMS is the GPS time of week and T the boot clock in ms;
# PARM has no time; no UNIT/MULT/FMTU records
PARM_MS = Format(129, "PARM", "Nf", "Name,Value")
GPS_MS = Format(130, "GPS", "BIHBcLLeeEefI",
                "Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T")
_MAG_MS_COLUMNS = "TimeMS,MagX,MagY,MagZ,OfsX,OfsY,OfsZ,MOfsX,MOfsY,MOfsZ"
MAGS_MS = tuple(Format(t, n, "Ihhhhhhhhh", _MAG_MS_COLUMNS)
                for t, n in ((15, "MAG"), (27, "MAG2"), (28, "MAG3")))
ATT_MS = Format(1, "ATT", "IccccCCCC",
                "TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,ErrRP,ErrYaw")
ORGN = Format(100, "ORGN", "QBLLe", "TimeUS,Type,Lat,Lng,Alt", "s#DUm", "F-GGB")
TIMEMS_FORMATS = (PARM_MS, GPS_MS, *MAGS_MS, ATT_MS)


class TextDumpWriter:
    """A text DataFlash dump as Mission Planner or a terminal download writes it: a preamble,
    ``FMT, type, length, NAME, format, columns`` lines, then ``NAME, v1, v2, ...`` with values
    as a reader shows them (scaled formats already scaled)."""

    def __init__(self, path: str | os.PathLike[str], formats: Iterable[Format],
                 preamble: str = "ArduCopter V3.1.5 (3c57e771)\nFree RAM: 1044\nAPM 2\n") -> None:
        self.path = Path(path)
        self._file = self.path.open("w", newline="\r\n")
        self._file.write("\n1\n\n" + preamble)
        self.formats = {f.name: f for f in (FMT, *formats)}
        for f in self.formats.values():
            self._file.write(f"FMT, {f.type}, {f.length}, {f.name}, {f.format}, {f.columns}\n")

    def write(self, name: str, **values: float | str) -> None:
        f = self.formats[name]
        cells = []
        for c, col in zip(f.format, f.columns.split(","), strict=True):
            v = values.get(col, "" if c in "nNZ" else 0)
            if c in "nNZ":
                cells.append(str(v))
            elif c in "fd":
                cells.append(f"{float(v):.7g}")
            elif c in SCALE:
                cells.append(f"{round(float(v) * SCALE[c]) / SCALE[c]:.{len(str(SCALE[c])) - 1}f}")
            else:
                cells.append(str(int(v)))
        self._file.write(", ".join([name, *cells]) + "\n")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def write_like(log: Any, path: str | os.PathLike[str], *, era: str = "TimeUS",
               text: bool = False, gps: bool = True,
               origin: tuple[float, float] | None = None) -> None:
    """A LogData's session as a DataFlash log of ``era`` ("TimeUS": ArduPilot 3.3 and later;
    "TimeMS": before), binary or (``text``) a text dump; ``gps``: write the GPS records;
    ``origin``: an ORGN record (TimeUS era) with this EKF origin."""
    old = era == "TimeMS"
    records: list[tuple[float, str, dict[str, Any]]] = []
    t0 = min(log.attitude.t_s)
    for e in log.param_events:
        v = {"Name": e.name, "Value": e.value} if old else {"Name": e.name, "Value": e.value,
                                                            "Default": 0.0}
        records.append((max(t0 - 0.01, 0.0), "PARM", v))
    for m in log.mags:
        for t, (x, y, z) in zip(m.t_s, m.field_mG):
            if old:
                records.append((t, MAGS_MS[m.index - 1].name, {"MagX": x, "MagY": y, "MagZ": z}))
            else:
                records.append((t, "MAG", {"I": m.index - 1, "MagX": x, "MagY": y, "MagZ": z,
                                           "Health": 1}))
    a = log.attitude
    for t, r, p, y in zip(a.t_s, a.roll_rad, a.pitch_rad, a.yaw_rad):
        records.append((t, "ATT", {"Roll": np.degrees(r), "Pitch": np.degrees(p),
                                   "Yaw": np.degrees(y) % 360.0}))
    g = log.gps
    for t, lat, lon, alt in zip(g.t_s, g.lat_deg, g.lon_deg, g.alt_m) if gps else ():
        week, week_ms = gps_week_ms(t + log.unix_offset_s)
        if old:
            records.append((t, "GPS", {"Status": 3, "TimeMS": week_ms, "Week": week,
                                       "NSats": 12, "Lat": lat, "Lng": lon, "Alt": alt,
                                       "T": int(round(t * 1e3))}))
        else:
            records.append((t, "GPS", {"I": 0, "Status": 3, "GMS": week_ms, "GWk": week,
                                       "NSats": 12, "Lat": lat, "Lng": lon, "Alt": alt}))
    if origin is not None:
        records.append((t0, "ORGN", {"Type": 0, "Lat": origin[0], "Lng": origin[1]}))
    records.sort(key=lambda rec: rec[0])
    formats = TIMEMS_FORMATS if old else (PARM, GPS, MAG, ATT) + ((ORGN,) if origin else ())
    writer: Any = TextDumpWriter(path, formats) if text else DataFlashWriter(
        path, formats, units=not old)
    with writer as w:
        for t, name, values in records:
            if name == "PARM" and old:
                w.write(name, **values)
            elif old:
                w.write(name, **({"TimeMS": int(round(t * 1e3))} if name != "GPS" else {}),
                        **values)
            else:
                w.write(name, TimeUS=int(round(t * 1e6)), **values)

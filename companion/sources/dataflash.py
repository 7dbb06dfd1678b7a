"""ArduPilot DataFlash logs (.bin, and text dumps .log) -> :class:`LogData`, through pymavlink's
DFReader (DFReader_binary, DFReader_text).

A .bin is a run of records ``A3 95 <type> <body>``; FMT records (type 128, the first one
describing FMT itself) give each type's name, struct format and column names, and DFReader
applies the format's scaling ('c' int16 x0.01, 'L' int32 x1e-7, 'e' int32 x0.01, ...). A text
dump (what Mission Planner / a terminal download writes) has the same records as lines
``NAME, v1, v2, ...`` after ``FMT, type, length, NAME, format, columns`` lines.

The boot clock of a record (:func:`time_column`): ``TimeUS`` (µs, ArduPilot 3.3 and later), else
``TimeMS`` (ms; ArduPilot 3.1-3.2), except in that era's GPS, whose ``TimeMS`` is the GPS time of
week and whose ``T`` is the boot clock in ms. That era's PARM ``Nf`` Name,Value has no time: it
takes the last timed record's (NaN before any). Era layouts (ArduCopter 3.1/3.2 LogStructure,
DataFlash.h):

- MAG ``Ihhhhhhhhh`` TimeMS,MagX,MagY,MagZ,OfsX,... (mG, corrected, body frame), MAG2, MAG3.
- ATT ``IccccCC[CC]`` TimeMS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw[,ErrRP,ErrYaw] (cdeg); some
  builds log ``IccC`` TimeMS,Roll,Pitch,Yaw.
- GPS ``BIHBcLLeeEefI`` Status,TimeMS,Week,NSats,HDop,Lat,Lng,RelAlt,Alt,Spd,GCrs,VZ,T: Status
  0-3 as GPS_FIX_TYPE, Alt cm, Spd cm/s ('E'), GCrs cdeg; Week/TimeMS give the UNIX offset.

Layouts as ArduPilot writes them (libraries/AP_Compass/LogStructure.h and
AP_Compass_logging / AP_Logger ``Write_Compass_instance``, libraries/AP_AHRS/LogStructure.h,
libraries/AP_GPS/LogStructure.h and ``AP_GPS::Write_GPS``, libraries/AP_Logger/LogStructure.h):

- MAG ``QBhhhhhhhhhBI`` TimeUS,I,MagX,MagY,MagZ,...: ``Compass::get_field(I)`` (corrected,
  body frame) as int16 mG; I is 0-based, so compass number I+1. Logs before ArduPilot 4.0
  have MAG, MAG2, MAG3 without I.
- ATT ``QccccCCCCB`` TimeUS,DesRoll,Roll,DesPitch,Pitch,DesYaw,Yaw,...: centidegrees, so
  degrees after DFReader; Yaw 0..360 (wrapped here to [-pi, pi) like MAVLink ATTITUDE).
- GPS ``QBBIHBcLLeffffB`` TimeUS,I,Status,GMS,GWk,NSats,HDop,Lat,Lng,Alt,Spd,GCrs,VZ,Yaw,U:
  Status is the GPS_FIX_TYPE, Alt cm (m after DFReader), Spd m/s, GCrs deg, Yaw deg with 0
  when the GPS gives none (read as not available). Only GPS 1 (I = 0) is read. GWk/GMS give
  the UNIX offset of the boot clock (GPS epoch 1980-01-06, minus 18 leap seconds).
- PARM ``QNff`` TimeUS,Name,Value,Default.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections import Counter
from typing import Any

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink, as everywhere in the project

from pymavlink import DFReader

from companion.sources import LogData, LogError, ParamEvent
from companion.sources import _streams as st

logger = logging.getLogger(__name__)

HEAD = b"\xa3\x95"
OLD_MAG_INDEX = {"MAG": 1, "MAG2": 2, "MAG3": 3}  # names before the I field
MAG_MESSAGES = tuple(OLD_MAG_INDEX)
ATTITUDE_MESSAGES = ("ATT",)
POSITION_MESSAGES = ("ORGN", "POS", "AHR2")  # Lat, Lng (deg): where there is no GPS fix
MESSAGES = [*MAG_MESSAGES, "ATT", "GPS", "PARM", "MSG", *POSITION_MESSAGES]
FIRMWARE = re.compile(r"\b(Ardu\w+|APM:\w+|ArduSub)\s+V?\d+\.\d+(\.\d+)?\S*")
TEXT_HEAD = b"FMT,"  # a text dump's first FMT line (after a preamble of a few short lines)
TEXT_PREAMBLE_BYTES = 512
TIME_COLUMNS = (("TimeUS", 1e-6), ("TimeMS", 1e-3))


def time_column(name: str, columns: list[str] | tuple[str, ...]) -> tuple[str, float] | None:
    """(column, seconds per unit) that holds the boot clock of records ``name`` with these
    columns, or None when they carry none (PARM before 3.3)."""
    if "TimeUS" in columns:
        return "TimeUS", 1e-6
    if name == "GPS" and "T" in columns:  # TimeMS there is the GPS time of week
        return "T", 1e-3
    if "TimeMS" in columns:
        return "TimeMS", 1e-3
    return None


def gps_week_columns(columns: list[str] | tuple[str, ...]) -> tuple[str, str] | None:
    """(week, ms of week) columns of a GPS record: GWk/GMS (3.3 on), Week/TimeMS before."""
    if "GWk" in columns and "GMS" in columns:
        return "GWk", "GMS"
    if "Week" in columns and "TimeMS" in columns:
        return "Week", "TimeMS"
    return None

Message = Any  # a DFReader.DFMessage


def read_dataflash(path: str | os.PathLike[str]) -> LogData:
    """Read MAG/ATT/GPS/PARM from a DataFlash log, binary or text (told by content). Streams
    may be empty; errors are LogError."""
    name = str(path)
    try:
        with open(name, "rb") as f:
            text = is_text_dataflash(f.read(TEXT_PREAMBLE_BYTES))
        reader = _TextReader(name) if text else DFReader.DFReader_binary(name)
    except OSError as exc:
        raise LogError(f"{name}: cannot read ({exc.strerror or exc})") from exc
    except Exception as exc:  # DFReader on a damaged file
        raise LogError(f"{name}: unreadable DataFlash log ({st.describe(exc)})") from exc
    try:
        if not reader.name_to_id:
            raise LogError(f"{name}: not a MAVLink telemetry log or DataFlash log "
                           "(no FMT records)")
        collector = _Collector("text dump" if text else ".bin")
        while (msg := reader.recv_match(type=MESSAGES, strict=True)) is not None:
            collector.add(msg)
        return collector.log_data(name)
    except LogError:
        raise
    except Exception as exc:  # DFReader raises assorted errors on garbage
        raise LogError(f"{name}: unreadable DataFlash log ({st.describe(exc)})") from exc
    finally:
        reader.close()


class _TextReader(DFReader.DFReader_text):
    """DFReader_text without its clock set-up: records are timed here by their own TimeUS /
    TimeMS, and that set-up fails on ArduPilot 3.0's GPS records, which have no week."""

    def init_clock(self) -> None:
        self._rewind(keep_messages=True)


def time_s(msg: Message) -> float:
    """Boot time of a record (s) from its time column; NaN for a record without one."""
    col = time_column(msg.get_type(), msg.get_fieldnames())
    if col is None:
        return math.nan
    return float(getattr(msg, col[0])) * col[1]


def untimed_error(mtype: str) -> LogError:
    return LogError(f"{mtype} records carry no time (ArduPilot 3.0 and older): the "
                    "magnetometer cannot be aligned with the attitude")


def gps_yaw_deg(yaw_deg: float) -> float:
    """GPS.Yaw in degrees; 0 (what ArduPilot logs without a yaw) is not available."""
    return math.nan if yaw_deg == 0.0 else float(yaw_deg)


class _Collector:
    """Rows of MAG/ATT/GPS/PARM records, in file order."""

    def __init__(self, container: str = ".bin") -> None:
        self.container = container
        self.firmware = ""
        self.time_column = ""
        self.untimed: set[str] = set()
        self.positions: dict[str, list[tuple[float, float]]] = {}
        self.clock = st.BootClock()
        self.counts: Counter[str] = Counter()
        self.mag: dict[int, list[st.MagRow]] = {}
        self.attitude_deg: list[st.AttitudeRow] = []
        self.gps: list[st.GpsRow] = []
        self.params: list[ParamEvent] = []
        self.gps_unix: list[st.OffsetRow] = []

    def add(self, msg: Message) -> None:
        mtype = msg.get_type()
        if mtype == "MSG":
            self.firmware = self.firmware or firmware_of(getattr(msg, "Message", ""))
            return
        if mtype in POSITION_MESSAGES:  # not counted, no clock: only a fallback position
            self.positions.setdefault(mtype, []).append((msg.Lat, msg.Lng))
            return
        self.counts[mtype] += 1
        t = time_s(msg)
        if mtype in ("ATT", *MAG_MESSAGES) and not self.time_column:
            self.time_column = (time_column(mtype, msg.get_fieldnames()) or ("",))[0]
        if math.isnan(t):
            if mtype != "PARM":  # ArduPilot 3.0: said in log_data if it is what is needed
                self.untimed.add(mtype)
                return
            t, boot = self.clock.t_s, self.clock.boot  # the last timed record's
        else:
            boot = self.clock.tick(t)
        if mtype == "ATT":
            self.attitude_deg.append((t, boot, msg.Roll, msg.Pitch, msg.Yaw))
        elif mtype == "GPS":
            self._gps(msg, t, boot)
        elif mtype == "PARM":
            self.params.append(ParamEvent(t_s=t, boot=boot, name=msg.Name, value=float(msg.Value)))
        else:  # MAG, MAG2, MAG3
            instance = getattr(msg, "I", None)
            index = OLD_MAG_INDEX[mtype] if instance is None else int(instance) + 1
            self.mag.setdefault(index, []).append((t, boot, msg.MagX, msg.MagY, msg.MagZ))

    def _gps(self, msg: Message, t: float, boot: int) -> None:
        if getattr(msg, "I", 0) != 0:
            return
        self.gps.append((t, boot, msg.Lat, msg.Lng, msg.Alt, msg.Status, msg.Spd, msg.GCrs,
                         gps_yaw_deg(getattr(msg, "Yaw", 0.0))))
        week = gps_week_columns(msg.get_fieldnames())
        if week is not None and getattr(msg, week[0]) > 0:
            self.gps_unix.append((boot, st.gps_unix_s(getattr(msg, week[0]),
                                                      getattr(msg, week[1])) - t))

    def log_data(self, path: str) -> LogData:
        needed = self.untimed & set(MAG_MESSAGES)
        if needed or self.mag:  # an untimed GPS is only a position lost
            needed |= self.untimed & {"ATT"}
        if needed:
            raise untimed_error("/".join(sorted(needed)))
        att = st.attitude_stream(self.attitude_deg, degrees=True)
        mags = (st.mag_stream(i, f"MAG[{i - 1}]", rows) for i, rows in sorted(self.mag.items()))
        offset = st.unix_offset_s(self.gps_unix)
        return LogData(
            path=path, kind="bin",
            mags=tuple(m for m in mags if m is not None),
            attitude=att,
            gps=st.gps_stream(self.gps),
            param_events=tuple(self.params),
            unix_offset_s=offset, unix_offset_source="GPS" if self.gps_unix else "none",
            counts=dict(self.counts),
            position=st.fallback_position({k: tuple(np.array(v, np.float64).reshape(-1, 2).T)
                                           for k, v in self.positions.items()}),
            log_format=log_format(self.container, self.time_column), firmware=self.firmware,
        )


def firmware_of(message: str) -> str:
    """The firmware named in a MSG text ("ArduCopter V3.2.1 (36b405fb)"), or ""."""
    m = FIRMWARE.search(message)
    return m.group(0) if m else ""


def log_format(container: str, time_col: str) -> str:
    """What a DataFlash log was recognised as, in words."""
    era = {"TimeUS": "TimeUS era (ArduPilot 3.3 and later)",
           "TimeMS": "TimeMS era (ArduPilot before 3.3)"}.get(time_col, "no timed records")
    return f"DataFlash {container}, {era}"


def is_dataflash(head: bytes) -> bool:
    """Whether a file's first bytes look like a DataFlash record."""
    return head[:2] == HEAD


def is_text_dataflash(head: bytes) -> bool:
    """Whether a file's first bytes look like a text DataFlash dump: an ``FMT,`` line at the
    start or after a short preamble (``ArduCopter V3.1``, ``Free RAM: ...``)."""
    lines = head.replace(b"\r", b"").split(b"\n")
    return any(line.startswith(TEXT_HEAD) for line in lines[:12])

"""MAVLink telemetry logs (.tlog) -> :class:`LogData`, through pymavlink.

A tlog is a run of records ``[8-byte big-endian UNIX time, µs][MAVLink 1 or 2 packet]`` as
MAVProxy, Mission Planner and QGroundControl write them. It holds every system on the link
(GCS, companion computers, ...); only the autopilot is read: the system of the first HEARTBEAT
whose ``autopilot`` is not MAV_AUTOPILOT_INVALID from component 1 (MAV_COMP_ID_AUTOPILOT1).

What ArduPilot puts in the messages read (libraries/GCS_MAVLink/GCS_Common.cpp,
libraries/AP_GPS/AP_GPS.cpp):

- RAW_IMU x/y/zmag: compass 1, ``Compass::get_field(0)`` (corrected, body frame, mG);
  ``time_usec`` is ``AP_HAL::micros64()`` (old firmware: 32-bit ``micros()``, which wraps every
  71.6 min; unwrapped here against the other messages' millisecond clock).
- SCALED_IMU2 / SCALED_IMU3 x/y/zmag: compasses 2 and 3, ``time_boot_ms``; sent with a zero
  field when the vehicle has no such compass, so all-zero samples are dropped.
- ATTITUDE roll/pitch/yaw (rad, yaw in [-pi, pi]), rollspeed/pitchspeed/yawspeed (body rates,
  rad/s), ``time_boot_ms``.
- GPS_RAW_INT: ``time_usec`` is ``last_fix_time_ms * 1000``, the boot time of the last fix
  (0 before the first fix: then the boot time of the last timed message is used); lat/lon
  degE7, alt mm, vel cm/s, cog cdeg (UINT16_MAX unknown); yaw cdeg, 0 = not configured,
  65535 = not available, 36000 = north. GLOBAL_POSITION_INT stands in when there is no
  GPS_RAW_INT (fix_type 3 where it has a position, course from its velocity).
- SYSTEM_TIME ``time_unix_usec`` (``AP_RTC``, 0 until set) with ``time_boot_ms``: the UNIX
  offset of the boot clock. Without it: tlog record times (median of record time - boot time).
- PARAM_VALUE: timed by the last timed message before it.

"Timed" messages (RAW_IMU, SCALED_IMU2/3, ATTITUDE, GLOBAL_POSITION_INT, SYSTEM_TIME) carry
the boot clock and mark reboots; GPS_RAW_INT does not, since its last-fix time stands still
while the fix is lost.
"""

from __future__ import annotations

import logging
import math
import os
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # before pymavlink: decode MAVLink 2 packets too

import numpy as np
from pymavlink import mavutil

from companion.sources import Array, LogData, LogError, ParamEvent
from companion.sources import _streams as st

logger = logging.getLogger(__name__)

DIALECT = "ardupilotmega"
MAG_MESSAGES = {"RAW_IMU": 1, "SCALED_IMU2": 2, "SCALED_IMU3": 3}  # -> compass number
ATTITUDE_MESSAGES = ("ATTITUDE",)
# a position where there is no GPS fix (message -> its latitude, longitude fields, degE7)
POSITION_FIELDS = {"HOME_POSITION": ("latitude", "longitude"),
                   "GPS_GLOBAL_ORIGIN": ("latitude", "longitude"),
                   "GLOBAL_POSITION_INT": ("lat", "lon"), "AHRS2": ("lat", "lng"),
                   "AHRS3": ("lat", "lng")}
MESSAGES = [*MAG_MESSAGES, "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "SYSTEM_TIME",
            "PARAM_VALUE", "HEARTBEAT", "HOME_POSITION", "GPS_GLOBAL_ORIGIN", "AHRS2", "AHRS3"]

MAV_AUTOPILOT_INVALID = 8
ATTITUDE_FIELDS = ("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed")  # rows' order
MAV_COMP_ID_AUTOPILOT1 = 1
UINT16_MAX = 65535
US32_WRAP_S = 2**32 * 1e-6  # period of a 32-bit microsecond counter
UNIX_US_MIN = 10**15  # a "boot" time beyond ~31 years is a UNIX time (MAVLink's own rule)

Message = Any  # a pymavlink MAVLink_message


def read_tlog(path: str | os.PathLike[str]) -> LogData:
    """Read the autopilot's streams from a tlog. Streams may be empty; errors are LogError."""
    name = str(path)
    try:
        mavutil.set_dialect(DIALECT)
        # mavmmaplog directly: mavlink_connection() would take "udp:x.tlog" for a socket and
        # run a file whose path holds "/bin/" as a program.
        conn = mavutil.mavmmaplog(name)
    except OSError as exc:
        raise LogError(f"{name}: cannot read ({exc.strerror or exc})") from exc
    except Exception as exc:  # pymavlink on a damaged file
        raise LogError(f"{name}: unreadable MAVLink log ({st.describe(exc)})") from exc
    try:
        source = _autopilot_source(conn, name)
        logger.debug("%s: autopilot is system %d component %d", name, *source)
        conn.rewind()
        collector = _Collector(source)
        while (msg := conn.recv_match(type=MESSAGES, blocking=False)) is not None:
            collector.add(msg)
        return collector.log_data(name)
    except LogError:
        raise
    except Exception as exc:  # pymavlink raises assorted errors on garbage
        raise LogError(f"{name}: unreadable MAVLink log ({st.describe(exc)})") from exc
    finally:
        conn.close()


def _autopilot_source(conn: Any, name: str) -> tuple[int, int]:
    """(system, component) of the autopilot; else the sender of the first ATTITUDE."""
    fallback = None
    heartbeats = 0
    while (msg := conn.recv_match(type=["HEARTBEAT", "ATTITUDE"], blocking=False)) is not None:
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if msg.get_type() == "HEARTBEAT":
            if msg.autopilot != MAV_AUTOPILOT_INVALID and src[1] == MAV_COMP_ID_AUTOPILOT1:
                return src
            heartbeats += 1
        elif fallback is None:
            fallback = src
    if fallback is not None:
        logger.warning("%s: no autopilot HEARTBEAT; reading system %d component %d", name,
                       *fallback)
        return fallback
    if heartbeats:
        raise LogError(f"{name}: no autopilot in the log (HEARTBEATs only from GCS or "
                       "companion components, and no ATTITUDE)")
    raise LogError(f"{name}: not a MAVLink telemetry log or DataFlash log "
                   "(no HEARTBEAT or ATTITUDE found)")


def raw_imu_time_s(time_usec: int, ref_s: float) -> float:
    """RAW_IMU time in s, unwrapping an old firmware's 32-bit ``micros()`` against ``ref_s``.

    ``ref_s`` is the boot time of the previous timed message (NaN: none). A wrap is undone only
    when it puts the sample within ``BOOT_JUMP_S`` of it, so a real reboot stays a reboot.
    """
    t = time_usec * 1e-6
    if time_usec < 2**32 and ref_s - t > US32_WRAP_S / 2:
        unwrapped = t + round((ref_s - t) / US32_WRAP_S) * US32_WRAP_S
        if abs(unwrapped - ref_s) < st.BOOT_JUMP_S:
            return unwrapped
    return t


def ground_velocity(vx_cm_s: int, vy_cm_s: int) -> tuple[float, float]:
    """GLOBAL_POSITION_INT vx/vy (cm/s, north/east) -> (speed m/s, course deg in [0, 360), NaN
    when still)."""
    speed = math.hypot(vx_cm_s, vy_cm_s) * 1e-2
    course = math.degrees(math.atan2(vy_cm_s, vx_cm_s)) % 360.0 if speed > 0 else math.nan
    return speed, course


def gps_yaw_deg(yaw_cdeg: int) -> float:
    """GPS_RAW_INT.yaw (cdeg; 0 not configured, 65535 not available, 36000 north) in degrees."""
    if yaw_cdeg == 0 or yaw_cdeg == UINT16_MAX:
        return math.nan
    return (yaw_cdeg % 36000) / 100.0


class _Collector:
    """Rows of one autopilot's messages, in file order."""

    def __init__(self, source: tuple[int, int]) -> None:
        self.source = source
        self.clock = st.BootClock()
        self.counts: Counter[str] = Counter()
        self.mag: dict[str, list[st.MagRow]] = {m: [] for m in MAG_MESSAGES}
        self.attitude: list[st.AttitudeRateRow] = []
        self.gps: list[st.GpsRow] = []
        self.global_position: list[st.GpsRow] = []
        self.params: list[ParamEvent] = []
        self.system_time: list[st.OffsetRow] = []
        self.gps_unix: list[st.OffsetRow] = []
        self.record_time: list[st.OffsetRow] = []
        self.positions: dict[str, list[tuple[float, float]]] = {}
        self.handlers: dict[str, Callable[[Message], None]] = {
            "RAW_IMU": self._raw_imu, "SCALED_IMU2": self._scaled_imu,
            "SCALED_IMU3": self._scaled_imu, "ATTITUDE": self._attitude,
            "GPS_RAW_INT": self._gps_raw_int, "GLOBAL_POSITION_INT": self._global_position_int,
            "SYSTEM_TIME": self._system_time, "PARAM_VALUE": self._param_value,
        }

    def add(self, msg: Message) -> None:
        if (msg.get_srcSystem(), msg.get_srcComponent()) == self.source:
            self.add_own(msg, msg.get_type())

    def add_own(self, msg: Message, mtype: str) -> None:
        """:meth:`add` for a message already known to be of this source and of type ``mtype``
        (the live collector's per-message path)."""
        self.counts[mtype] += 1
        handler = self.handlers.get(mtype)
        if handler is not None:
            handler(msg)
        if mtype in POSITION_FIELDS:
            lat, lon = POSITION_FIELDS[mtype]
            self.positions.setdefault(mtype, []).append((getattr(msg, lat) * 1e-7,
                                                         getattr(msg, lon) * 1e-7))

    def add_rows(self, t_s: Array, arrival_s: float,
                 columns: Mapping[str, tuple[Array, Array]]) -> None:
        """:meth:`add_own` of a run of RAW_IMU, SCALED_IMUn and ATTITUDE rows at once (the live
        link's :class:`~companion.link.framing.RowBlock`): ``t_s`` (n,) their boot times in
        order, none a step back from the last (the caller goes row by row then: a reboot, a
        wrapped clock), ``columns`` by name: the rows' places among the n and their fields."""
        boot, n = self.clock.boot, len(t_s)
        self.clock.t_s = float(t_s[-1])
        self.record_time.extend(zip([boot] * n, (arrival_s - t_s).tolist()))
        for name, (at, rows) in columns.items():
            self.counts[name] += len(at)
            fields = ATTITUDE_FIELDS if name == "ATTITUDE" else ("xmag", "ymag", "zmag")
            added = zip(t_s[at].tolist(), [boot] * len(at), *(rows[f].tolist() for f in fields))
            (self.attitude if name == "ATTITUDE" else self.mag[name]).extend(added)

    def _tick(self, msg: Message, t_s: float) -> int:
        boot = self.clock.tick(t_s)
        self.record_time.append((boot, msg._timestamp - t_s))
        return boot

    def _raw_imu(self, msg: Message) -> None:
        t = raw_imu_time_s(msg.time_usec, self.clock.t_s)
        self.mag["RAW_IMU"].append((t, self._tick(msg, t), msg.xmag, msg.ymag, msg.zmag))

    def _scaled_imu(self, msg: Message) -> None:
        t = msg.time_boot_ms * 1e-3
        self.mag[msg.get_type()].append((t, self._tick(msg, t), msg.xmag, msg.ymag, msg.zmag))

    def _attitude(self, msg: Message) -> None:
        t = msg.time_boot_ms * 1e-3
        self.attitude.append((t, self._tick(msg, t), msg.roll, msg.pitch, msg.yaw,
                              msg.rollspeed, msg.pitchspeed, msg.yawspeed))

    def _gps_raw_int(self, msg: Message) -> None:
        us = msg.time_usec
        if us >= UNIX_US_MIN:  # not ArduPilot: a UNIX time; place it by file order
            if math.isfinite(self.clock.t_s):
                self.gps_unix.append((self.clock.boot, us * 1e-6 - self.clock.t_s))
            t = self.clock.t_s
        else:
            t = us * 1e-6 if us > 0 else self.clock.t_s
        nan = math.nan
        self.gps.append((
            t, self.clock.boot, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3, msg.fix_type,
            nan if msg.vel == UINT16_MAX else msg.vel * 1e-2,
            nan if msg.cog == UINT16_MAX else msg.cog * 1e-2,
            gps_yaw_deg(getattr(msg, "yaw", 0)),  # MAVLink 2 extension
        ))

    def _global_position_int(self, msg: Message) -> None:
        t = msg.time_boot_ms * 1e-3
        boot = self._tick(msg, t)
        has_position = msg.lat != 0 or msg.lon != 0
        speed, course = ground_velocity(msg.vx, msg.vy)
        self.global_position.append((t, boot, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3,
                                     3 if has_position else 0, speed, course, math.nan))

    def _system_time(self, msg: Message) -> None:
        t = msg.time_boot_ms * 1e-3
        boot = self._tick(msg, t)
        if msg.time_unix_usec != 0:
            self.system_time.append((boot, msg.time_unix_usec * 1e-6 - t))

    def _param_value(self, msg: Message) -> None:
        self.params.append(ParamEvent(t_s=self.clock.t_s, boot=self.clock.boot,
                                      name=msg.param_id, value=float(msg.param_value)))

    def log_data(self, path: str) -> LogData:
        return log_data(path, mag=self.mag, attitude=self.attitude, gps=self.gps,
                        global_position=self.global_position, params=self.params,
                        system_time=self.system_time, gps_unix=self.gps_unix,
                        record_time=self.record_time, counts=self.counts,
                        positions={k: tuple(np.array(v, np.float64).reshape(-1, 2).T)
                                   for k, v in self.positions.items()})


def log_data(path: str, *, mag: Mapping[str, Sequence[st.MagRow] | Array],
             attitude: Sequence[st.AttitudeRateRow] | Array, gps: Sequence[st.GpsRow] | Array,
             global_position: Sequence[st.GpsRow] | Array, params: Sequence[ParamEvent],
             system_time: Sequence[st.OffsetRow] | Array,
             gps_unix: Sequence[st.OffsetRow] | Array,
             record_time: Sequence[st.OffsetRow] | Array, counts: Mapping[str, int],
             positions: Mapping[str, tuple[Array, Array]] | None = None) -> LogData:
    """:class:`LogData` from a tlog's rows, shared by this reader and
    :mod:`companion.sources.fasttlog`: rows are lists of tuples or N×width float arrays, in
    file order (``mag`` keyed by message name, rows as :data:`_streams.MagRow`, ...);
    ``positions``: latitudes and longitudes (deg) of the :data:`POSITION_FIELDS` messages."""
    mags = (st.mag_stream(index, name, mag.get(name, ())) for name, index in MAG_MESSAGES.items())
    offset, offset_source = math.nan, "none"
    for rows, source in ((system_time, "SYSTEM_TIME"), (gps_unix, "GPS"), (record_time, "tlog")):
        if len(rows):
            offset, offset_source = st.unix_offset_s(rows), source
            break
    return LogData(
        path=path, kind="tlog",
        mags=tuple(m for m in mags if m is not None),
        attitude=st.attitude_stream(attitude),
        gps=st.gps_stream(gps if len(gps) else global_position),
        param_events=tuple(params),
        unix_offset_s=offset, unix_offset_source=offset_source,
        counts=dict(counts), position=st.fallback_position(dict(positions or {})),
        log_format="MAVLink telemetry log (.tlog)",
    )


def is_tlog(head: bytes) -> bool:
    """Whether a file's first bytes look like a tlog record (timestamp, then a packet marker)."""
    return len(head) > 8 and head[8] in (0xFD, 0xFE)

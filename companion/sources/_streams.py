"""What the log readers share: the boot clock, stream assembly from rows, clock offsets.

Readers walk a log once in file order and append one tuple per message (plain lists: cheap);
the arrays of :mod:`companion.sources` are built here at the end.

Boot segments: ``boot`` starts at 0 and goes up by one when a timed message's boot time is
more than ``BOOT_JUMP_S`` earlier than the previous timed message's (the autopilot rebooted).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from companion import frames
from companion.sources import Array, AttitudeStream, GpsStream, IntArray, MagStream

BOOT_JUMP_S = 1.0
GPS_EPOCH_UNIX_S = 315_964_800  # 1980-01-06T00:00:00Z
GPS_LEAP_S = 18  # GPS time - UTC since 2017-01-01 (older logs are off by 1-2 s)
WEEK_S = 604_800

MagRow = tuple[float, int, float, float, float]  # t_s, boot, x, y, z (mG)
AttitudeRow = tuple[float, int, float, float, float]  # t_s, boot, roll, pitch, yaw
# t_s, boot, roll, pitch, yaw, p, q, r (body rates, rad/s)
AttitudeRateRow = tuple[float, int, float, float, float, float, float, float]
# t_s, boot, lat_deg, lon_deg, alt_m, fix_type, speed_m_s, course_deg, yaw_deg
GpsRow = tuple[float, int, float, float, float, int, float, float, float]
OffsetRow = tuple[int, float]  # boot, unix_s - t_s


class BootClock:
    """Boot index and boot time (s) of the latest timed message, in file order."""

    def __init__(self) -> None:
        self.boot = 0
        self.t_s = math.nan  # nothing timed yet

    def tick(self, t_s: float) -> int:
        """Record a timed message; return its boot index."""
        if t_s < self.t_s - BOOT_JUMP_S:  # False while t_s is NaN
            self.boot += 1
        self.t_s = t_s
        return self.boot


def boot_indices(t_s: Array) -> IntArray:
    """:class:`BootClock` over a whole run of timed messages at once: the boot index of each
    (``t_s`` in file order, no NaN)."""
    t = np.asarray(t_s, dtype=np.float64)
    jumps = t[1:] < t[:-1] - BOOT_JUMP_S
    return np.concatenate([np.zeros(min(len(t), 1), np.int64), np.cumsum(jumps, dtype=np.int64)])


def _table(rows: Sequence[tuple[float, ...]] | Array, width: int) -> Array:
    return np.array(rows, dtype=np.float64).reshape(-1, width)


def mag_stream(index: int, message: str, rows: Sequence[MagRow] | Array) -> MagStream | None:
    """A compass stream from its rows; rows with an all-zero field (no compass) are dropped."""
    a = _table(rows, 5)
    a = a[np.any(a[:, 2:5] != 0.0, axis=1)]
    if len(a) == 0:
        return None
    return MagStream(index=index, message=message, t_s=a[:, 0].copy(),
                     boot=a[:, 1].astype(np.int64), field_mG=a[:, 2:5].copy())


def attitude_stream(rows: Sequence[AttitudeRow] | Array, *,
                    degrees: bool = False) -> AttitudeStream:
    """Attitude from rows in radians, or in degrees (then yaw is wrapped to [-pi, pi) as
    MAVLink ATTITUDE has it; radians are kept as the vehicle sent them). Rows of 8 carry the
    body rates p, q, r (rad/s) after the angles (:data:`AttitudeRateRow`)."""
    width = 8 if len(rows) and len(rows[0]) == 8 else 5
    a = _table(rows, width)
    angles = a[:, 2:5].copy()
    if degrees:
        angles = np.radians(angles)
        angles[:, 2] = frames.wrap_pi(angles[:, 2])
    return AttitudeStream(t_s=a[:, 0].copy(), boot=a[:, 1].astype(np.int64),
                          roll_rad=angles[:, 0].copy(), pitch_rad=angles[:, 1].copy(),
                          yaw_rad=angles[:, 2].copy(),
                          rates_rad_s=a[:, 5:8].copy() if width == 8 else None)


def gps_stream(rows: Sequence[GpsRow] | Array) -> GpsStream:
    a = _table(rows, 9)
    return GpsStream(t_s=a[:, 0].copy(), boot=a[:, 1].astype(np.int64),
                     lat_deg=a[:, 2].copy(), lon_deg=a[:, 3].copy(), alt_m=a[:, 4].copy(),
                     fix_type=a[:, 5].astype(np.int64), speed_m_s=a[:, 6].copy(),
                     course_deg=a[:, 7].copy(), yaw_deg=a[:, 8].copy())


def unix_offset_s(rows: Sequence[OffsetRow] | Array) -> float:
    """Median of (unix - boot time) over the boot segment with the most samples (NaN if none).

    The offset changes at every reboot and :class:`LogData` holds one, so it is taken from the
    best-covered boot (ties: the earliest).
    """
    if len(rows) == 0:
        return math.nan
    a = _table(rows, 2)
    boots, n = np.unique(a[:, 0], return_counts=True)
    best = boots[np.argmax(n)]
    return float(np.median(a[a[:, 0] == best, 1]))


# records that give a position without a GPS fix, most trusted first: the home and the EKF's
# origin (set once, from GPS or by the ground station), then the EKF's own estimate, which
# without GPS is dead reckoning from anywhere (0, 0 included): taken only when it holds still
POSITION_ORIGINS = ("HOME_POSITION", "ORGN", "GPS_GLOBAL_ORIGIN")
POSITION_ESTIMATES = ("GLOBAL_POSITION_INT", "POS", "AHRS2", "AHR2", "AHRS3")
POSITION_SOURCES = (*POSITION_ORIGINS, *POSITION_ESTIMATES)
STEADY_SPREAD_DEG = 0.1  # an estimate whose records span more is drifting, not a position
STEADY_MIN_RECORDS = 10


def _on_globe(lat: Array, lon: Array) -> NDArray[np.bool_]:
    ok = np.isfinite(lat) & np.isfinite(lon) & (np.abs(lat) <= 90) & (np.abs(lon) <= 180)
    return ok & ((lat != 0) | (lon != 0))


def fallback_position(found: dict[str, tuple[Array, Array]]) -> tuple[float, float, str] | None:
    """A fixed position from the records that give one (source message -> lat_deg, lon_deg in
    file order): the first of an origin's, else the median of an estimate's that stays within
    STEADY_SPREAD_DEG; the most trusted source first (:data:`POSITION_SOURCES`)."""
    for source in POSITION_SOURCES:
        if source not in found:
            continue
        lat, lon = (np.asarray(a, np.float64) for a in found[source])
        ok = _on_globe(lat, lon)
        lat, lon = lat[ok], lon[ok]
        if source in POSITION_ORIGINS and len(lat):
            return float(lat[0]), float(lon[0]), source
        if len(lat) >= STEADY_MIN_RECORDS and max(np.ptp(lat), np.ptp(lon)) <= STEADY_SPREAD_DEG:
            return float(np.median(lat)), float(np.median(lon)), source
    return None


def describe(exc: BaseException) -> str:
    """An exception as one short line, for a LogError about a damaged file."""
    lines = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {lines[0]}" if lines else type(exc).__name__


def gps_unix_s(week: int, week_ms: float) -> float:
    """UNIX time (UTC) of a GPS week and milliseconds of week."""
    return GPS_EPOCH_UNIX_S + week * WEEK_S + week_ms * 1e-3 - GPS_LEAP_S

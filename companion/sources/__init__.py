"""Recorded logs -> :class:`LogData` (streams on the autopilot's boot clock).

Every reader returns the same shape, so the pipeline never knows where samples came from.
Times are seconds on the autopilot's boot clock; ``boot`` counts reboots seen in the file
(it increases by one each time the boot clock jumps backwards), so (boot, t_s) orders samples.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

Array = NDArray[np.float64]
IntArray = NDArray[np.int64]


class LogError(ValueError):
    """A log that cannot be used; the message says what is missing or wrong, in one line."""

    @classmethod
    def from_os_error(cls, path: object, exc: OSError, kind: str = "a log file") -> "LogError":
        """One line for a file that cannot be opened or read."""
        if isinstance(exc, FileNotFoundError):
            return cls(f"{path}: file not found")
        if isinstance(exc, IsADirectoryError):
            return cls(f"{path}: is a directory, not {kind}")
        return cls(f"{path}: cannot read ({exc.strerror or exc})")


@dataclass(frozen=True, eq=False)
class MagStream:
    """One compass as the vehicle published it (after its COMPASS_* correction)."""

    index: int  # 1, 2, 3 (ArduPilot compass number)
    message: str  # "RAW_IMU", "SCALED_IMU2", "SCALED_IMU3" or "MAG[i]"
    t_s: Array  # (N,) boot clock
    boot: IntArray  # (N,)
    field_mG: Array  # (N, 3) body FRD, as published


@dataclass(frozen=True, eq=False)
class AttitudeStream:
    t_s: Array  # (N,)
    boot: IntArray  # (N,)
    roll_rad: Array
    pitch_rad: Array
    yaw_rad: Array  # as the vehicle reports it (true heading from its EKF), wrapped
    rates_rad_s: Array | None = None  # (N, 3) body rates p, q, r (ATTITUDE rollspeed,
    # pitchspeed, yawspeed); None where the log has none (DataFlash ATT)


@dataclass(frozen=True, eq=False)
class GpsStream:
    t_s: Array  # (N,)
    boot: IntArray
    lat_deg: Array
    lon_deg: Array
    alt_m: Array
    fix_type: IntArray  # GPS_FIX_TYPE (>= 3: 3D fix)
    speed_m_s: Array  # ground speed
    course_deg: Array  # course over ground
    yaw_deg: Array  # dual-antenna GPS yaw, NaN where not available


@dataclass(frozen=True)
class ParamEvent:
    t_s: float  # boot clock of the last timed message before it (NaN when none)
    boot: int
    name: str
    value: float


@dataclass(frozen=True, eq=False)
class LogData:
    path: str
    kind: str  # "tlog" or "bin"
    mags: tuple[MagStream, ...]
    attitude: AttitudeStream
    gps: GpsStream
    param_events: tuple[ParamEvent, ...]
    unix_offset_s: float  # unix time = t_s + unix_offset_s (NaN when the log has no clock)
    unix_offset_source: str  # "SYSTEM_TIME", "GPS", "tlog", or "none"
    counts: dict[str, int] = field(default_factory=dict)  # messages read, by type
    # where the log has no GPS fix: a fixed position from another record (home, the EKF's
    # origin, its estimate; companion.sources._streams.POSITION_SOURCES), else None
    position: "tuple[float, float, str] | None" = None  # lat_deg, lon_deg, source message
    log_format: str = ""  # what was recognised, e.g. "DataFlash .bin, TimeMS era (before 3.3)"
    firmware: str = ""  # the vehicle's own words where the log has them ("ArduCopter V3.2.1")

    @property
    def params(self) -> dict[str, float]:
        """Last value of every parameter seen in the log."""
        return {e.name: e.value for e in self.param_events}

"""Synthetic tlogs written with pymavlink, laid out as MAVProxy writes them: each record is an
8-byte big-endian UNIX time in µs followed by one MAVLink packet (MAVLink 2, or 1 if asked).

``write_ship_tlog`` writes a small ArduPilot-like session (10 Hz ticks) and returns what the
autopilot sent, so a test can compare a reader's output with the truth.
"""

from __future__ import annotations

import math
import os
import random
import struct
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO, Self

import numpy as np

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v10 import ardupilotmega as mavlink1
from pymavlink.dialects.v20 import ardupilotmega as mavlink

AUTOPILOT = (1, 1)
GCS = (255, 190)  # MAVProxy's default
COMPANION = (1, 191)  # MAV_COMP_ID_ONBOARD_COMPUTER

encode = mavlink.MAVLink(None)  # message constructors: encode.raw_imu_encode(...)


class TlogWriter:
    """Packs messages from any (system, component) into a tlog; one sequence per sender.

    With ``mavlink1`` packets are MAVLink 1 with the base fields only, as an autopilot sends
    them on a MAVLink 1 channel (no extension fields such as GPS_RAW_INT.yaw). With
    ``signing_key`` (32 bytes) the MAVLink 2 packets of every sender are signed (pymavlink's
    signing: incompat flag 1 and a 13-byte signature after the CRC).
    """

    def __init__(self, path: str | os.PathLike[str], *, mavlink1: bool = False,
                 signing_key: bytes | None = None) -> None:
        self.path = Path(path)
        self.mavlink1 = mavlink1
        self.signing_key = signing_key
        self._file: BinaryIO = self.path.open("wb")
        self._senders: dict[tuple[int, int], Any] = {}

    def write(self, t_unix_s: float, msg: Any, source: tuple[int, int] = AUTOPILOT) -> None:
        protocol = mavlink1 if self.mavlink1 else mavlink
        sender = self._senders.get(source)
        if sender is None:
            sender = self._senders[source] = protocol.MAVLink(None, *source)
            if self.signing_key is not None and not self.mavlink1:
                sender.signing.secret_key = self.signing_key
                sender.signing.sign_outgoing = True
                sender.signing.timestamp = round(t_unix_s * 1e5)  # 10 µs units
        if self.mavlink1:
            v1 = getattr(mavlink1, type(msg).__name__)
            # char fields keep their bytes in _<name>_raw; the attribute is the decoded str
            msg = v1(*(getattr(msg, f"_{name}_raw", getattr(msg, name))
                       for name in v1.fieldnames))
        packet = msg.pack(sender)
        sender.seq = (sender.seq + 1) % 256
        self._file.write(struct.pack(">Q", round(t_unix_s * 1e6)) + packet)

    def write_bytes(self, data: bytes) -> None:
        self._file.write(data)

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


@dataclass
class Truth:
    """What the autopilot sent, as a reader should return it."""

    path: Path
    mag_t_s: dict[int, list[float]] = field(default_factory=dict)
    mag_boot: dict[int, list[int]] = field(default_factory=dict)
    mag_mG: dict[int, list[tuple[int, int, int]]] = field(default_factory=dict)
    att_t_s: list[float] = field(default_factory=list)
    att_boot: list[int] = field(default_factory=list)
    att_rad: list[tuple[float, float, float]] = field(default_factory=list)  # float32 values
    gps_t_s: list[float] = field(default_factory=list)
    gps_boot: list[int] = field(default_factory=list)
    gps: list[dict[str, float]] = field(default_factory=list)
    params: list[tuple[float, int, str, float]] = field(default_factory=list)
    system_time_offsets_s: dict[int, float] = field(default_factory=dict)  # boot -> unix - boot
    counts: Counter[str] = field(default_factory=Counter)

    def array(self, name: str, key: int | None = None) -> np.ndarray:
        value = getattr(self, name)
        return np.asarray(value if key is None else value[key], dtype=float)


def pack_counted(mav: Any, msg: Any) -> bytes:
    """``msg`` packed by ``mav`` with its sequence number, then the number moved on, as
    ``MAVLink.send`` does (``pack`` alone leaves it)."""
    frame = msg.pack(mav)
    mav.seq = (mav.seq + 1) % 256
    return frame


def _f32(x: float) -> float:
    return float(np.float32(x))


def write_ship_tlog(
    path: str | os.PathLike[str], *,
    ticks: int = 60,
    boot0_ms: int = 120_000,
    unix0_s: float = 1_750_000_000.0,
    latency_s: float = 0.015,
    compass2: str | None = "real",  # "real", "zero" (no second compass) or None (not sent)
    compass3: bool = False,
    omit: frozenset[str] = frozenset(),
    system_time: bool = True,
    global_position: bool = False,
    reboot_at: int | None = None,  # tick at which the boot clock restarts
    reboot_boot0_ms: int = 4_000,
    raw_imu_32bit: bool = False,  # RAW_IMU.time_usec as old firmware's wrapping micros()
    gcs: bool = False,
    companion: bool = False,
    garbage: bool = False,  # random bytes after every 7th record
    mavlink1: bool = False,
    signing_key: bytes | None = None,  # sign the MAVLink 2 packets of every sender
    param_change_at: int = 30,
    seed: int = 1,
) -> Truth:
    """A 10 Hz session of an ArduPilot boat; returns the truth of what the autopilot sent."""
    rng = np.random.default_rng(seed)
    junk = random.Random(seed)
    truth = Truth(Path(path))
    last_timed_s = math.nan  # boot time of the autopilot's latest timed message
    boot, boot_tick, boot_t0_ms = 0, 0, boot0_ms  # the boot clock restarts at a reboot

    with TlogWriter(path, mavlink1=mavlink1, signing_key=signing_key) as w:
        records = 0

        def send(t_unix: float, msg: Any, source: tuple[int, int] = AUTOPILOT) -> None:
            nonlocal records
            w.write(t_unix, msg, source)
            records += 1
            if source == AUTOPILOT:
                truth.counts[msg.get_type()] += 1
            if garbage and records % 7 == 0:
                w.write_bytes(bytes(junk.randrange(256) for _ in range(junk.randrange(1, 40))))

        def timed(t_s: float) -> None:
            nonlocal last_timed_s
            last_timed_s = t_s

        def param(t_unix: float, name: str, value: float) -> None:
            send(t_unix, encode.param_value_encode(name.encode(), value,
                                                   mavlink.MAV_PARAM_TYPE_REAL32, 900, 5))
            truth.params.append((last_timed_s, boot, name, _f32(value)))

        t_first = unix0_s + latency_s
        if gcs:  # the GCS speaks first
            send(t_first - 0.01, encode.heartbeat_encode(
                mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0), GCS)
        if companion:  # says "generic autopilot" from component 191: not the autopilot
            send(t_first - 0.005, encode.heartbeat_encode(
                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_GENERIC, 0, 0, 0),
                COMPANION)
        send(t_first, encode.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                              mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 81, 0, 4))
        param(t_first, "COMPASS_USE", 1.0)  # before any timed message: NaN time

        for k in range(ticks):
            if k == reboot_at:
                boot, boot_tick, boot_t0_ms = boot + 1, k, reboot_boot0_ms
            boot_ms = boot_t0_ms + 100 * (k - boot_tick)
            t_unix = unix0_s + 0.1 * k + latency_s  # tlog record time: received after sending
            if k % 10 == 0 and k > 0:
                send(t_unix, encode.heartbeat_encode(mavlink.MAV_TYPE_SURFACE_BOAT,
                                                     mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA, 81, 0, 4))
            mags = {1: "RAW_IMU", 2: "SCALED_IMU2" if compass2 else None,
                    3: "SCALED_IMU3" if compass3 else None}
            for index, mtype in mags.items():
                if mtype is None or mtype in omit:
                    continue
                x, y, z = (int(v) for v in rng.integers(-600, 600, 3))
                xyz = (0, 0, 0) if index == 2 and compass2 == "zero" else (x, y, z)
                if mtype == "RAW_IMU":
                    us = boot_ms * 1000 + 250
                    t_s = us * 1e-6
                    msg = encode.raw_imu_encode(us % 2**32 if raw_imu_32bit else us,
                                                10, 20, 1000, 1, 2, 3, *xyz)
                else:
                    t_s = boot_ms * 1e-3
                    make = encode.scaled_imu2_encode if index == 2 else encode.scaled_imu3_encode
                    msg = make(boot_ms, 10, 20, 1000, 1, 2, 3, *xyz)
                send(t_unix, msg)
                timed(t_s)
                if xyz != (0, 0, 0):
                    truth.mag_t_s.setdefault(index, []).append(t_s)
                    truth.mag_boot.setdefault(index, []).append(boot)
                    truth.mag_mG.setdefault(index, []).append(xyz)
            if "ATTITUDE" not in omit:
                roll, pitch = 0.3 * math.sin(0.4 * k), 0.1 * math.cos(0.3 * k)
                yaw = (0.2 * k + math.pi) % (2 * math.pi) - math.pi
                send(t_unix, encode.attitude_encode(boot_ms + 2, roll, pitch, yaw, 0, 0, 0))
                timed((boot_ms + 2) * 1e-3)
                truth.att_t_s.append((boot_ms + 2) * 1e-3)
                truth.att_boot.append(boot)
                truth.att_rad.append((_f32(roll), _f32(pitch), _f32(yaw)))
            if companion:  # someone else's attitude, on the same system
                send(t_unix, encode.attitude_encode(boot_ms, 1.0, 1.0, 1.0, 0, 0, 0), COMPANION)
            if k % 2 == 0 and "GPS_RAW_INT" not in omit:
                lat_e7, lon_e7 = 599_000_000 + 37 * k, 107_000_000 - 11 * k
                yaw_cd = (0, 36000, 9050, 65535)[(k // 2) % 4]
                fix_ms = boot_ms - 40 if k > 0 else 0  # 0: no fix yet -> file-order time
                send(t_unix, encode.gps_raw_int_encode(
                    fix_ms * 1000, 3, lat_e7, lon_e7, 12_345 + k, 120, 200, 512, 4_500 + k,
                    12, yaw=yaw_cd))
                truth.gps_t_s.append(fix_ms * 1e-3 if k > 0 else last_timed_s)
                truth.gps_boot.append(boot)
                yaw_deg = {0: math.nan, 36000: 0.0, 9050: 90.5, 65535: math.nan}[yaw_cd]
                truth.gps.append({
                    "lat_deg": lat_e7 * 1e-7, "lon_deg": lon_e7 * 1e-7,
                    "alt_m": (12_345 + k) * 1e-3, "fix_type": 3, "speed_m_s": 5.12,
                    "course_deg": (4_500 + k) * 1e-2,
                    "yaw_deg": math.nan if mavlink1 else yaw_deg})
            if global_position:
                send(t_unix, encode.global_position_int_encode(
                    boot_ms, 599_000_000, 107_000_000, 5_000, 100, 300, 400, 0, 65535))
                timed(boot_ms * 1e-3)
            if k % 10 == 5 and system_time:
                unix_us = round((unix0_s + 0.1 * k) * 1e6)
                send(t_unix, encode.system_time_encode(unix_us, boot_ms))
                timed(boot_ms * 1e-3)
                truth.system_time_offsets_s[boot] = unix_us * 1e-6 - boot_ms * 1e-3
            if gcs and k % 10 == 5:  # MAVProxy sends its own clock, and sets a parameter
                send(t_unix, encode.system_time_encode(round(t_unix * 1e6) + 7_000_000, 999),
                     GCS)
                send(t_unix, encode.param_set_encode(1, 1, b"COMPASS_OFS_Y", 99.0,
                                                     mavlink.MAV_PARAM_TYPE_REAL32), GCS)
            if k == 1:
                param(t_unix, "COMPASS_OFS_X", 10.5)
            if k == param_change_at:
                param(t_unix, "COMPASS_OFS_X", 20.25)
    return truth

"""Align magnetometer, attitude and position streams into per-compass sample arrays.

For every magnetometer sample: the reference attitude interpolated on the boot clock (yaw
unwrapped; samples inside gaps of the attitude stream are rejected and counted), the position,
the World Magnetic Model field there, and the raw field recovered by undoing the COMPASS_*
correction that was in effect when the vehicle published it. Bad input (NaN, saturated or
frozen fields, attitude jumps, time going backwards, reboots, damaged GPS fixes) is found by
:mod:`companion.quality`, left out and counted (``rejected``, ``quality``).

Parameters in a log arrive as PARAM_VALUE / PARM events. A parameter's first logged value is
taken as its value from the start of the log (a GCS fetches parameters after the streams start);
later changes take effect at their time, except the custom rotations (CUST_ROT*), which
ArduPilot reads at boot (AP_CustomRotations); COMPASS_ORIENTn itself is read every sample.

Published fields are int16 that ArduPilot truncated toward zero (a C float-to-int conversion):
:func:`companion.ardupilot.dequantise` puts each back in the middle of its 1 mG interval.
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion import ardupilot, geomag, quality
from companion.insufficient import NoDate, NoPosition
from companion.quality import SampleQuality
from companion.sources import AttitudeStream, GpsStream, LogData, LogError, MagStream

Array = NDArray[np.float64]
DEFAULT_MAX_GAP_S = 0.25
BOOT_KEY_S = 1e9  # (boot, t_s) -> one sortable number


def is_boot_param(name: str) -> bool:
    """Read by ArduPilot at boot only: the custom rotations."""
    return name.startswith("CUST_ROT")


def _compass_param(name: str, index: int) -> bool:
    n = ardupilot.names(index)
    return any(name.startswith(n[k]) for k in ("ofs", "dia", "odi")) or name in (
        n["scale"], n["orient"], n["external"], "AHRS_ORIENTATION") or is_boot_param(name)


@dataclass(frozen=True, eq=False)
class CompassSamples:
    """Aligned samples of one compass (N rows)."""

    index: int
    message: str
    t_s: Array  # (N,) boot clock
    boot: NDArray[np.int64]
    published_mG: Array  # (N, 3) what the vehicle published (its correction applied)
    raw_mG: Array  # (N, 3) correction undone, body-aligned frame of the current orientation
    roll_rad: Array  # (N,) reference attitude at the sample
    pitch_rad: Array
    yaw_rad: Array  # (N,) unwrapped
    lat_deg: Array
    lon_deg: Array
    field_ned_mG: Array  # (N, 3) World Magnetic Model
    rejected: dict[str, int] = field(default_factory=dict)
    lag: Any = None  # estimation.lag.LagEstimate the attitude was aligned with, if estimated
    quality: SampleQuality = field(default_factory=SampleQuality)  # bad input found, by kind

    def __len__(self) -> int:
        return len(self.t_s)


def _keys(boot: NDArray[np.int64], t_s: Array) -> Array:
    return boot * BOOT_KEY_S + t_s


def interpolate(t_src: Array, boot_src: NDArray[np.int64], values: Array, t: Array,
                boot: NDArray[np.int64], max_gap_s: float) -> tuple[Array, NDArray[np.bool_]]:
    """Linear interpolation of ``values`` (M, K) to times ``t`` (N,) within each boot; a sample
    is valid only if the two neighbours it falls between are at most ``max_gap_s`` apart."""
    out = np.full((len(t), values.shape[1]), np.nan)
    ok = np.zeros(len(t), dtype=bool)
    src_rows = dict(quality.rows_by_value(boot_src))
    for b, dst in quality.rows_by_value(boot):
        src = src_rows.get(b)
        ts, vs = (t_src[src], values[src]) if src is not None else (t_src[:0], values[:0])
        if len(ts) < 2:
            continue
        td = t[dst]
        hi = np.clip(np.searchsorted(ts, td, side="right"), 1, len(ts) - 1)
        lo = hi - 1
        valid = (td >= ts[0]) & (td <= ts[-1]) & (ts[hi] - ts[lo] <= max_gap_s)
        frac = np.clip((td - ts[lo]) / np.maximum(ts[hi] - ts[lo], 1e-9), 0.0, 1.0)
        out[dst] = vs[lo] + (vs[hi] - vs[lo]) * frac[:, None]
        ok[dst] = valid
    return out, ok


def crosses(t_src: Array, boot_src: NDArray[np.int64], breaks: NDArray[np.bool_], t: Array,
            boot: NDArray[np.int64]) -> NDArray[np.bool_]:
    """Whether each time ``t`` falls in a step of the source (from row m to the next row of
    its boot) that ``breaks`` (M,) marks."""
    out = np.zeros(len(t), dtype=bool)
    src_rows = dict(quality.rows_by_value(boot_src))
    for b, dst in quality.rows_by_value(boot):
        src = src_rows.get(b)
        ts = t_src[src] if src is not None else t_src[:0]
        if len(ts) < 2:
            continue
        hi = np.clip(np.searchsorted(ts, t[dst], side="right"), 1, len(ts) - 1)
        out[dst] = breaks[src][hi - 1]
    return out


@dataclass(frozen=True, eq=False)
class _Attitude:
    """An attitude stream ready to interpolate: its :func:`quality.attitude_quality`, and the
    rows it keeps with the yaw unwrapped per boot."""

    quality: quality.AttitudeQuality
    t_s: Array
    boot: NDArray[np.int64]
    rpy_rad: Array  # (M, 3)
    jump_after: NDArray[np.bool_]
    rpy_rate_rad_s: Array | None = None  # (M, 3) Euler angle rates, from the body rates


def euler_rates(rpy_rad: Array, pqr_rad_s: Array) -> Array:
    """(M, 3) rates of roll, pitch, yaw (ZYX Euler angles) from body rates p, q, r:
    φ' = p + (q sin φ + r cos φ) tan θ, θ' = q cos φ − r sin φ, ψ' = (q sin φ + r cos φ)/cos θ."""
    phi, theta = rpy_rad[:, 0], rpy_rad[:, 1]
    p, q, r = pqr_rad_s.T
    qr = q * np.sin(phi) + r * np.cos(phi)
    return np.stack([p + qr * np.tan(theta), q * np.cos(phi) - r * np.sin(phi),
                     qr / np.cos(theta)], axis=1)


# Alignment of a sparse attitude stream (telemetry at 1-4 Hz, its median step longer than
# ``max_gap_s``; a dense stream's occasional gaps stay left out, as a link loss or a reboot
# makes them): a magnetometer sample between two
# attitude samples further apart than the gap always taken (``max_gap_s``) is still aligned when
# the interpolation's estimated error is at most ALIGN_MAX_ERROR_DEG on every angle, up to
# ALIGN_MAX_GAP_S (a ship rolls with a period of several seconds). With the attitude's own rates
# (ATTITUDE rollspeed...) the interpolation over such a gap is cubic Hermite and its error is estimated from how
# far the rates disagree with the step (the trapezoid rule's residual, /8); without them it is
# linear and its error h²|θ''|/8, with θ'' from the divided differences of the neighbours.
ALIGN_MAX_GAP_S = 2.0
ALIGN_MAX_ERROR_DEG = 0.2


def _across_gaps(a: _Attitude, src: slice | NDArray[np.bool_], ts: Array, ys: Array,
                 lo: NDArray[np.intp], hi: NDArray[np.intp], s: Array
                 ) -> tuple[Array, NDArray[np.bool_]]:
    """(roll, pitch, yaw) over gaps wider than the gap always taken, and whether the estimated
    interpolation error is within ALIGN_MAX_ERROR_DEG (see above)."""
    h = (ts[hi] - ts[lo])[:, None]
    dy = ys[hi] - ys[lo]
    rates = None if a.rpy_rate_rad_s is None else a.rpy_rate_rad_s[src]
    if rates is not None and np.all(np.isfinite(rates)):
        m0, m1 = rates[lo], rates[hi]
        y = (ys[lo] * (2 * s**3 - 3 * s**2 + 1) + m0 * h * (s**3 - 2 * s**2 + s)
             + ys[hi] * (-2 * s**3 + 3 * s**2) + m1 * h * (s**3 - s**2))
        err = np.abs(dy - h * (m0 + m1) / 2.0) / 8.0
    else:
        y = ys[lo] + dy * s
        curv = np.zeros_like(ys)  # |θ''| at each source row from its neighbours
        if len(ts) >= 3:
            d1 = np.diff(ys, axis=0) / np.maximum(np.diff(ts), 1e-9)[:, None]
            c = 2.0 * np.abs(np.diff(d1, axis=0)) / np.maximum(ts[2:] - ts[:-2], 1e-9)[:, None]
            curv[1:-1] = c
            curv[0], curv[-1] = c[0], c[-1]
        err = h**2 * np.maximum(curv[lo], curv[hi]) / 8.0
    return y, np.all(err <= np.radians(ALIGN_MAX_ERROR_DEG), axis=1)


def _sparse_attitude_at(a: _Attitude, t: Array, boot: NDArray[np.int64], max_gap_s: float,
                        sparse_ok: bool = True) -> tuple[Array, NDArray[np.bool_]]:
    """(roll, pitch, yaw) (N, 3) at ``t`` and validity, for gaps up to ALIGN_MAX_GAP_S judged
    by the estimated interpolation error (see above); gaps up to ``max_gap_s`` always valid."""
    out = np.full((len(t), 3), np.nan)
    ok = np.zeros(len(t), dtype=bool)
    src_rows = dict(quality.rows_by_value(a.boot))
    for b, dst in quality.rows_by_value(boot):
        src = src_rows.get(b)
        if src is None:
            continue
        ts, ys = a.t_s[src], a.rpy_rad[src]
        if len(ts) < 2:
            continue
        td = t[dst]
        hi = np.clip(np.searchsorted(ts, td, side="right"), 1, len(ts) - 1)
        lo = hi - 1
        h = ts[hi] - ts[lo]
        s = np.clip((td - ts[lo]) / np.maximum(h, 1e-9), 0.0, 1.0)[:, None]
        dy = ys[hi] - ys[lo]
        y = ys[lo] + dy * s  # linear within max_gap_s, as always
        inside = (td >= ts[0]) & (td <= ts[-1])
        valid = inside & (h <= max_gap_s)
        wide = (h > max_gap_s) & (h <= ALIGN_MAX_GAP_S) & inside
        if sparse_ok and wide.any() and float(np.median(np.diff(ts))) > max_gap_s:
            y[wide], good = _across_gaps(a, src, ts, ys, lo[wide], hi[wide], s[wide])
            valid[wide] = good
        out[dst] = y
        ok[dst] = valid
    return out, ok


_ATTITUDE: "weakref.WeakKeyDictionary[AttitudeStream, _Attitude]" = weakref.WeakKeyDictionary()


def _attitude(att: AttitudeStream) -> _Attitude:
    """Once per stream: every compass and every pass of the lag estimate aligns against the
    same attitude."""
    ready = _ATTITUDE.get(att)
    if ready is None:
        aq = quality.attitude_quality(att.t_s, att.boot, att.roll_rad, att.pitch_rad, att.yaw_rad)
        k = aq.keep
        boot, yaw = att.boot[k], att.yaw_rad[k].copy()
        for _, rows in quality.rows_by_value(boot):
            yaw[rows] = np.unwrap(yaw[rows])
        rpy = np.stack([att.roll_rad[k], att.pitch_rad[k], yaw], axis=1)
        rates = None if att.rates_rad_s is None else euler_rates(rpy, att.rates_rad_s[k])
        ready = _Attitude(aq, att.t_s[k], boot, rpy, aq.jump_after[k], rates)
        _ATTITUDE[att] = ready
    return ready


def attitude_quality(att: AttitudeStream) -> quality.AttitudeQuality:
    """:func:`quality.attitude_quality` of a stream, once per stream."""
    return _attitude(att).quality


def attitude_at(att: AttitudeStream, t: Array, boot: NDArray[np.int64], max_gap_s: float,
                lag_s: float = 0.0, sparse: bool = False
                ) -> tuple[Array, NDArray[np.bool_], NDArray[np.bool_]]:
    """(roll, pitch, yaw unwrapped) (N, 3) rad at the mag times minus ``lag_s``, validity,
    and which fell across an attitude jump (not valid either). Rows that
    :func:`quality.attitude_quality` rejects (non-finite, out of time order) are left out."""
    a = _attitude(att)
    out, ok = _sparse_attitude_at(a, t - lag_s, boot, max_gap_s, sparse)
    jumped = ok & crosses(a.t_s, a.boot, a.jump_after, t - lag_s, boot)
    return out, ok & ~jumped, jumped


def gps_fixes(gps: GpsStream) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """3D fixes of the stream, and which of them :func:`quality.position_glitches` rejects."""
    fix = (gps.fix_type >= 3) & np.isfinite(gps.lat_deg) & np.isfinite(gps.lon_deg)
    fix &= ~((gps.lat_deg == 0) & (gps.lon_deg == 0))
    glitch = np.zeros(len(fix), dtype=bool)
    glitch[fix] = quality.position_glitches(gps.boot[fix], gps.lat_deg[fix], gps.lon_deg[fix],
                                            gps.alt_m[fix])
    return fix, glitch


def position_at(gps: GpsStream, t: Array, boot: NDArray[np.int64],
                given: tuple[float, float] | None,
                fallback: tuple[float, float, str] | None = None) -> Array:
    """(lat, lon, alt) (N, 3) at the mag times: the position ``given`` (--position) wherever it
    is, else from 3D fixes (held at the ends of the stream), else the log's ``fallback`` (home,
    EKF origin or a steady estimate: :attr:`LogData.position`); :class:`NoPosition` (exit 3)
    with none of them."""
    if given is not None:
        return np.tile([given[0], given[1], 0.0], (len(t), 1))
    fix, glitch = gps_fixes(gps)
    fix &= ~glitch
    if not fix.any():
        if fallback is None:
            raise NoPosition()
        return np.tile([fallback[0], fallback[1], 0.0], (len(t), 1))
    vals = np.stack([gps.lat_deg[fix], gps.lon_deg[fix], gps.alt_m[fix]], axis=1)
    keys_src, keys = _keys(gps.boot[fix], gps.t_s[fix]), _keys(boot, t)
    order = np.argsort(keys_src, kind="stable")
    return np.stack([np.interp(keys, keys_src[order], vals[order, k]) for k in range(3)], 1)


def chart_missing(log: LogData, position: tuple[float, float] | None,
                  decimal_year: float | None) -> str | None:
    """Why the chart's field cannot be had for this log: "no position" (no usable GPS fix, no
    other position in the log, none given: :func:`position_at` would raise :class:`NoPosition`)
    or "no date" (no clock, none given: :class:`NoDate`); None when it can."""
    if position is None and log.position is None:
        fix, glitch = gps_fixes(log.gps)
        if not (fix & ~glitch).any():
            return "no position"
    if decimal_year is None and not np.isfinite(log.unix_offset_s):
        return "no date"
    return None


@dataclass(frozen=True)
class ParamTimeline:
    """The parameters in effect at any (boot, t) of a log."""

    keys: Array  # (K,) change times as boot keys, first is -inf
    snapshots: tuple[dict[str, float], ...]

    @classmethod
    def from_log(cls, log: LogData, relevant=lambda name: True) -> "ParamTimeline":
        current: dict[str, float] = {}
        for e in log.param_events:  # first logged value holds from the start
            current.setdefault(e.name, e.value)
        keys, snaps = [-np.inf], [dict(current)]
        for e in log.param_events:
            if current.get(e.name) == e.value or not relevant(e.name):
                continue
            current[e.name] = e.value
            key = e.boot * BOOT_KEY_S + (e.t_s if np.isfinite(e.t_s) else 0.0)
            keys.append(max(key, keys[-1]))
            snaps.append(dict(current))
        return cls(np.array(keys), tuple(snaps))

    def at(self, key: float) -> dict[str, float]:
        return self.snapshots[int(np.searchsorted(self.keys, key, side="right")) - 1]

    @property
    def final(self) -> dict[str, float]:
        return self.snapshots[-1]


def undo_correction(mag: MagStream, timeline: ParamTimeline) -> Array:
    """Raw field (N, 3) in the body-aligned frame of the final parameters' orientation."""
    keys = _keys(mag.boot, mag.t_s)
    snap_id = np.searchsorted(timeline.keys, keys, side="right") - 1
    final_o = ardupilot.CompassCorrection.from_params(mag.index, timeline.final).orientation
    raw = np.empty_like(mag.field_mG)
    boot_key = {b: float(keys[rows].min()) for b, rows in quality.rows_by_value(mag.boot)}
    n = len(timeline.snapshots)
    for group, rows in quality.rows_by_value(mag.boot * n + snap_id):  # (boot, snapshot)
        b, s = divmod(group, n)
        at_boot = timeline.at(boot_key[b])  # custom rotations: read at boot
        params = {k: v for k, v in timeline.snapshots[s].items() if not is_boot_param(k)}
        params.update({k: v for k, v in at_boot.items() if is_boot_param(k)})
        corr = ardupilot.CompassCorrection.from_params(mag.index, params)
        raw[rows] = corr.undo(ardupilot.dequantise(mag.field_mG[rows])) @ final_o.T
    return raw


def with_lag(log: LogData, s: CompassSamples, lag_s: float, max_gap_s: float,
             yaw_track: "YawTrack | None" = None, sparse: bool = False) -> CompassSamples:
    """The same samples with the attitude (and reference yaw) taken ``lag_s`` earlier; samples
    that then fall into an attitude gap or across an attitude jump are dropped and counted."""
    att, ok, jumped = attitude_at(log.attitude, s.t_s, s.boot, max_gap_s, lag_s, sparse)
    if yaw_track is not None:
        ref, ref_ok = _track_at(yaw_track, s.t_s - lag_s, s.boot)
        att[:, 2], ok = ref[:, 0], ok & ref_ok
    out = replace(s, roll_rad=att[:, 0], pitch_rad=att[:, 1], yaw_rad=att[:, 2])
    out = _take(out, ok)
    return replace(out, rejected={**s.rejected, "attitude_gap": s.rejected.get(
        "attitude_gap", 0) + int(np.count_nonzero(~ok & ~jumped)), "attitude_jump":
        s.rejected.get("attitude_jump", 0) + int(np.count_nonzero(jumped))})


def _track_at(track: "YawTrack", t: Array, boot: NDArray[np.int64]
              ) -> tuple[Array, NDArray[np.bool_]]:
    k = np.isfinite(track.yaw_rad) & quality.in_time_order(track.t_s, track.boot)
    t_src, boot_src, yaw = track.t_s[k], track.boot[k], track.yaw_rad[k].copy()
    for _, rows in quality.rows_by_value(boot_src):
        yaw[rows] = np.unwrap(yaw[rows])
    return interpolate(t_src, boot_src, yaw[:, None], t, boot, track.max_gap_s)


@dataclass(frozen=True, eq=False)
class YawTrack:
    """A heading reference other than ATTITUDE.yaw, on the boot clock (GPS yaw, gyrocompass)."""

    t_s: Array
    boot: NDArray[np.int64]
    yaw_rad: Array  # true heading
    source: str
    max_gap_s: float = 1.0  # GPS yaw comes at 5 Hz, a gyrocompass at 1-20 Hz


def align(log: LogData, mag: MagStream, *, max_gap_s: float = DEFAULT_MAX_GAP_S,
          lag_s: float = 0.0, position: tuple[float, float] | None = None,
          decimal_year: float | None = None, field_model: str = "wmm",
          yaw_track: YawTrack | None = None, sparse: bool = False,
          field: geomag.EarthField | None = None) -> CompassSamples:
    """Aligned, corrected-for-the-vehicle samples of one compass of a log; the yaw comes from
    ``yaw_track`` when one is given (roll and pitch always from the attitude). ``sparse``: align
    across the gaps of a sparse attitude stream where the interpolation is good enough
    (:data:`ALIGN_MAX_ERROR_DEG`; replay of a whole log, not the live collector's chunks).
    ``field``: one field for every sample instead of the chart's at the positions (where
    :func:`chart_missing`), the positions then NaN."""
    a = log.attitude
    aq = attitude_quality(a)
    mq = quality.mag_quality(mag.t_s, mag.boot, mag.field_mG, aq, a.t_s, a.boot)
    if not mq.keep.any():
        raise LogError(f"compass {mag.index}: no usable magnetometer sample ("
                       f"{quality.describe_mag(mq.quality)})")
    usable = mq.keep  # finite, in time order, not saturated, frozen or just after a reboot
    att, ok, jumped = attitude_at(a, mag.t_s, mag.boot, max_gap_s, lag_s, sparse)
    rejected = {**mq.rejected, "attitude_jump": int(np.count_nonzero(usable & jumped)),
                "attitude_gap": int(np.count_nonzero(usable & ~ok & ~jumped))}
    if yaw_track is not None:
        ref, ref_ok = _track_at(yaw_track, mag.t_s - lag_s, mag.boot)
        att[:, 2] = ref[:, 0]
        rejected["reference_gap"] = int(np.count_nonzero(usable & ok & ~ref_ok))
        ok = ok & ref_ok
    keep = usable & ok
    if not keep.any():
        raise LogError(f"compass {mag.index}: no magnetometer sample has attitude around it")
    t, boot = mag.t_s[keep], mag.boot[keep]
    timeline = ParamTimeline.from_log(log, lambda name: _compass_param(name, mag.index))
    sub = MagStream(mag.index, mag.message, t, boot, mag.field_mG[keep])
    raw = undo_correction(sub, timeline)
    if field is not None:  # no chart here: the field-free solve's (geomag.estimated_field)
        pos = np.full((len(t), 3), np.nan)
        field_ned = np.tile(field.ned_mG, (len(t), 1))
    else:
        pos = position_at(log.gps, t, boot, position, log.position)
        if decimal_year is None:
            if not np.isfinite(log.unix_offset_s):
                raise NoDate()
            decimal_year = geomag.decimal_year(float(np.median(t)) + log.unix_offset_s)
        field_ned = geomag.field_ned_mG(pos[:, 0], pos[:, 1], pos[:, 2], decimal_year,
                                        field_model)
    return CompassSamples(mag.index, mag.message, t, boot, mag.field_mG[keep], raw,
                          att[keep, 0], att[keep, 1], att[keep, 2], pos[:, 0], pos[:, 1],
                          field_ned, rejected, quality=replace(
                              mq.quality, position_glitches=int(gps_fixes(log.gps)[1].sum())))


# what streams at which rate (and the parameter that sets it) when the rate is too low
STREAM_RATE_PARAMS = {"tlog": {"ATTITUDE": "SRn_EXTRA1", "RAW_IMU": "SRn_RAW_SENS",
                               "SCALED_IMU2": "SRn_RAW_SENS", "SCALED_IMU3": "SRn_RAW_SENS"},
                      "bin": {"ATT": "LOG_BITMASK (ATTITUDE_FAST)", "MAG": "LOG_BITMASK (COMPASS)"}}
GOOD_RATE_HZ = 10.0
LEFT_OUT_NOTE = 0.05  # of the magnetometer samples: say the sparse attitude above this


def rate_hz(t_s: Array) -> float:
    """Median rate of a stream (Hz; NaN with fewer than two samples)."""
    d = np.diff(np.asarray(t_s, float))
    d = d[d > 0]
    return float(1.0 / np.median(d)) if len(d) else float("nan")


def describe_rates(log: LogData, s: CompassSamples, mag: MagStream) -> str | None:
    """One line when a stream is too slow for the alignment: how many samples the sparse
    attitude left out, and which stream rate (parameter) would give more."""
    att_hz, mag_hz = rate_hz(log.attitude.t_s), rate_hz(mag.t_s)
    gaps = s.rejected.get("attitude_gap", 0)
    kind = "tlog" if log.kind == "tlog" else "bin"
    att_name = "ATTITUDE" if kind == "tlog" else "ATT"
    mag_name = mag.message if kind == "tlog" else "MAG"
    words = []
    if gaps > LEFT_OUT_NOTE * len(mag.t_s) and att_hz < GOOD_RATE_HZ:
        words.append(f"{gaps} of {len(mag.t_s)} samples left out: {att_name} at {att_hz:.1f} Hz "
                     f"is too sparse to align them within {ALIGN_MAX_ERROR_DEG}° (raise "
                     f"{STREAM_RATE_PARAMS[kind][att_name]} to {GOOD_RATE_HZ:.0f} Hz or more)")
    if mag_hz < GOOD_RATE_HZ / 2:
        words.append(f"{mag_name} at {mag_hz:.1f} Hz gives few samples (raise "
                     f"{STREAM_RATE_PARAMS[kind].get(mag_name, 'its stream rate')} to "
                     f"{GOOD_RATE_HZ:.0f} Hz or more)")
    return f"compass {s.index}: " + "; ".join(words) if words else None


# --- live: a bounded, well-spread store of aligned samples ------------------------------------

CELL_HEADING_DEG, CELL_ROLL_DEG, CELL_PITCH_DEG = 15.0, 2.0, 1.0


def _cells(s: CompassSamples) -> NDArray[np.int64]:
    h = np.floor(np.mod(np.degrees(s.yaw_rad), 360.0) / CELL_HEADING_DEG).astype(np.int64)
    r = np.floor(np.degrees(s.roll_rad) / CELL_ROLL_DEG).astype(np.int64) + 1000
    p = np.floor(np.degrees(s.pitch_rad) / CELL_PITCH_DEG).astype(np.int64) + 1000
    return (h * 2048 + r) * 2048 + p


_ROWS = ("t_s", "boot", "published_mG", "raw_mG", "roll_rad", "pitch_rad", "yaw_rad", "lat_deg",
         "lon_deg", "field_ned_mG")


def _concat(a: CompassSamples, b: CompassSamples) -> CompassSamples:
    rej = {k: a.rejected.get(k, 0) + b.rejected.get(k, 0) for k in {*a.rejected, *b.rejected}}
    return replace(a, rejected=rej, quality=a.quality + b.quality,
                   **{n: np.concatenate([getattr(a, n), getattr(b, n)]) for n in _ROWS})


def _concat_all(parts: list[CompassSamples]) -> CompassSamples:
    """:func:`_concat` of many at once (one copy of each array)."""
    first = parts[0]
    keys = {k for p in parts for k in p.rejected}
    quality = first.quality
    for p in parts[1:]:
        quality = quality + p.quality
    return replace(first, rejected={k: sum(p.rejected.get(k, 0) for p in parts) for k in keys},
                   quality=quality,
                   **{n: np.concatenate([getattr(p, n) for p in parts]) for n in _ROWS})


def _take(s: CompassSamples, keep: NDArray[np.bool_] | slice) -> CompassSamples:
    return replace(s, **{n: getattr(s, n)[keep] for n in _ROWS})


def thinned(s: CompassSamples, at_most: int) -> CompassSamples:
    """Every k-th sample, evenly, so that about ``at_most`` remain (all if fewer)."""
    return _take(s, slice(None, None, max(1, len(s) // at_most)))


def spread_keep(cells: NDArray[np.int64], capacity: int) -> NDArray[np.bool_]:
    """Which samples (in time order) to keep so that at most ``capacity`` remain, taking the
    newest of each attitude cell first: a long straight leg cannot crowd out the turn."""
    n = len(cells)
    if n <= capacity:
        return np.ones(n, dtype=bool)
    order = np.lexsort((-np.arange(n), cells))  # by cell, newest first within a cell
    sorted_cells = cells[order]
    start = np.r_[0, np.flatnonzero(np.diff(sorted_cells)) + 1]
    counts = np.diff(np.r_[start, n])
    rank = np.empty(n, dtype=np.int64)
    rank[order] = np.arange(n) - np.repeat(start, counts)
    lo, hi = 0, int(counts.max())  # largest quota q with Σ min(count, q) <= capacity
    while lo < hi:
        q = (lo + hi + 1) // 2
        if np.minimum(counts, q).sum() <= capacity:
            lo = q
        else:
            hi = q - 1
    return rank < max(lo, 1)


@dataclass
class SampleReservoir:
    """Aligned samples of one compass, bounded in memory, spread over headings and tilts.

    The raw field is kept in the sensor frame, so a change of orientation (after a reboot with
    a new custom rotation) leaves the stored samples valid; :meth:`samples` returns them in the
    body-aligned frame of the orientation given. Chunks are merged (and the spread kept, an
    O(capacity) step) once a quarter of the capacity waits, or when the samples are read:
    adding a chunk costs little. ``cells_seen`` counts the attitude cells (heading, roll,
    pitch) ever filled: new information for a solve. Thread-safe (a solve reads it aside).
    """

    capacity: int = 20000
    _store: CompassSamples | None = None
    added: int = 0
    cells_seen: int = 0
    _chunks: list[CompassSamples] = field(default_factory=list, repr=False)
    _waiting: int = 0
    _known: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, np.int64), repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def add(self, chunk: CompassSamples, orientation: Array) -> None:
        """Add samples whose ``raw_mG`` is in the frame of ``orientation`` (3, 3)."""
        if len(chunk) == 0:
            return
        sensor = replace(chunk, raw_mG=chunk.raw_mG @ orientation)  # r_s = O^T r_b (rows)
        cells = np.unique(_cells(sensor))
        with self._lock:
            new = np.setdiff1d(cells, self._known, assume_unique=True)
            if len(new):  # bounded by the attitudes a hull can take, not by time
                self._known = np.union1d(self._known, new)
                self.cells_seen += len(new)
            self._chunks.append(sensor)
            self._waiting += len(sensor)
            self.added += len(chunk)
            if self._waiting >= max(self.capacity // 4, 1):
                self._merge()

    def _merge(self) -> None:
        if not self._chunks:
            return
        parts = ([] if self._store is None else [self._store]) + self._chunks
        merged = parts[0] if len(parts) == 1 else _concat_all(parts)
        self._store = _take(merged, spread_keep(_cells(merged), self.capacity))
        self._chunks, self._waiting = [], 0

    def samples(self, orientation: Array) -> CompassSamples | None:
        with self._lock:
            self._merge()
            store = self._store
        if store is None:
            return None
        return replace(store, raw_mG=store.raw_mG @ orientation.T)

    def __len__(self) -> int:
        stored = 0 if self._store is None else len(self._store)
        return min(self.capacity, stored + self._waiting)

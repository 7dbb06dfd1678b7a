"""Sample quality: which magnetometer and attitude samples of a log cannot be used, and why.

Pure numpy: streams in (times on the boot clock, boot index, values), masks and counts out.
:func:`companion.samples.align` calls it, excludes what it flags from the fit and counts it in
``CompassSamples.rejected`` (magnetometer samples, by reason) and ``CompassSamples.quality``
(what was found in each stream). The limits are gathered in :class:`QualityLimits`.

Magnetometer (published field, int16 mG as RAW_IMU / SCALED_IMUn / MAG carry it):

- ``non_finite``: a NaN or Inf component.
- ``time_backwards``: within a boot, the samples outside the longest run in time order (the
  longest non-decreasing subsequence): a sample stamped 0.5 s late is the one dropped, not the
  ten good ones after it. A jump back of more than 1 s is a reboot (a new boot segment, see
  :mod:`companion.sources._streams`), not this.
- ``saturated``: a component at the int16 limits (``|v| >= 32767``, what an overflowing
  reading becomes), or stuck at a rail: the same value for ``rail_min_samples`` samples or more,
  at that component's extreme over the boot and further from its median than
  ``rail_margin`` × the median field magnitude (a clipped axis: the others may still move).
- ``frozen``: the same 3-vector in a run of at least ``frozen_min_samples`` samples *and* at
  least ``frozen_min_s`` of stream time (samples × median period). ArduPilot repeats the last
  reading when the driver has none newer (a 10 Hz compass streamed at 50 Hz repeats each value
  five times; AP_Compass calls a compass unhealthy only after 500 ms without a reading), so a
  short run is a slow sensor, not a dead one; a quarter of a second of one unchanged vector, to
  the last mG on three axes, is a dead sensor (real noise of 1-3 mG makes five identical
  readings in a row from a live sensor very unlikely). The whole run is excluded.

Attitude (ATTITUDE / ATT):

- ``non_finite`` and ``time_backwards`` rows as above are dropped before interpolation.
- ``jumps``: consecutive samples whose roll, pitch or yaw (wrapped) differ by more than
  ``max(min_jump_deg, max_rate_deg_s × Δt)``: a ship does not roll 90°/s (a heavy roll of 30° in
  an 8 s period peaks near 25°/s) and an EKF yaw reset or a damaged value does. No magnetometer
  sample is interpolated across a jump (a spike costs the two intervals around it).

Boot clock: a reset (the boot segment after it starts at least 1 s earlier than the one before
it ended, by the medians of their first and last few attitude samples) is a ``reboot``; the
magnetometer samples of the first ``reboot_settle_s`` after it are excluded (the EKF is
re-aligning: tilt in a second or two, yaw when GPS yaw or the compass is in). A new boot
segment that continues the old clock, or one of a sample or two, is a damaged time (a
``clock_glitch``: a flipped high bit of a DataFlash TimeUS), not a reboot.

GPS: fixes off the globe or a kilometre off the running median of their neighbours are
``position_glitches``, left out of the position the field model is taken at.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, fields

import numpy as np
from numpy.typing import NDArray

from companion import ardupilot

Array = NDArray[np.float64]
Mask = NDArray[np.bool_]
IntArray = NDArray[np.int64]

INT16_LIMIT = 32767  # |published| at or beyond this: saturated (int16 range -32768..32767)
BOOT_JUMP_S = 1.0  # as companion.sources._streams: a step back of more is a reboot
EDGE_SAMPLES = 5  # attitude samples whose median times a boot segment's start and end


@dataclass(frozen=True)
class QualityLimits:
    """Acceptance limits, in one place."""

    frozen_min_samples: int = 5
    frozen_min_s: float = 0.25
    rail_min_samples: int = 5
    rail_margin: float = 1.0  # × median |B|
    max_rate_deg_s: float = 90.0
    min_jump_deg: float = 3.0
    reboot_settle_s: float = 10.0


@dataclass(frozen=True)
class SampleQuality:
    """What was found, by kind. Magnetometer counts are samples excluded (each counted under its
    first reason, in field order); attitude counts are attitude samples or steps."""

    non_finite: int = 0
    time_backwards: int = 0
    saturated: int = 0
    frozen: int = 0
    reboot_settle: int = 0
    attitude_non_finite: int = 0
    attitude_time_backwards: int = 0
    attitude_jumps: int = 0  # steps between consecutive attitude samples
    reboots: int = 0
    clock_glitches: int = 0
    position_glitches: int = 0  # GPS fixes

    def __add__(self, other: SampleQuality) -> SampleQuality:
        return SampleQuality(**{f.name: getattr(self, f.name) + getattr(other, f.name)
                                for f in fields(self)})

    def as_dict(self) -> dict[str, int]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


MAG_REASONS = ("non_finite", "time_backwards", "saturated", "frozen", "reboot_settle")


# --- building blocks -------------------------------------------------------------------------

def rows_by_value(values: IntArray) -> list[tuple[int, slice | Mask]]:
    """(value, its rows) for each distinct value (a boot number, say), ascending; the rows are
    every row (a slice, no copy) in the usual case of one value (a stream from one boot)."""
    values = np.asarray(values)
    if len(values) and bool(np.all(values == values[0])):
        return [(int(values[0]), slice(None))]
    return [(int(v), values == v) for v in np.unique(values)]


def _segments(boot: IntArray) -> list[NDArray[np.intp]]:
    """Row indices of each boot segment, in stream order."""
    return [np.arange(len(boot))[rows] for _, rows in rows_by_value(boot)]


def _longest_ordered(t: Array) -> Mask:
    """The longest non-decreasing subsequence of ``t`` (patience sorting, O(n log n))."""
    n = len(t)
    keep = np.zeros(n, dtype=bool)
    if n == 0:
        return keep
    if np.all(np.diff(t) >= 0):
        keep[:] = True
        return keep
    tails: list[float] = []  # smallest tail time of an ordered run of each length
    tail_at: list[int] = []
    prev = np.full(n, -1, dtype=np.int64)
    for i, x in enumerate(t.tolist()):
        k = bisect.bisect_right(tails, x)
        if k == len(tails):
            tails.append(x)
            tail_at.append(i)
        else:
            tails[k], tail_at[k] = x, i
        prev[i] = tail_at[k - 1] if k > 0 else -1
    i = tail_at[-1]
    while i >= 0:
        keep[i] = True
        i = int(prev[i])
    return keep


def in_time_order(t_s: Array, boot: IntArray) -> Mask:
    """Samples in time order within their boot (the others went backwards); NaN times are not."""
    t = np.asarray(t_s, dtype=np.float64)
    ok = np.zeros(len(t), dtype=bool)
    for rows in _segments(np.asarray(boot)):
        rows = rows[np.isfinite(t[rows])]
        ok[rows[_longest_ordered(t[rows])]] = True
    return ok


def _runs(same_as_prev: Mask) -> tuple[IntArray, IntArray]:
    """(start, length) of the runs of rows joined by ``same_as_prev`` (row i equals row i-1)."""
    n = len(same_as_prev)
    starts = np.flatnonzero(~same_as_prev)
    return starts, np.diff(np.r_[starts, n])


def _run_mask(same_as_prev: Mask, min_len: int) -> Mask:
    starts, lengths = _runs(same_as_prev)
    long = lengths >= min_len
    out = np.zeros(len(same_as_prev), dtype=bool)
    for s, k in zip(starts[long], lengths[long]):
        out[s:s + k] = True
    return out


def _median_period_s(t: Array) -> float:
    dt = np.diff(t)
    dt = dt[dt > 0]
    return float(np.median(dt)) if len(dt) else math.inf


def frozen(field_mG: Array, t_s: Array, limits: QualityLimits = QualityLimits()) -> Mask:
    """Samples in runs of one identical 3-vector long enough to be a dead sensor (one boot
    segment, in time order)."""
    f = np.asarray(field_mG, dtype=np.float64)
    if len(f) == 0:
        return np.zeros(0, dtype=bool)
    same = np.r_[False, np.all(f[1:] == f[:-1], axis=1)]
    period = _median_period_s(np.asarray(t_s, dtype=np.float64))
    by_time = math.ceil(limits.frozen_min_s / period - 1e-9) if math.isfinite(period) else 1
    return _run_mask(same, max(limits.frozen_min_samples, by_time))


def saturated(field_mG: Array, limits: QualityLimits = QualityLimits()) -> Mask:
    """Samples with a component at the int16 limits or stuck at a rail (one boot segment)."""
    f = np.asarray(field_mG, dtype=np.float64)
    out: Mask = np.any(np.abs(f) >= INT16_LIMIT, axis=1)
    if len(f) < limits.rail_min_samples:
        return out
    magnitude = float(np.median(np.linalg.norm(f, axis=1)))
    for k in range(3):
        v = f[:, k]
        far = np.abs(v - np.median(v)) > limits.rail_margin * magnitude
        at_rail = far & ((v == v.max()) | (v == v.min()))
        same = np.r_[False, v[1:] == v[:-1]] & at_rail & np.r_[False, at_rail[:-1]]
        out |= _run_mask(same, limits.rail_min_samples) & at_rail
    return out


def attitude_jumps(t_s: Array, roll_rad: Array, pitch_rad: Array, yaw_rad: Array,
                   limits: QualityLimits = QualityLimits()) -> Mask:
    """(N,) True at row i when the step to row i+1 is impossible for a ship (one boot segment,
    in time order, finite); the last row is False."""
    n = len(t_s)
    if n < 2:
        return np.zeros(n, dtype=bool)
    d = np.stack([np.diff(roll_rad), np.diff(pitch_rad),
                  np.angle(np.exp(1j * np.diff(yaw_rad)))], axis=1)
    step_deg = np.degrees(np.max(np.abs(d), axis=1))
    allowed = np.maximum(limits.min_jump_deg, limits.max_rate_deg_s * np.diff(t_s))
    jump: Mask = np.r_[step_deg > allowed, False]
    return jump


# --- the two streams -------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class AttitudeQuality:
    keep: Mask  # (M,) rows usable for interpolation
    jump_after: Mask  # (M,) kept row whose step to the next kept row (same boot) is a jump
    non_finite: int
    time_backwards: int
    jumps: int


def attitude_quality(t_s: Array, boot: IntArray, roll_rad: Array, pitch_rad: Array,
                     yaw_rad: Array, limits: QualityLimits = QualityLimits()) -> AttitudeQuality:
    """Rows of an attitude stream to interpolate on, and the steps not to interpolate across."""
    t = np.asarray(t_s, dtype=np.float64)
    angles = np.stack([roll_rad, pitch_rad, yaw_rad], axis=1).astype(np.float64)
    finite = np.isfinite(t) & np.all(np.isfinite(angles), axis=1)
    ordered = np.zeros(len(t), dtype=bool)
    ordered[finite] = in_time_order(t[finite], np.asarray(boot)[finite])
    keep = finite & ordered
    jump_after = np.zeros(len(t), dtype=bool)
    for rows in _segments(np.asarray(boot)):
        rows = rows[keep[rows]]
        a = angles[rows]
        jump_after[rows] = attitude_jumps(t[rows], a[:, 0], a[:, 1], a[:, 2], limits)
    return AttitudeQuality(keep, jump_after, int(np.count_nonzero(~finite)),
                           int(np.count_nonzero(finite & ~ordered)),
                           int(np.count_nonzero(jump_after)))


def boot_resets(att_t_s: Array, att_boot: IntArray) -> tuple[dict[int, float], int]:
    """({boot: start time} of the segments that follow a real reboot, clock glitches), from the
    usable attitude rows (in time order within each boot).

    Each boot segment of ``EDGE_SAMPLES`` rows or more is compared with the last such segment
    before it, by the median time of its first rows against that of the other's last rows; a
    shorter segment is a damaged time or two, not a boot."""
    t, boot = np.asarray(att_t_s, dtype=np.float64), np.asarray(att_boot)
    resets: dict[int, float] = {}
    glitches, end_s = 0, None  # end of the last real segment
    for b, rows in rows_by_value(boot):
        tb = t[rows]
        if len(tb) < EDGE_SAMPLES:
            glitches += 1
            continue
        start_s = float(np.median(tb[:EDGE_SAMPLES]))
        if end_s is not None:
            if start_s < end_s - BOOT_JUMP_S:
                resets[int(b)] = start_s
            else:
                glitches += 1
        end_s = float(np.median(tb[-EDGE_SAMPLES:]))
    return resets, glitches


@dataclass(frozen=True, eq=False)
class MagQuality:
    keep: Mask  # (N,) usable samples
    reasons: dict[str, Mask]  # reason -> (N,) samples excluded for it (first reason only)
    quality: SampleQuality

    @property
    def rejected(self) -> dict[str, int]:
        return {k: int(np.count_nonzero(m)) for k, m in self.reasons.items()}


def mag_quality(t_s: Array, boot: IntArray, field_mG: Array, att: AttitudeQuality,
                att_t_s: Array, att_boot: IntArray,
                limits: QualityLimits = QualityLimits()) -> MagQuality:
    """Which magnetometer samples to exclude and why, with the attitude stream's findings."""
    t = np.asarray(t_s, dtype=np.float64)
    b = np.asarray(boot)
    f = np.asarray(field_mG, dtype=np.float64)
    n = len(t)
    found = {k: np.zeros(n, dtype=bool) for k in MAG_REASONS}
    found["non_finite"] = ~np.all(np.isfinite(f), axis=1) | ~np.isfinite(t)
    ok = ~found["non_finite"]
    found["time_backwards"][ok] = ~in_time_order(t[ok], b[ok])
    ok &= ~found["time_backwards"]
    for rows in _segments(b):
        rows = rows[ok[rows]]
        found["saturated"][rows] = saturated(f[rows], limits)
        found["frozen"][rows] = frozen(f[rows], t[rows], limits)
    at = np.asarray(att_t_s, dtype=np.float64)[att.keep]
    resets, glitches = boot_resets(at, np.asarray(att_boot)[att.keep])
    for boot_index, start_s in resets.items():
        found["reboot_settle"] |= (b == boot_index) & (t < start_s + limits.reboot_settle_s)
    reasons, taken = {}, np.zeros(n, dtype=bool)
    for k in MAG_REASONS:  # each sample under its first reason
        reasons[k] = found[k] & ~taken
        taken |= found[k]
    counts = {k: int(np.count_nonzero(m)) for k, m in reasons.items()}
    return MagQuality(~taken, reasons, SampleQuality(
        **counts, attitude_non_finite=att.non_finite,
        attitude_time_backwards=att.time_backwards, attitude_jumps=att.jumps,
        reboots=len(resets), clock_glitches=glitches))


MAG_WORDS = {"non_finite": "non-finite", "time_backwards": "out of time order",
             "saturated": "saturated", "frozen": "frozen", "reboot_settle": "just after a reboot"}


def describe_mag(q: SampleQuality) -> str:
    """The magnetometer samples excluded, in words ("20 frozen, 11 saturated")."""
    d = q.as_dict()
    return ", ".join(f"{d[k]} {w}" for k, w in MAG_WORDS.items() if d[k]) or "none excluded"


def describe(index: int, q: SampleQuality) -> str | None:
    """One warning line for a compass's bad input, or None when there was none."""
    d = q.as_dict()
    mag = [f"{d[k]} {w}" for k, w in MAG_WORDS.items() if d[k]]
    att = [f"{n} {w}" for n, w in ((q.attitude_non_finite, "non-finite"),
                                   (q.attitude_time_backwards, "out of time order"),
                                   (q.attitude_jumps, "jumps")) if n]
    clock = [f"{n} {w}" for n, w in ((q.reboots, "reboot" + "s" * (q.reboots != 1)),
                                     (q.clock_glitches, "damaged times")) if n]
    if q.position_glitches:
        clock.append(f"{q.position_glitches} GPS fixes off the track")
    if not (mag or att or clock):
        return None
    parts = []
    if mag:
        parts.append("magnetometer samples excluded: " + ", ".join(mag))
    if att:
        parts.append("attitude samples: " + ", ".join(att))
    if clock:
        parts.append("clock and position: " + ", ".join(clock))
    return f"compass {index}: bad input: " + "; ".join(parts)


# --- position --------------------------------------------------------------------------------

EARTH_RADIUS_M = 6_371_000.0
POSITION_WINDOW = 5  # fixes of the running median a fix is compared with
MAX_POSITION_STEP_M = 1000.0  # from that median: no ship goes so far in two GPS periods


def position_glitches(boot: IntArray, lat_deg: Array, lon_deg: Array, alt_m: Array) -> Mask:
    """GPS fixes (in time order) off the globe, or more than ``MAX_POSITION_STEP_M`` across or
    up from the running median of the fixes around them (a damaged value, not a ship). The
    position only picks the World Magnetic Model field, which changes by a few nT a kilometre:
    the limit can be loose."""
    lat, lon = np.asarray(lat_deg, dtype=np.float64), np.asarray(lon_deg, dtype=np.float64)
    alt = np.asarray(alt_m, dtype=np.float64)
    bad = ~((np.abs(lat) <= 90.0) & (np.abs(lon) <= 360.0) & np.isfinite(alt))
    for rows in _segments(np.asarray(boot)):
        rows = rows[~bad[rows]]
        if len(rows) < POSITION_WINDOW:
            continue
        la, lo = lat[rows], np.angle(np.exp(1j * np.radians(lon[rows])))
        north_m = np.radians(la - _running_median(la)) * EARTH_RADIUS_M
        east_m = (np.angle(np.exp(1j * (lo - _running_median(lo))))
                  * EARTH_RADIUS_M * np.cos(np.radians(la)))
        up_m = alt[rows] - _running_median(alt[rows])
        bad[rows] = (np.hypot(north_m, east_m) > MAX_POSITION_STEP_M) | (
            np.abs(up_m) > MAX_POSITION_STEP_M)
    return bad


def _running_median(x: Array) -> Array:
    half = POSITION_WINDOW // 2
    windows = np.lib.stride_tricks.sliding_window_view(np.pad(x, half, mode="edge"),
                                                       POSITION_WINDOW)
    return np.median(windows, axis=1)


# --- streams ---------------------------------------------------------------------------------

MAX_COMPASSES = 3  # ArduPilot logs and streams compasses 1-3 (MAG I 0-2, RAW_IMU/SCALED_IMU2/3)
STRAY_FRACTION = 0.01  # of the largest compass stream's samples


def stray_compasses(samples_by_index: dict[int, int]) -> tuple[int, ...]:
    """Compass streams that cannot be a compass: a number ArduPilot does not use, or fewer
    samples than ``STRAY_FRACTION`` of the largest stream (a damaged instance byte of a .bin
    record makes a "compass" of a handful of samples)."""
    most = max(samples_by_index.values(), default=0)
    return tuple(sorted(i for i, n in samples_by_index.items()
                        if not 1 <= i <= MAX_COMPASSES or n < STRAY_FRACTION * most))


def describe_stray(samples_by_index: dict[int, int], stray: tuple[int, ...]) -> str:
    listed = ", ".join(f"{i} ({samples_by_index[i]} samples)" for i in stray)
    return (f"ignored {len(stray)} magnetometer stream{'s' * (len(stray) != 1)} too small or "
            f"out of range to be a compass (damaged instance numbers?): {listed}")


def firmware_without(index: int, params: dict[str, float]) -> tuple[str, ...]:
    """Correction parameters of compass ``index`` that the vehicle's firmware does not have, by
    what the log holds: no COMPASS_DIA*/ODI* of any compass (before ArduPilot 3.3, whose
    compass calibrator brought them), or no COMPASS_ORIENTn where neither COMPASS_DIAn nor
    COMPASS_EXTERNn shows a firmware that has it (compass 2 before 3.3). ArduPilot applies no
    such term there: it is the identity, not a lost value."""
    n = ardupilot.names(index)
    if not any(k.startswith("COMPASS_") for k in params):
        return ()
    out: list[str] = []
    if not any(k.startswith(("COMPASS_DIA", "COMPASS_ODI")) for k in params):
        out += [n[k] + axis for k in ("dia", "odi") for axis in "XYZ"]
    has_orient = n["orient"] in params or n["dia"] + "X" in params or (
        index > 1 and n["external"] in params)
    if not has_orient:
        out.append(n["orient"])
    return tuple(out)


def describe_firmware(index: int, absent: tuple[str, ...]) -> str:
    """One line: the firmware era recognised from the parameters it lacks."""
    eras = []
    if any("_DIA" in a or "_ODI" in a for a in absent):
        eras.append("no COMPASS_DIA/ODI (firmware before ArduPilot 3.3): soft-iron matrix "
                    "taken as the identity")
    if any("ORIENT" in a for a in absent):
        eras.append(f"no {ardupilot.names(index)['orient']} in this firmware: orientation "
                    "taken as none")
    return f"compass {index}: " + "; ".join(eras)


def missing_compass_params(index: int, params: dict[str, float]) -> tuple[str, ...]:
    """Correction parameters of compass ``index`` missing from a log that has the others (a
    PARAM_VALUE lost to a damaged packet): without them the vehicle's correction cannot be
    undone, and a default in their place would be silently wrong. Empty when the log has all of
    them, or none (then the defaults are assumed, and said so). Parameters the firmware does not
    have (:func:`firmware_without`) are not missing: ArduPilot applies no such term."""
    n = ardupilot.names(index)
    absent = set(firmware_without(index, params))
    wanted = [w for w in [n[k] + axis for k in ("ofs", "dia", "odi") for axis in "XYZ"]
              + [n["orient"]] if w not in absent]
    have = [w in params for w in wanted]
    core = [h for w, h in zip(wanted, have) if w != n["orient"]]  # OFS, DIA, ODI
    return () if all(have) or not any(core) else tuple(
        w for w, h in zip(wanted, have) if not h)


def describe_missing(missing: dict[int, tuple[str, ...]]) -> str:
    return "; ".join(f"compass {i} not calibrated: {', '.join(names)} missing from the log "
                     "though its other COMPASS_* parameters are there (a lost PARAM_VALUE?), "
                     "so the vehicle's correction cannot be undone"
                     for i, names in missing.items())

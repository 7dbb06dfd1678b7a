"""The live collector: MAVLink messages in, calibration and compensated heading out. Pure.

A state machine (ArduPilot's CompassCalibrator is the model), changed only by
:meth:`Collector.set_state` and reported as immutable :class:`Progress` snapshots::

    COLLECTING -> SOLVING -> READY -> PUSHING -> VERIFIED
         ^           |         |        |  ^  `---> ROLLED_BACK, FAILED (rollback in doubt),
         `-----------'         |        |  |        REFUSED (nothing written)
                               |        v  | (disarmed)
                               |      PENDING (armed: waiting to push)
                               `--(more data)--> SOLVING

Per message (:meth:`Collector.take`) only its row is kept and the latest attitude and field
noted; :meth:`Collector.heading` compensates the latest sample when an output wants one
(scalar arithmetic on a cached affine map). The rows are aligned in batches
(:meth:`Collector.flush`, or :meth:`~Collector.flush_job` in a worker thread: up to
``FLUSH_PERIOD_S`` of the vehicle's time, a flush's cost being mostly fixed) by the replay
pipeline's own :func:`companion.samples.align` (attitude interpolation, undoing the vehicle's
*current* parameters, WMM), and kept in a bounded, well-spread :class:`SampleReservoir` per
compass: memory is O(1) in time at sea (the rows left between flushes are bounded too).
:meth:`Collector.solve` runs :func:`calibrate_samples`, the same code path as ``companion
replay``. No sockets, clocks or files here: time comes in messages.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass, replace
from typing import Any, Callable

import numpy as np

from companion import ardupilot, frames, geomag, quality
from companion.estimation.lag import LagEstimate, estimate_lag, estimate_lag_vertical
from companion.estimation.fit import FitError
from companion.link.framing import RowBlock
from companion.pipeline import (LAG_MIN_S, Calibration, Reference, Settings, calibrate_samples,
                                choose_reference, gps_yaw_track, lag_of)
from companion.samples import SampleReservoir, YawTrack, align
from companion.sources import LogError, MagStream, ParamEvent
from companion.sources._streams import BOOT_JUMP_S
from companion.sources.fasttlog import DTYPES
from companion.sources.tlog import MAG_MESSAGES, _Collector as MessageRows

ALIGN_MARGIN_S = 0.5  # mag samples this close to the newest attitude wait for the next flush
CONTEXT_S = 2.0  # attitude kept across flushes for interpolation
FLUSH_PERIOD_S = 30.0  # of the vehicle's time: rows aligned in batches this long (a flush has a
# fixed cost of some 20 ms, whatever its length: benchmarks/liveloop.py)
MAG_WAIT_S = 10.0  # magnetometer rows with no attitude to align against are dropped after this
MAX_BUFFER_S = 120.0  # without auto_flush: flushed here all the same when none came this long
OFFSET_ROWS = 512  # clock-offset rows kept (their median places the boot clock in UNIX time)
MIN_SAMPLES = 200
LAG_CHUNK_MIN = 100  # samples of a chunk for its own fit to measure the lag (no calibration yet)
WANTED = {*MAG_MESSAGES, "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "SYSTEM_TIME"}
# where take_block finds the latest attitude's and field's values in a row (DTYPES' order)
_ATTITUDE_AT = [DTYPES["ATTITUDE"].names.index(f)
                for f in ("roll", "pitch", "rollspeed", "pitchspeed")]
_MAG_AT = {name: [DTYPES[name].names.index(f) for f in ("xmag", "ymag", "zmag")]
           for name in MAG_MESSAGES}


class State(str, enum.Enum):
    COLLECTING = "COLLECTING"
    SOLVING = "SOLVING"
    READY = "READY"
    PUSHING = "PUSHING"
    VERIFIED = "VERIFIED"
    ROLLED_BACK = "ROLLED_BACK"
    PENDING = "PENDING"  # the push was refused because the vehicle is armed: goes at disarm
    REFUSED = "REFUSED"  # the push was refused for another reason; nothing was written
    FAILED = "FAILED"  # a rollback could not be verified: parameters in doubt


@dataclass(frozen=True)
class CompassProgress:
    index: int
    samples: int
    heading_span_deg: float
    roll_range_deg: tuple[float, float]
    pitch_range_deg: tuple[float, float]
    predicted_error_deg: float  # NaN before the first solve
    status: str  # "collecting", "ok", "insufficient"
    missing_motion: tuple[str, ...] = ()


@dataclass(frozen=True)
class Progress:
    state: State
    boot_time_s: float
    compasses: tuple[CompassProgress, ...]
    solves: int
    message: str = ""


@dataclass(frozen=True)
class Heading:
    """Compensated heading of one compass at one sample."""

    index: int
    boot_time_s: float
    heading_mag_deg: float
    heading_true_deg: float
    declination_deg: float  # the chart's plus the local anomaly estimated, where there is one
    predicted_error_deg: float  # NaN until calibrated (then the vehicle's own correction)
    calibrated: bool
    true_error_deg: float = math.nan  # predicted, 1σ: the magnetic one and the declination's
    total_mG: float = math.nan  # measured field, heading-errors paper (1)-(2)
    horizontal_mG: float = math.nan
    vertical_mG: float = math.nan
    inclination_deg: float = math.nan
    vehicle_error_deg: float = math.nan  # what ArduPilot will show with the parameters proposed


def message_time_s(msg: Any) -> float | None:
    """Boot time of a timed message, else None."""
    t = msg.get_type()
    if t == "RAW_IMU":
        return msg.time_usec * 1e-6
    if t in ("SCALED_IMU2", "SCALED_IMU3", "ATTITUDE", "GLOBAL_POSITION_INT", "SYSTEM_TIME"):
        return msg.time_boot_ms * 1e-3
    return None


@dataclass(frozen=True)
class _HeadingMap:
    """``body = matrix @ field + offset`` for one compass (see :meth:`Collector._heading_map`)."""

    matrix: tuple[tuple[float, float, float], ...]
    offset: tuple[float, float, float]
    dequantise: bool
    predicted_deg: float
    declination_anomaly_deg: float
    declination_sigma_deg: float
    calibrated: bool
    vehicle_error_deg: float  # the vehicle's own heading after a push (Heading's)


@dataclass(frozen=True)
class _Flushed:
    """What a flush job leaves: the rows still needed, the cut per compass, how many added."""

    kept: MessageRows
    last_cut: dict[int, float]
    epoch: int  # the vehicle's boot (as the collector counts them) the rows came from
    added: int


def _since(rows: list[Any], t_s: float) -> list[Any]:
    """Rows (time first) stamped ``t_s`` or later."""
    return [r for r in rows if r[0] >= t_s]


def _trim(r: MessageRows, context_s: float, mag_s: float) -> None:
    """Drop the rows no later flush needs: magnetometer rows up to ``mag_s`` (aligned, or too
    old to be), attitude and position before ``context_s`` (the newest position kept, for a
    fix that stands still), all but a tail of the clock offsets."""
    r.mag = {name: [row for row in v if row[0] > mag_s] for name, v in r.mag.items()}
    r.attitude = _since(r.attitude, context_s)
    for name in ("gps", "global_position"):
        v = getattr(r, name)
        setattr(r, name, _since(v, context_s) or v[-1:])
    for name in ("system_time", "gps_unix", "record_time"):
        v = getattr(r, name)
        if len(v) > OFFSET_ROWS:
            setattr(r, name, v[-OFFSET_ROWS:])
    r.params = []


class Collector:
    """Collects, aligns and solves; keeps the state. One per vehicle."""

    def __init__(self, settings: Settings, *, source: tuple[int, int] = (1, 1),
                 capacity: int = 20000, min_samples: int = MIN_SAMPLES) -> None:
        self.settings = settings
        self.source = source
        self.min_samples = min_samples
        self.state = State.COLLECTING
        self.params: dict[str, float] = {}
        self.unusable: dict[int, tuple[str, ...]] = {}  # compass -> correction params not read
        self.reservoirs: dict[int, SampleReservoir] = {}
        self.messages: dict[int, str] = {}
        self.calibration: Calibration | None = None
        self.solves = 0
        self.rejected = 0
        self._rows = MessageRows(source)  # what waits for alignment, as rows (bounded)
        self._latest: dict[int, tuple[float, float, float, float]] = {}  # compass -> t, x, y, z
        self._affine: dict[int, _HeadingMap] = {}  # compass -> published field to body, cached
        self._flushed_s = -math.inf  # boot time of the last flush
        self._first_s = -math.inf  # boot time of the first message (of this boot)
        self._epoch = 0  # reboots and parameter sets: a flush job from before puts nothing back
        self.auto_flush = True  # take() flushes every FLUSH_PERIOD_S (the service does it aside)
        self._last_cut = {i: -math.inf for i in MAG_MESSAGES.values()}
        self._attitude: tuple[float, ...] | None = None  # roll, pitch, their rates, t
        self._declination_deg = math.nan
        self._capacity = capacity
        self._boot_t = -math.inf
        self._year: float | None = None
        self._corrections: dict[tuple[int, int], ardupilot.CompassCorrection] = {}
        self.reference: Reference | None = None  # chosen at the first flush with data
        self.gyrocompass: Callable[[], Any] | None = None  # -> gyrocompass.HeadingTrack
        self._arrival: collections.deque[float] = collections.deque(maxlen=256)
        self.lag_s = settings.lag_s or 0.0  # magnetometer behind attitude, applied at align
        self._lag_sum = [0.0, 0.0]  # Σ τ/σ², Σ 1/σ² of the chunks since the last update
        self.lag_known = settings.lag_s is not None  # given, measured or restored
        self._aligned_flushes = 0  # whose turn it is to measure the lag by its own fit (_align)

    # --- state ---------------------------------------------------------------------------
    def set_state(self, state: State) -> None:
        self.state = state

    def set_params(self, params: dict[str, float]) -> None:
        """The vehicle's parameters now (read at start, and again after every push).

        Samples still waiting for alignment were published under the old parameters: drop them.
        """
        self.params = dict(params)
        self._corrections.clear()
        self._affine.clear()
        self._rows.mag = {m: [] for m in MAG_MESSAGES}
        self._epoch += 1  # a flush job in flight puts back no field of the old parameters
        self._latest.clear()
        # a compass whose correction is only partly known cannot be undone: left alone
        self.unusable = {i: lost for i in MAG_MESSAGES.values()
                         if (lost := quality.missing_compass_params(i, self.params))}

    def _correction(self, index: int, params: dict[str, float]) -> ardupilot.CompassCorrection:
        """The correction of compass ``index`` under ``params`` (cached: the hot path)."""
        key = (index, id(params))
        if key not in self._corrections:
            self._corrections[key] = ardupilot.CompassCorrection.from_params(index, params)
        return self._corrections[key]

    # --- input ---------------------------------------------------------------------------
    def add(self, msg: Any) -> list[Heading]:
        """Take one message from the vehicle; return the compensated headings it yields."""
        index = self.take(msg)
        h = self.heading(index) if index else None
        return [h] if h is not None else []

    def take(self, msg: Any) -> int:
        """Take one message (only what must be done per message: its row kept for the next
        flush, the latest attitude and field noted); return the compass number when it was a
        magnetometer sample, else 0. Flushes every ``FLUSH_PERIOD_S`` of the vehicle's time."""
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.source:
            return 0
        mtype = msg.get_type()
        index = MAG_MESSAGES.get(mtype, 0)
        if mtype not in WANTED or index in self.unusable:
            return 0
        if mtype == "RAW_IMU":
            t: float | None = msg.time_usec * 1e-6
        elif mtype != "GPS_RAW_INT":
            t = msg.time_boot_ms * 1e-3
        else:
            t = None
        if t is not None:
            if t < self._boot_t - 1.0:  # the vehicle rebooted: what waits is of the old boot
                self._last_cut = {i: -math.inf for i in self._last_cut}
                self._rows = MessageRows(self.source)
                self._epoch += 1
                self._first_s = -math.inf
                self._latest.clear()
                self._flushed_s = -math.inf
            self._boot_t = t
            if self._first_s == -math.inf:
                self._first_s = t
            stamp = getattr(msg, "_timestamp", None)
            if stamp is not None:  # arrival on our clock, as a gyrocompass's
                self._arrival.append(stamp - t)
        if not (index and self.state == State.PUSHING):  # parameters in flux: not collected
            self._rows.add_own(msg, mtype)
        if mtype == "ATTITUDE":
            self._attitude = (msg.roll, msg.pitch, msg.rollspeed, msg.pitchspeed, t)
        elif index:
            self._latest[index] = (t, msg.xmag, msg.ymag, msg.zmag)
        if t is not None:
            self._flush_when_due(t, t)
        return index

    def take_block(self, block: RowBlock) -> list[int]:
        """:meth:`take` of every row of a block of RAW_IMU, SCALED_IMUn and ATTITUDE rows (the
        live link's :class:`~companion.link.framing.RowBlock`) at once, with numpy; return the
        compass numbers with a sample in it. A block that is not all of this vehicle's rows of
        compasses in use, steps back in time (the vehicle rebooted) or comes while pushing goes
        row by row through :meth:`take`."""
        columns = block.columns()
        t = np.empty(len(block))
        for name, (at, rows) in columns.items():
            t[at] = rows["time_usec"] * 1e-6 if name == "RAW_IMU" else \
                rows["time_boot_ms"] * 1e-3
        last = self._rows.clock.t_s  # (take's and the rows' reboot tests, on the whole block)
        if block.source != self.source or self.state == State.PUSHING \
                or any(MAG_MESSAGES.get(name, 0) in self.unusable for name in columns) \
                or (len(t) > 1 and float(np.min(np.diff(t))) < -1.0) or t[0] < self._boot_t - 1.0 \
                or (math.isfinite(last) and t[0] < last - BOOT_JUMP_S):
            return sorted({i for m in block.messages() if (i := self.take(m))})
        self._boot_t = float(t[-1])
        if self._first_s == -math.inf:
            self._first_s = float(t[0])
        self._arrival.extend((block.arrival_s - t[-self._arrival.maxlen:]).tolist())
        self._rows.add_rows(t, block.arrival_s, columns)
        indices = []
        for name, (at, rows) in columns.items():
            r, t_s = rows[-1].item(), float(t[at[-1]])
            if name == "ATTITUDE":
                self._attitude = (*(r[k] for k in _ATTITUDE_AT), t_s)
            else:
                index = MAG_MESSAGES[name]
                self._latest[index] = (t_s, *(r[k] for k in _MAG_AT[name]))
                indices.append(index)
        self._flush_when_due(float(t[0]), float(t[-1]))
        return sorted(indices)

    def _flush_when_due(self, first_s: float, t_s: float) -> None:
        """After messages timed from ``first_s`` to ``t_s``: the flush of every
        ``FLUSH_PERIOD_S``, or what stands for it."""
        if t_s - self._flushed_s >= FLUSH_PERIOD_S:
            if self._flushed_s == -math.inf:
                self._flushed_s = first_s  # the first flush waits a period of data
            elif self.state == State.PUSHING:  # no field is taken: what waits stays bounded
                _trim(self._rows, t_s - CONTEXT_S, -math.inf)
            elif self.auto_flush or t_s - self._flushed_s >= MAX_BUFFER_S:
                self.flush()  # (the service's flushes stalled, e.g. by a long solve: bounded)

    def flush(self) -> int:
        """Align what is buffered into the reservoirs, here and now; return the number of
        samples added. :meth:`flush_job` is the same in two halves, for a worker thread."""
        job = self.flush_job()
        return self.finish_flush(job())

    @property
    def boot_time_s(self) -> float:
        """The vehicle's boot time of its latest timed message."""
        return self._boot_t

    def flush_due(self, min_period_s: float = FLUSH_PERIOD_S) -> bool:
        """Time for a flush: a quarter of the time collected since the vehicle booted (or we
        joined), at least ``min_period_s`` and at most ``FLUSH_PERIOD_S`` of its time since the
        last one — often while the first samples come, in cheap batches later."""
        period = min(FLUSH_PERIOD_S, max(min_period_s, 0.25 * (self._boot_t - self._first_s)))
        return self._boot_t - self._flushed_s >= period

    def flush_job(self) -> Callable[[], _Flushed]:
        """Take the buffered rows (a swap: cheap, on the caller's thread) and return the job
        that aligns them into the reservoirs — CPU-bound, run aside while :meth:`take` goes
        on; hand its result to :meth:`finish_flush` back on this thread."""
        rows, self._rows = self._rows, MessageRows(self.source)
        self._rows.clock = rows.clock  # one boot clock: the detached rows no longer tick it
        self._flushed_s = self._boot_t
        arrival, epoch, cuts = list(self._arrival), self._epoch, dict(self._last_cut)
        params = self.params  # replaced, never changed, by set_params: those of these rows
        return lambda: self._align(rows, arrival, epoch, cuts, params)

    def finish_flush(self, done: _Flushed) -> int:
        """Put back the rows a later flush still needs, in front of those taken meanwhile."""
        if done.epoch != self._epoch:  # the vehicle rebooted meanwhile: they are of the old boot
            return done.added
        self._last_cut = done.last_cut
        kept, new = done.kept, self._rows
        new.mag = {name: kept.mag[name] + new.mag[name] for name in new.mag}
        for name in ("attitude", "gps", "global_position", "system_time", "gps_unix",
                     "record_time"):
            setattr(new, name, getattr(kept, name) + getattr(new, name))
        self._update_lag()  # at once: a step before the first calibration drops little
        return done.added

    def _align(self, rows: MessageRows, arrival: list[float], epoch: int,
               last_cut: dict[int, float], params: dict[str, float]) -> _Flushed:
        """The flush's work on detached rows (thread-safe: touches no row :meth:`take` adds
        to; the reservoirs lock). What stays buffered afterwards: the magnetometer rows not
        yet aligned, ``CONTEXT_S`` of attitude and position, a tail of clock offsets."""
        data = rows.log_data("live")
        boot_t = rows.clock.t_s
        if len(data.attitude.t_s) < 2 or not data.mags:
            _trim(rows, boot_t - CONTEXT_S, boot_t - MAG_WAIT_S)
            return _Flushed(rows, last_cut, epoch, 0)
        cut = float(data.attitude.t_s.max()) - ALIGN_MARGIN_S
        data = replace(data, param_events=tuple(ParamEvent(math.nan, int(data.attitude.boot[-1]),
                                                           k, v) for k, v in params.items()))
        gps = gps_yaw_track(data)
        gyro = self._gyro_track(int(data.attitude.boot[-1]), arrival)
        if self.reference is None:  # once: the reservoir must not mix references
            self.reference = choose_reference(self.settings.reference, params,
                                              gps_yaw=gps is not None,
                                              gyrocompass=gyro is not None)
        track = {"gps-yaw": gps, "gyrocompass": gyro}.get(self.reference.yaw_source)
        if self.reference.yaw_source in ("gps-yaw", "gyrocompass") and track is None:
            _trim(rows, cut - CONTEXT_S, cut)  # no reference now: skip
            return _Flushed(rows, {i: cut for i in last_cut}, epoch, 0)
        added = 0
        # before a calibration, the lag is measured by a chunk's own fit (a yaw-free one, some
        # 40 ms, is most of a flush's cost): on one compass a flush, in turn, since all share it
        measured = [m.index for m in data.mags if self.settings.compass in (None, m.index)]
        self._aligned_flushes += 1
        turn = measured[self._aligned_flushes % len(measured)] if measured else None
        for mag in data.mags:
            keep = (mag.t_s > last_cut[mag.index]) & (mag.t_s <= cut)
            if not keep.any() or (self.settings.compass not in (None, mag.index)):
                continue
            sub = MagStream(mag.index, mag.message, mag.t_s[keep], mag.boot[keep],
                            mag.field_mG[keep])
            def aligned(lag_s: float) -> Any:
                return align(data, sub, max_gap_s=self.settings.max_gap_s,
                             position=self.settings.position,
                             decimal_year=self.settings.decimal_year,
                             field_model=self.settings.field_model, yaw_track=track,
                             lag_s=lag_s)
            try:
                s = aligned(self.lag_s)
            except LogError:
                self.rejected += len(sub.t_s)  # e.g. no GPS fix yet: nothing to align against
                last_cut[mag.index] = cut
                continue
            if self._first_lag(s):  # the chunk again, with the lag it showed
                s = aligned(self.lag_s)
            self.rejected += sum(s.rejected.values())
            self._measure_lag(s, own_fit=mag.index == turn)
            orientation = self._orientation(mag.index, params)
            self.reservoirs.setdefault(mag.index, SampleReservoir(self._capacity)).add(
                s, orientation)
            self.messages[mag.index] = mag.message
            last_cut[mag.index] = cut
            added += len(s)
            self._declination_deg = float(np.degrees(np.arctan2(s.field_ned_mG[-1, 1],
                                                                s.field_ned_mG[-1, 0])))
        self._year = geomag.decimal_year(cut + data.unix_offset_s) \
            if math.isfinite(data.unix_offset_s) else None
        _trim(rows, cut - CONTEXT_S, cut)
        return _Flushed(rows, last_cut, epoch, added)

    def buffered(self) -> int:
        """Rows waiting in the buffer (all streams): bounded, whatever the time at sea."""
        r = self._rows
        return (sum(len(v) for v in r.mag.values()) + len(r.attitude) + len(r.gps)
                + len(r.global_position) + len(r.system_time) + len(r.gps_unix)
                + len(r.record_time) + len(r.params))

    def _measure_lag(self, s: Any, own_fit: bool = True) -> None:
        """Residual lag of a fresh, continuous chunk under the current calibration (the
        reservoir is spread, not continuous: the lag is measured here, before it); with no
        calibration yet, by the chunk's own fit if ``own_fit``."""
        r = self._result(s.index)
        if self.settings.lag_s is not None or len(s) < 20:
            return
        if r is None:  # no calibration yet: the chunk's own fit, as the replay measures it
            if not own_fit or self.reference is None or len(s) < LAG_CHUNK_MIN:
                return
            try:
                est = lag_of(s, vertical_only=not self.reference.measured)
            except FitError:
                return
            self._add_lag(est)
            return
        local = r.anomaly.apply(s.field_ned_mG)  # the field the model was fitted against
        fitted_in = self._correction(s.index, self.calibration.current_params).orientation
        raw = s.raw_mG @ self._orientation(s.index) @ fitted_in.T  # into the model's frame
        if self.calibration.reference.measured:
            earth_body = frames.earth_to_body(local, s.roll_rad, s.pitch_rad, s.yaw_rad)
            est = estimate_lag(s.t_s, s.boot, earth_body, raw, r.fit.model)
        else:  # no trusted yaw: by the vertical alone (pipeline.lag_of)
            est = estimate_lag_vertical(s.t_s, s.boot, s.roll_rad, s.pitch_rad, raw, r.fit.model,
                                        local[:, 2])
        self._add_lag(est)

    def _first_lag(self, s: Any) -> bool:
        """Before any lag is known (none given, none measured, none restored): the first chunk
        long enough measures it with its own fit (``pipeline.lag_of``, as the replay does), so
        that no sample is kept aligned with a lag far off (in circles a yaw-free fit takes the
        turn rate times the lag for a soft-iron rotation about the vertical: 0.11 s at 21°/s,
        2.3°, on real ArduPilot SITL). True when the lag was set: align the chunk again."""
        if self.lag_known or self.settings.lag_s is not None or self.reference is None \
                or len(s) < LAG_CHUNK_MIN:
            return False
        try:
            est = lag_of(s, vertical_only=not self.reference.measured)
        except FitError:
            return False
        self.lag_known = True
        if not (np.isfinite(est.lag_s) and abs(est.lag_s) >= max(2.0 * est.sigma_s, LAG_MIN_S)):
            return False
        self.lag_s += est.lag_s
        return True

    def _add_lag(self, est: LagEstimate) -> None:
        if np.isfinite(est.sigma_s) and est.sigma_s > 0:
            self._lag_sum[0] += est.lag_s / est.sigma_s ** 2
            self._lag_sum[1] += 1.0 / est.sigma_s ** 2

    def _update_lag(self) -> None:
        """Apply the lag measured since the last step (to the samples to come: those kept stay
        as they are; after :meth:`_first_lag` the steps are small). The lag is saved with the
        samples in the state directory, so a restart does not measure it afresh."""
        num, den = self._lag_sum
        if den <= 0:
            return
        step, sigma = num / den, 1.0 / np.sqrt(den)
        if abs(step) > max(2.0 * sigma, LAG_MIN_S):
            self.lag_s += step
            self._lag_sum = [0.0, 0.0]

    def _gyro_track(self, boot: int, arrival: list[float]) -> YawTrack | None:
        """The gyrocompass's recent headings on the vehicle's boot clock: both are stamped on
        arrival by our clock, so the arrival offset of the vehicle's messages maps them."""
        if self.gyrocompass is None or not arrival:
            return None
        track = self.gyrocompass()
        ok = track.valid
        if np.count_nonzero(ok) < 2:
            return None
        t = track.unix_s[ok] - float(np.median(arrival))
        return YawTrack(t, np.full(len(t), boot, dtype=np.int64),
                        np.radians(track.heading_true_deg[ok]), "gyrocompass")

    # --- solving -------------------------------------------------------------------------
    def ready_to_solve(self) -> bool:
        return any(len(r) >= self.min_samples for r in self.reservoirs.values())

    def solve_job(self) -> Callable[[], Calibration] | None:
        """A snapshot of the reservoirs and parameters, as a job that runs the replay pipeline
        on it: CPU-bound, so the service runs it in a thread while messages keep coming."""
        self._update_lag()
        lag = LagEstimate(self.lag_s, 0.0, 0)
        chosen = [(res, self._orientation(index)) for index, res in sorted(self.reservoirs.items())
                  if len(res) >= self.min_samples]
        year = self.settings.decimal_year or self._year
        if not chosen or year is None:
            return None
        params, settings, reference = dict(self.params), self.settings, self.reference

        def job() -> Calibration:  # the reservoirs' snapshot is taken in the job (they lock)
            samples = [replace(res.samples(orientation), lag=lag) for res, orientation in chosen]
            return calibrate_samples(samples, params, settings, year, reference)
        return job

    def accept(self, cal: Calibration) -> None:
        self.solves += 1
        self.calibration = cal
        self._affine.clear()
        self._corrections = {k: v for k, v in self._corrections.items()
                             if k[1] == id(self.params)}

    def solve(self) -> Calibration | None:
        """Solve now, in this thread."""
        job = self.solve_job()
        if job is None:
            return None
        self.accept(job())
        return self.calibration

    def progress(self, message: str = "") -> Progress:
        out = []
        by_index = {r.index: r for r in self.calibration.compasses} if self.calibration else {}
        for index, res in sorted(self.reservoirs.items()):
            r = by_index.get(index)
            s = res.samples(np.eye(3)) if r is None else None
            if r is not None:
                o = r.observability
                out.append(CompassProgress(index, len(res), o.heading_span_deg, o.roll_range_deg,
                                           o.pitch_range_deg, o.predicted_heading_error_deg,
                                           r.status, o.missing_motion))
            elif s is not None:
                from companion.estimation.observability import heading_span_deg

                rr = tuple(float(x) for x in np.degrees(np.percentile(s.roll_rad, [2, 98])))
                pr = tuple(float(x) for x in np.degrees(np.percentile(s.pitch_rad, [2, 98])))
                out.append(CompassProgress(index, len(res), heading_span_deg(s.yaw_rad), rr, pr,
                                           math.nan, "collecting"))
        return Progress(self.state, self._boot_t, tuple(out), self.solves, message)

    # --- heading -------------------------------------------------------------------------
    def _orientation(self, index: int, params: dict[str, float] | None = None) -> np.ndarray:
        return ardupilot.CompassCorrection.from_params(
            index, self.params if params is None else params).orientation

    def heading(self, index: int) -> Heading | None:
        """The compensated heading of compass ``index`` at its latest sample, tilted by the
        latest ATTITUDE carried to the sample's time by its rates (None before both came).
        Scalar arithmetic on a cached affine map: computed only when an output wants one."""
        latest = self._latest.get(index)
        if self._attitude is None or latest is None:
            return None
        t, x, y, z = latest
        if not (x or y or z):
            return None
        roll, pitch, roll_rate, pitch_rate, t_att = self._attitude
        dt = min(max(t - t_att, -0.2), 0.2)  # the tilt at the mag sample, from the rates
        roll, pitch = roll + roll_rate * dt, pitch + pitch_rate * dt
        m = self._affine.get(index)
        if m is None:
            m = self._affine[index] = self._heading_map(index)
        if m.dequantise:  # ArduPilot truncates toward zero: the middle of the interval
            x, y, z = (v + math.copysign(0.5, v) if v else 0.0 for v in (x, y, z))
        (a, b, c), (d, e, f), (g, h, k) = m.matrix
        bx, by, bz = (a * x + b * y + c * z + m.offset[0], d * x + e * y + f * z + m.offset[1],
                      g * x + h * y + k * z + m.offset[2])
        # frames.level: Ry(pitch) @ Rx(roll) @ body, in scalars (the hot path)
        cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
        x1, x2 = cr * by - sr * bz, sr * by + cr * bz
        lx, ly, lz = cp * bx + sp * x2, x1, cp * x2 - sp * bx
        mag_deg = math.degrees(math.atan2(-ly, lx)) % 360.0
        decl = self._declination_deg + m.declination_anomaly_deg
        true_deg = (mag_deg + decl) % 360.0 if math.isfinite(decl) else math.nan
        horizontal = math.hypot(lx, ly)
        return Heading(index, t, mag_deg, true_deg, decl, m.predicted_deg, m.calibrated,
                       math.hypot(m.predicted_deg, m.declination_sigma_deg),
                       math.sqrt(bx * bx + by * by + bz * bz), horizontal, lz,
                       math.degrees(math.atan2(lz, horizontal)), m.vehicle_error_deg)

    def _heading_map(self, index: int) -> _HeadingMap:
        """Published field -> compensated body field of compass ``index``, under the current
        parameters and calibration: affine (undoing ArduPilot's correction, then the Poisson
        model's, eq. (1)), so taken from the exact maps at 0 and the unit vectors."""
        r = self._result(index)
        if r is None or self.calibration is None:
            return _HeadingMap(((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
                               (0.0, 0.0, 0.0), False, math.nan, 0.0, math.nan, False,
                               math.nan)
        current = self._correction(index, self.params)
        # raw in the frame the model was fitted in (the orientation at solve time)
        fitted_in = self._correction(index, self.calibration.current_params).orientation
        points = np.vstack([np.zeros(3), np.eye(3)])
        body = r.fit.model.correct(current.undo(points) @ fitted_in.T)
        offset, matrix = body[0], (body[1:] - body[0]).T
        return _HeadingMap(tuple(tuple(float(v) for v in row) for row in matrix),  # type: ignore[arg-type]
                           tuple(float(v) for v in offset), True,  # type: ignore[arg-type]
                           r.observability.predicted_heading_error_deg,
                           r.anomaly.declination_deg, r.declination_sigma_deg, True,
                           r.vehicle_error_deg)

    def _result(self, index: int):
        if self.calibration is None or self.calibration.status != "ok":
            return None
        return next((r for r in self.calibration.compasses if r.index == index), None)

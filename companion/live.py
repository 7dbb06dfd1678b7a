"""The live collector: MAVLink messages in, calibration and compensated heading out. Pure.

A state machine (ArduPilot's CompassCalibrator is the model), changed only by
:meth:`Collector.set_state` and reported as immutable :class:`Progress` snapshots::

    COLLECTING -> SOLVING -> READY -> PUSHING -> VERIFIED
         ^           |         |        |  ^  `---> ROLLED_BACK, FAILED (rollback in doubt),
         `-----------'         |        |  |        REFUSED (nothing written)
                               |        v  | (disarmed)
                               |      PENDING (armed: waiting to push)
                               `--(more data)--> SOLVING

Messages are buffered for a few seconds, then aligned by the replay pipeline's own
:func:`companion.samples.align` (attitude interpolation, undoing the vehicle's *current*
parameters, WMM), and kept in a bounded, well-spread :class:`SampleReservoir` per compass:
memory is O(1) in time at sea. :meth:`Collector.solve` runs :func:`calibrate_samples`, the same
code path as ``companion replay``. No sockets, clocks or files here: time comes in messages.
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
from companion.pipeline import (LAG_MIN_S, Calibration, Reference, Settings, calibrate_samples,
                                choose_reference, gps_yaw_track)
from companion.samples import SampleReservoir, YawTrack, align
from companion.sources import LogError, MagStream, ParamEvent
from companion.sources.tlog import MAG_MESSAGES, _Collector as MessageRows

ALIGN_MARGIN_S = 0.5  # mag samples this close to the newest attitude wait for the next flush
CONTEXT_S = 2.0  # attitude kept across flushes for interpolation
MIN_SAMPLES = 200
WANTED = {*MAG_MESSAGES, "ATTITUDE", "GPS_RAW_INT", "GLOBAL_POSITION_INT", "SYSTEM_TIME"}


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


def _keep_from(pending: list[Any], t_s: float) -> list[Any]:
    """The buffered messages still needed after a flush: those stamped ``t_s`` or later, and
    the unstamped ones (GPS_RAW_INT is on the UNIX clock, not the boot clock) that arrived
    after the first of those — not every GPS fix since the start, flush after flush."""
    times = [message_time_s(m) for m in pending]
    first = next((i for i, t in enumerate(times) if t is not None and t >= t_s), len(pending))
    return [m for m, t in zip(pending[first:], times[first:]) if t is None or t >= t_s]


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
        self._pending: list[Any] = []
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

    # --- state ---------------------------------------------------------------------------
    def set_state(self, state: State) -> None:
        self.state = state

    def set_params(self, params: dict[str, float]) -> None:
        """The vehicle's parameters now (read at start, and again after every push).

        Samples still waiting for alignment were published under the old parameters: drop them.
        """
        self.params = dict(params)
        self._corrections.clear()
        self._pending = [m for m in self._pending if m.get_type() not in MAG_MESSAGES]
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
        if (msg.get_srcSystem(), msg.get_srcComponent()) != self.source:
            return []
        mtype = msg.get_type()
        if mtype not in WANTED or MAG_MESSAGES.get(mtype) in self.unusable:
            return []
        t = message_time_s(msg)
        if t is not None and t < self._boot_t - 1.0:  # the vehicle rebooted
            self._last_cut = {i: -math.inf for i in self._last_cut}
            self._pending = []
        if t is not None:
            self._boot_t = t
            if hasattr(msg, "_timestamp"):  # arrival on our clock, as a gyrocompass's
                self._arrival.append(msg._timestamp - t)
        self._pending.append(msg)
        if mtype == "ATTITUDE":
            self._attitude = (msg.roll, msg.pitch, msg.rollspeed, msg.pitchspeed, t)
        if mtype in MAG_MESSAGES:
            return self._heading(msg, MAG_MESSAGES[mtype], t)
        return []

    def flush(self) -> int:
        """Align what is buffered into the reservoirs; return the number of samples added."""
        rows = MessageRows(self.source)
        for m in self._pending:
            rows.add(m)
        data = rows.log_data("live")
        if len(data.attitude.t_s) < 2 or not data.mags:
            return 0
        cut = float(data.attitude.t_s.max()) - ALIGN_MARGIN_S
        data = replace(data, param_events=tuple(ParamEvent(math.nan, int(data.attitude.boot[-1]),
                                                           k, v) for k, v in self.params.items()))
        gps = gps_yaw_track(data)
        gyro = self._gyro_track(int(data.attitude.boot[-1]))
        if self.reference is None:  # once: the reservoir must not mix references
            self.reference = choose_reference(self.settings.reference, self.params,
                                              gps_yaw=gps is not None,
                                              gyrocompass=gyro is not None)
        track = {"gps-yaw": gps, "gyrocompass": gyro}.get(self.reference.yaw_source)
        if self.reference.yaw_source in ("gps-yaw", "gyrocompass") and track is None:
            self._last_cut = {i: cut for i in self._last_cut}  # no reference now: skip
            return 0
        added = 0
        for mag in data.mags:
            keep = (mag.t_s > self._last_cut[mag.index]) & (mag.t_s <= cut)
            if not keep.any() or (self.settings.compass not in (None, mag.index)):
                continue
            sub = MagStream(mag.index, mag.message, mag.t_s[keep], mag.boot[keep],
                            mag.field_mG[keep])
            try:
                s = align(data, sub, max_gap_s=self.settings.max_gap_s,
                          position=self.settings.position, decimal_year=self.settings.decimal_year,
                          field_model=self.settings.field_model, yaw_track=track,
                          lag_s=self.lag_s)
            except LogError:
                self.rejected += len(sub.t_s)  # e.g. no GPS fix yet: nothing to align against
                self._last_cut[mag.index] = cut
                continue
            self.rejected += sum(s.rejected.values())
            self._measure_lag(s)
            orientation = self._orientation(mag.index)
            self.reservoirs.setdefault(mag.index, SampleReservoir(self._capacity)).add(
                s, orientation)
            self.messages[mag.index] = mag.message
            self._last_cut[mag.index] = cut
            added += len(s)
            self._declination_deg = float(np.degrees(np.arctan2(s.field_ned_mG[-1, 1],
                                                                s.field_ned_mG[-1, 0])))
        self._year = geomag.decimal_year(cut + data.unix_offset_s) \
            if math.isfinite(data.unix_offset_s) else None
        self._pending = _keep_from(self._pending, cut - CONTEXT_S)
        return added

    def _measure_lag(self, s: Any) -> None:
        """Residual lag of a fresh, continuous chunk under the current calibration (the
        reservoir is spread, not continuous: the lag is measured here, before it)."""
        r = self._result(s.index)
        if r is None or self.settings.lag_s is not None or len(s) < 20:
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
        if np.isfinite(est.sigma_s) and est.sigma_s > 0:
            self._lag_sum[0] += est.lag_s / est.sigma_s ** 2
            self._lag_sum[1] += 1.0 / est.sigma_s ** 2

    def _update_lag(self) -> None:
        num, den = self._lag_sum
        if den <= 0:
            return
        step, sigma = num / den, 1.0 / np.sqrt(den)
        if abs(step) > max(2.0 * sigma, LAG_MIN_S):
            self.lag_s += step
            self._lag_sum = [0.0, 0.0]

    def _gyro_track(self, boot: int) -> YawTrack | None:
        """The gyrocompass's recent headings on the vehicle's boot clock: both are stamped on
        arrival by our clock, so the arrival offset of the vehicle's messages maps them."""
        if self.gyrocompass is None or not self._arrival:
            return None
        track = self.gyrocompass()
        ok = track.valid
        if np.count_nonzero(ok) < 2:
            return None
        t = track.unix_s[ok] - float(np.median(self._arrival))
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
        samples = [replace(res.samples(self._orientation(index)), lag=lag)
                   for index, res in sorted(self.reservoirs.items())
                   if len(res) >= self.min_samples]
        year = self.settings.decimal_year or self._year
        if not samples or year is None:
            return None
        params, settings, reference = dict(self.params), self.settings, self.reference
        return lambda: calibrate_samples(samples, params, settings, year, reference)

    def accept(self, cal: Calibration) -> None:
        self.solves += 1
        self.calibration = cal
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
            s = res.samples(np.eye(3))
            r = by_index.get(index)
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
    def _orientation(self, index: int) -> np.ndarray:
        return ardupilot.CompassCorrection.from_params(index, self.params).orientation

    def _heading(self, msg: Any, index: int, t: float | None) -> list[Heading]:
        if self._attitude is None or t is None:
            return []
        field = np.array([[msg.xmag, msg.ymag, msg.zmag]], dtype=float)
        if not field.any():
            return []
        roll, pitch, roll_rate, pitch_rate, t_att = self._attitude
        dt = min(max(t - t_att, -0.2), 0.2)  # the tilt at the mag sample, from the rates
        roll, pitch = roll + roll_rate * dt, pitch + pitch_rate * dt
        current = self._correction(index, self.params)
        r = self._result(index)
        if r is not None and self.calibration is not None:
            # raw in the frame the model was fitted in (the orientation at solve time)
            fitted_in = self._correction(index, self.calibration.current_params).orientation
            body = r.fit.model.correct(current.undo(ardupilot.dequantise(field)) @ fitted_in.T)
            predicted = r.observability.predicted_heading_error_deg
            decl = self._declination_deg + r.anomaly.declination_deg  # the local field's
            decl_sigma = r.declination_sigma_deg
        else:
            body, predicted = field, math.nan
            decl, decl_sigma = self._declination_deg, math.nan
        lvl = frames.level(body, roll, pitch)[0]  # once: the hot path (frames.heading's way)
        mag_deg = math.degrees(math.atan2(-lvl[1], lvl[0])) % 360.0
        true_deg = float(frames.wrap_360(mag_deg + decl)) if math.isfinite(decl) else math.nan
        horizontal, vertical = float(np.hypot(lvl[0], lvl[1])), float(lvl[2])
        return [Heading(index, t, mag_deg, true_deg, decl, predicted, r is not None,
                        float(np.hypot(predicted, decl_sigma)), float(np.linalg.norm(body)),
                        horizontal, vertical, math.degrees(math.atan2(vertical, horizontal)),
                        r.vehicle_error_deg if r is not None else math.nan)]

    def _result(self, index: int):
        if self.calibration is None or self.calibration.status != "ok":
            return None
        return next((r for r in self.calibration.compasses if r.index == index), None)

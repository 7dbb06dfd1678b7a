"""The calibration pipeline: log data -> aligned samples -> Poisson fit -> parameters, deviation.

One code path for replay and live: :func:`calibrate_compass` takes aligned samples, whatever
their source; :func:`calibrate` runs it on every compass of a log. Pure: no files, no printing.
"""

from __future__ import annotations

import concurrent.futures
import os
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from companion import ardupilot, fieldfree, frames, geomag, insufficient, model, quality
from companion.estimation.fit import OBSERVED_RATIO, FitError, PoissonFit, Prior, fit_poisson
from companion.estimation.observability import (ErrorBudget, Observability, error_budget,
                                                observability)
from companion.estimation.lag import LagEstimate, estimate_lag, estimate_lag_vertical
from companion.estimation.localfield import (ANOMALY_TERMS, FieldAnomaly, MeasuredField, combine,
                                             estimable_anomalies, fit_joint, measured_field,
                                             vehicle_model)
from companion.estimation import uncertainty
from companion.estimation.yawfree import fit_yaw_free, fit_yaw_free_joint
from companion.vehicle_params import VehicleOutcome, VehicleWide, choose, vehicle_wide
from companion.samples import (CompassSamples, ParamTimeline, YawTrack, align, chart_missing,
                               describe_rates, thinned, with_lag)
from companion.sources import LogData, LogError, MagStream

Array = NDArray[np.float64]
T, U = TypeVar("T"), TypeVar("U")
TRUSTED_YAW_SOURCES = {2: "GPS", 3: "GPS with compass fallback", 6: "ExternalNav", 8: "GSF"}


@dataclass(frozen=True)
class Settings:
    """What the user chose; defaults are the CLI's defaults."""

    compass: int | None = None  # None: every compass in the log
    max_predicted_error_deg: float = 1.0
    vertical_error_deg: float = uncertainty.VERTICAL_ERROR_DEG  # σB of the reference's
    # roll/pitch, random part (real EKF in waves: 0.15° / 0.26°), correlated over ...
    reference_correlation_s: float = uncertainty.REFERENCE_CORRELATION_S  # ... this time
    vertical_bias_deg: float = uncertainty.VERTICAL_BIAS_DEG  # σ of its constant bias
    vertical_drift_deg: float = uncertainty.VERTICAL_DRIFT_DEG  # σ of the bias's slow change
    max_dropped_rotation_deg: float = 0.05
    max_gap_s: float = 0.25
    field_model: str = "wmm"
    position: tuple[float, float] | None = None
    decimal_year: float | None = None
    reference: str = "auto"  # one of REFERENCES
    lag_s: float | None = None  # magnetometer behind attitude; None: estimate it
    prior_sigma_F: float = 0.05  # how far the ship's field may be from the current calibration
    prior_sigma_M_mG: float = 1000.0  # hard iron: anything; soft iron: small
    local_field: str = "auto"  # one of LOCAL_FIELD: estimate the chart's error, or trust it
    known_scale: bool = False  # the magnetometer's gain is trusted: the intensity is estimable
    reference_heading_error_deg: float = 0.1  # σ of the true-heading reference, per sample
    reference_heading_lag_s: float = uncertainty.HEADING_LAG_SIGMA_S  # σ of its timing error
    reference_wander_deg: float | None = None  # its slow wander's σ (None: by its kind)
    reference_wander_s: float | None = None  # ... and correlation time
    force_external: bool = False  # an internal compass may be made external for its rotation
    set_primary: bool = False  # write COMPASS_PRIMARY / COMPASS_USEn when one compass is best
    write_declination: bool = False  # write the local declination (COMPASS_DEC, AUTODEC = 0)


REFERENCES = ("auto", "attitude", "gps-yaw", "gyrocompass", "none")
LOCAL_FIELD = ("auto", "chart")
GPS_YAW_MIN_FRACTION = 0.5  # of the GPS fixes carrying a dual-antenna yaw, to use it


@dataclass(frozen=True)
class Reference:
    """Where the heading the fit is referred to comes from, and whether it can be trusted."""

    yaw_source: str  # "attitude", "gps-yaw", "gyrocompass" or "none" (yaw-free solve)
    circular: bool  # the reference heading comes from the compass being calibrated
    ek3_src1_yaw: int | None
    reason: str
    requested: str = "auto"

    @property
    def measured(self) -> bool:
        """Is there a heading to compare the compass with, sample by sample?"""
        return self.yaw_source != "none"


@dataclass(frozen=True, eq=False)
class CompassResult:
    samples: CompassSamples
    fit: PoissonFit
    observability: Observability
    budget: ErrorBudget
    solution: ardupilot.ParamSolution
    coefficients: model.DeviationCoefficients
    card: model.DeviationCard
    heading_raw_deg: Array  # (N,) magnetic heading of the uncorrected field
    heading_vehicle_deg: Array  # (N,) as the vehicle corrects it now
    heading_compensated_deg: Array  # (N,) with this calibration
    reference_heading_deg: Array  # (N,) true heading of the reference
    declination_deg: Array  # (N,) local: the chart's plus the estimated anomaly
    anomaly: FieldAnomaly  # local field minus chart, as estimated with this compass
    measured: MeasuredField  # heading-errors paper (1)-(3) of the compensated samples
    declination_sigma_deg: float  # of the declination used for true heading
    true_heading_error_deg: float  # predicted, 1σ: the magnetic one and the declination's
    heading_rms_before_deg: float
    heading_rms_after_deg: float
    status: str  # "ok" or "insufficient"
    vehicle: VehicleOutcome | None = None  # what the vehicle gets, and the error it will show
    status_reason: str = ""  # why the status is not "ok"

    @property
    def index(self) -> int:
        return self.samples.index

    @property
    def vehicle_error_deg(self) -> float:
        """Predicted heading error ArduPilot will show (1σ): with the parameters proposed, or
        with its current ones where they are kept; the fit's own figure without a plan."""
        return self.vehicle.predicted_heading_error_deg if self.vehicle is not None \
            else self.observability.predicted_heading_error_deg


@dataclass(frozen=True, eq=False)
class Calibration:
    status: str
    earth_field: geomag.EarthField
    reference: Reference
    compasses: tuple[CompassResult, ...]
    params_source: str  # "log" or "defaults"
    current_params: dict[str, float]
    warnings: tuple[str, ...] = field(default_factory=tuple)
    vehicle: VehicleWide | None = None  # which compass to trust; the declination

    @property
    def anomaly(self) -> FieldAnomaly:
        """The local field against the chart, from every compass's estimate."""
        return combine([r.anomaly for r in self.compasses])


def choose_reference(requested: str, params: dict[str, float], *, gps_yaw: bool,
                     gyrocompass: bool) -> Reference:
    """The reference for this run: the one asked for, or with ``auto`` the best available —
    a trusted EKF yaw, else dual-antenna GPS yaw, else a gyrocompass, else the yaw-free solve."""
    att = yaw_reference(params)
    ek3 = att.ek3_src1_yaw
    if requested not in REFERENCES:
        raise LogError(f"unknown reference {requested!r} (choose from {', '.join(REFERENCES)})")
    if requested == "attitude":
        return Reference("attitude", att.circular, ek3, att.reason + (
            " (used because --reference attitude insists)" if att.circular else ""), requested)
    if requested == "gps-yaw" and not gps_yaw:
        raise LogError("--reference gps-yaw: no dual-antenna GPS yaw (GPS_RAW_INT.yaw) here")
    if requested == "gyrocompass" and not gyrocompass:
        raise LogError("--reference gyrocompass: no gyrocompass heading was given")
    if requested == "gps-yaw" or (requested == "auto" and att.circular and gps_yaw):
        return Reference("gps-yaw", False, ek3, "dual-antenna GPS yaw" + (
            f"; not the EKF yaw: {att.reason}" if att.circular else ""), requested)
    if requested == "gyrocompass" or (requested == "auto" and att.circular and gyrocompass):
        return Reference("gyrocompass", False, ek3, "gyrocompass true heading (NMEA)" + (
            f"; not the EKF yaw: {att.reason}" if att.circular else ""), requested)
    if requested == "none" or att.circular:
        return Reference("none", False, ek3, "yaw-free solve: roll, pitch and the World "
                         "Magnetic Model only" + (f", since {att.reason}" if att.circular else ""),
                         requested)
    return Reference("attitude", False, ek3, att.reason, requested)


def without_chart(reference: Reference, why: str) -> Reference:
    """The reference where no chart gives the field (``why``: "no position" or "no date"): the
    yaw-free solve, which needs no declination (:mod:`companion.fieldfree`); a heading
    reference asked for by name needs the chart's declination, and is refused for it."""
    if reference.requested not in ("auto", "none"):
        raise insufficient.NoPosition() if why == "no position" else insufficient.NoDate()
    if reference.yaw_source == "none":
        return replace(reference, reason=reference.reason.replace(
            "the World Magnetic Model", f"the field the samples show ({why})"))
    return Reference("none", False, reference.ek3_src1_yaw, f"yaw-free solve: {why}, so the "
                     f"field is estimated from the samples and the {reference.yaw_source} "
                     "heading (true, against a declination not known here) is not used",
                     reference.requested)


def yaw_reference(params: dict[str, float]) -> Reference:
    """Is ATTITUDE.yaw independent of the compass? EKF3 source 1 decides."""
    value = params.get("EK3_SRC1_YAW")
    if value is None:
        return Reference("attitude", True, None,
                         "EK3_SRC1_YAW not in the log: the EKF yaw may come from the compass")
    v = int(value)
    if v in TRUSTED_YAW_SOURCES:
        return Reference("attitude", False, v, f"EKF yaw from {TRUSTED_YAW_SOURCES[v]}")
    return Reference("attitude", True, v,
                     f"EK3_SRC1_YAW={v}: the EKF yaw comes from the compass being calibrated, "
                     "so fitting against it is circular")


def _rms(x: Array) -> float:
    return float(np.sqrt(np.mean(np.square(x)))) if len(x) else float("nan")


@dataclass(frozen=True, eq=False)
class CompassFit:
    """First stage of one compass: the fit and what it says, before parameters are chosen."""

    samples: CompassSamples
    fit: PoissonFit
    observability: Observability
    budget: ErrorBudget
    field_ned_mG: Array  # (3,) mean local field over the samples
    anomaly: FieldAnomaly


def reference_errors(s: CompassSamples, settings: Settings, reference: Reference
                     ) -> uncertainty.ReferenceErrors:
    """The reference's errors as the user states them (honest defaults), and the lag's σ."""
    lag_sigma = float(getattr(s.lag, "sigma_s", 0.0) or 0.0)
    return uncertainty.ReferenceErrors.stated(
        vertical_error_deg=settings.vertical_error_deg,
        correlation_s=settings.reference_correlation_s,
        vertical_bias_deg=settings.vertical_bias_deg,
        vertical_drift_deg=settings.vertical_drift_deg, yaw_source=reference.yaw_source,
        yaw_error_deg=settings.reference_heading_error_deg,
        lag_sigma_s=lag_sigma if np.isfinite(lag_sigma) else 0.0,
        heading_lag_sigma_s=settings.reference_heading_lag_s,
        yaw_wander_deg=settings.reference_wander_deg, yaw_wander_s=settings.reference_wander_s)


def fit_compass(s: CompassSamples, settings: Settings, reference: Reference,
                current: dict[str, float], chart: geomag.EarthField | None = None) -> CompassFit:
    """Fit one compass's aligned samples and judge the motion: by batch least squares against
    the reference heading (vessel paper (6)-(8)), jointly with the local field's error against
    the chart where the reference allows, or yaw-free when there is none; what the motion
    cannot show stays at the current calibration (a loose prior). ``chart``: the field model
    here, whose own uncertainty an anomaly estimate must beat."""
    roll, pitch, yaw = s.roll_rad, s.pitch_rad, s.yaw_rad
    prior = Prior.loose(ardupilot.CompassCorrection.from_params(s.index, current).implied_model(),
                        settings.prior_sigma_F, settings.prior_sigma_M_mG)
    earth_body = frames.earth_to_body(s.field_ned_mG, roll, pitch, yaw)  # T_i (eq. 4-5)
    errors = reference_errors(s, settings, reference)
    motion = uncertainty.Motion(s.t_s, s.boot, roll, pitch, yaw, s.field_ned_mG, errors)
    field_free = chart is not None and chart.estimated  # no chart: the samples' own field
    if settings.local_field == "chart" and not field_free:
        estimate, why = (), tuple((n, "the chart is trusted (--local-field chart)")
                                  for n in ANOMALY_TERMS)
    else:  # field-free: the intensity too, about the samples' own at the current gain
        estimate, why = estimable_anomalies(reference.measured, reference.circular,
                                            settings.known_scale or field_free)
    if field_free:
        why = tuple((n, "unknown: no chart and no true-heading reference (magnetic heading "
                     "only)") if n == "declination" else (n, w) for n, w in why)
    anomaly = FieldAnomaly(not_estimated=why)
    chart_sigma = None if chart is None or field_free else np.array([
        np.radians(chart.declination_sigma_deg), np.radians(chart.inclination_sigma_deg),
        chart.intensity_sigma_nT / chart.total_nT])
    if reference.yaw_source == "none":
        # started from the fit against the vehicle's own yaw: circular, but near (a sphere
        # through a short arc of headings is not)
        start = fit_poisson(earth_body, s.raw_mG, prior=prior).model \
            if np.all(np.isfinite(yaw)) else None

        def solve(p: Prior) -> PoissonFit:
            nonlocal anomaly
            joint = fit_yaw_free_joint(s.raw_mG, roll, pitch, s.field_ned_mG, start=start,
                                       prior=p, estimate=estimate, chart_sigma=chart_sigma,
                                       known_scale=settings.known_scale or field_free,
                                       not_estimated=why, motion=motion,
                                       free=estimate if field_free else ())
            anomaly = joint.anomaly
            return joint.fit
    elif not estimate:
        def solve(p: Prior) -> PoissonFit:
            return fit_poisson(earth_body, s.raw_mG, prior=p, motion=motion)
    else:  # the Poisson model with the local field's error against the chart (joint fit)
        def solve(p: Prior) -> PoissonFit:
            nonlocal anomaly
            joint = fit_joint(s.raw_mG, roll, pitch, yaw, s.field_ned_mG, prior=p,
                              known_scale=settings.known_scale, estimate=estimate,
                              chart_sigma=chart_sigma, not_estimated=why, motion=motion)
            anomaly = joint.anomaly
            return joint.fit
    fit = solve(prior)
    # partial observability: what the data barely see is held at the current calibration,
    # not left to drift with the noise (flat water: c, f, k against P, Q, R)
    unseen = [t for t, seen in fit.estimated(OBSERVED_RATIO).items() if not seen]
    if unseen:  # a kept term is only as good as the current calibration: its covariance
        # counts that calibration's own error and what it drags the free terms by (U6); both
        # covariances honest, the terms are held only where holding predicts better — with a
        # heading reference; the yaw-free solve always holds them (its loose solution can run
        # far along what no heading shows, beyond what a linear covariance can say)
        loose, loose_anomaly = fit, anomaly
        held = replace(solve(prior.pinning(unseen)), prior=prior, kept=tuple(unseen))

        def predicted(f: PoissonFit, a: FieldAnomaly) -> float:
            return observability(f, np.mean(a.apply(s.field_ned_mG), axis=0), yaw, roll,
                                 pitch, settings.max_predicted_error_deg
                                 ).predicted_heading_error_deg

        fit = held
        if reference.measured and predicted(loose, loose_anomaly) < predicted(held, anomaly):
            fit, anomaly = replace(loose, kept=tuple(unseen)), loose_anomaly
    if anomaly.estimated:  # from here on the samples carry the local field
        s = replace(s, field_ned_mG=anomaly.apply(s.field_ned_mG))
    mean_field = np.mean(s.field_ned_mG, axis=0)
    h_mG = float(np.hypot(mean_field[0], mean_field[1]))
    incl = float(np.degrees(np.arctan2(mean_field[2], h_mG)))
    obs = observability(fit, mean_field, yaw, roll, pitch, settings.max_predicted_error_deg)
    sigma_k = float(np.mean(fit.sigma_mG[:2]))
    budget = error_budget(sigma_k, h_mG, incl, errors.vertical_sigma_deg)
    return CompassFit(s, fit, obs, budget, mean_field, anomaly)


def realise(cf: CompassFit, current: dict[str, float], solution: ardupilot.ParamSolution,
            settings: Settings, measured: bool = True,
            chart_declination_sigma_deg: float = float("nan"),
            outcome: VehicleOutcome | None = None) -> CompassResult:
    """Deviation coefficients, card, headings and measured field of a fitted compass with its
    parameters ``solution`` (chosen while the others' were ``current``);
    ``chart_declination_sigma_deg``: the field model's own (WMM error model)."""
    s, fit, field_ned = cf.samples, cf.fit, cf.field_ned_mG
    h_mG, z_mG = float(np.hypot(field_ned[0], field_ned[1])), float(field_ned[2])
    roll, pitch = s.roll_rad, s.pitch_rad
    coef = model.deviation_coefficients(fit.model, h_mG, z_mG)

    decl = np.degrees(np.arctan2(s.field_ned_mG[:, 1], s.field_ned_mG[:, 0]))
    ref = frames.wrap_360(np.degrees(s.yaw_rad))
    hdg_raw, hdg_vehicle, hdg_comp = np.degrees(frames.heading(  # (3, N, 3): one levelling
        np.stack([s.raw_mG, s.published_mG, fit.model.correct(s.raw_mG)]), roll, pitch))
    used = fit.weights > 0
    if not measured:  # no heading to compare with: the vehicle's yaw is the compass's own
        used = np.zeros_like(used)
    ref_mag = ref - decl
    dev_before = frames.wrap_180(ref_mag - hdg_vehicle)
    dev_after = frames.wrap_180(ref_mag - hdg_comp)

    now = ardupilot.CompassCorrection.from_params(s.index, current)
    new = ardupilot.CompassCorrection.from_params(s.index, {**current, **solution.params})

    def reads(corr: ardupilot.CompassCorrection):
        return lambda b: corr.apply(fit.model.distort(b) @ now.orientation)  # r_s = O^T r_b

    headings = model.card_headings_deg()
    card = model.DeviationCard(
        headings,
        model.deviation_deg(reads(now), h_mG, z_mG, headings),
        model.deviation_deg(reads(new), h_mG, z_mG, headings),
        model.binned_deviation(ref_mag[used], dev_before[used]),
        model.binned_deviation(ref_mag[used], dev_after[used]))
    ok = cf.observability.predicted_heading_error_deg <= settings.max_predicted_error_deg
    mfield = measured_field(fit.model.correct(s.raw_mG), roll, pitch,
                           s.yaw_rad if measured else None, sigma_k_mG=cf.budget.sigma_k_mG,
                           sigma_B_deg=cf.budget.sigma_B_deg,
                           sigma_reference_deg=settings.reference_heading_error_deg)
    decl_sigma = cf.anomaly.declination_sigma_deg if "declination" in cf.anomaly.estimated \
        else chart_declination_sigma_deg
    true_error = float(np.hypot(cf.observability.predicted_heading_error_deg, decl_sigma))
    why = "" if ok else (f"predicted heading error {cf.observability.predicted_heading_error_deg:.3f}"
                         f"° above {settings.max_predicted_error_deg:g}°")
    if ok and outcome is not None and \
            outcome.predicted_heading_error_deg > settings.max_predicted_error_deg:
        ok, why = False, (f"on the vehicle {outcome.predicted_heading_error_deg:.3f}° predicted "
                          f"({outcome.method}, {outcome.decision}) above "
                          f"{settings.max_predicted_error_deg:g}°")
    return CompassResult(s, fit, cf.observability, cf.budget, solution, coef, card,
                         frames.wrap_360(hdg_raw), frames.wrap_360(hdg_vehicle),
                         frames.wrap_360(hdg_comp), ref, decl, cf.anomaly, mfield,
                         float(decl_sigma), true_error, _rms(dev_before[used]),
                         _rms(dev_after[used]), "ok" if ok else "insufficient", outcome, why)


def realise_all(fits: list[CompassFit], current: dict[str, float], settings: Settings,
                measured: bool = True, chart_declination_sigma_deg: float = float("nan")
                ) -> list[CompassResult]:
    """Parameters for every compass by the heading the vehicle will show
    (:func:`companion.vehicle_params.choose`: the custom rotations to whom they gain most, the
    current calibration kept where the new one is not better). Then the rest, side by side."""
    plans = choose(fits, current, settings, measured)
    return per_compass(lambda cf: realise(cf, *plans[cf.samples.index][:2], settings, measured,
                                          chart_declination_sigma_deg,
                                          plans[cf.samples.index][2]), fits)


def calibrate_samples(samples: list[CompassSamples], params: dict[str, float],
                      settings: Settings, decimal_year: float,
                      reference: Reference | None = None,
                      earth_field: geomag.EarthField | None = None) -> Calibration:
    """Calibrate aligned samples of one or more compasses, given the vehicle's parameters now.

    The one code path of replay and live: both come here with samples from :func:`align`.
    ``earth_field``: the field the samples were aligned with where no chart could give it
    (:mod:`companion.fieldfree`); else the chart's at the middle sample.
    """
    warnings: list[str] = []
    has_compass_params = any(k.startswith("COMPASS_") for k in params)
    if not has_compass_params:
        warnings.append("no COMPASS_* parameters known: assumed ArduPilot defaults "
                        "(no correction applied by the vehicle)")
    if params.get("COMPASS_MOTCT", 0) not in (0, 0.0):
        warnings.append("COMPASS_MOTCT is set: motor compensation is not undone")
    if reference is None:
        reference = choose_reference(settings.reference, params, gps_yaw=False,
                                     gyrocompass=False)
    if reference.circular:
        warnings.append("CIRCULAR REFERENCE: " + reference.reason + "; the fit learns the "
                        "compass's own error and its accuracy figures cannot be trusted")
    mid = len(samples[0]) // 2
    ef = earth_field or geomag.earth_field(float(samples[0].lat_deg[mid]),
                                           float(samples[0].lon_deg[mid]), 0.0, decimal_year,
                                           settings.field_model)
    if ef.estimated:
        warnings.append(fieldfree.note(ef))
    results = realise_all(per_compass(lambda s: insufficient.fitting(
        s.index, lambda: _angles(s),
        lambda: fit_compass(s, settings, reference, params, ef)), samples),
                          params, settings, reference.measured, ef.declination_sigma_deg)
    if ef.estimated:  # no declination is known: no true heading
        results = [replace(r, declination_deg=np.full(len(r.declination_deg), np.nan))
                   for r in results]
    for r in results:
        warnings.extend(r.solution.warnings)
        bad_input = quality.describe(r.index, r.samples.quality)
        if bad_input:
            warnings.append(bad_input)
    status = "ok" if all(r.status == "ok" for r in results) else "insufficient"
    return Calibration(status, ef, reference, tuple(results),
                       "log" if has_compass_params else "defaults", params, tuple(warnings),
                       vehicle_wide(results, params, settings, ef.declination_deg))


def per_compass(fn: Callable[[T], U], items: list[T]) -> list[U]:
    """``fn`` over the compasses, in threads: numpy lets go of the GIL in its heavy loops, so
    two compasses take little more than one on two cores."""
    if len(items) < 2:
        return [fn(x) for x in items]
    with concurrent.futures.ThreadPoolExecutor(min(len(items), os.cpu_count() or 1)) as pool:
        return list(pool.map(fn, items))


LAG_MIN_S = 0.0005  # smaller steps are left alone
LAG_SAMPLES = 50_000  # the lag is estimated on at most this many samples


def lag_of(s: CompassSamples, vertical_only: bool = False) -> LagEstimate:
    """Lag of a compass behind the attitude, from a fit against the attitude as it is, by the
    whole field — or, with ``vertical_only`` (no trusted yaw: the EKF's pull on the yaw moves
    with the rolling), from a yaw-free fit by the vertical alone."""
    earth_body = frames.earth_to_body(s.field_ned_mG, s.roll_rad, s.pitch_rad, s.yaw_rad)
    fit = fit_poisson(earth_body, s.raw_mG)
    if vertical_only:  # the circular fit is a start, not a model: its F learnt the yaw's pull
        free = fit_yaw_free(s.raw_mG, s.roll_rad, s.pitch_rad, s.field_ned_mG, start=fit.model)
        return estimate_lag_vertical(s.t_s, s.boot, s.roll_rad, s.pitch_rad, s.raw_mG,
                                     free.model, s.field_ned_mG[:, 2], free.weights)
    return estimate_lag(s.t_s, s.boot, earth_body, s.raw_mG, fit.model, fit.weights)


def _angles(s: CompassSamples) -> tuple[Array, Array, Array, Array]:
    return s.t_s, s.yaw_rad, s.roll_rad, s.pitch_rad


def gps_yaw_track(log: LogData) -> YawTrack | None:
    """The dual-antenna GPS yaw of a log as a reference track, if it has enough of it."""
    g = log.gps
    ok = np.isfinite(g.yaw_deg) & (g.fix_type >= 3)
    if len(ok) == 0 or ok.mean() < GPS_YAW_MIN_FRACTION:
        return None
    return YawTrack(g.t_s[ok], g.boot[ok], np.radians(g.yaw_deg[ok]), "gps-yaw")


def calibrate(log: LogData, settings: Settings = Settings(),
              gyrocompass: YawTrack | None = None) -> Calibration:
    """Calibrate every compass of a log (or the one chosen). ``gyrocompass``: a true-heading
    track on the log's boot clock (from an NMEA file recorded beside it). A compass with no
    usable sample (a dead sensor) is left out, with the reason in the warnings, and the others
    calibrated; with none left, the reason is the error."""
    found = {m.index: len(m.t_s) for m in log.mags}
    stray = quality.stray_compasses(found)
    mags = [m for m in log.mags if settings.compass in (None, m.index) and m.index not in stray]
    if not mags:
        have = ", ".join(str(m.index) for m in log.mags) or "none"
        raise LogError(f"{log.path}: no compass {settings.compass} in the log (compasses: {have})")
    params = ParamTimeline.from_log(log).final
    missing = {m.index: lost for m in mags
               if (lost := quality.missing_compass_params(m.index, params))}
    mags = [m for m in mags if m.index not in missing]
    if not mags:
        raise LogError(f"{log.path}: {quality.describe_missing(missing)}")
    gps = gps_yaw_track(log)
    reference = choose_reference(settings.reference, params, gps_yaw=gps is not None,
                                 gyrocompass=gyrocompass is not None)
    no_chart = chart_missing(log, settings.position, settings.decimal_year)
    sample_field = None  # with no chart, the field-free solve's (companion/fieldfree.py)
    if no_chart is not None:
        reference = without_chart(reference, no_chart)
        sample_field = fieldfree.sample_field(
            log, mags, no_chart, max_gap_s=settings.max_gap_s,
            decimal_year=settings.decimal_year, params=params,
            prior_sigma_F=settings.prior_sigma_F, prior_sigma_M_mG=settings.prior_sigma_M_mG)
    track = {"gps-yaw": gps, "gyrocompass": gyrocompass}.get(reference.yaw_source)

    def aligned(mag: MagStream, lag_s: float) -> CompassSamples:
        return align(log, mag, max_gap_s=settings.max_gap_s, position=settings.position,
                     decimal_year=settings.decimal_year, field_model=settings.field_model,
                     yaw_track=track, lag_s=lag_s, sparse=True, field=sample_field)

    def lagged(mag: MagStream) -> CompassSamples:
        if settings.lag_s is not None:
            return replace(aligned(mag, settings.lag_s), lag=LagEstimate(settings.lag_s, 0.0, 0))
        s0 = aligned(mag, 0.0)
        few = thinned(s0, LAG_SAMPLES)  # evenly: central differences still see the roll
        s, lag = few, LagEstimate(0.0, 0.0, 0)
        for _ in range(4):  # the estimate is a linearisation: a few passes settle it
            step = lag_of(s, vertical_only=not reference.measured)
            if abs(step.lag_s) < max(2.0 * step.sigma_s, LAG_MIN_S):
                break
            lag = LagEstimate(lag.lag_s + step.lag_s, step.sigma_s, step.samples)
            s = with_lag(log, few, lag.lag_s, settings.max_gap_s, track, True)
        return replace(with_lag(log, s0, lag.lag_s, settings.max_gap_s, track, True)
                       if lag.lag_s else s0, lag=lag)

    def lagged_or_why(mag: MagStream) -> CompassSamples | LogError | FitError:
        try:
            return insufficient.fitting(mag.index, lambda: _angles(aligned(mag, 0.0)),
                                        lambda: lagged(mag))
        except (LogError, FitError) as exc:  # this compass's data, or the whole log's
            return exc

    outcomes = per_compass(lagged_or_why, mags)
    by_index = {m.index: m for m in mags}
    samples = [o for o in outcomes if isinstance(o, CompassSamples)]
    left_out = [f"left out: {o}" for o in outcomes if not isinstance(o, CompassSamples)]
    if not samples:  # nothing to calibrate: the first reason is the answer
        raise next(o for o in outcomes if not isinstance(o, CompassSamples))
    year = sample_field.decimal_year if sample_field is not None else \
        settings.decimal_year if settings.decimal_year is not None else geomag.decimal_year(
            float(np.median(samples[0].t_s)) + log.unix_offset_s)
    cal = calibrate_samples(samples, params, settings, year, reference, sample_field)
    said = ([quality.describe_stray(found, stray)] if stray else []) + (
        [quality.describe_missing(missing)] if missing else []) + left_out + [
        quality.describe_firmware(s.index, era) for s in samples
        if (era := quality.firmware_without(s.index, params))] + [
        note for s in samples if (note := describe_rates(log, s, by_index[s.index]))]
    return replace(cal, warnings=(*said, *cal.warnings)) if said else cal

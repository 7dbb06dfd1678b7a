"""Field-free calibration: a log with no position or no date, and none given (issue 13).

The World Magnetic Model needs both, so without them the field is unknown, but a calibration
of the magnetic heading does not need it. Without a position there is no GPS either, so the
heading reference is the compass-derived EKF yaw or none, and the yaw-free solve
(:mod:`companion.estimation.yawfree`) applies; it sees the field only through its vertical
component and horizontal intensity at each sample's roll and pitch. Its targets come from
the samples themselves (:func:`companion.estimation.fieldfree.sample_field`): the intensity,
at the current calibration's overall gain (a scale the heading cannot see), and the
inclination as a start, which the calibration's solve then frees under a broad prior and never
drops (``free``), so the predicted error counts it as the unknown it is. What cannot be known is
said: with no declination there is no true heading (NaN, "unknown") and no COMPASS_DEC, and
the calibration says "field: estimated from the samples, no position" (or "no date").
``--position`` and ``--date`` still win: with them the chart is used as always.
"""

from __future__ import annotations

from companion import ardupilot, geomag
from companion.estimation import fieldfree
from companion.estimation.fit import Prior
from companion.samples import align
from companion.sources import LogData, LogError, MagStream


def sample_field(log: LogData, mags: list[MagStream], why: str, *, max_gap_s: float,
                 decimal_year: float | None, params: dict[str, float], prior_sigma_F: float,
                 prior_sigma_M_mG: float) -> geomag.EarthField:
    """The field the solve needs, from the first compass that aligns (its samples, and its
    current calibration ``params`` with the loose prior's σ as the calibration's solve has
    it); ``why``: what the chart lacks (:func:`samples.chart_missing`)."""
    placeholder = geomag.estimated_field(1.0, 0.0, 0.0, why)
    first: LogError | None = None
    for mag in mags:
        try:
            s = align(log, mag, max_gap_s=max_gap_s, sparse=True, field=placeholder)
        except LogError as exc:  # this compass has nothing aligned: the next one may
            first = first or exc
            continue
        prior = Prior.loose(ardupilot.CompassCorrection.from_params(mag.index, params)
                            .implied_model(), prior_sigma_F, prior_sigma_M_mG)
        f = fieldfree.sample_field(s.published_mG, s.raw_mG, s.roll_rad, s.pitch_rad,
                                   s.yaw_rad, prior)
        return geomag.estimated_field(f.total_mG, f.inclination_deg, f.yaw_offset_deg, why,
                                      float("nan") if decimal_year is None else decimal_year)
    assert first is not None, "no compass to estimate the field from"
    raise first


def note(ef: geomag.EarthField) -> str:
    """What a field-free calibration is, in one warning."""
    return (f"field: {ef.chart}: the World Magnetic Model needs the position and date; "
            f"intensity {ef.total_nT / 100.0:.0f} mG (at the current calibration's gain) and "
            f"inclination {ef.inclination_deg:.1f}° of the samples, the inclination estimated "
            "with each compass and counted in the predicted error; magnetic heading only: the "
            "declination is unknown, so no true heading and no COMPASS_DEC; give --position "
            "LAT,LON and --date YYYY-MM-DD for the chart's field")

"""Earth field from the World Magnetic Model of the log's date (through pygeomag), NED, mG.

Each WMM is valid for five years from its epoch; the chart is chosen by the date (``CHARTS``):
WMM2010 for 2010-2015, WMM2015v2 for 2015-2020 (NOAA's out-of-cycle revision, which replaces
WMM2015), WMM2020, WMM2025; ``wmmhr`` is WMMHR2025 (2025-2030 only). A date outside every chart
is a :class:`GeomagError` naming the span and ``--date``. The uncertainty is the chart's own
error model (pygeomag's); WMM2010, which pygeomag gives none for, takes WMM2015's (its
successor's, of the same size: NOAA/BGS technical reports).

pygeomag takes altitude in km and a decimal year; it is pure Python (about 1 ms a call), so
values are cached per position cell (``CELL_DEG``) and ``YEAR_STEP``: the model is smooth on that scale
(well under 1 nT per cell), and a long log then costs a handful of calls.
"""

from __future__ import annotations

import datetime as dt
import functools
import threading
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pygeomag import GeoMag

CELL_DEG = 0.02
YEAR_STEP = 1e-3  # cache step of the date: about 9 hours
MODELS = ("wmm", "wmmhr")
# family -> (first year of validity, coefficient file, chart name), by epoch; each is valid 5 years
CHARTS: dict[str, tuple[tuple[float, str, str], ...]] = {
    "wmm": ((2010.0, "wmm/WMM_2010.COF", "WMM2010"), (2015.0, "wmm/WMM_2015v2.COF", "WMM2015v2"),
            (2020.0, "wmm/WMM_2020.COF", "WMM2020"), (2025.0, "wmm/WMM_2025.COF", "WMM2025")),
    "wmmhr": ((2025.0, "wmm/WMMHR_2025.COF", "WMMHR2025"),),
}
LIFE_SPAN_YEARS = 5.0
_CALL = threading.Lock()  # a GeoMag keeps its working arrays on itself: one call at a time


class GeomagError(ValueError):
    """Position or date outside what the model covers."""


@dataclass(frozen=True)
class EarthField:
    """Model field at one place and date (heading-errors paper (1)-(2) quantities)."""

    model: str  # the family asked for: "wmm" or "wmmhr"
    lat_deg: float
    lon_deg: float
    alt_m: float
    decimal_year: float
    north_nT: float
    east_nT: float
    down_nT: float
    declination_sigma_deg: float
    inclination_sigma_deg: float
    intensity_sigma_nT: float
    chart: str = "WMM2025"  # the chart of the date: "WMM2010" ... "WMM2025", "WMMHR2025"
    estimated: bool = False  # from the samples, not a chart (:func:`estimated_field`)

    @property
    def ned_mG(self) -> NDArray[np.float64]:
        return np.array([self.north_nT, self.east_nT, self.down_nT]) / 100.0

    @property
    def horizontal_nT(self) -> float:
        return float(np.hypot(self.north_nT, self.east_nT))

    @property
    def total_nT(self) -> float:
        return float(np.linalg.norm([self.north_nT, self.east_nT, self.down_nT]))

    @property
    def declination_deg(self) -> float:
        """NaN for a field estimated from the samples: no declination is known there."""
        if self.estimated:
            return float("nan")
        return float(np.degrees(np.arctan2(self.east_nT, self.north_nT)))

    @property
    def inclination_deg(self) -> float:
        return float(np.degrees(np.arctan2(self.down_nT, self.horizontal_nT)))


def chart_for(model: str, decimal_year: float) -> tuple[str, str]:
    """(coefficient file, chart name) of the chart of ``model`` valid at ``decimal_year``;
    GeomagError naming the span covered and --date otherwise."""
    if model not in CHARTS:
        raise GeomagError(f"unknown field model {model!r} (choose from {', '.join(MODELS)})")
    for start, path, name in reversed(CHARTS[model]):
        if start <= decimal_year <= start + LIFE_SPAN_YEARS:
            return path, name
    first, last = CHARTS[model][0][0], CHARTS[model][-1][0] + LIFE_SPAN_YEARS
    other = " (or --field-model wmm)" if model != "wmm" else ""
    raise GeomagError(f"{model}: no chart for the date {decimal_year:.2f}: the World Magnetic "
                      f"Model covers {first:.0f}-{last:.0f}; give the date with --date "
                      f"YYYY-MM-DD if the log's clock is wrong{other}")


@functools.lru_cache(maxsize=8)
def _geomag(path: str) -> GeoMag:
    return GeoMag(coefficients_file=path, high_resolution="WMMHR" in path)


def _uncertainty(result: object, year: float) -> tuple[float, float, float]:
    """(σD deg, σI deg, σF nT) of the chart's error model; WMM2015's for WMM2010."""
    if year < CHARTS["wmm"][1][0]:
        h = float(getattr(result, "h"))
        return float(np.hypot(0.23, 5430.0 / h)), 0.22, 152.0  # WMM2015 error model
    u = result.calculate_uncertainty()  # type: ignore[attr-defined]
    return u.d, u.i, u.f


@functools.lru_cache(maxsize=65536)
def _cell(model: str, lat_cell: int, lon_cell: int, alt_hm: int, year_key: int) -> EarthField:
    lat, lon = lat_cell * CELL_DEG, lon_cell * CELL_DEG
    year = year_key * YEAR_STEP
    path, chart = chart_for(model, year)
    try:
        with _CALL:
            r = _geomag(path).calculate(glat=lat, glon=lon, alt=alt_hm / 10.0, time=year)
            sigma = _uncertainty(r, year)
    except (ValueError, ArithmeticError) as exc:  # pygeomag raises ValueError outside its span
        raise GeomagError(f"{chart} has no field at {lat:.3f}, {lon:.3f}, {year:.2f}: {exc}") from exc
    return EarthField(model, lat, lon, alt_hm * 100.0, year, r.x, r.y, r.z, *sigma, chart=chart)


def earth_field(
    lat_deg: float, lon_deg: float, alt_m: float, decimal_year: float, model: str = "wmm"
) -> EarthField:
    """Model field at one position (cached per cell and date step)."""
    if not (np.isfinite(lat_deg) and np.isfinite(lon_deg) and -90 <= lat_deg <= 90):
        raise GeomagError(f"no valid position ({lat_deg}, {lon_deg})")
    lon = (lon_deg + 180.0) % 360.0 - 180.0
    alt_hm = int(round(np.clip(alt_m, -1000.0, 850e3) / 100.0))  # 100 m steps
    return _cell(model, int(round(lat_deg / CELL_DEG)), int(round(lon / CELL_DEG)), alt_hm,
                 int(round(decimal_year / YEAR_STEP)))


def estimated_field(total_mG: float, inclination_deg: float, yaw_offset_deg: float, why: str,
                    decimal_year: float = float("nan")) -> EarthField:
    """The field the solve needs where no chart can give it (``why``: "no position" or "no
    date", and none given): the samples' own intensity and inclination
    (:func:`companion.estimation.localfield.field_from_samples`). Its horizontal part points
    ``yaw_offset_deg`` from the vehicle's yaw north, the frame that yaw is in (the solves'
    starts use it; none of them sees it otherwise): it is no declination, and
    :attr:`EarthField.declination_deg` is NaN, unknown. No position, no σ of a chart: the
    inclination's is the solve's, which frees it (FREE_PRIOR_SIGMA)."""
    t_nT, inc, dec = total_mG * 100.0, np.radians(inclination_deg), np.radians(
        yaw_offset_deg if np.isfinite(yaw_offset_deg) else 0.0)
    return EarthField("estimated", float("nan"), float("nan"), float("nan"), decimal_year,
                      float(t_nT * np.cos(inc) * np.cos(dec)),
                      float(t_nT * np.cos(inc) * np.sin(dec)), float(t_nT * np.sin(inc)),
                      float("nan"), float("nan"), float("nan"),
                      chart=f"estimated from the samples, {why}", estimated=True)


def field_ned_mG(
    lat_deg: ArrayLike, lon_deg: ArrayLike, alt_m: ArrayLike, decimal_year: ArrayLike,
    model: str = "wmm",
) -> NDArray[np.float64]:
    """Model field (N, 3) NED in mG at N positions; one model call per distinct cell."""
    lat, lon, alt, year = np.broadcast_arrays(*(np.atleast_1d(np.asarray(a, float))
                                                for a in (lat_deg, lon_deg, alt_m, decimal_year)))
    # one integer key per cell (1-D unique is fast; row-wise unique of a (N, 4) array is not):
    # mixed radix over each cell index's span within this log, which is small
    cells = [np.round(lat / CELL_DEG), np.round(lon / CELL_DEG), np.round(alt / 100.0),
             np.round(year / YEAR_STEP)]
    key = np.zeros(len(lat), dtype=np.int64)
    for c in cells:
        lo = np.nanmin(c) if len(c) else 0.0
        c = (c - lo).astype(np.int64)
        key = key * (int(c.max(initial=0)) + 1) + c
    uniq, first, inverse = np.unique(key, return_index=True, return_inverse=True)
    values = np.array([earth_field(lat[i], lon[i], alt[i], year[i], model).ned_mG for i in first])
    return values[inverse.reshape(-1)]


def apply_anomaly(field_ned_mG: ArrayLike, declination_deg: float = 0.0,
                  inclination_deg: float = 0.0, intensity_pct: float = 0.0) -> NDArray[np.float64]:
    """Field (N, 3) NED mG with its declination and inclination shifted by these angles and its
    intensity scaled by (1 + intensity_pct/100): the local field where the chart is off."""
    b = np.atleast_2d(np.asarray(field_ned_mG, dtype=float))
    h = np.hypot(b[:, 0], b[:, 1])
    dec = np.arctan2(b[:, 1], b[:, 0]) + np.radians(declination_deg)
    inc = np.arctan2(b[:, 2], h) + np.radians(inclination_deg)
    f = np.linalg.norm(b, axis=1) * (1.0 + intensity_pct / 100.0)
    return np.stack([f * np.cos(inc) * np.cos(dec), f * np.cos(inc) * np.sin(dec),
                     f * np.sin(inc)], axis=1)


def decimal_year(unix_time_s: float) -> float:
    """Decimal year of a UNIX time (UTC), as the WMM takes it."""
    t = dt.datetime.fromtimestamp(float(unix_time_s), tz=dt.timezone.utc)
    start = dt.datetime(t.year, 1, 1, tzinfo=dt.timezone.utc)
    end = dt.datetime(t.year + 1, 1, 1, tzinfo=dt.timezone.utc)
    return t.year + (t - start).total_seconds() / (end - start).total_seconds()

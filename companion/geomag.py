"""Earth field from the World Magnetic Model (WMM2025 through pygeomag), NED, milligauss.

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
_CALL = threading.Lock()  # a GeoMag keeps its working arrays on itself: one call at a time


class GeomagError(ValueError):
    """Position or date outside what the model covers."""


@dataclass(frozen=True)
class EarthField:
    """Model field at one place and date (heading-errors paper (1)-(2) quantities)."""

    model: str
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
        return float(np.degrees(np.arctan2(self.east_nT, self.north_nT)))

    @property
    def inclination_deg(self) -> float:
        return float(np.degrees(np.arctan2(self.down_nT, self.horizontal_nT)))


@functools.lru_cache(maxsize=2)
def _geomag(model: str) -> GeoMag:
    if model not in MODELS:
        raise GeomagError(f"unknown field model {model!r} (choose from {', '.join(MODELS)})")
    if model == "wmmhr":
        return GeoMag(coefficients_file="wmm/WMMHR_2025.COF", high_resolution=True)
    return GeoMag(coefficients_file="wmm/WMM_2025.COF")


@functools.lru_cache(maxsize=65536)
def _cell(model: str, lat_cell: int, lon_cell: int, alt_hm: int, year_key: int) -> EarthField:
    lat, lon = lat_cell * CELL_DEG, lon_cell * CELL_DEG
    year = year_key * YEAR_STEP
    try:
        with _CALL:
            r = _geomag(model).calculate(glat=lat, glon=lon, alt=alt_hm / 10.0, time=year)
            u = r.calculate_uncertainty()
    except (ValueError, ArithmeticError) as exc:  # pygeomag raises ValueError outside its span
        raise GeomagError(f"{model} has no field at {lat:.3f}, {lon:.3f}, {year:.2f}: {exc}") from exc
    return EarthField(model, lat, lon, alt_hm * 100.0, year, r.x, r.y, r.z, u.d, u.i, u.f)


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

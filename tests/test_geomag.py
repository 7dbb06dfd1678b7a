import numpy as np
import pytest

from companion import geomag


# NOAA's WMM2025 test values (WMM2025_TestValues.txt): year, altitude km, lat, lon, declination
@pytest.mark.parametrize("year,alt_km,lat,lon,decl", [
    (2025.0, 0.0, 80.0, 0.0, 1.28), (2025.0, 0.0, 0.0, 120.0, -0.16),
    (2025.0, 0.0, -80.0, 240.0, 68.78), (2025.0, 100.0, 80.0, 0.0, 0.85),
    (2027.5, 0.0, 80.0, 0.0, 2.59), (2027.5, 100.0, -80.0, 240.0, 67.93),
])
def test_noaa_declination(year, alt_km, lat, lon, decl):
    f = geomag.earth_field(lat, lon, alt_km * 1000.0, year)
    assert f.declination_deg == pytest.approx(decl, abs=0.011)


def test_vectorised_matches_scalar_and_caches():
    lat = np.array([59.9, 59.9001, 60.5, 59.9])
    lon = np.array([30.3, 30.3, 31.0, 30.3])
    ned = geomag.field_ned_mG(lat, lon, 0.0, 2026.5)
    for i in range(4):
        assert ned[i] == pytest.approx(geomag.earth_field(lat[i], lon[i], 0, 2026.5).ned_mG)
    assert np.array_equal(ned[0], ned[3])
    # mG = nT / 100, and the total is Earth-like
    assert 300.0 < np.linalg.norm(ned[0]) < 600.0


def test_uncertainty_from_error_model():
    f = geomag.earth_field(59.9, 30.3, 0.0, 2026.5)
    # WMM2025 error model: σD = sqrt(0.26² + (5417/H)²)
    assert f.declination_sigma_deg == pytest.approx(np.hypot(0.26, 5417 / f.horizontal_nT), rel=1e-3)


@pytest.mark.parametrize("lat,lon", [(np.nan, 0.0), (91.0, 0.0), (0.0, np.inf)])
def test_bad_position_is_an_error(lat, lon):
    with pytest.raises(geomag.GeomagError):
        geomag.earth_field(lat, lon, 0.0, 2026.0)


def test_decimal_year():
    assert geomag.decimal_year(1767225600.0) == pytest.approx(2026.0)  # 2026-01-01T00:00Z
    assert geomag.decimal_year(1767225600.0 + 365 * 86400 / 2) == pytest.approx(2026.5)


def test_concurrent_calls_from_threads_agree_with_sequential_ones():
    """pygeomag keeps its working arrays on the GeoMag object: the compasses are fitted in
    threads, so the calls must not interleave (they did: a corrupted field, det(I+F) < 0)."""
    import concurrent.futures

    from companion import geomag

    geomag._cell.cache_clear()
    lats = np.linspace(-60.0, 60.0, 40)
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        got = list(pool.map(lambda lat: geomag.earth_field(lat, 10.0, 0.0, 2026.5, "wmmhr").ned_mG,
                            lats))
    geomag._cell.cache_clear()
    want = [geomag.earth_field(lat, 10.0, 0.0, 2026.5, "wmmhr").ned_mG for lat in lats]
    np.testing.assert_allclose(np.array(got), np.array(want), rtol=0, atol=1e-9)

"""WGS-84 frame conversions against published values, pymap3d, and their own inverses."""

from __future__ import annotations

import numpy as np
import pymap3d
import pytest

from defoneos_mava.errors import UserError
from defoneos_mava.sim.geo import (
    GeoOrigin,
    ecef_to_geodetic,
    ecef_to_ned,
    geodetic_to_ecef,
    geodetic_to_ned,
    ned_to_ecef,
    ned_to_geodetic,
)

MM = 1e-3  # metres
WGS84 = pymap3d.Ellipsoid.from_name("wgs84")

# Origins chosen for where conversions go wrong: high latitude (meridians converge), the
# southern hemisphere (sign of latitude), the antimeridian (longitude wraps), and ordinary UK.
ORIGINS = [
    pytest.param((78.22, 15.65, 30.0), id="svalbard-78N"),
    pytest.param((-33.87, 151.21, 40.0), id="sydney-south"),
    pytest.param((-16.5, 179.9, 0.0), id="fiji-antimeridian"),
    pytest.param((54.45, -3.0, 300.0), id="lake-district"),
    pytest.param((51.48, 0.0, 45.0), id="greenwich"),
]
POINTS_PER_ORIGIN = 400  # 2,000 points in all


def _points_within(radius_m: float, count: int, seed: int) -> tuple[np.ndarray, ...]:
    """Random NED offsets, uniform in a ball of the given radius."""
    rng = np.random.default_rng(seed)
    direction = rng.normal(size=(3, count))
    direction /= np.linalg.norm(direction, axis=0)
    radius = radius_m * rng.uniform(size=count) ** (1.0 / 3.0)
    n, e, d = direction * radius
    return n, e, d


def _geodetic_error_m(lat_a, lon_a, alt_a, lat_b, lon_b, alt_b) -> np.ndarray:
    """Distance between two nearby geodetic points, in metres, from their angle differences."""
    dlat = np.radians(lat_a - lat_b)
    # Wrap the longitude difference so 179.999 and -179.999 count as close.
    dlon = np.radians((lon_a - lon_b + 180.0) % 360.0 - 180.0)
    north = dlat * WGS84.semimajor_axis
    east = dlon * WGS84.semimajor_axis * np.cos(np.radians(lat_b))
    return np.sqrt(north**2 + east**2 + (alt_a - alt_b) ** 2)


def _distance(a: tuple, b: tuple) -> np.ndarray:
    return np.sqrt(sum((np.asarray(p) - np.asarray(q)) ** 2 for p, q in zip(a, b)))


# --- published reference values -----------------------------------------------------------


@pytest.mark.parametrize(
    ("geodetic", "ecef"),
    [
        pytest.param((0.0, 0.0, 0.0), (6378137.0, 0.0, 0.0), id="equator-prime-meridian"),
        pytest.param((0.0, 90.0, 0.0), (0.0, 6378137.0, 0.0), id="equator-90E"),
        # The semi-minor axis b = a (1 - f).
        pytest.param((90.0, 0.0, 0.0), (0.0, 0.0, 6356752.314245), id="north-pole"),
        pytest.param((-90.0, 0.0, 100.0), (0.0, 0.0, -6356852.314245), id="south-pole-100m"),
    ],
)
def test_published_geodetic_to_ecef(geodetic, ecef):
    assert _distance(geodetic_to_ecef(*geodetic), ecef) < MM
    lat, lon, alt = ecef_to_geodetic(*ecef)
    assert abs(lat - geodetic[0]) < 1e-9 and abs(alt - geodetic[2]) < MM


def test_non_trivial_point_matches_pymap3d():
    point = (54.45, -3.0, 978.0)  # Scafell Pike, roughly
    expected = pymap3d.geodetic2ecef(*point, ell=WGS84)
    assert _distance(geodetic_to_ecef(*point), expected) < MM


# --- agreement with pymap3d ----------------------------------------------------------------


@pytest.mark.parametrize("origin", ORIGINS)
def test_agrees_with_pymap3d_within_10km(origin):
    lat0, lon0, alt0 = origin
    seed = int(1000 * (lat0 + 90) + (lon0 + 180))  # fixed, and different per origin
    n, e, d = _points_within(10_000.0, POINTS_PER_ORIGIN, seed=seed)
    ref_lat, ref_lon, ref_alt = pymap3d.ned2geodetic(n, e, d, lat0, lon0, alt0, ell=WGS84)

    # NED -> geodetic.
    lat, lon, alt = ned_to_geodetic(n, e, d, lat0, lon0, alt0)
    assert _geodetic_error_m(lat, lon, alt, ref_lat, ref_lon, ref_alt).max() < MM

    # geodetic -> NED.
    ours = geodetic_to_ned(ref_lat, ref_lon, ref_alt, lat0, lon0, alt0)
    theirs = pymap3d.geodetic2ned(ref_lat, ref_lon, ref_alt, lat0, lon0, alt0, ell=WGS84)
    assert _distance(ours, theirs).max() < MM

    # geodetic -> ECEF, and back.
    ecef = geodetic_to_ecef(ref_lat, ref_lon, ref_alt)
    assert _distance(ecef, pymap3d.geodetic2ecef(ref_lat, ref_lon, ref_alt, ell=WGS84)).max() < MM
    theirs_geo = pymap3d.ecef2geodetic(*ecef, ell=WGS84)
    assert _geodetic_error_m(*ecef_to_geodetic(*ecef), *theirs_geo).max() < MM


# --- round trips ---------------------------------------------------------------------------


@pytest.mark.parametrize("origin", ORIGINS)
def test_geodetic_ned_round_trip(origin):
    n, e, d = _points_within(10_000.0, POINTS_PER_ORIGIN, seed=7)
    lat, lon, alt = ned_to_geodetic(n, e, d, *origin)
    back = geodetic_to_ned(lat, lon, alt, *origin)
    assert _distance(back, (n, e, d)).max() < MM


def test_ecef_ned_round_trip():
    n, e, d = _points_within(10_000.0, 1000, seed=11)
    x, y, z = ned_to_ecef(n, e, d, 78.22, 15.65, 30.0)
    assert _distance(ecef_to_ned(x, y, z, 78.22, 15.65, 30.0), (n, e, d)).max() < MM


def test_ecef_geodetic_round_trip_everywhere():
    # Whole globe, poles and their neighbourhoods included, from a deep mine to geostationary.
    rng = np.random.default_rng(3)
    lat = np.concatenate(
        [rng.uniform(-90, 90, 2000), [90.0, -90.0, 89.999999, -89.999999, 0.0, 1e-9]]
    )
    lon = rng.uniform(-180, 180, lat.size)
    alt = rng.choice([-5_000.0, 0.0, 8_848.0, 400e3, 35_786e3], lat.size)
    ecef = geodetic_to_ecef(lat, lon, alt)
    # Position agreement in metres bounds the inverse's error directly, at every latitude.
    assert _distance(geodetic_to_ecef(*ecef_to_geodetic(*ecef)), ecef).max() < 0.1 * MM
    assert np.abs(ecef_to_geodetic(*ecef)[2] - alt).max() < 0.1 * MM


def test_geo_origin_methods_match_functions():
    origin = GeoOrigin(54.45, -3.0, 300.0)
    n, e, d = origin.to_ned(54.46, -2.99, 310.0)
    assert _distance((n, e, d), geodetic_to_ned(54.46, -2.99, 310.0, 54.45, -3.0, 300.0)) < MM
    assert _geodetic_error_m(*origin.to_geodetic(n, e, d), 54.46, -2.99, 310.0) < MM


def test_outputs_are_float64_and_broadcast():
    n, e, d = geodetic_to_ned(np.array([54.45, 54.46]), -3.0, 0.0, 54.45, -3.0, 0.0)
    assert n.dtype == np.float64 and n.shape == e.shape == d.shape == (2,)
    x, _, _ = geodetic_to_ecef(0, 0, 0)  # ints in, float64 out
    assert isinstance(x, np.ndarray) and x.dtype == np.float64


# --- bad input -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("call", "field"),
    [
        pytest.param(lambda: geodetic_to_ecef(91.0, 0.0, 0.0), "lat", id="lat-91"),
        pytest.param(lambda: geodetic_to_ecef(0.0, 181.0, 0.0), "lon", id="lon-181"),
        pytest.param(lambda: geodetic_to_ecef(0.0, 0.0, np.nan), "alt", id="alt-nan"),
        pytest.param(lambda: geodetic_to_ecef([0.0, np.nan], 0.0, 0.0), "lat", id="lat-nan"),
        pytest.param(lambda: ecef_to_geodetic(np.inf, 0.0, 0.0), "x", id="x-inf"),
        pytest.param(lambda: geodetic_to_ned(0, 0, 0, -91.0, 0, 0), "lat0", id="lat0-91"),
        pytest.param(lambda: ned_to_geodetic(np.nan, 0, 0, 0, 0, 0), "n", id="n-nan"),
        pytest.param(lambda: GeoOrigin(0.0, 181.0, 0.0), "lon", id="origin-lon-181"),
    ],
)
def test_bad_input_raises_user_error_naming_field(call, field):
    with pytest.raises(UserError) as caught:
        call()
    assert caught.value.field == field
    assert str(caught.value).startswith(f"{field}: ")
    assert caught.value.fix

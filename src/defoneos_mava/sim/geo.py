"""WGS-84 geodetic frames: geodetic (lat, lon, height), ECEF, and local NED about an origin.

The frames are PX4's: the simulator works in a local tangent plane about a geodetic origin,
x north, y east, z down (NED), and a geodetic position is latitude and longitude in degrees
with altitude as height above the WGS-84 ellipsoid in metres (not above mean sea level).

Everything here is numpy float64, not the float32 JAX of the physics loop. These functions run
once when a scenario loads, to place waypoints and vehicles, so speed does not matter, but
precision does: an ECEF coordinate is about 6.4e6 m, and float32 (about 7 significant digits)
would round it to roughly half a metre, far worse than the millimetre these conversions keep.

All functions take scalars or numpy arrays, broadcast them together, and return float64 arrays.
Angles are degrees at the API; radians only inside.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import UserError

Array = NDArray[np.float64]

# WGS-84 defining constants, and the quantities derived from them.
WGS84_A = 6378137.0  # semi-major axis, m
WGS84_F = 1.0 / 298.257223563  # flattening
WGS84_B = WGS84_A * (1.0 - WGS84_F)  # semi-minor axis, m
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)  # first eccentricity squared
WGS84_EP2 = WGS84_E2 / (1.0 - WGS84_E2)  # second eccentricity squared

# Bowring's iteration gains about three orders of magnitude of accuracy per step, so from a
# good start it reaches float64 round-off in two or three; the cap only guards against a loop
# that never ends on pathological input (points near the Earth's centre).
_LATITUDE_TOLERANCE_RAD = 1e-14  # about 0.06 nm on the surface
_MAX_BOWRING_ITERATIONS = 10


# --- validation ---------------------------------------------------------------------------


def _as_finite_float64(value: ArrayLike, field: str) -> Array:
    """Convert to a float64 array, refusing NaN and infinities, which would silently spread."""
    try:
        array = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise UserError(
            f"expected a number or array of numbers, got {value!r}",
            field=field,
            fix=f"give {field} as a number",
        ) from err
    if not np.all(np.isfinite(array)):
        raise UserError(
            f"must be finite, got {value!r}",
            field=field,
            fix=f"give {field} as a finite number (no NaN or infinity)",
        )
    return array


def _checked_in_range(value: ArrayLike, field: str, low: float, high: float, unit: str) -> Array:
    array = _as_finite_float64(value, field)
    if np.any((array < low) | (array > high)):
        bad = array[(array < low) | (array > high)].ravel()[0]
        raise UserError(
            f"must be within [{low:g}, {high:g}] {unit}, got {bad:g}",
            field=field,
            fix=f"give {field} in degrees between {low:g} and {high:g}",
        )
    return array


def _checked_latitude(value: ArrayLike, field: str = "lat") -> Array:
    return _checked_in_range(value, field, -90.0, 90.0, "degrees")


def _checked_longitude(value: ArrayLike, field: str = "lon") -> Array:
    return _checked_in_range(value, field, -180.0, 180.0, "degrees")


def _checked_geodetic(
    lat: ArrayLike, lon: ArrayLike, alt: ArrayLike, suffix: str = ""
) -> tuple[Array, Array, Array]:
    return (
        _checked_latitude(lat, "lat" + suffix),
        _checked_longitude(lon, "lon" + suffix),
        _as_finite_float64(alt, "alt" + suffix),
    )


def _checked_triple(
    a: ArrayLike, b: ArrayLike, c: ArrayLike, names: tuple[str, str, str]
) -> tuple[Array, Array, Array]:
    return (
        _as_finite_float64(a, names[0]),
        _as_finite_float64(b, names[1]),
        _as_finite_float64(c, names[2]),
    )


def _broadcast(*arrays: Array) -> tuple[Array, ...]:
    # Copies, so callers may never write through a read-only broadcast view.
    return tuple(np.array(a, dtype=np.float64) for a in np.broadcast_arrays(*arrays))


# --- geodetic <-> ECEF --------------------------------------------------------------------


def _prime_vertical_radius(sin_lat: Array) -> Array:
    """Radius of curvature in the prime vertical, N(lat)."""
    return WGS84_A / np.sqrt(1.0 - WGS84_E2 * sin_lat * sin_lat)


def _geodetic_rad_to_ecef(lat: Array, lon: Array, alt: Array) -> tuple[Array, Array, Array]:
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    n = _prime_vertical_radius(sin_lat)
    x = (n + alt) * cos_lat * np.cos(lon)
    y = (n + alt) * cos_lat * np.sin(lon)
    z = (n * (1.0 - WGS84_E2) + alt) * sin_lat
    return x, y, z


def geodetic_to_ecef(lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> tuple[Array, Array, Array]:
    """Geodetic (degrees, degrees, metres above the ellipsoid) to ECEF metres."""
    lat_a, lon_a, alt_a = _checked_geodetic(lat, lon, alt)
    x, y, z = _geodetic_rad_to_ecef(np.radians(lat_a), np.radians(lon_a), alt_a)
    return _broadcast(x, y, z)  # type: ignore[return-value]


def _bowring_latitude(p: Array, z: Array) -> Array:
    """Geodetic latitude (radians) from distance to the axis p and height z, by Bowring's
    method iterated to convergence.

    The reduced latitude beta is kept as an angle from atan2, never as tan(beta), so the
    iteration stays well conditioned at the poles where p -> 0.
    """
    beta = np.arctan2(z, (1.0 - WGS84_F) * p)  # start from the reduced latitude of a sphere
    lat = np.zeros_like(beta)
    for _ in range(_MAX_BOWRING_ITERATIONS):
        sin_b, cos_b = np.sin(beta), np.cos(beta)
        new_lat = np.arctan2(
            z + WGS84_EP2 * WGS84_B * sin_b**3,
            p - WGS84_E2 * WGS84_A * cos_b**3,
        )
        converged = np.all(np.abs(new_lat - lat) < _LATITUDE_TOLERANCE_RAD)
        lat = new_lat
        if converged:
            break
        beta = np.arctan2((1.0 - WGS84_F) * np.sin(lat), np.cos(lat))
    return lat


def _ecef_to_geodetic_rad(x: Array, y: Array, z: Array) -> tuple[Array, Array, Array]:
    p = np.hypot(x, y)
    lat = _bowring_latitude(p, z)
    lon = np.arctan2(y, x)
    sin_lat, cos_lat = np.sin(lat), np.cos(lat)
    n = _prime_vertical_radius(sin_lat)
    # Not p / cos(lat) - N, which divides by zero at the poles: this form projects the point
    # onto the normal and is accurate at every latitude.
    alt = p * cos_lat + (z + WGS84_E2 * n * sin_lat) * sin_lat - n
    return lat, lon, alt


def ecef_to_geodetic(x: ArrayLike, y: ArrayLike, z: ArrayLike) -> tuple[Array, Array, Array]:
    """ECEF metres to geodetic (degrees, degrees, metres above the ellipsoid).

    Accurate to well under 0.1 mm from deep below the surface to beyond geostationary
    orbit, poles included. Undefined near the Earth's centre, as geodetic latitude is.
    """
    x_a, y_a, z_a = _checked_triple(x, y, z, ("x", "y", "z"))
    lat, lon, alt = _ecef_to_geodetic_rad(*np.broadcast_arrays(x_a, y_a, z_a))
    return _broadcast(np.degrees(lat), np.degrees(lon), alt)  # type: ignore[return-value]


# --- ECEF <-> local NED -------------------------------------------------------------------


def _ned_basis(lat0: Array, lon0: Array) -> tuple[tuple[Array, Array, Array], ...]:
    """The north, east and down unit vectors at the origin, in ECEF components."""
    sin_lat, cos_lat = np.sin(lat0), np.cos(lat0)
    sin_lon, cos_lon = np.sin(lon0), np.cos(lon0)
    north = (-sin_lat * cos_lon, -sin_lat * sin_lon, cos_lat)
    east = (-sin_lon, cos_lon, np.zeros_like(lon0))
    down = (-cos_lat * cos_lon, -cos_lat * sin_lon, -sin_lat)
    return north, east, down


def _checked_origin(
    lat0: ArrayLike, lon0: ArrayLike, alt0: ArrayLike
) -> tuple[Array, Array, Array]:
    lat_a, lon_a, alt_a = _checked_geodetic(lat0, lon0, alt0, suffix="0")
    return np.radians(lat_a), np.radians(lon_a), alt_a


def ecef_to_ned(
    x: ArrayLike, y: ArrayLike, z: ArrayLike, lat0: ArrayLike, lon0: ArrayLike, alt0: ArrayLike
) -> tuple[Array, Array, Array]:
    """ECEF metres to local NED metres about the geodetic origin (lat0, lon0, alt0)."""
    x_a, y_a, z_a = _checked_triple(x, y, z, ("x", "y", "z"))
    lat0_r, lon0_r, alt0_a = _checked_origin(lat0, lon0, alt0)
    x0, y0, z0 = _geodetic_rad_to_ecef(lat0_r, lon0_r, alt0_a)
    # Subtract the origin before rotating, so the large ECEF magnitudes cancel exactly first.
    dx, dy, dz = x_a - x0, y_a - y0, z_a - z0
    north, east, down = _ned_basis(lat0_r, lon0_r)
    n = north[0] * dx + north[1] * dy + north[2] * dz
    e = east[0] * dx + east[1] * dy + east[2] * dz
    d = down[0] * dx + down[1] * dy + down[2] * dz
    return _broadcast(n, e, d)  # type: ignore[return-value]


def ned_to_ecef(
    n: ArrayLike, e: ArrayLike, d: ArrayLike, lat0: ArrayLike, lon0: ArrayLike, alt0: ArrayLike
) -> tuple[Array, Array, Array]:
    """Local NED metres about the geodetic origin (lat0, lon0, alt0) to ECEF metres."""
    n_a, e_a, d_a = _checked_triple(n, e, d, ("n", "e", "d"))
    lat0_r, lon0_r, alt0_a = _checked_origin(lat0, lon0, alt0)
    x0, y0, z0 = _geodetic_rad_to_ecef(lat0_r, lon0_r, alt0_a)
    north, east, down = _ned_basis(lat0_r, lon0_r)
    # The basis is orthonormal, so the inverse rotation is its transpose.
    x = x0 + north[0] * n_a + east[0] * e_a + down[0] * d_a
    y = y0 + north[1] * n_a + east[1] * e_a + down[1] * d_a
    z = z0 + north[2] * n_a + east[2] * e_a + down[2] * d_a
    return _broadcast(x, y, z)  # type: ignore[return-value]


# --- geodetic <-> local NED ---------------------------------------------------------------


def geodetic_to_ned(
    lat: ArrayLike,
    lon: ArrayLike,
    alt: ArrayLike,
    lat0: ArrayLike,
    lon0: ArrayLike,
    alt0: ArrayLike,
) -> tuple[Array, Array, Array]:
    """Geodetic point to local NED metres about the geodetic origin (lat0, lon0, alt0)."""
    x, y, z = geodetic_to_ecef(lat, lon, alt)
    return ecef_to_ned(x, y, z, lat0, lon0, alt0)


def ned_to_geodetic(
    n: ArrayLike,
    e: ArrayLike,
    d: ArrayLike,
    lat0: ArrayLike,
    lon0: ArrayLike,
    alt0: ArrayLike,
) -> tuple[Array, Array, Array]:
    """Local NED metres about the geodetic origin (lat0, lon0, alt0) to a geodetic point."""
    x, y, z = ned_to_ecef(n, e, d, lat0, lon0, alt0)
    return ecef_to_geodetic(x, y, z)


@dataclass(frozen=True)
class GeoOrigin:
    """The geodetic origin of a local NED frame (degrees, degrees, metres above the ellipsoid).

    Validated when made, so a bad origin in a scenario fails at load, not at first use.
    """

    lat: float
    lon: float
    alt: float = 0.0

    def __post_init__(self) -> None:
        lat, lon, alt = _checked_geodetic(self.lat, self.lon, self.alt)
        if lat.ndim or lon.ndim or alt.ndim:
            raise UserError(
                "an origin is one point, got an array",
                field="lat" if lat.ndim else "lon" if lon.ndim else "alt",
                fix="give the origin's lat, lon and alt as single numbers",
            )
        # Store plain floats so the origin hashes, compares and prints simply.
        object.__setattr__(self, "lat", float(lat))
        object.__setattr__(self, "lon", float(lon))
        object.__setattr__(self, "alt", float(alt))

    def to_ned(self, lat: ArrayLike, lon: ArrayLike, alt: ArrayLike) -> tuple[Array, Array, Array]:
        """Geodetic point to NED metres about this origin."""
        return geodetic_to_ned(lat, lon, alt, self.lat, self.lon, self.alt)

    def to_geodetic(self, n: ArrayLike, e: ArrayLike, d: ArrayLike) -> tuple[Array, Array, Array]:
        """NED metres about this origin to a geodetic point."""
        return ned_to_geodetic(n, e, d, self.lat, self.lon, self.alt)

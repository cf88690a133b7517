"""Flat-earth conversion between the local NED frame and WGS-84 geodetic coordinates.

Core module (numpy only): the simulator emits GPS fixes with it and the estimator maps them back.

The local frame's origin sits at ``(lat0, lon0, alt0)``; north and east offsets are scaled by the
WGS-84 meridian and prime-vertical radii of curvature at ``lat0``. The error grows as
(distance / Earth radius)^2 relative: under a millimetre within a few hundred metres of the origin.
"""

from __future__ import annotations

import math

import numpy as np

from twin.errors import ConfigError

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def _radii(lat0_deg: float) -> tuple[float, float]:
    """Meridian and prime-vertical radii of curvature (m) at latitude lat0 (deg)."""
    if not (math.isfinite(lat0_deg) and abs(lat0_deg) < 89.0):
        raise ConfigError(
            f"the origin latitude must be finite and within +-89 deg for the flat-earth "
            f"conversion, got {lat0_deg}"
        )
    s2 = math.sin(math.radians(lat0_deg)) ** 2
    denom = 1.0 - WGS84_E2 * s2
    r_north = WGS84_A_M * (1.0 - WGS84_E2) / denom**1.5
    r_east = WGS84_A_M / math.sqrt(denom)
    return r_north, r_east


def ned_to_geodetic(
    pos_ned_m: np.ndarray, origin: tuple[float, float, float]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local NED positions (..., 3) m -> (lat deg, lon deg, alt m above MSL), each (...).

    ``origin`` is ``(lat0 deg, lon0 deg, alt0 m MSL)`` of the local frame's origin.
    """
    lat0, lon0, alt0 = origin
    p = np.asarray(pos_ned_m, dtype=float)
    r_north, r_east = _radii(lat0)
    lat = lat0 + np.degrees(p[..., 0] / r_north)
    lon = lon0 + np.degrees(p[..., 1] / (r_east * math.cos(math.radians(lat0))))
    return lat, lon, alt0 - p[..., 2]


def geodetic_to_ned(
    lat_deg: np.ndarray | float,
    lon_deg: np.ndarray | float,
    alt_msl_m: np.ndarray | float,
    origin: tuple[float, float, float],
) -> np.ndarray:
    """(lat deg, lon deg, alt m MSL) -> local NED positions (..., 3) m; inverse of the above."""
    lat0, lon0, alt0 = origin
    r_north, r_east = _radii(lat0)
    north = np.radians(np.asarray(lat_deg, dtype=float) - lat0) * r_north
    dlon = np.asarray(lon_deg, dtype=float) - lon0
    east = np.radians(dlon) * r_east * math.cos(math.radians(lat0))
    down = alt0 - np.asarray(alt_msl_m, dtype=float)
    return np.stack(np.broadcast_arrays(north, east, down), axis=-1)

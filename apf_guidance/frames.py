"""Geodetic <-> local NED conversions (WGS-84, via pymap3d), for the shared swarm frame.

Each vehicle's LOCAL_POSITION_NED is relative to its own EKF origin (GPS_GLOBAL_ORIGIN); neighbours
arrive as geodetic GLOBAL_POSITION_INT and threats as ADSB_VEHICLE. Everything is projected into one
swarm frame: local NED (z down) about the scenario's ``home``. Over a task area of a few km the NED axes
of nearby origins are parallel to well under a milliradian, so vectors (velocities, accelerations)
carry over between those frames unchanged; positions are converted through geodetic coordinates.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class GeoOrigin:
    """Origin of a local NED frame: WGS-84 latitude/longitude in degrees, altitude above MSL in metres.

    (Altitudes are treated as ellipsoidal heights; the geoid offset is common to every vehicle of a
    swarm, so it cancels in the relative positions the field uses.)
    """

    lat_deg: float
    lon_deg: float
    alt_m: float


# The home of a scenario that names none (PX4 SITL's default location, Zurich).
DEFAULT_HOME = GeoOrigin(47.397742, 8.545594, 488.0)


def ned_to_geodetic(ned_m: np.ndarray, origin: GeoOrigin) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Local NED (N,3) or (3,) about ``origin`` to latitude, longitude (deg) and altitude (m)."""
    import pymap3d  # imported where it is needed (116 ms)

    ned = np.asarray(ned_m, dtype=float)
    return pymap3d.ned2geodetic(ned[..., 0], ned[..., 1], ned[..., 2],
                                origin.lat_deg, origin.lon_deg, origin.alt_m)


def geodetic_to_ned(lat_deg: np.ndarray | float, lon_deg: np.ndarray | float, alt_m: np.ndarray | float,
                    origin: GeoOrigin) -> np.ndarray:
    """Latitude, longitude (deg) and altitude (m) to local NED (...,3) about ``origin``."""
    import pymap3d

    n, e, d = pymap3d.geodetic2ned(lat_deg, lon_deg, alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m)
    return np.stack([np.asarray(n, float), np.asarray(e, float), np.asarray(d, float)], axis=-1)


class NedProjector:
    """Latitude, longitude (deg), altitude (m) of one point to local NED about a fixed ``origin``: pymap3d's
    geodetic2ned (WGS-84 to ECEF, then the origin's rotation) with the origin's terms computed once and
    plain floats instead of arrays, for the node's one-neighbour-report-at-a-time path (~20 us a call
    through pymap3d; the 100-node process converts ~2,000 a second). Agrees with ``geodetic_to_ned`` to
    < 1e-6 m (tests/apf_guidance/test_frames.py)."""

    _A = 6378137.0
    _B = 6356752.31424518

    def __init__(self, origin: GeoOrigin) -> None:
        self.origin = origin
        a, b = self._A, self._B
        self._e2 = 1.0 - (b * b) / (a * a)
        self._x0, self._y0, self._z0 = self._ecef(origin.lat_deg, origin.lon_deg, origin.alt_m)
        lat0, lon0 = math.radians(origin.lat_deg), math.radians(origin.lon_deg)
        self._sl, self._cl, self._so, self._co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)

    def _ecef(self, lat_deg: float, lon_deg: float, alt_m: float) -> tuple[float, float, float]:
        lat, lon = math.radians(lat_deg), math.radians(lon_deg)
        sl, cl = math.sin(lat), math.cos(lat)
        n = self._A / math.sqrt(1.0 - self._e2 * sl * sl)
        return (n + alt_m) * cl * math.cos(lon), (n + alt_m) * cl * math.sin(lon), (n * (1.0 - self._e2) + alt_m) * sl

    def __call__(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        x, y, z = self._ecef(lat_deg, lon_deg, alt_m)
        dx, dy, dz = x - self._x0, y - self._y0, z - self._z0
        sl, cl, so, co = self._sl, self._cl, self._so, self._co
        t = co * dx + so * dy
        east = -so * dx + co * dy
        north = -sl * t + cl * dz
        up = cl * t + sl * dz
        return np.array([north, east, -up])


def reframe_ned(ned_m: np.ndarray, src: GeoOrigin, dst: GeoOrigin) -> np.ndarray:
    """A position in the NED frame about ``src`` expressed in the NED frame about ``dst``."""
    if src == dst:
        return np.asarray(ned_m, dtype=float)
    return geodetic_to_ned(*ned_to_geodetic(ned_m, src), dst)

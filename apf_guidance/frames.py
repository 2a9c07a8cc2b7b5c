"""Geodetic <-> local NED conversions (WGS-84, via pymap3d), for the shared swarm frame.

Each vehicle's LOCAL_POSITION_NED is relative to its own EKF origin (GPS_GLOBAL_ORIGIN); neighbours
arrive as geodetic GLOBAL_POSITION_INT and threats as ADSB_VEHICLE. Everything is projected into one
swarm frame: local NED (z down) about the scenario's ``home``. Over a task area of a few km the NED axes
of nearby origins are parallel to well under a milliradian, so vectors (velocities, accelerations)
carry over between those frames unchanged; positions are converted through geodetic coordinates.
"""

from __future__ import annotations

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


def reframe_ned(ned_m: np.ndarray, src: GeoOrigin, dst: GeoOrigin) -> np.ndarray:
    """A position in the NED frame about ``src`` expressed in the NED frame about ``dst``."""
    if src == dst:
        return np.asarray(ned_m, dtype=float)
    return geodetic_to_ned(*ned_to_geodetic(ned_m, src), dst)

"""Moving threats of the scenario (paper Eq. 5) and their ADSB_VEHICLE encoding.

Threat states are in the shared swarm frame (local NED about the scenario home, z down); ADSB_VEHICLE
carries them geodetically, as a real ADS-B receiver would.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from apf_guidance.frames import GeoOrigin, ned_to_geodetic
from apf_guidance.scenario import Threat

ICAO_BASE = 0xAD0000
# ADSB_FLAGS: VALID_COORDS | VALID_ALTITUDE | VALID_HEADING | VALID_VELOCITY | VALID_CALLSIGN | SIMULATED
# | VERTICAL_VELOCITY_VALID (no squawk is sent, so VALID_SQUAWK is not set)
ADSB_FLAGS = 1 | 2 | 4 | 8 | 16 | 64 | 128
ADSB_EMITTER_UAV = 14
ADSB_ALT_GEOMETRIC = 1


@dataclass(frozen=True)
class ThreatStates:
    names: tuple[str, ...]
    pos_ned_m: np.ndarray  # (M,3)
    vel_ned_mps: np.ndarray  # (M,3)
    radii_m: np.ndarray  # (M,)


class ThreatField:
    """All threats of a scenario, evaluated at simulated time ``t_s``."""

    def __init__(self, threats: tuple[Threat, ...], dt_s: float, origin: GeoOrigin) -> None:
        self.threats = threats
        self.dt_s = dt_s
        self.origin = origin

    def __len__(self) -> int:
        return len(self.threats)

    def states(self, t_s: float) -> ThreatStates:
        if not self.threats:
            z = np.zeros((0, 3))
            return ThreatStates((), z, z.copy(), np.zeros(0))
        pv = [th.state_at(t_s, self.dt_s) for th in self.threats]
        return ThreatStates(tuple(th.name for th in self.threats), np.array([p for p, _ in pv]),
                            np.array([v for _, v in pv]), np.array([th.radius_m for th in self.threats]))

    def adsb_args(self, t_s: float) -> list[dict]:
        """Keyword arguments for ``adsb_vehicle_encode`` for every threat."""
        s = self.states(t_s)
        if not len(s.names):
            return []
        lat, lon, alt = ned_to_geodetic(s.pos_ned_m, self.origin)
        out = []
        for k, name in enumerate(s.names):
            vn, ve, vd = (float(x) for x in s.vel_ned_mps[k])
            heading = math.degrees(math.atan2(ve, vn)) % 360.0
            out.append(dict(
                ICAO_address=ICAO_BASE + k, lat=int(round(float(lat[k]) * 1e7)), lon=int(round(float(lon[k]) * 1e7)),
                altitude_type=ADSB_ALT_GEOMETRIC, altitude=int(round(float(alt[k]) * 1000.0)),
                heading=int(round(heading * 100.0)) % 36000, hor_velocity=min(int(round(math.hypot(vn, ve) * 100.0)), 65535),
                ver_velocity=max(-32768, min(32767, int(round(-vd * 100.0)))), callsign=name[:8].encode("ascii", "replace"),
                emitter_type=ADSB_EMITTER_UAV, tslc=0, flags=ADSB_FLAGS, squawk=0))
        return out

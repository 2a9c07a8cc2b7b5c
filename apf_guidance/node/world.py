"""The node's picture of the world, with ages: own state, neighbours, threats, in one swarm frame.

Pure: no I/O and no clock of its own; every update and query takes the time as an argument. Times are
*autopilot* seconds (the vehicle's ``time_boot_ms`` and the :class:`AutopilotClock` estimate between
messages), so ages and timeouts stay right when an emulator runs faster than real time.

Frames: the swarm frame is local NED (z down) about the scenario's ``home``. The own vehicle's
LOCAL_POSITION_NED is about its own EKF origin (GPS_GLOBAL_ORIGIN); it is projected into the swarm frame
through that origin with an affine map (exact at the origin, computed once per origin through pymap3d).
Neighbours (GLOBAL_POSITION_INT) and threats (ADSB_VEHICLE) are geodetic and projected directly.
Velocities and accelerations carry over unchanged (the NED axes of nearby origins are parallel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..frames import GeoOrigin, geodetic_to_ned, ned_to_geodetic
from ..obstacles import Spheres


class AutopilotClock:
    """Autopilot time between telemetry messages: the last ``time_boot`` plus wall time x rate.

    The rate (autopilot seconds per wall second: the emulator's speed-up, 1 on real hardware) is
    estimated from successive samples at least 0.2 wall seconds apart. A jump back in time (a reboot)
    resets the estimate.
    """

    def __init__(self) -> None:
        self.boot_s: float | None = None
        self.wall_s = 0.0
        self.rate = 1.0
        self._ref: tuple[float, float] | None = None   # (boot, wall) of the last rate sample

    def update(self, boot_s: float, wall_s: float) -> None:
        if self.boot_s is not None and boot_s < self.boot_s - 1.0:
            self._ref, self.rate = None, 1.0            # the autopilot rebooted
        self.boot_s, self.wall_s = boot_s, wall_s
        if self._ref is None:
            self._ref = (boot_s, wall_s)
            return
        dw = wall_s - self._ref[1]
        if dw >= 0.2:
            r = (boot_s - self._ref[0]) / dw
            if 0.01 < r < 1000.0:
                self.rate = r if self.rate == 1.0 and abs(r - 1.0) > 0.3 else 0.7 * self.rate + 0.3 * r
            self._ref = (boot_s, wall_s)

    def now(self, wall_s: float) -> float | None:
        """Estimated autopilot time at ``wall_s`` (None before the first sample)."""
        if self.boot_s is None:
            return None
        return self.boot_s + max(0.0, wall_s - self.wall_s) * self.rate


class SwarmFrame:
    """Projections into the swarm frame (local NED about ``home``)."""

    def __init__(self, home: GeoOrigin) -> None:
        self.home = home
        self._affine: dict[GeoOrigin, tuple[np.ndarray, np.ndarray]] = {}

    def _affine_of(self, origin: GeoOrigin) -> tuple[np.ndarray, np.ndarray]:
        aff = self._affine.get(origin)
        if aff is None:
            if origin == self.home:
                aff = (np.zeros(3), np.eye(3))
            else:
                pts = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 100.0, 0], [0, 0, 100.0]])
                out = geodetic_to_ned(*ned_to_geodetic(pts, origin), self.home)
                aff = (out[0], ((out[1:] - out[0]) / 100.0).T)
            self._affine[origin] = aff
        return aff

    def local_to_swarm(self, local_ned_m: np.ndarray, origin: GeoOrigin) -> np.ndarray:
        """A position in the NED frame about ``origin`` in the swarm frame."""
        offset, jac = self._affine_of(origin)
        return offset + jac @ local_ned_m

    def swarm_to_local(self, swarm_ned_m: np.ndarray, origin: GeoOrigin) -> np.ndarray:
        offset, jac = self._affine_of(origin)
        return np.linalg.solve(jac, np.asarray(swarm_ned_m) - offset)

    def geodetic_to_swarm(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        return geodetic_to_ned(lat_deg, lon_deg, alt_m, self.home)


@dataclass(frozen=True)
class OwnState:
    """The own vehicle at autopilot time ``t_s``: swarm-frame position, velocity (NED)."""

    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    local_ned_m: np.ndarray   # as reported, about the vehicle's own origin


@dataclass(frozen=True)
class Track:
    """A neighbour or threat: swarm-frame position and velocity measured at own-autopilot time ``t_s``."""

    key: int | str
    t_s: float
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    radius_m: float = 0.0
    name: str = ""

    def age_s(self, now_s: float) -> float:
        return now_s - self.t_s

    def position_at(self, now_s: float, extrapolate: bool) -> np.ndarray:
        if not extrapolate:
            return self.pos_ned_m
        return self.pos_ned_m + self.vel_ned_mps * min(max(0.0, now_s - self.t_s), 1.0)


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


class Traffic:
    """Neighbours (by sysid) and threats (by ICAO address), with ages; may be shared by several nodes
    in one process, since every vehicle link carries the same swarm traffic."""

    def __init__(self, frame: SwarmFrame, neighbour_timeout_s: float, threat_timeout_s: float,
                 threat_radii_m: dict[str, float] | None = None, default_threat_radius_m: float = 0.5) -> None:
        self.frame = frame
        self.neighbour_timeout_s = neighbour_timeout_s
        self.threat_timeout_s = threat_timeout_s
        self.threat_radii_m = dict(threat_radii_m or {})
        self.default_threat_radius_m = default_threat_radius_m
        self.neighbours: dict[int, Track] = {}
        self.threats: dict[int, Track] = {}
        self.rejected = 0
        # stacked copies of the tracks for the ticks, rebuilt lazily after a change (``_version``), and the
        # last query's result: the nodes of one process that tick at the same instant share one of each
        self._version = 0
        self._stack: tuple | None = None
        self._snap: tuple | None = None
        self._threat_snap: tuple | None = None

    def update_neighbour(self, sysid: int, lat_e7: int, lon_e7: int, alt_mm: int, vx_cms: int, vy_cms: int,
                         vz_cms: int, now_s: float) -> bool:
        """A GLOBAL_POSITION_INT of vehicle ``sysid``; False (and counted) if unusable."""
        lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3
        if not (_finite(lat, lon, alt, now_s) and abs(lat) <= 90 and abs(lon) <= 180 and (lat_e7 or lon_e7)):
            self.rejected += 1
            return False
        pos = self.frame.geodetic_to_swarm(lat, lon, alt)
        self.neighbours[sysid] = Track(sysid, now_s, pos, np.array([vx_cms, vy_cms, vz_cms], float) * 0.01)
        self._version += 1
        return True

    def update_threat(self, icao: int, callsign: str, lat_e7: int, lon_e7: int, alt_mm: int, heading_cdeg: int,
                      hor_vel_cms: int, ver_vel_cms: int, flags: int, now_s: float) -> bool:
        """An ADSB_VEHICLE; needs valid coordinates and altitude (flags 1 and 2); False if unusable."""
        lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3
        if (flags & 3) != 3 or not (_finite(lat, lon, alt, now_s) and abs(lat) <= 90 and abs(lon) <= 180):
            self.rejected += 1
            return False
        vel = np.zeros(3)
        if flags & 4 and flags & 8:
            hdg = math.radians(heading_cdeg * 0.01)
            vel[0], vel[1] = hor_vel_cms * 0.01 * math.cos(hdg), hor_vel_cms * 0.01 * math.sin(hdg)
        if flags & 128:
            vel[2] = -ver_vel_cms * 0.01      # ADSB vertical velocity is up-positive
        name = callsign.strip()
        radius = self.threat_radii_m.get(name, self.default_threat_radius_m)
        self.threats[icao] = Track(icao, now_s, self.frame.geodetic_to_swarm(lat, lon, alt), vel, radius, name)
        self._version += 1
        return True

    def prune(self, now_s: float) -> list[tuple[str, Track]]:
        """Drop neighbours and threats older than their timeouts; returns ("neighbour"|"threat", track)."""
        dropped = []
        for kind, table, timeout in (("neighbour", self.neighbours, self.neighbour_timeout_s),
                                     ("threat", self.threats, self.threat_timeout_s)):
            for key in [k for k, tr in table.items() if now_s - tr.t_s > timeout]:
                dropped.append((kind, table.pop(key)))
        if dropped:
            self._version += 1
        return dropped

    def _stacked(self) -> tuple:
        """(version, neighbour ids (K,), pos (K,3), vel (K,3), t (K,), the same for threats + radii)."""
        if self._stack is None or self._stack[0] != self._version:
            def stack(tracks: list[Track]) -> tuple:
                k = len(tracks)
                return (np.array([tr.pos_ned_m for tr in tracks], float).reshape(k, 3),
                        np.array([tr.vel_ned_mps for tr in tracks], float).reshape(k, 3),
                        np.array([tr.t_s for tr in tracks], float))
            nb, th = list(self.neighbours.values()), list(self.threats.values())
            ids = np.array([tr.key for tr in nb], dtype=np.int64)
            self._stack = (self._version, ids, *stack(nb), *stack(th), np.array([tr.radius_m for tr in th], float))
        return self._stack

    @staticmethod
    def _at(now_s: float, pos: np.ndarray, vel: np.ndarray, t: np.ndarray, timeout_s: float,
            extrapolate: bool) -> tuple[np.ndarray, np.ndarray]:
        """The fresh rows (mask) and their positions at ``now_s`` (moved on by velocity x age, at most 1 s)."""
        age = now_s - t
        fresh = age <= timeout_s
        p = pos[fresh]
        if extrapolate:
            p = p + vel[fresh] * np.minimum(np.maximum(0.0, age[fresh]), 1.0)[:, None]
        return fresh, p

    def neighbour_snapshot(self, now_s: float, extrapolate: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Every fresh neighbour at ``now_s``: sysids (K,) and swarm positions (K,3), read-only; computed
        once per instant and shared by the nodes that tick then (each excludes its own sysid)."""
        key = (now_s, extrapolate, self._version)
        snap = self._snap
        if snap is None or snap[0] != key:
            st = self._stacked()
            fresh, p = self._at(now_s, st[2], st[3], st[4], self.neighbour_timeout_s, extrapolate)
            ids = st[1][fresh]
            ids.flags.writeable = p.flags.writeable = False
            snap = self._snap = (key, ids, p)
        return snap[1], snap[2]

    def neighbour_positions(self, now_s: float, exclude: int, extrapolate: bool = True) -> np.ndarray:
        """(K,3) fresh neighbour positions (swarm frame), without vehicle ``exclude``."""
        ids, pos = self.neighbour_snapshot(now_s, extrapolate)
        return pos[ids != exclude]

    def threat_spheres(self, now_s: float, extrapolate: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Fresh threats: centres (M,3) and radii (M,)."""
        sph = self.threat_spheres_at(now_s, extrapolate)
        return sph.centres_m, sph.radii_m

    def threat_spheres_at(self, now_s: float, extrapolate: bool = True) -> Spheres:
        """Fresh threats at ``now_s`` as the field's Spheres (computed once per instant, shared)."""
        key = (now_s, extrapolate, self._version)
        snap = self._threat_snap
        if snap is None or snap[0] != key:
            st = self._stacked()
            fresh, c = self._at(now_s, st[5], st[6], st[7], self.threat_timeout_s, extrapolate)
            snap = self._threat_snap = (key, Spheres(c, st[8][fresh]) if len(c) else Spheres())
        return snap[1]


class OwnPicture:
    """The own vehicle: origin, latest state and the autopilot clock."""

    def __init__(self, frame: SwarmFrame) -> None:
        self.frame = frame
        self.origin: GeoOrigin | None = None
        self.state: OwnState | None = None
        self.clock = AutopilotClock()
        self.rejected = 0

    def set_origin(self, lat_e7: int, lon_e7: int, alt_mm: int) -> bool:
        lat, lon, alt = lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3
        if not (_finite(lat, lon, alt) and abs(lat) <= 90 and abs(lon) <= 180):
            self.rejected += 1
            return False
        self.origin = GeoOrigin(lat, lon, alt)
        return True

    def update(self, time_boot_ms: int, x: float, y: float, z: float, vx: float, vy: float, vz: float,
               wall_s: float) -> OwnState | None:
        """A LOCAL_POSITION_NED; the new state, or None if rejected (NaN, old, or no origin yet)."""
        t = time_boot_ms * 1e-3
        if not _finite(x, y, z, vx, vy, vz) or max(abs(x), abs(y), abs(z)) > 1e6 or max(abs(vx), abs(vy), abs(vz)) > 1e3:
            self.rejected += 1
            return None
        prev = self.state
        if prev is not None and prev.t_s - 1.0 <= t <= prev.t_s:   # duplicate or reordered (not a reboot)
            self.rejected += 1
            return None
        self.clock.update(t, wall_s)
        if self.origin is None:
            return None
        local = np.array([x, y, z])
        self.state = OwnState(t, self.frame.local_to_swarm(local, self.origin), np.array([vx, vy, vz]), local)
        return self.state

    def age_s(self, wall_s: float) -> float:
        """Autopilot seconds since the last accepted LOCAL_POSITION_NED (inf before the first)."""
        now = self.clock.now(wall_s)
        if now is None:
            return math.inf
        return now - self.clock.boot_s

"""What the live view knows of the swarm, from MAVLink numbers alone: vehicles, trails, threats, the
schedule step the nodes report, and the nodes' field arrows.

Pure: no I/O, no clock; every update and :meth:`LivePicture.frame` take the time (seconds, any
monotonic base) as an argument. Updates take the raw MAVLink field values; a value that cannot be a
position (latitude out of range, no fix, NaN or infinite vectors, an unknown arrow name, a schedule step
the scenario does not have) is dropped and counted in :attr:`LivePicture.dropped`, never raised.

Frame: everything out of here is the swarm frame, local NED in metres about the scenario's ``home``
(x north, y east, z down), the frame of the rest of the package. Geodetic positions are kept as
received and converted for all vehicles at once per frame (one pymap3d call).
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

import numpy as np

from ..frames import GeoOrigin, geodetic_to_ned
from ..scenario import Scenario

# DEBUG_VECT names a node sends its field components under (x, y, z = NED m/s^2), and what they are.
ARROW_NAMES = {"APF_ATT": "attraction", "APF_REP": "repulsion", "APF_SAF": "safety"}
ADSB_VALID_COORDS, ADSB_VALID_ALTITUDE = 1, 2


@dataclass(frozen=True)
class LiveFrame:
    """One instant of the picture, swarm frame (local NED about home, metres, z down).

    ``trails[k]`` is the (K,3) path of ``sysids[k]``, oldest first, ending at its current position.
    ``arrows`` maps an arrow kind (``attraction``, ``repulsion``, ``safety``) to the sysids that have a
    fresh one, their positions (k,3) and the vectors (k,3, m/s^2 NED). ``step`` is the schedule step
    the nodes report (None: no node heard, ``formation`` is then the first step's). ``gone_*``: ids
    that went stale since the previous frame (for the scene's deletions).
    """

    t_s: float
    sysids: tuple[int, ...]
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    trails: tuple[np.ndarray, ...]
    threat_names: tuple[str, ...]
    threat_pos_ned_m: np.ndarray
    threat_radii_m: np.ndarray
    formation: str
    step: int | None
    slots_ned_m: np.ndarray
    arrows: dict[str, tuple[tuple[int, ...], np.ndarray, np.ndarray]]
    gone_vehicles: tuple[int, ...]
    gone_threats: tuple[str, ...]


class _Ring:
    """The last ``capacity`` trail points of one vehicle (NED), oldest first."""

    __slots__ = ("buf", "n", "at")

    def __init__(self, capacity: int) -> None:
        self.buf = np.zeros((capacity, 3))
        self.n = 0
        self.at = 0

    def push(self, p: np.ndarray) -> None:
        self.buf[self.at] = p
        self.at = (self.at + 1) % len(self.buf)
        self.n = min(self.n + 1, len(self.buf))

    def points(self) -> np.ndarray:
        if self.n < len(self.buf):
            return self.buf[:self.n].copy()
        return np.concatenate([self.buf[self.at:], self.buf[:self.at]])


class LivePicture:
    """The swarm as heard: ``stale_s`` after its last message a vehicle, threat, node step or arrow
    is forgotten. Trails keep one point per ``trail_period_s`` for ``trail_s``."""

    def __init__(self, scenario: Scenario, *, stale_s: float = 3.0, trail_s: float = 30.0,
                 trail_period_s: float = 0.5, default_threat_radius_m: float = 0.5) -> None:
        self.scenario = scenario
        self.home = GeoOrigin(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_msl_m)
        self.stale_s = stale_s
        self.trail_period_s = trail_period_s
        self._trail_cap = max(2, int(math.ceil(trail_s / trail_period_s)) + 1)
        # ADSB carries no size: a threat of the scenario is matched by its callsign (the emulator sends
        # the threat's name, cut to 8 characters)
        self._threat_radius = {th.name[:8]: th.radius_m for th in scenario.threats}
        self.default_threat_radius_m = default_threat_radius_m
        self.dropped: Counter[str] = Counter()
        self._geo: dict[int, tuple[float, float, float, float]] = {}     # sysid -> lat, lon, alt, t
        self._vel: dict[int, np.ndarray] = {}
        self._trails: dict[int, _Ring] = {}
        self._threats: dict[int, tuple[str, float, float, float, float]] = {}  # icao -> name, lat, lon, alt, t
        self._steps: dict[int, tuple[int, float]] = {}                  # node sysid -> step, t
        self._arrows: dict[tuple[str, int], tuple[np.ndarray, float]] = {}
        self._last_trail_t = -math.inf
        self._shown_vehicles: set[int] = set()
        self._shown_threats: set[str] = set()

    # ------------------------------------------------------------------------------------- updates
    def update_vehicle(self, sysid: int, lat_e7: int, lon_e7: int, alt_mm: int, vx_cms: int, vy_cms: int,
                       vz_cms: int, now_s: float) -> bool:
        """GLOBAL_POSITION_INT: lat/lon degE7, alt MSL mm, velocity cm/s NED."""
        if not (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000) or (lat_e7 == 0 and lon_e7 == 0):
            self.dropped["vehicle_bad_position"] += 1
            return False
        self._geo[int(sysid)] = (lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3, now_s)
        self._vel[int(sysid)] = np.array([vx_cms, vy_cms, vz_cms], float) * 0.01
        return True

    def update_threat(self, icao: int, callsign: str, lat_e7: int, lon_e7: int, alt_mm: int, flags: int,
                      now_s: float) -> bool:
        """ADSB_VEHICLE: lat/lon degE7, altitude (MSL or geometric) mm; needs VALID_COORDS and VALID_ALTITUDE."""
        need = ADSB_VALID_COORDS | ADSB_VALID_ALTITUDE
        if flags & need != need or not (abs(lat_e7) <= 900_000_000 and abs(lon_e7) <= 1_800_000_000):
            self.dropped["threat_bad_position"] += 1
            return False
        name = callsign.strip() or f"{icao:06X}"
        self._threats[int(icao)] = (name, lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3, now_s)
        return True

    def update_node_step(self, sysid: int, step: int, now_s: float) -> bool:
        """A guidance node's HEARTBEAT (type 18, component 191): custom_mode = its schedule step."""
        if not 0 <= step < len(self.scenario.schedule):
            self.dropped["node_bad_step"] += 1
            return False
        self._steps[int(sysid)] = (int(step), now_s)
        return True

    def update_arrow(self, sysid: int, name: str, x: float, y: float, z: float, now_s: float) -> bool:
        """DEBUG_VECT ``APF_ATT`` / ``APF_REP`` / ``APF_SAF`` of node ``sysid``: NED m/s^2."""
        kind = ARROW_NAMES.get(name)
        if kind is None:
            self.dropped["arrow_unknown_name"] += 1
            return False
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
            self.dropped["arrow_not_finite"] += 1
            return False
        self._arrows[(kind, int(sysid))] = (np.array([x, y, z], float), now_s)
        return True

    # ------------------------------------------------------------------------------------- queries
    def _fresh(self, t: float, now_s: float) -> bool:
        return now_s - t <= self.stale_s

    def step(self, now_s: float) -> int | None:
        """The latest schedule step any fresh node reports (nodes only ever move forward, to the maximum)."""
        fresh = [s for s, t in self._steps.values() if self._fresh(t, now_s)]
        return max(fresh) if fresh else None

    def frame(self, now_s: float) -> LiveFrame:
        """The picture at ``now_s``; forgets what went stale and adds a trail point when one is due."""
        for key in [k for k, v in self._geo.items() if not self._fresh(v[3], now_s)]:
            del self._geo[key], self._vel[key]
            self._trails.pop(key, None)
        for key in [k for k, v in self._threats.items() if not self._fresh(v[4], now_s)]:
            del self._threats[key]
        for key in [k for k, v in self._arrows.items() if not self._fresh(v[1], now_s)]:
            del self._arrows[key]
        ids = tuple(sorted(self._geo))
        if ids:
            geo = np.array([self._geo[s][:3] for s in ids])
            pos = geodetic_to_ned(geo[:, 0], geo[:, 1], geo[:, 2], self.home).reshape(len(ids), 3)
            vel = np.array([self._vel[s] for s in ids])
        else:
            pos, vel = np.zeros((0, 3)), np.zeros((0, 3))
        pushed = now_s - self._last_trail_t >= self.trail_period_s - 1e-9 or now_s < self._last_trail_t
        if pushed:
            self._last_trail_t = now_s
            for s, p in zip(ids, pos, strict=True):
                ring = self._trails.get(s)
                if ring is None:
                    ring = self._trails[s] = _Ring(self._trail_cap)
                ring.push(p)
        # between trail points the path ends at the current position
        trails = tuple(self._trails[s].points() if pushed else
                       (np.vstack([self._trails[s].points(), p]) if s in self._trails else p[None])
                       for s, p in zip(ids, pos, strict=True))
        th = sorted(self._threats.items(), key=lambda kv: (kv[1][0], kv[0]))
        names = [v[0] for _, v in th]
        # entity ids must be unique: a callsign heard from two ICAO addresses gets the address appended
        tnames = tuple(n if names.count(n) == 1 else f"{n}-{icao:06X}" for n, (icao, _) in zip(names, th, strict=True))
        th = [v for _, v in th]
        if th:
            g = np.array([t[1:4] for t in th])
            tpos = geodetic_to_ned(g[:, 0], g[:, 1], g[:, 2], self.home).reshape(len(th), 3)
        else:
            tpos = np.zeros((0, 3))
        radii = np.array([self._threat_radius.get(n, self.default_threat_radius_m) for n in names])
        step = self.step(now_s)
        formation = self.scenario.schedule[0 if step is None else step].formation
        row = {s: k for k, s in enumerate(ids)}
        arrows: dict[str, tuple[tuple[int, ...], np.ndarray, np.ndarray]] = {}
        for kind in ARROW_NAMES.values():
            have = tuple(s for s in ids if (kind, s) in self._arrows)
            if have:
                arrows[kind] = (have, pos[[row[s] for s in have]],
                                np.array([self._arrows[(kind, s)][0] for s in have]))
        gone_v = tuple(sorted(self._shown_vehicles - set(ids)))
        gone_t = tuple(sorted(self._shown_threats - set(tnames)))
        self._shown_vehicles, self._shown_threats = set(ids), set(tnames)
        return LiveFrame(now_s, ids, pos, vel, trails, tnames, tpos, radii, formation, step,
                         np.asarray(self.scenario.formations[formation], float), arrows, gone_v, gone_t)

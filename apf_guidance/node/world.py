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
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..frames import GeoOrigin, NedProjector, geodetic_to_ned, ned_to_geodetic
from ..neighbour_freshness import extrapolated, is_fresh
from ..obstacles import Spheres
from .protocol import SWARM_MSG_IDS


class AutopilotClock:
    """Autopilot time between telemetry messages, and how late each sample arrived.

    ``rate`` (autopilot seconds per wall second: the emulator's speed-up, 1 on real hardware) is measured
    between the least-delayed samples of 0.5-s buckets up to RATE_BASELINE_S apart, so arrival jitter and a
    start-up burst of queued samples hardly move it. A sample's
    delay is its arrival offset (``wall - boot / rate``) above the smallest offset of the last DELAY_WINDOW_S:
    the time it queued somewhere (socket, router, a stalled node), in autopilot seconds. A jump back in time
    (a reboot) resets both.

    Why the long baseline: a rate from 0.2-s spans is off by a few % under jitter, which over a 2-s reference
    window reads as tens of ms of false delay (seen: nodes refusing 3-10 % of their states as older than 3 T
    while the emulator ran 15 ms behind at most). ``settled`` says when the baseline is long enough
    (SETTLED_S) for the delay to be evidence.
    """

    DELAY_WINDOW_S = 2.0      # wall s: the least-delayed sample of this long is the delay reference
    RATE_BASELINE_S = 20.0    # wall s of reference samples the rate is measured across
    SETTLED_S = 2.0           # wall s of baseline after which the delay estimate is trusted
    _HIST_EVERY_S = 0.5

    def __init__(self) -> None:
        self.boot_s: float | None = None
        self.wall_s = 0.0
        self.rate = 1.0
        self.delay_s = 0.0                            # the last sample's delay (autopilot s), see delay_of
        self._win: deque[tuple[float, float]] = deque()    # (wall, boot), offsets increasing: a sliding minimum
        self._hist: deque[tuple[float, float]] = deque()   # (wall, boot): each bucket's least-delayed sample
        self._bucket_start = -math.inf
        self._startup_bucket = True
        self._first: tuple[float, float] | None = None   # (wall, boot) of the first sample since (re)boot

    def _offset(self, wall_s: float, boot_s: float) -> float:
        return wall_s - boot_s / self.rate

    def update(self, boot_s: float, wall_s: float) -> None:
        if self.boot_s is not None and boot_s < self.boot_s - 1.0:
            self.rate = 1.0                             # the autopilot rebooted
            self._win.clear()
            self._hist.clear()
            self._bucket_start = -math.inf
            self._startup_bucket = True
            self._first = None
        if self.boot_s is None or self._first is None:
            self._first = (wall_s, boot_s)
        self.boot_s, self.wall_s = boot_s, wall_s
        o = self._offset(wall_s, boot_s)
        while self._win and self._offset(*self._win[-1]) >= o:
            self._win.pop()
        self._win.append((wall_s, boot_s))
        while len(self._win) > 1 and self._win[0][0] < wall_s - self.DELAY_WINDOW_S:
            self._win.popleft()
        # the rate baseline: the least-delayed sample of each HIST_EVERY_S bucket (a start-up burst of queued
        # samples is replaced by the on-time ones of its bucket), first bucket to newest
        if not self._hist or wall_s - self._bucket_start >= self._HIST_EVERY_S:
            self._hist.append((wall_s, boot_s))
            self._bucket_start = wall_s
        elif o < self._offset(*self._hist[-1]):
            self._hist[-1] = (wall_s, boot_s)
        if self._startup_bucket and len(self._hist) >= 3:
            self._hist.popleft()    # its samples were compared at the default rate 1: its best may be a late one
            self._startup_bucket = False
        while len(self._hist) > 2 and self._hist[0][0] < wall_s - self.RATE_BASELINE_S:
            self._hist.popleft()
        # the newest end is the last complete bucket: the current one's best may still be a late sample;
        # until there are buckets, the first sample to the window's best (a rough rate, not yet settled)
        if len(self._hist) >= 3:
            (w0, b0), (w1, b1) = self._hist[0], self._hist[-2]
        else:
            (w0, b0), (w1, b1) = self._first, self._win[0]
        if w1 - w0 >= 0.2:
            r = (b1 - b0) / (w1 - w0)
            if 0.01 < r < 1000.0:
                self.rate = r
        self.delay_s = max(0.0, self.delay_of(boot_s, wall_s))

    @property
    def settled(self) -> bool:
        """The rate's baseline spans SETTLED_S: the delay estimate is evidence (the first 2-3 wall s it is not)."""
        return not self._startup_bucket and self._hist[-2][0] - self._hist[0][0] >= self.SETTLED_S

    def delay_of(self, boot_s: float, wall_s: float) -> float:
        """How much later (autopilot s) a sample stamped ``boot_s`` arrived at ``wall_s`` than the least-delayed
        sample of the last DELAY_WINDOW_S. 0 before any sample."""
        if not self._win:
            return 0.0
        # the window is a sliding minimum: offsets increase from its head (update pops every larger one
        # before it appends), so the head is the least-delayed sample (a rate refined since shifts the
        # entries against each other by their boot-time span x the relative change: well under 1 ms once
        # the clock is settled, and an unsettled clock's delay is not acted on)
        return self.rate * (self._offset(wall_s, boot_s) - self._offset(*self._win[0]))

    def now(self, wall_s: float) -> float | None:
        """Estimated autopilot time at ``wall_s`` (None before the first sample)."""
        if self.boot_s is None:
            return None
        return self.boot_s + max(0.0, wall_s - self.wall_s) * self.rate


class SwarmFrame:
    """Projections into the swarm frame (local NED about ``home``)."""

    def __init__(self, home: GeoOrigin) -> None:
        self.home = home
        self._affine: dict[GeoOrigin, tuple[np.ndarray, np.ndarray] | None] = {}
        self._last: tuple[GeoOrigin | None, tuple[np.ndarray, np.ndarray] | None] = (None, None)
        self._proj: NedProjector | None = None

    def _affine_of(self, origin: GeoOrigin) -> tuple[np.ndarray, np.ndarray] | None:
        """(offset, jacobian) from ``origin``'s NED frame to the swarm frame; None when it is the swarm frame
        (a shared origin: the emulator's default, a swarm's common EKF origin)."""
        last, aff = self._last
        if origin is last:          # the same origin object every message: no hashing
            return aff
        if origin in self._affine:
            aff = self._affine[origin]
        else:
            aff = None
            if origin != self.home:
                pts = np.array([[0.0, 0, 0], [100.0, 0, 0], [0, 100.0, 0], [0, 0, 100.0]])
                out = geodetic_to_ned(*ned_to_geodetic(pts, origin), self.home)
                aff = (out[0], ((out[1:] - out[0]) / 100.0).T)
            self._affine[origin] = aff
        self._last = (origin, aff)
        return aff

    def local_to_swarm(self, local_ned_m: np.ndarray, origin: GeoOrigin) -> np.ndarray:
        """A position in the NED frame about ``origin`` in the swarm frame."""
        aff = self._affine_of(origin)
        if aff is None:
            return np.array(local_ned_m, dtype=float)
        return aff[0] + aff[1] @ local_ned_m

    def swarm_to_local(self, swarm_ned_m: np.ndarray, origin: GeoOrigin) -> np.ndarray:
        aff = self._affine_of(origin)
        if aff is None:
            return np.array(swarm_ned_m, dtype=float)
        return np.linalg.solve(aff[1], np.asarray(swarm_ned_m) - aff[0])

    def geodetic_to_swarm(self, lat_deg: float, lon_deg: float, alt_m: float) -> np.ndarray:
        proj = self._proj
        if proj is None:
            proj = self._proj = NedProjector(self.home)
        return proj(lat_deg, lon_deg, alt_m)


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


def _finite(*xs: float) -> bool:
    return all(math.isfinite(x) for x in xs)


@dataclass(frozen=True)
class SwarmSnapshot:
    """The fresh neighbours and threats at autopilot time ``t_s`` (swarm frame, NED, z down), positions moved
    on to ``t_s`` when extrapolating; velocities NED m/s beside them (what ``method: safe`` needs)."""

    t_s: float
    neighbour_ids: np.ndarray          # (K,) sysids
    neighbour_pos_ned_m: np.ndarray    # (K,3)
    neighbour_vel_ned_mps: np.ndarray  # (K,3)
    threats: Spheres                   # (M) centres and radii
    threat_vel_ned_mps: np.ndarray     # (M,3)
    # the formation members heard before but not within the neighbour timeout: sysids, last reported
    # positions (not moved on) and ages (s), for the hold decision (``neighbour_freshness.stale_hold``)
    stale_ids: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))   # (S,)
    stale_pos_ned_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))        # (S,3)
    stale_age_s: np.ndarray = field(default_factory=lambda: np.zeros(0))                 # (S,)


@dataclass(frozen=True)
class SwarmRole:
    """Which swarm traffic one node decodes into the (possibly shared) picture: ``owner`` every neighbour
    and threat it hears, otherwise only the neighbours whose sysid is in ``sources``. In the many-node process
    node 0 owns the picture and node 1 adds node 0's own vehicle (which node 0 never hears as a neighbour);
    the links of the others drop GLOBAL_POSITION_INT and ADSB_VEHICLE before decoding."""

    owner: bool = True
    sources: frozenset[int] = frozenset()

    def hears(self, src: int) -> bool:
        """Whether GLOBAL_POSITION_INT from ``src`` (-1: a threat report) goes into the picture."""
        return self.owner or src in self.sources


def swarm_roles(sysids: list[int]) -> list[tuple[SwarmRole, frozenset[int], frozenset[int]]]:
    """Per node of one process (in ``sysids`` order): its role, and its link's ``skip_ids``/``keep_src``
    (``link.skip_frames``): one node decodes the swarm, one more adds that node's own vehicle."""
    if len(sysids) == 1:
        return [(SwarmRole(), frozenset(), frozenset())]
    swarm = SWARM_MSG_IDS
    first = frozenset(sysids[:1])
    return [(SwarmRole(True), frozenset(), frozenset()), (SwarmRole(False, first), swarm, first),
            *[(SwarmRole(False), swarm, frozenset()) for _ in sysids[2:]]]


class Traffic:
    """Neighbours (by sysid) and threats (by ICAO address), with ages; may be shared by several nodes
    in one process, since every vehicle link carries the same swarm traffic. A neighbour of the formation
    (``members``: the config's sysids) is never forgotten: past the timeout it is *stale* (its last report
    and age in the snapshot); any other sysid's track is dropped then, like a threat's."""

    def __init__(self, frame: SwarmFrame, neighbour_timeout_s: float, threat_timeout_s: float,
                 threat_radii_m: dict[str, float] | None = None, default_threat_radius_m: float = 0.5,
                 members: frozenset[int] = frozenset()) -> None:
        self.frame = frame
        self.members = frozenset(members)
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
        """Drop neighbours (not of the formation) and threats older than their timeouts; returns
        ("neighbour"|"threat", track)."""
        dropped = []
        for kind, table, timeout in (("neighbour", self.neighbours, self.neighbour_timeout_s),
                                     ("threat", self.threats, self.threat_timeout_s)):
            for key in [k for k, tr in table.items() if now_s - tr.t_s > timeout and
                        not (kind == "neighbour" and k in self.members)]:
                dropped.append((kind, table.pop(key)))
        if dropped:
            self._version += 1
        return dropped

    def _stacked(self) -> tuple:
        """(version, neighbour ids (K,), pos (K,3), vel (K,3), t (K,), the same for threats + radii, and which
        neighbours are of the formation (K,) bool)."""
        if self._stack is None or self._stack[0] != self._version:
            def stack(tracks: list[Track]) -> tuple:
                k = len(tracks)
                return (np.array([tr.pos_ned_m for tr in tracks], float).reshape(k, 3),
                        np.array([tr.vel_ned_mps for tr in tracks], float).reshape(k, 3),
                        np.array([tr.t_s for tr in tracks], float))
            nb, th = list(self.neighbours.values()), list(self.threats.values())
            ids = np.array([tr.key for tr in nb], dtype=np.int64)
            member = np.array([tr.key in self.members for tr in nb], dtype=bool)    # np.isin: ~20 us a tick
            self._stack = (self._version, ids, *stack(nb), *stack(th), np.array([tr.radius_m for tr in th], float),
                           member)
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

    def snapshot(self, now_s: float, extrapolate: bool = True) -> SwarmSnapshot:
        """Every fresh neighbour and threat at ``now_s``, read-only; computed once per instant and shared by
        the nodes that tick then (each row ignores the neighbour with its own sysid)."""
        key = (now_s, extrapolate, self._version)
        snap = self._snap
        if snap is None or snap[0] != key:
            st = self._stacked()
            age = now_s - st[4]
            fresh = is_fresh(age, self.neighbour_timeout_s)
            p = extrapolated(st[2][fresh], st[3][fresh], age[fresh] if extrapolate else np.zeros(int(fresh.sum())),
                             self.neighbour_timeout_s)
            ids, v = st[1][fresh], st[3][fresh]
            stale = ~fresh & st[9]
            tfresh, c = self._at(now_s, st[5], st[6], st[7], self.threat_timeout_s, extrapolate)
            tv = st[6][tfresh]
            s_ids, s_pos, s_age = st[1][stale], st[2][stale], age[stale]
            for arr in (ids, p, v, c, tv, s_ids, s_pos, s_age):
                arr.flags.writeable = False
            threats = Spheres(c, st[8][tfresh]) if len(c) else Spheres()
            snap = self._snap = (key, SwarmSnapshot(now_s, ids, p, v, threats, tv, s_ids, s_pos, s_age))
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
        # finite and plausible in one pass (a NaN fails every comparison, an inf the bound)
        if not (abs(x) <= 1e6 and abs(y) <= 1e6 and abs(z) <= 1e6 and abs(vx) <= 1e3 and abs(vy) <= 1e3
                and abs(vz) <= 1e3):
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

"""Ground truth: collision, obstacle-penetration and geofence detection on the true states.

Collision rules (the offline simulator's): two vehicles whose centres are closer than the collision
distance ``c`` (``params.body_size_m``); a vehicle centre within ``c/2`` of an obstacle's or a threat's
surface. Only onsets are reported (a pair that stays in contact is one event). Frame: shared NED.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from apf_guidance.obstacles import ObstacleSet, Spheres, sphere_clearance
from apf_guidance.scenario import Geofence


@dataclass(frozen=True)
class Incident:
    t_s: float
    kind: str  # collision | obstacle | threat | geofence
    sysid: int
    other: str
    distance_m: float

    def text(self) -> str:
        what = {"collision": "collision with vehicle", "obstacle": "inside obstacle", "threat": "hit by threat",
                "geofence": "geofence breach"}[self.kind]
        return f"t={self.t_s:.2f}s sysid {self.sysid}: {what} {self.other} (d={self.distance_m:.3f} m)"


@dataclass
class TruthMonitor:
    """Live incident detection; ``check`` returns the incidents that started at this sample."""

    sysids: tuple[int, ...]
    body_size_m: float
    obstacles: ObstacleSet = field(default_factory=ObstacleSet)
    geofence: Geofence | None = None
    incidents: list[Incident] = field(default_factory=list)
    min_separation_m: float = np.inf
    _active: set = field(default_factory=set)

    def check(self, t_s: float, pos_ned_m: np.ndarray, threats: Spheres | None = None,
              airborne: np.ndarray | None = None) -> list[Incident]:
        found: dict[tuple, Incident] = {}
        n = len(self.sysids)
        c = self.body_size_m
        if n > 1:
            d = np.linalg.norm(pos_ned_m[:, None, :] - pos_ned_m[None, :, :], axis=2)
            iu = np.triu_indices(n, 1)
            self.min_separation_m = min(self.min_separation_m, float(d[iu].min()))
            for i, j in zip(*np.nonzero(np.triu(d < c, 1)), strict=True):
                key = ("collision", self.sysids[i], self.sysids[j])
                found[key] = Incident(t_s, "collision", self.sysids[i], str(self.sysids[j]), float(d[i, j]))
        if len(self.obstacles):
            rho, _ = self.obstacles.clearance(pos_ned_m)
            for i, k in zip(*np.nonzero(rho < c / 2), strict=True):
                found[("obstacle", self.sysids[i], k)] = Incident(t_s, "obstacle", self.sysids[i], f"#{k}", float(rho[i, k]))
        if threats is not None and len(threats):
            rho, _ = sphere_clearance(pos_ned_m, threats)
            for i, k in zip(*np.nonzero(rho < c / 2), strict=True):
                found[("threat", self.sysids[i], k)] = Incident(t_s, "threat", self.sysids[i], f"#{k}", float(rho[i, k]))
        if self.geofence is not None:
            inside = self.geofence.contains(pos_ned_m)
            for i in np.nonzero(~inside)[0]:
                found[("geofence", self.sysids[i])] = Incident(t_s, "geofence", self.sysids[i], "", 0.0)
        new = [inc for key, inc in found.items() if key not in self._active]
        self._active = set(found)
        self.incidents.extend(new)
        return new

    def summary(self) -> str:
        kinds = {k: sum(1 for i in self.incidents if i.kind == k) for k in ("collision", "obstacle", "threat", "geofence")}
        sep = "n/a" if not np.isfinite(self.min_separation_m) else f"{self.min_separation_m:.3f} m"
        return (f"truth: {kinds['collision']} collisions, {kinds['obstacle']} obstacle penetrations, "
                f"{kinds['threat']} threat hits, {kinds['geofence']} geofence breaches; min separation {sep}")

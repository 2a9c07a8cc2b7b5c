"""The controller: field (B vehicles x their neighbours) -> geofence rule -> accelerations or velocity targets. Pure.

Geofence rule (the paper's rectangular task area with altitude limits, shrunk by a margin): on each axis
the velocity towards a face after this tick, ``v'``, may be at most the speed from which the vehicle can
still stop before the face at ``a_max``, ``v'^2 / (2 a_max) + v' T <= d`` (d: distance to the face). A
component that would exceed it is reduced (down to braking at ``a_max``), so the node never accelerates
a vehicle out of the box; outside the box only accelerations back towards it are allowed. The other
components are scaled so that ``|a| <= a_max`` still holds (if the braking components alone exceed it,
they are scaled together to ``a_max`` and the others set to 0), and the velocity limit is kept.
"""

from __future__ import annotations

import math

import numpy as np

from ..field import FieldOutput, accelerations
from ..limits import clip_norm
from ..obstacles import ObstacleSet, Spheres
from ..params import ApfParams
from ..scenario import Geofence


def _max_speed_towards(d_m: float, a_max: float, dt: float) -> float:
    """Largest v >= 0 with v^2/(2 a) + v T <= d (0 if d <= 0)."""
    if d_m <= 0.0:
        return 0.0
    return a_max * (-dt + math.sqrt(dt * dt + 2.0 * d_m / a_max))


def geofence_limit(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, accel_ned_mps2: np.ndarray,
                   fence: Geofence, margin_m: float, dt_s: float, a_max_mps2: float) -> tuple[np.ndarray, bool]:
    """The acceleration (3,) with the geofence rule applied, and whether it changed anything."""
    a = np.array(accel_ned_mps2, dtype=float)
    lo = fence.min_ned_m + margin_m
    hi = fence.max_ned_m - margin_m
    constrained = np.zeros(3, dtype=bool)
    for k in range(3):
        v = float(vel_ned_mps[k])
        # towards the upper face (+k): next velocity at most vmax_up; towards the lower face: at least -vmax_lo
        vmax_up = _max_speed_towards(float(hi[k] - pos_ned_m[k]), a_max_mps2, dt_s)
        vmax_lo = _max_speed_towards(float(pos_ned_m[k] - lo[k]), a_max_mps2, dt_s)
        if hi[k] < lo[k]:                     # margin larger than the box: stop on this axis
            vmax_up = vmax_lo = 0.0
        v_next = v + a[k] * dt_s
        if v_next > vmax_up and a[k] > (vmax_up - v) / dt_s - 1e-12:
            a[k] = max(-a_max_mps2, min(a[k], (vmax_up - v) / dt_s))
            constrained[k] = True
        elif v_next < -vmax_lo and a[k] < (-vmax_lo - v) / dt_s + 1e-12:
            a[k] = min(a_max_mps2, max(a[k], (-vmax_lo - v) / dt_s))
            constrained[k] = True
    if not constrained.any():
        return a, False
    free = ~constrained
    used = float(np.sum(a[constrained] ** 2))
    if used > a_max_mps2 * a_max_mps2:
        # braking on several axes at once, each up to a_max: the vector would exceed a_max (up to
        # sqrt(3) a_max). Brake along the same direction at a_max; nothing is left for the free axes.
        a[constrained] *= a_max_mps2 / math.sqrt(used)
        a[free] = 0.0
        return a, True
    room = a_max_mps2 * a_max_mps2 - used
    free_norm = float(np.sqrt(np.sum(a[free] ** 2)))
    if free_norm > math.sqrt(room):
        a[free] *= math.sqrt(room) / free_norm
    return a, True


def tick_rows(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, goal_ned_m: np.ndarray, params: ApfParams,
              obstacles: ObstacleSet, threats: Spheres, others_ned_m: np.ndarray, fence: Geofence | None,
              margin_m: float, self_ids: np.ndarray | None = None,
              others_ids: np.ndarray | None = None) -> tuple[FieldOutput, np.ndarray, np.ndarray]:
    """The commanded accelerations of B vehicles (rows) at one instant, in one field call: the field's
    components (B rows), the accelerations after the geofence rule (B,3) and, per row, whether the
    geofence changed it. ``others_ned_m`` (K,3) is one neighbour list for all rows; with ``self_ids`` (B,)
    and ``others_ids`` (K,) a row ignores the neighbour with its own id. ValueError on non-finite inputs."""
    out = accelerations(pos_ned_m, vel_ned_mps, goal_ned_m, params, obstacles, threats, others_ned_m,
                        self_ids, others_ids)
    a = out.accel_mps2
    clipped = np.zeros(len(a), dtype=bool)
    if fence is not None:   # per row: the scalar rule costs ~5 us a row, less than numpy's overhead for B = 1
        a = a.copy()
        for i in range(len(a)):
            a[i], clipped[i] = geofence_limit(pos_ned_m[i], vel_ned_mps[i], a[i], fence, margin_m, params.dt_s,
                                              params.a_max_mps2)
    return out, a, clipped


def field_velocities(out: FieldOutput, k_fri: float) -> np.ndarray:
    """The APF's velocity field (B,3): ``(F_att + F_rep + F_int) / K_fri``, the velocity at which friction
    (Eq. 15) balances the other forces, i.e. where the paper's dynamics ``psi dv/dt = F - K_fri v`` settle.
    A velocity-controlled autopilot flies it with its own dynamics and limits."""
    return (out.attraction + out.repulsion_obstacles + out.repulsion_threats + out.interaction) / k_fri


def velocity_targets(pos_ned_m: np.ndarray, vel_field_ned_mps: np.ndarray, v_max_mps: float, fence: Geofence | None,
                     margin_m: float, dt_s: float, a_max_mps2: float, response_s: float = 0.0) -> np.ndarray:
    """The velocity targets (B,3) NED of velocity setpoints: the field velocities within ``v_max``.

    Not ``v + a T``: with a saturated acceleration that would ask for a velocity only ``a_max T`` away from
    the current one, so braking for a neighbour would be as weak as the autopilot's P gain on that small error
    (on SITL two vehicles flew through each other that way). The field velocity points away at ``v_max`` and
    the autopilot brakes at its own limit. Towards a geofence face each component is at most the speed from
    which the vehicle still stops before the face at ``a_max`` after ``response_s``:
    ``v^2/(2 a_max) + v (T + response) <= d`` (as ``geofence_limit`` does for accelerations). A target held
    after the node dies is therefore a velocity <= v_max."""
    v = clip_norm(np.asarray(vel_field_ned_mps, float).reshape(-1, 3), v_max_mps)
    if fence is None:
        return v
    pos = np.asarray(pos_ned_m, float).reshape(-1, 3)
    lo, hi = fence.min_ned_m + margin_m, fence.max_ned_m - margin_m
    t = dt_s + response_s

    def max_speed(d: np.ndarray) -> np.ndarray:
        return np.where(d > 0.0, a_max_mps2 * (-t + np.sqrt(t * t + 2.0 * np.maximum(d, 0.0) / a_max_mps2)), 0.0)

    box = hi >= lo
    up = np.where(box, max_speed(hi - pos), 0.0)
    down = np.where(box, max_speed(pos - lo), 0.0)
    return np.minimum(np.maximum(v, -down), up)

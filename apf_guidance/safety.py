"""Safety layer on top of the APF: control barrier functions for double integrators, vectorised over N vehicles.

The APF (``field.accelerations``) proposes a nominal acceleration ``a_nom`` for each vehicle. This module
returns the acceleration nearest to it (least squares) that keeps every pair, obstacle, threat and geofence
face safe for a double integrator with ``|a| <= a_max`` and ``|v| <= v_max``:

    minimise |a - a_nom|^2   subject to   G_k a <= b_k (one row per barrier),  |a| <= a_max.

The parts, one module each: ``barriers`` (the barrier rows of pairs, obstacles and geofence faces),
``threat_tubes`` (threat evasion), ``deadlock`` (deadlock breaking on the nominal), ``barrier_qp`` (the
solver and its fallback); ``safety_params`` holds the margins and gains. This module runs them in order.

**Inputs a node really has.** Own position/velocity; neighbours' positions AND velocities (another
vehicle's GLOBAL_POSITION_INT), threats' positions, radii and velocities (ADSB_VEHICLE), static obstacles
and the geofence box (config). A neighbour or threat whose position is not finite is dropped; one whose
velocity is not finite or faster than ``absurd_speed_mps`` keeps its position with velocity zero
(a static point: rejected before it can shape any barrier). Both are counted in the output.

Frame: local NED, metres, z down (``z_down x u`` is "right of heading u" seen from above). Pure numpy: no I/O,
no clocks, no globals.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.distance import cdist, pdist

from .barrier_qp import solve_qp, solve_rows
from .barriers import Z_DOWN, Rows, barrier_row, geofence_rows, obstacle_rows, pair_rows, right_of, unit_rows
from .deadlock import shaping, stuck
from .limits import limit_acceleration
from .neighbours import DENSE_MAX_N, _upper_triangle, pairs_within
from .obstacles import ObstacleSet, Spheres
from .params import ApfParams
from .safety_params import SafetyOutput, SafetyParams
from .threat_tubes import threat_rows
from .vector_norm import norm as row_norm

__all__ = ["SafetyOutput", "SafetyParams", "Z_DOWN", "barrier_row", "right_of", "safe_accelerations",
           "sanitize_tracks", "solve_qp", "unit_rows"]


# ------------------------------------------------------------------------------------------ input checks


def _points(name: str, arr: np.ndarray | None, n: int | None = None) -> np.ndarray:
    arr = np.zeros((0, 3)) if arr is None else np.asarray(arr, dtype=float)
    if arr.size and (arr.ndim not in (1, 2) or arr.shape[-1] != 3):
        raise ValueError(f"safety input {name!r} must have shape (3,) or (N,3), got {arr.shape}")
    arr = arr.reshape(-1, 3)
    if n is not None and len(arr) != n:
        raise ValueError(f"safety input {name!r} needs {n} rows, got {len(arr)}")
    return arr


def sanitize_tracks(pos_m: np.ndarray, vel_mps: np.ndarray | None, absurd_speed_mps: float
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Tracks (K,3) of other vehicles or threats as the layer uses them: ``(keep, pos, vel, rejected)``.

    A row whose position is not finite is dropped (``keep`` False); one whose velocity is missing, not finite
    or faster than ``absurd_speed_mps`` keeps its position with velocity zero. ``rejected`` counts both.
    When every track is good, pos and vel are the inputs themselves (no copies): read them only."""
    pos_m = _points("track positions", pos_m)
    vel = np.zeros_like(pos_m) if vel_mps is None else _points("track velocities", vel_mps, len(pos_m))
    keep = np.isfinite(pos_m).all(axis=1)
    # |v|^2 <= limit^2 is False for NaN and for overflow to inf: no warnings to silence (np.errstate is slow)
    speed2 = np.einsum("ij,ij->i", vel, vel)
    bad_v = ~(np.isfinite(vel).all(axis=1) & (speed2 <= absurd_speed_mps * absurd_speed_mps))
    if keep.all() and not bad_v.any():      # the common case, every track good: no copies (read only)
        return keep, pos_m, vel, 0
    rejected = len(keep) - int(np.count_nonzero(keep & ~bad_v)) if vel_mps is not None else len(keep) - int(
        np.count_nonzero(keep))
    vel = np.where(bad_v[:, None], 0.0, vel)
    return keep, pos_m[keep], vel[keep], rejected



# ---------------------------------------------------------------------------------------------- the layer


def _veer_reach(w2: np.ndarray, base_reach: float, sp: SafetyParams) -> np.ndarray:
    """Distance within which a pair with squared relative speed ``w2`` can get a term: ``base_reach`` (pair
    barrier, local veer, jam) or a collision course within the veer horizon. The predictive veer needs the
    closest approach t* in (0, T) and a miss < 2 D; since d <= miss + t* |w|, that implies d < |w| T + 2 D.
    Padded by a relative 1e-9 so that rounding never drops a pair the veer would use."""
    return np.maximum(base_reach, (np.sqrt(w2) * sp.veer_horizon_s + 2.0 * sp.pair_distance_m) * (1.0 + 1e-9))


def _fence_bounds(geofence) -> tuple[np.ndarray, np.ndarray] | None:
    if geofence is None:
        return None
    if hasattr(geofence, "min_ned_m"):
        lo, hi = geofence.min_ned_m, geofence.max_ned_m
    else:
        lo, hi = geofence
    return np.asarray(lo, dtype=float).reshape(3), np.asarray(hi, dtype=float).reshape(3)


def safe_accelerations(pos_m: np.ndarray, vel_mps: np.ndarray, nominal_mps2: np.ndarray, params: ApfParams,
                       safety: SafetyParams | None = None, obstacles: ObstacleSet | None = None,
                       threats: Spheres | None = None, threat_vel_mps: np.ndarray | None = None,
                       geofence=None, others_m: np.ndarray | None = None,
                       others_vel_mps: np.ndarray | None = None, self_ids: np.ndarray | None = None,
                       others_ids: np.ndarray | None = None) -> SafetyOutput:
    """The safe accelerations of N vehicles at one instant (NED metres, m/s, m/s^2).

    pos_m, vel_mps, nominal_mps2: (N,3) own states and the APF's commands (``FieldOutput.accel_mps2``).
    ``others_m`` None: the N vehicles are each other's neighbours (the offline roll-out, velocities
    ``vel_mps``). Otherwise ``others_m``/``others_vel_mps`` (K,3) are the neighbours (a node: N = 1), with
    optional ``self_ids`` (N,)/``others_ids`` (K,) so that a row never treats its own track as a neighbour.
    threats: spheres at this instant, ``threat_vel_mps`` (M,3) their velocities (None: zero).
    geofence: an object with ``min_ned_m``/``max_ned_m`` or a (min, max) pair, or None.
    Own states must be finite (ValueError); bad neighbour/threat tracks are rejected and counted.
    """
    sp = safety if safety is not None else SafetyParams()
    pos = _points("pos_m", pos_m)
    n_veh = len(pos)
    vel = _points("vel_mps", vel_mps, n_veh)
    nominal = _points("nominal_mps2", nominal_mps2, n_veh)
    for name, arr in (("pos_m", pos), ("vel_mps", vel), ("nominal_mps2", nominal)):
        if not np.isfinite(arr).all():
            raise ValueError(f"safety input {name!r} contains NaN or infinite values; refusing to compute a command")
    a_max, v_max = params.a_max_mps2, params.v_max_mps
    a_brake = sp.braking_fraction * a_max
    obstacles = obstacles if obstacles is not None else ObstacleSet()

    # neighbours
    rejected_n = 0
    pair_reach = sp.pair_distance_m + (2.0 * v_max) ** 2 / (2.0 * 2.0 * a_brake) + sp.extra_range_m
    # a collision course within the veer horizon needs d < closing speed * T + 2 D
    speed = np.sqrt(np.einsum("ij,ij->i", vel, vel))
    v_top = float(speed.max()) if n_veh else 0.0
    if others_m is not None and np.size(others_vel_mps):
        ov = np.asarray(others_vel_mps, dtype=float).reshape(-1, 3)
        ov = ov[np.isfinite(ov).all(axis=1)]
        if len(ov):
            v_top += min(float(np.sqrt(np.max(np.einsum("ij,ij->i", ov, ov)))), sp.absurd_speed_mps)
    else:
        v_top *= 2.0
    veer_reach = v_top * sp.veer_horizon_s + 2.0 * sp.pair_distance_m if sp.veer_gain_mps2 > 0 else 0.0
    pair_query = max(pair_reach, sp.rotation_range_m, veer_reach)
    mirror = dp = None
    base_reach = max(pair_reach, sp.rotation_range_m)
    if others_m is None:           # the cluster: undirected pairs i < j, mirrored where needed
        pos_o, vel_o = pos, vel
        if n_veh <= DENSE_MAX_N:
            # Only pairs that some term can use: a pair barrier or local veer (d < base_reach) or a collision
            # course within the veer horizon (d < |v_i - v_j| T + 2 D, see _veer_reach). Exact: the others
            # contribute 0.
            iu, ju = _upper_triangle(n_veh) if n_veh >= 2 else (np.zeros(0, np.intp), np.zeros(0, np.intp))
            d2 = pdist(pos, "sqeuclidean") if n_veh >= 2 else np.zeros(0)
            reach = base_reach
            if sp.veer_gain_mps2 > 0 and n_veh >= 2:
                reach = _veer_reach(pdist(vel, "sqeuclidean"), base_reach, sp)
            close = np.flatnonzero(d2 < reach * reach)
            ia, jb = iu.take(close), ju.take(close)
        else:
            ia, jb = pairs_within(pos, pair_query)
        mirror = jb
    else:
        keep, pos_o, vel_o, rejected_n = sanitize_tracks(others_m, others_vel_mps, sp.absurd_speed_mps)
        if self_ids is not None or others_ids is not None:
            if self_ids is None or others_ids is None:
                raise ValueError("self_ids and others_ids go together")
            self_ids = np.asarray(self_ids).reshape(-1)
            others_ids = np.asarray(others_ids).reshape(-1)
            if len(self_ids) != n_veh or len(others_ids) != len(keep):
                raise ValueError("self_ids needs one id per row of pos_m, others_ids one per row of others_m")
            others_ids = others_ids[keep]
        if len(pos_o):
            # Dense (N,K) distances; as for the cluster, only pairs that some term can use (d < base_reach, or
            # a collision course within the veer horizon: d < |v_i - v_j| T + 2 D; exact: the others
            # contribute 0), which for a large batch is far fewer than within the fastest pair's reach.
            diff = pos_o[None, :, :] - pos[:, None, :]
            d2 = np.einsum("ijk,ijk->ij", diff, diff)
            reach = base_reach
            if sp.veer_gain_mps2 > 0:
                reach = _veer_reach(cdist(vel, vel_o, "sqeuclidean"), base_reach, sp)
            close = d2 < reach * reach
            if self_ids is not None:       # a vehicle is never its own neighbour (its own track in the list)
                close &= self_ids[:, None] != others_ids[None, :]
            ia, jb = np.nonzero(close)
            dp = diff.reshape(-1, 3).take(ia * len(pos_o) + jb, axis=0)
        else:
            ia = jb = np.zeros(0, dtype=np.intp)

    # threats
    rejected_t = 0
    if threats is not None and len(threats):
        keep_t, thr_pos, thr_vel, rejected_t = sanitize_tracks(threats.centres_m, threat_vel_mps, sp.absurd_speed_mps)
        thr_rad = threats.radii_m[keep_t]
        bad_r = ~np.isfinite(thr_rad) | (thr_rad < 0)
        if bad_r.any():
            rejected_t += int(bad_r.sum())
            thr_pos, thr_vel, thr_rad = thr_pos[~bad_r], thr_vel[~bad_r], thr_rad[~bad_r]
    else:
        thr_pos, thr_vel, thr_rad = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0)

    # nominal shaping: deadlock breaking, then no acceleration along a threat's heading inside its tube
    # (ndarray.take rather than fancy indexing: the same rows, several times faster for small arrays)
    if dp is None:
        dp = pos_o.take(jb, axis=0) - pos.take(ia, axis=0)
    w_rel = vel.take(ia, axis=0) - vel_o.take(jb, axis=0)
    d_pair = np.sqrt(np.einsum("ij,ij->i", dp, dp))
    shaped = (stuck(ia, mirror, d_pair, vel, nominal, a_max, sp)
              + shaping(ia, mirror, dp, w_rel, d_pair, nominal, n_veh, sp))
    rows = Rows()
    strip = threat_rows(rows, pos, vel, thr_pos, thr_vel, thr_rad, sp, a_brake, v_max)
    if strip is not None:
        ahead = np.einsum("ij,ij->i", shaped, strip)
        shaped = shaped - np.maximum(ahead, 0.0)[:, None] * strip
    nrm = row_norm(shaped)[:, None]
    shaped = shaped * np.minimum(1.0, a_max / np.maximum(nrm, 1e-300))

    # barriers
    if len(ia):
        close = np.flatnonzero(d_pair < pair_reach)
        pair_rows(rows, ia.take(close), -dp.take(close, axis=0), w_rel.take(close, axis=0), d_pair.take(close),
                  sp, a_brake, None if mirror is None else mirror.take(close))
    static_reach = sp.obstacle_margin_m + v_max**2 / (2.0 * a_brake) + sp.extra_range_m
    obstacle_rows(rows, pos, vel, obstacles, static_reach, sp, a_brake)
    fence = _fence_bounds(geofence)
    if fence is not None:
        geofence_rows(rows, pos, vel, fence[0], fence[1],
                       sp.geofence_margin_m + v_max**2 / (2.0 * a_brake) + sp.extra_range_m, sp, a_brake)
    owner, g, b, h, weight = rows.arrays(sp.kappa_per_s, a_brake)

    accel = shaped.copy()
    active = np.zeros(n_veh, dtype=int)
    infeasible = np.zeros(n_veh, dtype=bool)
    min_h = np.full(n_veh, np.inf)
    count = np.bincount(owner, minlength=n_veh) if len(owner) else np.zeros(n_veh, dtype=int)
    if len(owner):
        np.minimum.at(min_h, owner, h)
        slack = b - np.einsum("ij,ij->i", g, shaped.take(owner, axis=0))
        violated = slack < 0.0
        active = np.bincount(owner[violated], minlength=n_veh)
        solve = np.flatnonzero(active > 0)
        if len(solve):
            accel[solve], infeasible[solve] = solve_rows(solve, owner, g, b, weight, slack, shaped, vel, sp,
                                                          params)
    # The exact velocity ball and a_max on every row the layer touched; an untouched row is the nominal bit
    # for bit (the field's command, already limited).
    touched = np.any(accel != nominal, axis=1)
    if touched.any():
        accel[touched] = limit_acceleration(accel[touched], vel[touched], params.dt_s, v_max, a_max)
    modified = np.any(np.abs(accel - shaped) > 1e-12, axis=1)
    return SafetyOutput(accel, shaped, modified, active, infeasible, min_h, rejected_n, rejected_t, count,
                        owner, g, b, h)

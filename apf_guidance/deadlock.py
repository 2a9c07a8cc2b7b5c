"""Deadlock breaking in the safety layer: right-hand terms that shape the nominal before the filter.

**Deadlock breaking.** Symmetric crossings (antipodal swaps) stall under decentralised barriers (the
liveness problem, e.g. "Collision Avoidance and Liveness of Multi-agent Systems with CBF-based
Controllers", arXiv:2012.10261). Three right-hand terms shape the nominal before the filter (all NED,
"right" = ``z_down x`` heading seen from above): a predictive veer right of the relative velocity for each
neighbour on a collision course within ``veer_horizon_s``; a local veer right of each neighbour within
``rotation_range_m`` that the vehicle approaches or is pushed towards; and, in a jam (a neighbour within
1.25 D, pushed but not progressing), the nominal itself turned right by up to ``stuck_turn_deg``. Every
vehicle turns the same way: a consistent roundabout, and a packed ring turns as a whole.

Frame: local NED, metres, z down. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from .safety_params import SafetyParams

_JAM_FACTOR = 1.25     # a neighbour closer than this x D makes a jam (packed rings sit at ~0.6 D)
_RIGHT = np.array([-1.0, 1.0])    # z_down x (n, e, d) = (-e, n, 0): (e, n) = v[:, 1::-1] times this


def right_z(v: np.ndarray) -> np.ndarray:
    """z_down x v, rows (horizontal; zero for vertical v): (-v_e, v_n, 0)."""
    out = np.zeros_like(v)
    out[:, 0], out[:, 1] = -v[:, 1], v[:, 0]
    return out


def shaping(ia, mirror, dp, w, d, nominal, n_veh: int, sp: SafetyParams) -> np.ndarray:
    """Deadlock breaking added to the nominal, from pairs (ia: vehicle, dp = p_j - p_i, w = v_i - v_j,
    d = |dp|; ``mirror`` None: directed pairs, else j of undirected pairs, which get the mirrored terms):

    * local rule: for a neighbour within ``rotation_range_m`` that the vehicle approaches or is pushed
      towards, ``rotation_gain * w(d) * z_down x m`` (m = dp/d): veer right of the neighbour;
    * predictive rule: for a neighbour on a collision course (closest approach within ``veer_horizon_s``
      and closer than 2 D), ``veer_gain * (1 - miss/2D)(1 - t*/T) * right of w``. Both vehicles of a pair
      veer right of their own relative heading, so they separate; in a symmetric crossing every vehicle
      turns the same way (a roundabout). Both terms are antisymmetric in the pair (j's is minus i's)."""
    out = np.zeros((n_veh, 3))
    if not len(ia):
        return out
    # Every term is horizontal (right of something, z_down x .): north and east only. ndarray.take rather
    # than fancy indexing throughout: the same rows, several times faster at these sizes.
    f_i = np.zeros((len(ia), 2))
    f_j = np.zeros((len(ia), 2)) if mirror is not None else None
    if sp.rotation_gain_mps2 > 0.0:
        near = np.flatnonzero((d < sp.rotation_range_m) & (d > 0.0))
        if len(near):
            d_n = d.take(near)
            m = dp.take(near, axis=0) / d_n[:, None]
            closing = np.einsum("ij,ij->i", m, w.take(near, axis=0)) > 0.05
            wgt = np.clip((sp.rotation_range_m - d_n) / max(sp.rotation_range_m - sp.pair_distance_m, 1e-6),
                          0.0, 1.0) * sp.rotation_gain_mps2
            r = m[:, 1::-1] * (_RIGHT * wgt[:, None])                # z_down x m, horizontal part
            on_i = closing | (np.einsum("ij,ij->i", m, nominal.take(ia.take(near), axis=0)) > 0.0)
            f_i[near] = r * on_i[:, None]
            if mirror is not None:
                on_j = closing | (np.einsum("ij,ij->i", m, nominal.take(mirror.take(near), axis=0)) < 0.0)
                f_j[near] = -(r * on_j[:, None])
    if sp.veer_gain_mps2 > 0.0:
        w2 = np.einsum("ij,ij->i", w, w)
        t_star = np.einsum("ij,ij->i", dp, w) / np.maximum(w2, 1e-12)
        cand = np.flatnonzero((w2 > 0.01) & (t_star > 0.0) & (t_star < sp.veer_horizon_s))
        if len(cand):
            ts = t_star.take(cand)
            w_c = w.take(cand, axis=0)
            miss_v = dp.take(cand, axis=0) - ts[:, None] * w_c
            miss = np.sqrt(np.einsum("ij,ij->i", miss_v, miss_v))
            reach = 2.0 * sp.pair_distance_m
            ok = np.flatnonzero(miss < reach)
            if len(ok):
                sel = cand.take(ok)
                r = w_c.take(ok, axis=0)[:, 1::-1] * _RIGHT             # z_down x w, horizontal part
                rn = np.sqrt(np.einsum("ij,ij->i", r, r))
                wgt = (1.0 - miss.take(ok) / reach) * (1.0 - ts.take(ok) / sp.veer_horizon_s)
                flat = rn > 0.5 * np.sqrt(w2.take(sel))          # mostly horizontal relative motion only
                fv = (sp.veer_gain_mps2 * wgt * flat / np.maximum(rn, 1e-12))[:, None] * r
                f_i[sel] += fv
                if mirror is not None:
                    f_j[sel] -= fv
    for k in range(2):
        out[:, k] = np.bincount(ia, weights=f_i[:, k], minlength=n_veh)
        if mirror is not None:
            out[:, k] += np.bincount(mirror, weights=f_j[:, k], minlength=n_veh)
    return out


def stuck(ia, mirror, d, vel, nominal, a_max: float, sp: SafetyParams) -> np.ndarray:
    """Deadlock breaking for a jam (a packed ring in an antipodal swap, where every pair term cancels and
    each vehicle's nominal pushes into its neighbours): a vehicle with a neighbour within 1.25 D (the pair
    distance; a packed ring sits at ~0.6 D) that is pushed by its nominal but makes less than ``stuck_speed_mps`` of progress
    along it turns the horizontal part of its nominal to the right, by ``stuck_turn_deg * w`` with
    ``w = (1 - v.n/v_stuck) * min(1, 2|a_nom|/a_max)`` (n = a_nom/|a_nom|), magnitude kept. At w = 1 the
    nominal no longer pushes into the jam: the packed ring loosens and turns as a whole, and keeps turning
    while nobody progresses (a half turn takes everyone across). Returns the new nominal."""
    n_veh = len(vel)
    if sp.stuck_turn_deg == 0.0 or not len(ia):
        return nominal
    crowded = np.zeros(n_veh, dtype=bool)
    near = d < _JAM_FACTOR * sp.pair_distance_m
    crowded[ia[near]] = True
    if mirror is not None:
        crowded[mirror[near]] = True
    a_n = np.sqrt(np.einsum("ij,ij->i", nominal, nominal))
    progress = np.einsum("ij,ij->i", vel, nominal) / np.maximum(a_n, 1e-12)     # speed along the nominal
    wgt = crowded * np.clip(1.0 - progress / sp.stuck_speed_mps, 0.0, 1.0) * np.minimum(1.0, 2.0 * a_n / a_max)
    if not wgt.any():
        return nominal
    theta = np.deg2rad(sp.stuck_turn_deg) * wgt
    out = nominal.copy()
    out[:, :2] = np.cos(theta)[:, None] * nominal[:, :2] + np.sin(theta)[:, None] * right_z(nominal)[:, :2]
    return out

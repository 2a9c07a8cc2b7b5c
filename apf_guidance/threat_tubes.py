"""Threat evasion in the safety layer: barrier rows about moving threats, as tubes along their paths.

**Threats are tubes, not spheres.** A threat faster than ``v_max`` cannot be outrun, and the radial barrier
of a sphere pushes a UAV straight ahead of it. Ahead of a moving threat (along-track ``s`` in
``[0, v_T t_h + range]``) the barrier is the lateral distance to the threat's path (a tube of the threat's
radius along its velocity), so its normal is perpendicular to the path: the UAV escapes sideways, never
ahead; behind the threat it is the sphere. A UAV exactly on the path escapes to the right of the threat's
heading (``z_down x u``, a consistent right-hand rule). Threat accelerations are not known to a node
(ADSB_VEHICLE carries velocity only) and are taken as zero. The nominal's component *along* the threat's
heading is removed for a UAV inside the tube horizon, so the APF's radial threat repulsion does not make it
run ahead either. Once it is behind the threat nothing holds it: the APF brings it back to its slot.

Frame: local NED, metres, z down (``z_down x u`` is "right of heading u" seen from above). Pure numpy.
"""

from __future__ import annotations

import numpy as np

from .barriers import HARD_SURFACE_M, Rows, box_gap2, right_of
from .safety_params import SafetyParams
from .vector_norm import norm as row_norm


def threat_rows(rows: Rows, pos, vel, thr_pos, thr_vel, thr_rad, sp: SafetyParams, a_brake: float,
                 v_max: float) -> np.ndarray:
    """Threat barriers; returns the (vehicle, threat-heading) pairs inside the tube horizon, for the nominal
    shaping: an (N,3) array of the heading to strip from the nominal (zero where none), or None when no
    vehicle is near a threat (nothing to strip)."""
    n_veh = len(pos)
    if not len(thr_pos) or not n_veh:
        return None
    speed_t = row_norm(thr_vel)
    reach = (sp.threat_margin_m + (speed_t + v_max) ** 2 / (2.0 * a_brake) + sp.extra_range_m
             + thr_rad)                                              # (M,)
    along_max = speed_t * sp.threat_horizon_s + reach
    # A vehicle near a threat is within along_max + reach + radius of its centre (tube or sphere): skip the
    # stage when no threat is that close to the vehicles' bounding box.
    far = (along_max + reach + thr_rad) * (1.0 + 1e-9) + 1e-9
    if not (box_gap2(pos.min(axis=0), pos.max(axis=0), thr_pos) <= far * far).any():
        return None
    dp_all = pos[:, None, :] - thr_pos[None, :, :]                   # (N,M,3)
    dist = row_norm(dp_all)
    moving = speed_t > sp.threat_min_speed_mps
    u_t = np.where(moving[:, None], thr_vel / np.maximum(speed_t, 1e-12)[:, None], 0.0)
    s_all = np.einsum("nmk,mk->nm", dp_all, u_t)
    lat_all = dp_all - s_all[..., None] * u_t[None]
    lat_d = row_norm(lat_all)
    in_tube = moving[None, :] & (s_all > 0.0) & (s_all <= along_max[None, :])
    near = np.where(in_tube, lat_d - thr_rad[None, :] <= reach[None, :], dist - thr_rad[None, :] <= reach[None, :])
    i, m = np.nonzero(near)
    if not len(i):
        return None
    flat = i * len(thr_pos) + m                                      # (vehicle, threat) in the (N,M) arrays
    tube = in_tube.take(flat)
    w = vel.take(i, axis=0) - thr_vel.take(m, axis=0)
    u = u_t.take(m, axis=0)
    # sphere rows (behind, or slow threats); the distances are those computed above
    dp = dp_all.reshape(-1, 3).take(flat, axis=0)
    d_s = dist.take(flat)
    n_s = np.where(d_s[:, None] > 0.0, dp / np.where(d_s > 0.0, d_s, 1.0)[:, None], 0.0)
    d_s = np.maximum(d_s, 1e-9)
    lat = lat_all.reshape(-1, 3).take(flat, axis=0)
    d_l = lat_d.take(flat)
    n_l = np.where(d_l[:, None] > 0.0, lat / np.where(d_l > 0.0, d_l, 1.0)[:, None], 0.0)
    on_axis = tube & (d_l < 1e-9)
    if on_axis.any():
        n_l[on_axis] = right_of(u[on_axis])
    n = np.where(tube[:, None], n_l, n_s)
    centre = np.where(tube, np.maximum(d_l, 1e-9), d_s)
    rho = centre - thr_rad.take(m)
    rdot = np.einsum("ij,ij->i", n, w)
    w_perp = np.where(tube[:, None], w - np.einsum("ij,ij->i", w, u)[:, None] * u, w)
    curv = (np.einsum("ij,ij->i", w_perp, w_perp) - rdot * rdot) / centre
    rows.add(i, n, rho, rdot, curv, sp.threat_margin_m, HARD_SURFACE_M + sp.hard_margin_m, a_brake, 1.0, 2.0)
    # Nominal shaping: inside the tube's lateral reach, do not accelerate along the threat's heading.
    close = tube & (rho <= sp.threat_margin_m + reach.take(m))
    if not close.any():
        return None
    strip = np.zeros((n_veh, 3))
    strip[i[close]] = u[close]
    return strip



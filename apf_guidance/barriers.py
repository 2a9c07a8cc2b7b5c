"""Barrier rows of the safety layer: one linear constraint ``G a <= b`` per pair, obstacle and geofence face.

**Barriers.** Safety barrier certificates for double integrators with acceleration limits (L. Wang,
A. D. Ames, M. Egerstedt, "Safety barrier certificates for collisions-free multirobot systems", IEEE T-RO
33(3), 2017; the heterogeneous version is arXiv:1609.00651): the pair barrier
``h_ij = sqrt(2 (a_i + a_j)(|dp| - Ds)) + dp.dv/|dp|``. Generalised here to any distance ``rho`` to be
kept above ``D`` with braking capacity ``A``:

    h = sqrt(2 A (rho - D)) + rho_dot,         (h >= 0: braking at A stops before rho = D)
    dh/dt = n.a_rel + (|w_perp|^2 - rho_dot^2)/r + A rho_dot / sqrt(2 A (rho - D)) >= -kappa h

with ``n`` the unit normal along which ``rho`` grows, ``w`` the relative velocity and ``r`` the distance to
the centre of curvature (the centre for a sphere or a UAV, the axis for a tube, infinity for a plane). The
constraint is linear in ``a``: ``G = -n``, ``b = share * [(|w_perp|^2 - rho_dot^2)/r + A rho_dot/sqrt(..) +
kappa h]``. UAV pairs split the bound equally (``share = 1/2``, ``A = 2 a_brake``: each vehicle takes half the
responsibility as in Wang et al.'s decentralised certificates, so the reciprocal constraints together
certify the pair without any communication beyond positions and velocities); obstacles, threats and
geofence faces are the vehicle's alone (``share = 1``, ``A = a_brake``). ``a_brake = braking_fraction *
a_max`` keeps some acceleration for the other constraints. The class-K function is linear (``kappa h``,
one gain in 1/s) where Wang et al. use ``gamma h^3``; this is a choice, not a measured comparison. Inside the
margin the barrier is kept about a hard distance just outside a collision, with a push out of the margin
(see :func:`barrier_row`).

Frame: local NED, metres, z down. Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .obstacles import ObstacleSet, cylinder_clearance
from .safety_params import SafetyParams

Z_DOWN = np.array([0.0, 0.0, 1.0])
_EPS_X_M = 1e-4        # floor on rho - D under the square root
# Hard distances just outside a collision (body size 0.5 m between centres, c/2 to a surface): inside the
# margins the barriers are kept about these.
HARD_PAIR_M = 0.6
HARD_SURFACE_M = 0.3


@dataclass
class Rows:
    """Barrier rows, collected per kind (threats, pairs, obstacles, geofence faces) as their geometry, then
    turned into ``G a <= b`` by one :func:`barrier_row` call for all of them (one set of array operations
    per tick instead of one per kind: the layer's cost is numpy's per-call overhead, see docs/science.md
    "Costs"). Each piece: owner (C,), unit normal n (C,3), rho (C,), rho_dot (C,), curvature (C,) and its
    kind's margin D, hard distance, braking capacity A, share and urgency gain."""

    pieces: list = field(default_factory=list)

    def add(self, owner, n, rho, rho_dot, curvature, margin_m: float, hard_m: float, brake_mps2: float,
            share: float, weight_gain: float) -> None:
        if len(owner):
            self.pieces.append((owner, n, rho, rho_dot, curvature, (margin_m, hard_m, brake_mps2, share, weight_gain)))

    def arrays(self, kappa_per_s: float, emergency_mps2: float):
        """owner (C,), G (C,3), b (C,), h (C,), urgency weight (C,) = gain / max(rho - D, 5 cm) (information),
        in the order the pieces were added."""
        if not self.pieces:
            return np.zeros(0, np.intp), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)
        if len(self.pieces) == 1:
            owner, n, rho, rdot, curv, (margin, hard, brake, share, gain) = self.pieces[0]
        else:
            owner, n, rho, rdot, curv = (np.concatenate([pc[k] for pc in self.pieces]) for k in range(5))
            margin, hard, brake, share, gain = np.repeat(np.array([pc[5] for pc in self.pieces]).T,
                                                         [len(pc[0]) for pc in self.pieces], axis=1)
        g, b, h = barrier_row(n, rho, rdot, curv, margin, hard, brake, kappa_per_s, share, emergency_mps2)
        return owner, g, b, h, gain / np.maximum(rho - margin, 0.05)


def barrier_row(n: np.ndarray, rho_m: np.ndarray, rho_dot_mps: np.ndarray, curvature_mps2: np.ndarray,
                margin_m, hard_m, brake_mps2, kappa_per_s: float, share, emergency_mps2: float
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One barrier per row (vectorised): ``G a <= b`` and the barrier value h (m/s).

    n (C,3): unit normal along which rho grows; rho_m, rho_dot_mps (C,): distance and its rate;
    curvature_mps2 (C,): ``(|w_perp|^2 - rho_dot^2)/r`` (0 for a plane); ``brake_mps2``: A in h.
    ``margin_m``, ``hard_m``, ``brake_mps2`` and ``share`` are numbers or one per row.
    Outside the margin D (``margin_m``) it is the barrier of the module docstring. Between D and the hard
    distance (``hard_m``, just outside a collision) the same barrier is kept about the hard distance, plus
    a push out of the margin growing to ``emergency/2`` at the hard distance while the outward speed is
    below ``sqrt(2 A depth) + 5 cm/s``. Below the hard distance: ``n.a >= emergency`` while not leaving."""
    inside = rho_m <= margin_m
    below = rho_m <= hard_m
    # the certificate about D outside the margin, about the hard distance inside it
    x = rho_m - np.where(inside, hard_m, margin_m)
    two_a = 2.0 * brake_mps2
    root = np.sqrt(two_a * np.maximum(x, _EPS_X_M))
    h = root + rho_dot_mps
    bound = curvature_mps2 + brake_mps2 * rho_dot_mps / root + kappa_per_s * h
    depth = np.maximum(margin_m - rho_m, 0.0)
    slow = rho_dot_mps < np.sqrt(two_a * depth) + 0.05
    push = np.where(slow, 0.5 * emergency_mps2 * np.minimum(depth / np.maximum(margin_m - hard_m, 1e-6), 1.0), 0.0)
    b = np.where(below, np.where(slow, -emergency_mps2, 1e9), bound - push) * share
    h = np.where(inside, np.minimum(h, 0.0) - depth, h)
    return -n, b, h


def unit_rows(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    norm = np.linalg.norm(v, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        u = np.where(norm[:, None] > 0.0, v / norm[:, None], 0.0)
    return u, norm


def right_of(u: np.ndarray) -> np.ndarray:
    """Unit vector to the right of heading u (rows), seen from above in NED: ``z_down x u``; for a vertical
    heading, east x u."""
    r = np.cross(np.broadcast_to(Z_DOWN, u.shape), u)
    vertical = np.linalg.norm(r, axis=1) < 1e-9
    if vertical.any():
        r[vertical] = np.cross(np.broadcast_to([0.0, 1.0, 0.0], u[vertical].shape), u[vertical])
    return unit_rows(r)[0]


def pair_rows(rows: Rows, ia, dp, dv, d, sp: SafetyParams, a_brake: float, mirror=None) -> None:
    """Pair barriers of vehicles ia: dp = p_i - p_j, dv = v_i - v_j, d = |dp|. ``mirror`` (j of each pair):
    j gets the mirrored row too (normal negated, the same rho, rho_dot, curvature, hence the same b and h)."""
    if not len(ia):
        return
    coincident = d <= 0.0
    if coincident.any():   # no direction: both brake along a fixed, consistent axis (north) rather than NaN
        if mirror is not None:
            ia, dp, dv, d = (np.concatenate([ia, mirror]), np.concatenate([dp, -dp]), np.concatenate([dv, -dv]),
                             np.tile(d, 2))
            coincident, mirror = np.tile(coincident, 2), None
        d = np.where(coincident, 1e-9, d)
        n = dp / d[:, None]
        n[coincident] = [1.0, 0.0, 0.0]
    else:
        n = dp / d[:, None]
    rdot = np.einsum("ij,ij->i", n, dv)
    curv = (np.einsum("ij,ij->i", dv, dv) - rdot * rdot) / d
    if mirror is not None:
        ia, n, d, rdot, curv = (np.concatenate([ia, mirror]), np.concatenate([n, -n]), np.tile(d, 2),
                                np.tile(rdot, 2), np.tile(curv, 2))
    rows.add(ia, n, d, rdot, curv, sp.pair_distance_m, HARD_PAIR_M + sp.hard_margin_m, 2.0 * a_brake,
             sp.neighbour_share, 1.0)


def box_gap2(lo: np.ndarray, hi: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Squared distance from each point (M,k) to the box [lo, hi] (k,): a lower bound on its distance to
    anything inside the box (here: the vehicles), for skipping a stage when nothing is near."""
    gap = np.maximum(np.maximum(lo - points, points - hi), 0.0)
    return np.einsum("ij,ij->i", gap, gap)


def obstacle_rows(rows: Rows, pos, vel, obstacles: ObstacleSet, reach_m: float, sp: SafetyParams,
                   a_brake: float) -> None:
    """Barriers of every (vehicle, obstacle) with clearance <= ``reach_m``, by vehicle then obstacle
    (spheres first). Spheres, or cylinders, none of which is within reach of the vehicles' bounding box are
    skipped; otherwise the clearances of all pairs (a few array operations), normals only where needed."""
    if not len(obstacles) or not len(pos):
        return
    sph, cyl = obstacles.spheres, obstacles.cylinders
    lo, hi = pos.min(axis=0), pos.max(axis=0)
    pad = reach_m * (1.0 + 1e-9) + 1e-9                # conservative: rounding never drops a row
    use_s = len(sph) and bool((box_gap2(lo, hi, sph.centres_m) <= (sph.radii_m + pad) ** 2).any())
    use_c = len(cyl) and bool(((box_gap2(lo[:2], hi[:2], cyl.axes_ne_m) <= (cyl.radii_m + pad) ** 2)
                               & (hi[2] >= cyl.tops_down_m - pad) & (lo[2] <= cyl.bottoms_down_m + pad)).any())
    if not (use_s or use_c):
        return
    n_s = len(sph) if use_s else 0
    rhos = []
    if use_s:
        diff_s = pos[:, None, :] - sph.centres_m[None, :, :]
        dist_s = np.linalg.norm(diff_s, axis=2)
        rhos.append(dist_s - sph.radii_m[None, :])
    if use_c:
        horiz = pos[:, None, :2] - cyl.axes_ne_m[None, :, :]
        r_h = np.linalg.norm(horiz, axis=2)
        dh = np.maximum(r_h - cyl.radii_m[None, :], 0.0)
        z = pos[:, None, 2]
        top, bottom = cyl.tops_down_m[None, :], cyl.bottoms_down_m[None, :]
        dz = np.where(z < top, z - top, np.where(z > bottom, z - bottom, 0.0))
        out_dist = np.hypot(dh, dz)
        cyl_inside = bool((out_dist <= 0.0).any())
        rho_c = out_dist
        if cyl_inside:          # rare: the depth to each face, as obstacles.cylinder_clearance computes it
            rho_c, nrm_c = cylinder_clearance(pos, cyl)
        rhos.append(rho_c)
    rho_all = rhos[0] if len(rhos) == 1 else np.concatenate(rhos, axis=1)
    r, m = np.nonzero(rho_all <= reach_m)
    if not len(r):
        return
    rho = rho_all[r, m]
    n = np.empty((len(r), 3))
    is_s = m < n_s
    if n_s:
        rs, ms = (r, m) if is_s.all() else (r[is_s], m[is_s])
        dd = dist_s[rs, ms]
        n[is_s] = np.where(dd[:, None] > 0.0, diff_s[rs, ms] / np.where(dd > 0.0, dd, 1.0)[:, None], 0.0)
        cen = rho + sph.radii_m[np.minimum(m, n_s - 1)]
    if not is_s.all():
        rc, mc = r[~is_s], m[~is_s] - n_s
        if cyl_inside:
            n[~is_s] = nrm_c[rc, mc]
        else:
            rr, od = r_h[rc, mc], out_dist[rc, mc]
            radial = np.where(rr[:, None] > 0.0, horiz[rc, mc] / np.where(rr > 0.0, rr, 1.0)[:, None], 0.0)
            out_vec = np.concatenate([radial * dh[rc, mc][:, None], dz[rc, mc][:, None]], axis=1)
            n[~is_s] = np.where(od[:, None] > 0.0, out_vec / np.where(od > 0.0, od, 1.0)[:, None], 0.0)
    zero = ~n.any(axis=1)
    if zero.any():
        n[zero] = [1.0, 0.0, 0.0]
    vv = vel[r]
    rdot = np.einsum("ij,ij->i", n, vv)
    if n_s:   # spheres: curvature about the centre; cylinders: dropped (conservative)
        curv = np.where(is_s, (np.einsum("ij,ij->i", vv, vv) - rdot * rdot) / np.maximum(cen, 1e-6), 0.0)
    else:
        curv = np.zeros(len(r))
    rows.add(r, n, rho, rdot, curv, sp.obstacle_margin_m, HARD_SURFACE_M + sp.hard_margin_m, a_brake, 1.0, 1.0)


# the six faces of the geofence box: +N, -N, +E, -E, +D, -D (sign: +1 for the max face)
_FACE_AXIS = np.array([0, 0, 1, 1, 2, 2])
_FACE_SIGN = np.array([1.0, -1.0, 1.0, -1.0, 1.0, -1.0])


def geofence_rows(rows: Rows, pos, vel, fence_min, fence_max, reach_m, sp: SafetyParams, a_brake) -> None:
    """One barrier per geofence face within ``reach_m`` of a vehicle, face by face (N max, N min, E max, ...)."""
    bound = np.column_stack([fence_max, fence_min]).reshape(6)
    rho_all = _FACE_SIGN[:, None] * (bound[:, None] - pos.T[_FACE_AXIS])   # (6,N) distance to each face, inside +
    face, sel = np.nonzero(rho_all <= reach_m)
    if not len(sel):
        return
    axis, sign = _FACE_AXIS[face], _FACE_SIGN[face]
    n = np.zeros((len(sel), 3))
    n[np.arange(len(sel)), axis] = -sign                  # rho grows moving away from the face
    rows.add(sel, n, rho_all[face, sel], -sign * vel[sel, axis], np.zeros(len(sel)), sp.geofence_margin_m,
             min(HARD_SURFACE_M, 0.5 * sp.geofence_margin_m), a_brake, 1.0, 1.0)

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

from dataclasses import dataclass

import numpy as np

from .obstacles import ObstacleSet, cylinder_clearance, sphere_clearance
from .safety_params import SafetyParams

Z_DOWN = np.array([0.0, 0.0, 1.0])
_EPS_X_M = 1e-4        # floor on rho - D under the square root
# Hard distances just outside a collision (body size 0.5 m between centres, c/2 to a surface): inside the
# margins the barriers are kept about these.
HARD_PAIR_M = 0.6
HARD_SURFACE_M = 0.3


@dataclass
class Rows:
    """Barrier rows, flat: owner vehicle (C,), G (C,3), b (C,), h (C,), urgency weight (C,) (information)."""

    owner: list
    g: list
    b: list
    h: list
    weight: list

    def add(self, owner, g, b, h, weight) -> None:
        if len(owner):
            self.owner.append(owner)
            self.g.append(g)
            self.b.append(b)
            self.h.append(h)
            self.weight.append(weight)

    def arrays(self):
        if not self.owner:
            return np.zeros(0, np.intp), np.zeros((0, 3)), np.zeros(0), np.zeros(0), np.zeros(0)
        return (np.concatenate(self.owner), np.concatenate(self.g), np.concatenate(self.b),
                np.concatenate(self.h), np.concatenate(self.weight))


def barrier_row(n: np.ndarray, rho_m: np.ndarray, rho_dot_mps: np.ndarray, curvature_mps2: np.ndarray,
                margin_m: float, hard_m: float, brake_mps2: float, kappa_per_s: float, share: float,
                emergency_mps2: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One barrier per row (vectorised): ``G a <= b`` and the barrier value h (m/s).

    n (C,3): unit normal along which rho grows; rho_m, rho_dot_mps (C,): distance and its rate;
    curvature_mps2 (C,): ``(|w_perp|^2 - rho_dot^2)/r`` (0 for a plane); ``brake_mps2``: A in h.
    Outside the margin D (``margin_m``) it is the barrier of the module docstring. Between D and the hard
    distance (``hard_m``, just outside a collision) the same barrier is kept about the hard distance, plus
    a push out of the margin growing to ``emergency/2`` at the hard distance while the outward speed is
    below ``sqrt(2 A depth) + 5 cm/s``. Below the hard distance: ``n.a >= emergency`` while not leaving."""

    def certificate(dist):
        x = rho_m - dist
        root = np.sqrt(2.0 * brake_mps2 * np.maximum(x, _EPS_X_M))
        h = root + rho_dot_mps
        return h, curvature_mps2 + brake_mps2 * rho_dot_mps / root + kappa_per_s * h

    h, bound = certificate(margin_m)
    h_hard, bound_hard = certificate(hard_m)
    depth = np.maximum(margin_m - rho_m, 0.0)
    v_out = np.sqrt(2.0 * brake_mps2 * depth) + 0.05
    push = np.where(rho_dot_mps < v_out, 0.5 * emergency_mps2 * np.minimum(depth / max(margin_m - hard_m, 1e-6), 1.0),
                    0.0)
    inside = rho_m <= margin_m
    below = rho_m <= hard_m
    b = np.where(below, np.where(rho_dot_mps < v_out, -emergency_mps2, 1e9),
                 np.where(inside, bound_hard - push, bound)) * share
    h = np.where(inside, np.minimum(h_hard, 0.0) - depth, h)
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


def pair_rows(rows: Rows, ia, dp, dv, d, sp: SafetyParams, a_brake: float) -> None:
    """Pair barriers of vehicles ia: dp = p_i - p_j, dv = v_i - v_j, d = |dp|."""
    if not len(ia):
        return
    d = d.copy()
    coincident = d <= 0.0
    d[coincident] = 1e-9
    n = dp / d[:, None]
    if coincident.any():   # no direction: brake along a fixed, consistent axis (north) rather than NaN
        n[coincident] = [1.0, 0.0, 0.0]
    rdot = np.einsum("ij,ij->i", n, dv)
    curv = (np.einsum("ij,ij->i", dv, dv) - rdot * rdot) / d
    g, b, h = barrier_row(n, d, rdot, curv, sp.pair_distance_m, HARD_PAIR_M + sp.hard_margin_m, 2.0 * a_brake, sp.kappa_per_s,
                          sp.neighbour_share, a_brake)
    rows.add(ia, g, b, h, 1.0 / np.maximum(d - sp.pair_distance_m, 0.05))


def obstacle_rows(rows: Rows, pos, vel, obstacles: ObstacleSet, reach_m: float, sp: SafetyParams,
                   a_brake: float) -> None:
    if not len(obstacles):
        return
    near = obstacles.rows_near(pos, reach_m)
    if not len(near):
        return
    p, v = pos[near], vel[near]
    parts = []
    if len(obstacles.spheres):
        rho, nrm = sphere_clearance(p, obstacles.spheres)
        centre_d = rho + obstacles.spheres.radii_m[None, :]
        parts.append((rho, nrm, centre_d))
    if len(obstacles.cylinders):
        rho, nrm = cylinder_clearance(p, obstacles.cylinders)
        parts.append((rho, nrm, np.full_like(rho, np.inf)))   # curvature dropped: conservative
    rho = np.concatenate([x[0] for x in parts], axis=1)
    nrm = np.concatenate([x[1] for x in parts], axis=1)
    cen = np.concatenate([x[2] for x in parts], axis=1)
    r, m = np.nonzero(rho <= reach_m)
    if not len(r):
        return
    n = nrm[r, m]
    zero = np.linalg.norm(n, axis=1) == 0.0
    n[zero] = [1.0, 0.0, 0.0]
    vv = v[r]
    rdot = np.einsum("ij,ij->i", n, vv)
    curv = np.where(np.isfinite(cen[r, m]), (np.einsum("ij,ij->i", vv, vv) - rdot * rdot)
                    / np.maximum(cen[r, m], 1e-6), 0.0)
    g, b, h = barrier_row(n, rho[r, m], rdot, curv, sp.obstacle_margin_m, HARD_SURFACE_M + sp.hard_margin_m, a_brake, sp.kappa_per_s,
                          1.0, a_brake)
    rows.add(near[r], g, b, h, 1.0 / np.maximum(rho[r, m] - sp.obstacle_margin_m, 0.05))



def geofence_rows(rows: Rows, pos, vel, fence_min, fence_max, reach_m, sp: SafetyParams, a_brake) -> None:
    owners, gs, rhos, rdots = [], [], [], []
    for k in range(3):
        for sign, bound in ((1.0, fence_max[k]), (-1.0, fence_min[k])):
            rho = sign * (bound - pos[:, k])             # distance to the face, inside positive
            sel = np.flatnonzero(rho <= reach_m)
            if not len(sel):
                continue
            n = np.zeros((len(sel), 3))
            n[:, k] = -sign                               # rho grows moving away from the face
            owners.append(sel)
            gs.append(n)
            rhos.append(rho[sel])
            rdots.append(-sign * vel[sel, k])
    if not owners:
        return
    n = np.concatenate(gs)
    rho = np.concatenate(rhos)
    g, b, h = barrier_row(n, rho, np.concatenate(rdots), np.zeros(len(rho)), sp.geofence_margin_m,
                          min(HARD_SURFACE_M, 0.5 * sp.geofence_margin_m), a_brake, sp.kappa_per_s, 1.0, a_brake)
    rows.add(np.concatenate(owners), g, b, h, 1.0 / np.maximum(rho - sp.geofence_margin_m, 0.05))



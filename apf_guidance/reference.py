"""SLOW REFERENCE ONLY: a literal per-vehicle, per-pair Python-loop transcription of the APF equations.

Not for flight, not for the roll-out. It exists so that the vectorised core (:mod:`apf_guidance.field`)
can be cross-checked against an independent, obviously-correct reading of the equations, and so that the
speed-up of the vectorised core can be measured (``tools/bench_field.py``). It is written from the
equations in ``shared/spec/apf-method.md`` (paper Eq. 3-19) with plain floats and ``math``, one vehicle
and one obstacle or neighbour at a time; it deliberately shares no code with ``field.py``,
``obstacles.py``, ``neighbours.py`` or ``limits.py``.

Conventions that the spec leaves open and the project fixes (they match the core's documented choices):

* clearance ``rho_m`` to a sphere is ``|X - c| - r``; to a vertical cylinder the distance to the nearest
  point of the solid, or minus the depth to the nearest face when inside;
* repulsion is active while ``rho_m <= rho0``; inside that zone the clearance used in the formulas is
  floored at ``min_clearance_m`` (keeps the field finite if a vehicle is on or inside a surface);
* UAV pairs interact when strictly closer than the interaction range; ``d`` in ``(1 - rho0^2/d^2)`` is
  floored at ``min_clearance_m``; coincident vehicles exert no force on each other;
* limits: clamp the next velocity ``v + a T`` to ``v_max``, derive the acceleration, clamp it to ``a_max``.
"""

from __future__ import annotations

import math

import numpy as np

from .obstacles import ObstacleSet, Spheres
from .params import ApfParams

Vec = list[float]


def _sub(a: Vec, b: Vec) -> Vec:
    return [a[0] - b[0], a[1] - b[1], a[2] - b[2]]


def _norm(a: Vec) -> float:
    return math.sqrt(a[0] * a[0] + a[1] * a[1] + a[2] * a[2])


def _scaled(a: Vec, s: float) -> Vec:
    return [a[0] * s, a[1] * s, a[2] * s]


def _add_into(acc: Vec, a: Vec) -> None:
    acc[0] += a[0]
    acc[1] += a[1]
    acc[2] += a[2]


def _clip(a: Vec, max_norm: float) -> Vec:
    n = _norm(a)
    return _scaled(a, max_norm / n) if n > max_norm else list(a)


def goal_factor_and_slope(rho_g: float, p: ApfParams) -> tuple[float, float]:
    """The factor on the repulsive potential and its derivative d/d rho_g (Eq. 10, 11)."""
    if p.variant == "improved":
        q = 1.0 + p.beta * rho_g * rho_g
        return 1.0 - 1.0 / q, 2.0 * p.beta * rho_g / (q * q)
    if p.variant == "gaussian":
        r2 = p.gaussian_radius_m ** 2
        g = math.exp(-rho_g * rho_g / r2)
        return 1.0 - g, 2.0 * rho_g / r2 * g
    if p.variant == "traditional":
        return 1.0, 0.0
    # an independent transcription on purpose: a new entry of goal_factors.GOAL_FACTORS needs its own here
    raise NotImplementedError(f"reference: no transcription of variant {p.variant!r}; add it to "
                              "goal_factor_and_slope (tests/apf_guidance/test_reference.py runs every variant)")


def sphere_clearance_normal(x: Vec, centre: Vec, radius: float) -> tuple[float, Vec]:
    """rho = |X - c| - r and n = (X - c)/|X - c| (zero normal at the centre)."""
    d = _sub(x, centre)
    dist = _norm(d)
    return dist - radius, (_scaled(d, 1.0 / dist) if dist > 0.0 else [0.0, 0.0, 0.0])


def cylinder_clearance_normal(x: Vec, axis_ne: Vec, radius: float, top_down: float,
                              bottom_down: float) -> tuple[float, Vec]:
    """Clearance to a vertical solid cylinder (NED, z down, top_down < bottom_down) and the outward normal."""
    hn, he = x[0] - axis_ne[0], x[1] - axis_ne[1]
    r_h = math.hypot(hn, he)
    radial = [hn / r_h, he / r_h, 0.0] if r_h > 0.0 else [0.0, 0.0, 0.0]
    z = x[2]
    dh = max(r_h - radius, 0.0)
    if z < top_down:
        dz = z - top_down
    elif z > bottom_down:
        dz = z - bottom_down
    else:
        dz = 0.0
    dist = math.hypot(dh, dz)
    if dist > 0.0:                                  # outside: from the nearest point of the solid
        return dist, [radial[0] * dh / dist, radial[1] * dh / dist, dz / dist]
    depth_side, depth_top, depth_bottom = radius - r_h, z - top_down, bottom_down - z
    depth = min(depth_side, depth_top, depth_bottom)
    if depth == depth_top:
        return -depth, [0.0, 0.0, -1.0]
    if depth == depth_bottom:
        return -depth, [0.0, 0.0, 1.0]
    return -depth, radial


def repulsion_one(x: Vec, e: Vec, rho: float, n: Vec, p: ApfParams, use_factor: bool) -> Vec:
    """F1 + F2 from one obstacle (Eq. 8, 13, 14); zero outside rho0."""
    if rho > p.rho0_m:
        return [0.0, 0.0, 0.0]
    r = max(rho, p.min_clearance_m)
    inv = 1.0 / r - 1.0 / p.rho0_m
    f_rep = _scaled(n, p.k_rep * inv / (r * r))              # traditional repulsion (Eq. 8)
    if not use_factor or p.variant == "traditional":
        return f_rep
    rho_g = _norm(e)
    factor, slope = goal_factor_and_slope(rho_g, p)
    f1 = _scaled(f_rep, factor)                              # away from the obstacle
    if rho_g > 0.0:                                          # towards the goal
        f2 = _scaled(e, -0.5 * p.k_rep * inv * inv * slope / rho_g)
    else:
        f2 = [0.0, 0.0, 0.0]
    return [f1[0] + f2[0], f1[1] + f2[1], f1[2] + f2[2]]


def interaction_one(xi: Vec, xj: Vec, p: ApfParams) -> Vec:
    """F_ij = -K_u (1 - rho0^2/d^2) (X_i - X_j)/d (Eq. 9) within the interaction range, else zero."""
    diff = _sub(xi, xj)
    d = _norm(diff)
    if d >= p.interaction_range or d == 0.0:
        return [0.0, 0.0, 0.0]
    d_floor = max(d, p.min_clearance_m)
    return _scaled(diff, -p.k_u * (1.0 - p.rho0_m ** 2 / (d_floor * d_floor)) / d)


def limit(a: Vec, v: Vec, p: ApfParams) -> Vec:
    """The acceleration whose next velocity stays within v_max, then clamped to a_max (Eq. 18, 19)."""
    v_next = _clip([v[k] + a[k] * p.dt_s for k in range(3)], p.v_max_mps)
    return _clip([(v_next[k] - v[k]) / p.dt_s for k in range(3)], p.a_max_mps2)


def reference_accelerations(pos_m: np.ndarray, vel_mps: np.ndarray, goal_m: np.ndarray, params: ApfParams,
                            obstacles: ObstacleSet | None = None, threats: Spheres | None = None,
                            others_m: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(raw, limited) accelerations (N,3): F_total / psi (Eq. 16-17) and after the limits (Eq. 18-19).

    Same inputs as :func:`apf_guidance.field.accelerations`; ``others_m`` None means the N vehicles
    interact among themselves, otherwise each vehicle is pushed by the K listed positions.
    """
    p = params
    pos = [list(map(float, r)) for r in np.asarray(pos_m, float).reshape(-1, 3)]
    vel = [list(map(float, r)) for r in np.asarray(vel_mps, float).reshape(-1, 3)]
    goal = [list(map(float, r)) for r in np.asarray(goal_m, float).reshape(-1, 3)]
    obstacles = obstacles if obstacles is not None else ObstacleSet()
    sph_c = [list(map(float, r)) for r in obstacles.spheres.centres_m]
    sph_r = [float(r) for r in obstacles.spheres.radii_m]
    cyl = obstacles.cylinders
    cyl_rows = [(list(map(float, cyl.axes_ne_m[k])), float(cyl.radii_m[k]), float(cyl.tops_down_m[k]),
                 float(cyl.bottoms_down_m[k])) for k in range(len(cyl))]
    thr_c = [] if threats is None else [list(map(float, r)) for r in threats.centres_m]
    thr_r = [] if threats is None else [float(r) for r in threats.radii_m]
    others = None if others_m is None else [list(map(float, r)) for r in np.asarray(others_m, float).reshape(-1, 3)]

    raw_out, cmd_out = [], []
    for i, x in enumerate(pos):
        e = _sub(x, goal[i])
        force = _scaled(e, -p.k_att)                                        # F_att (Eq. 7)
        for c, r in zip(sph_c, sph_r, strict=True):                         # static spheres
            rho, n = sphere_clearance_normal(x, c, r)
            _add_into(force, repulsion_one(x, e, rho, n, p, True))
        for axis, r, top, bottom in cyl_rows:                               # static cylinders
            rho, n = cylinder_clearance_normal(x, axis, r, top, bottom)
            _add_into(force, repulsion_one(x, e, rho, n, p, True))
        for c, r in zip(thr_c, thr_r, strict=True):                         # moving threats
            rho, n = sphere_clearance_normal(x, c, r)
            _add_into(force, repulsion_one(x, e, rho, n, p, p.goal_factor_on_threats))
        if others is None:
            for j, xj in enumerate(pos):                                    # F_ij (Eq. 9)
                if j != i:
                    _add_into(force, interaction_one(x, xj, p))
        else:
            for xj in others:
                _add_into(force, interaction_one(x, xj, p))
        _add_into(force, _scaled(vel[i], -p.k_fri))                         # F_fri (Eq. 15)
        a = _scaled(force, 1.0 / p.mass_kg)                                 # Eq. 17
        raw_out.append(a)
        cmd_out.append(limit(a, vel[i], p))
    return np.array(raw_out, dtype=float).reshape(-1, 3), np.array(cmd_out, dtype=float).reshape(-1, 3)

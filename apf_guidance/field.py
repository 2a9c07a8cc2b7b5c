"""The improved artificial potential field (paper Eq. 3-18), vectorised over N vehicles.

Pure functions of arrays and an :class:`ApfParams`: no I/O, no clocks, no globals. The offline
roll-out, the guidance node (N = 1 plus neighbours) and the tests all call :func:`accelerations`.

Frame: any right-handed Cartesian frame in metres; the project passes local NED (z down).
Notation follows ``shared/spec/apf-method.md``: ``e = X - X_goal``, ``rho_g = |e|``, ``rho_m`` the
clearance to obstacle m's surface, ``n_m`` its outward normal.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .goal_factors import GOAL_FACTORS
from .limits import limit_acceleration
from .neighbours import cross_pairs_within, pairs_within
from .obstacles import ObstacleSet, Spheres, sphere_clearance, sphere_rows_near
from .params import ApfParams
from .vector_norm import norm as row_norm

# ---------------------------------------------------------------------------------------------- factors


def goal_factor(error_m: np.ndarray, params: ApfParams) -> tuple[np.ndarray, np.ndarray]:
    """The factor multiplying the repulsive potential, and its gradient w.r.t. X: the registered
    ``params.variant`` (``goal_factors.GOAL_FACTORS``: improved P of Eq. 11, gaussian G of Eq. 10,
    traditional 1). Returns (N,) and (N,3); exact at the goal.
    """
    return GOAL_FACTORS[params.variant](error_m, params)


# ------------------------------------------------------------------------------------------- potentials


def attraction_potential(pos_m: np.ndarray, goal_m: np.ndarray, params: ApfParams) -> np.ndarray:
    """U_att = 1/2 K_att rho_g^2 (Eq. 3), (N,)."""
    e = pos_m - goal_m
    return 0.5 * params.k_att * np.einsum("ij,ij->i", e, e)


def _clearance_term(rho_m: np.ndarray, params: ApfParams) -> tuple[np.ndarray, np.ndarray]:
    """(1/rho - 1/rho0) where active (rho <= rho0, clearance floored), else 0; and the floored rho."""
    rho = np.maximum(rho_m, params.min_clearance_m)
    return np.where(rho_m <= params.rho0_m, 1.0 / rho - 1.0 / params.rho0_m, 0.0), rho


def repulsion_potential(pos_m: np.ndarray, goal_m: np.ndarray, rho_m: np.ndarray, params: ApfParams,
                        apply_factor: bool = True) -> np.ndarray:
    """sum_m 1/2 K_rep (1/rho_m - 1/rho0)^2 * P (Eq. 4, 12), (N,); rho_m is (N,M)."""
    inv, _ = _clearance_term(rho_m, params)
    raw = 0.5 * params.k_rep * np.sum(inv * inv, axis=1)
    if not apply_factor:
        return raw
    factor, _ = goal_factor(pos_m - goal_m, params)
    return raw * factor


def interaction_potential(dist_m: np.ndarray, params: ApfParams) -> np.ndarray:
    """U_ij = K_u (d_ij + rho0^2 / d_ij) (Eq. 6)."""
    return params.k_u * (dist_m + params.rho0_m**2 / dist_m)


# ----------------------------------------------------------------------------------------------- forces


def attraction_force(pos_m: np.ndarray, goal_m: np.ndarray, params: ApfParams) -> np.ndarray:
    """F_att = -K_att e (Eq. 7), (N,3)."""
    return -params.k_att * (pos_m - goal_m)


def repulsion_force(pos_m: np.ndarray, goal_m: np.ndarray, rho_m: np.ndarray, normal: np.ndarray,
                    params: ApfParams, apply_factor: bool = True) -> np.ndarray:
    """Sum over obstacles of F1 + F2 (Eq. 13-14), (N,3); rho_m (N,M), normal (N,M,3).

    F1 = P K_rep (1/rho - 1/rho0)/rho^2 n (away from the obstacle);
    F2 = -1/2 K_rep (1/rho - 1/rho0)^2 grad P (towards the goal). With ``apply_factor`` False (or the
    traditional variant) P = 1 and F2 = 0: Eq. 8.
    """
    if rho_m.shape[1] == 0:
        return np.zeros_like(pos_m)
    inv, rho = _clearance_term(rho_m, params)
    push = np.einsum("nm,nmk->nk", params.k_rep * inv / (rho * rho), normal)
    if not apply_factor:
        return push
    factor, grad_factor = goal_factor(pos_m - goal_m, params)
    u_raw = 0.5 * params.k_rep * np.sum(inv * inv, axis=1)
    return factor[:, None] * push - u_raw[:, None] * grad_factor


def _pair_forces(pos_a_m: np.ndarray, pos_b_m: np.ndarray, ia: np.ndarray, jb: np.ndarray,
                 params: ApfParams) -> np.ndarray:
    """Force on each row of ``pos_a_m`` from the listed pairs (Eq. 9), summed with bincount."""
    out = np.zeros_like(pos_a_m)
    if len(ia) == 0:
        return out
    diff = pos_a_m[ia] - pos_b_m[jb]
    d = row_norm(diff)
    d_safe = np.maximum(d, params.min_clearance_m)
    # -K_u (1 - rho0^2/d^2) (Xi - Xj)/d; coincident vehicles (d == 0) have no direction: zero force.
    mag = np.where(d > 0.0, -params.k_u * (1.0 - params.rho0_m**2 / (d_safe * d_safe)) / np.maximum(d, 1e-300), 0.0)
    f = diff * mag[:, None]
    for k in range(3):
        out[:, k] = np.bincount(ia, weights=f[:, k], minlength=len(pos_a_m))
    return out


def interaction_force(pos_m: np.ndarray, params: ApfParams, others_m: np.ndarray | None = None,
                      self_ids: np.ndarray | None = None, others_ids: np.ndarray | None = None) -> np.ndarray:
    """Sum of F_ij (Eq. 9) over neighbours within the interaction range, (N,3).

    ``others_m`` None: the N vehicles interact among themselves (the cluster roll-out). Otherwise the N
    vehicles are pushed by the K positions in ``others_m`` (K,3) (a guidance node: itself plus neighbours).
    ``self_ids`` (N,) and ``others_ids`` (K,), if given, identify the rows: a row of ``pos_m`` is not pushed
    by a row of ``others_m`` with the same id (one shared neighbour list for several vehicles).
    """
    rng = params.interaction_range
    if others_m is None:
        i, j = pairs_within(pos_m, rng)
        return _pair_forces(pos_m, pos_m, np.concatenate([i, j]), np.concatenate([j, i]), params)
    if len(others_m) == 0:
        return np.zeros_like(pos_m)
    a, b = cross_pairs_within(pos_m, others_m, rng, self_ids, others_ids)
    return _pair_forces(pos_m, others_m, a, b, params)


def friction_force(vel_mps: np.ndarray, params: ApfParams) -> np.ndarray:
    """F_fri = -K_fri v (Eq. 15), (N,3)."""
    return -params.k_fri * vel_mps


# ---------------------------------------------------------------------------------------------- the tick


@dataclass(frozen=True)
class FieldOutput:
    """Force components (N,3 each, in the caller's frame) and the commanded acceleration (m/s^2).

    ``accel_raw_mps2`` is F_total / psi (Eq. 17) before the limits; ``accel_mps2`` is after the
    acceleration saturation and the velocity-keeping rule (Eq. 18-19): what a vehicle is sent.
    """

    attraction: np.ndarray
    repulsion_obstacles: np.ndarray
    repulsion_threats: np.ndarray
    interaction: np.ndarray
    friction: np.ndarray
    accel_raw_mps2: np.ndarray
    accel_mps2: np.ndarray

    @property
    def repulsion(self) -> np.ndarray:
        return self.repulsion_obstacles + self.repulsion_threats


def _points(name: str, arr: np.ndarray) -> np.ndarray:
    """``arr`` as (N,3) floats; a single (3,) vector is one row, an empty one no rows.
    Any other shape is rejected, never silently reshaped."""
    arr = np.asarray(arr, dtype=float)
    if arr.size and (arr.ndim not in (1, 2) or arr.shape[-1] != 3):
        raise ValueError(f"field input {name!r} must have shape (3,) or (N,3), got {arr.shape}")
    return arr.reshape(-1, 3)


def _repulsion_rows(pos_m: np.ndarray, goal_m: np.ndarray, rows: np.ndarray, clearance, params: ApfParams,
                    apply_factor: bool = True) -> np.ndarray:
    """:func:`repulsion_force` evaluated only on ``rows`` (those that may be within rho0 of a surface);
    every other row is exactly zero, as it would be in the dense evaluation (the force is row-wise)."""
    out = np.zeros_like(pos_m)
    if len(rows):
        rho, normal = clearance(pos_m[rows])
        out[rows] = repulsion_force(pos_m[rows], goal_m[rows], rho, normal, params, apply_factor)
    return out


def _require_finite(name: str, arr: np.ndarray) -> None:
    if not np.isfinite(arr).all():
        raise ValueError(f"field input {name!r} contains NaN or infinite values; refusing to compute a command")


def accelerations(pos_m: np.ndarray, vel_mps: np.ndarray, goal_m: np.ndarray, params: ApfParams,
                  obstacles: ObstacleSet | None = None, threats: Spheres | None = None,
                  others_m: np.ndarray | None = None, self_ids: np.ndarray | None = None,
                  others_ids: np.ndarray | None = None) -> FieldOutput:
    """Commanded accelerations for N vehicles at once (Eq. 16-19).

    pos_m, vel_mps, goal_m: (N,3). obstacles: static obstacles; threats: moving threats at this instant
    (spheres). others_m, self_ids, others_ids: see :func:`interaction_force` (the ids need ``others_m``).
    Raises ValueError on NaN/inf inputs, so no command is ever computed from a broken state.
    """
    pos_m, vel_mps, goal_m = _points("pos_m", pos_m), _points("vel_mps", vel_mps), _points("goal_m", goal_m)
    if not (len(pos_m) == len(vel_mps) == len(goal_m)):
        raise ValueError("field inputs pos_m, vel_mps and goal_m must have the same number of rows")
    _require_finite("pos_m", pos_m)
    _require_finite("vel_mps", vel_mps)
    _require_finite("goal_m", goal_m)
    if others_m is not None:
        others_m = _points("others_m", others_m)
        _require_finite("others_m", others_m)
    if self_ids is not None or others_ids is not None:
        if others_m is None or self_ids is None or others_ids is None:
            raise ValueError("self_ids and others_ids go together, and only with others_m")
        self_ids, others_ids = np.asarray(self_ids).reshape(-1), np.asarray(others_ids).reshape(-1)
        if len(self_ids) != len(pos_m) or len(others_ids) != len(others_m):
            raise ValueError("self_ids needs one id per row of pos_m, others_ids one per row of others_m")
    obstacles = obstacles if obstacles is not None else ObstacleSet()
    threats = threats if threats is not None else Spheres()
    _require_finite("threats", threats.centres_m)
    _require_finite("threat radii", threats.radii_m)  # a NaN radius made the command NaN

    f_att = attraction_force(pos_m, goal_m, params)
    # Repulsion is zero beyond rho0: evaluate it only on the rows a cheap filter finds near a surface.
    f_obs = _repulsion_rows(pos_m, goal_m, obstacles.rows_near(pos_m, params.rho0_m), obstacles.clearance, params)
    if len(threats):
        f_thr = _repulsion_rows(pos_m, goal_m, sphere_rows_near(pos_m, threats, params.rho0_m),
                                lambda p: sphere_clearance(p, threats), params,
                                apply_factor=params.goal_factor_on_threats)
    else:
        f_thr = np.zeros_like(pos_m)
    f_int = interaction_force(pos_m, params, others_m, self_ids, others_ids)
    f_fri = friction_force(vel_mps, params)
    raw = (f_att + f_obs + f_thr + f_int + f_fri) / params.mass_kg
    cmd = limit_acceleration(raw, vel_mps, params.dt_s, params.v_max_mps, params.a_max_mps2)
    return FieldOutput(f_att, f_obs, f_thr, f_int, f_fri, raw, cmd)

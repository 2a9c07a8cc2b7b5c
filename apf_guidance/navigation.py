"""Geodesic attraction: a navigation function from the static obstacles, so attraction follows a
collision-free path instead of the straight line (the escape from concave traps).

For each goal the geodesic distance ``D(x)`` to the goal around the known static obstacles (inflated by
``clearance_m``) is computed once on a grid by the fast marching method (J. A. Sethian, "A fast marching
level set method for monotonically advancing fronts", PNAS 93(4), 1996; the ``scikit-fmm`` implementation).
``D`` has no local minimum but the goal (it is a navigation function in the sense of E. Rimon and
D. E. Koditschek, IEEE T-RA 8(5), 1992, up to the grid), so attraction down its gradient cannot be trapped
by a concave wall. The attraction keeps the paper's magnitude law with the geodesic distance:

    F_att = -K_att D(x) grad D(x)/|grad D(x)|        (paper Eq. 7 with |e| -> D, e/|e| -> grad D)

blended with the paper's ``-K_att e`` where the straight line is free: weight ``w = clip((D - |e| -
2 cell) / blend_m, 0, 1)``, so with the goal in sight (``D = |e|``) the field is exactly the paper's.
Moving threats and neighbours are not in the grid: they stay local (APF repulsion and the safety layer).

Blocked cells (within ``clearance_m`` of a surface) get the value of the nearest free cell plus the distance
to it, so the gradient points out of them. Cells around the goal are never blocked (a goal may lie close to
an obstacle, inside its influence zone). The grid spans the bounding box of the points given (starts,
goals, obstacles) plus ``margin_m``, clipped to the geofence; outside it the attraction is the paper's.

Frame: local NED metres (any Cartesian frame works). Pure: numpy/scipy/scikit-fmm on arrays, no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import numpy as np
from scipy import ndimage

from .bounds import Bounds, Positive, check_fields
from .obstacles import ObstacleSet


@dataclass(frozen=True)
class NavigationParams:
    """Grid and blending of the geodesic attraction (metres)."""

    enabled: bool = True
    cell_m: Positive = 0.25          # finest grid cell
    max_cells: Annotated[int, Bounds(ge=1000)] = 250_000  # per goal; the cell grows until the grid fits
    clearance_m: Positive = 0.8      # cells closer than this to an obstacle surface are blocked
    margin_m: Positive = 5.0         # grid = bounding box of starts, goals and obstacles + this
    blend_m: Positive = 0.5          # excess of D over |e| over which the attraction turns fully geodesic

    def __post_init__(self) -> None:
        check_fields(self)


def _grid(lo: np.ndarray, hi: np.ndarray, params: NavigationParams) -> tuple[np.ndarray, float, tuple[int, ...]]:
    size = hi - lo
    cell = params.cell_m
    while True:
        shape = tuple(int(math.ceil(s / cell)) + 1 for s in size)
        if int(np.prod(shape)) <= params.max_cells:
            return lo, cell, shape
        cell *= 1.1


class NavigationField:
    """Geodesic distance fields for a set of goals (G,3) on one grid; built once per goal set.

    ``distance`` (G,nx,ny,nz) and its gradient ``grad`` (G,nx,ny,nz,3), float32. Use :meth:`attraction`."""

    def __init__(self, obstacles: ObstacleSet, goals_m: np.ndarray, points_m: np.ndarray,
                 params: NavigationParams | None = None, geofence=None) -> None:
        import skfmm  # optional heavy dependency, imported where it is needed

        self.params = p = params if params is not None else NavigationParams()
        goals = np.asarray(goals_m, dtype=float).reshape(-1, 3)
        pts = np.vstack([goals, np.asarray(points_m, dtype=float).reshape(-1, 3)])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
        if len(obstacles.spheres):
            c, r = obstacles.spheres.centres_m, obstacles.spheres.radii_m[:, None]
            lo, hi = np.minimum(lo, (c - r).min(axis=0)), np.maximum(hi, (c + r).max(axis=0))
        if len(obstacles.cylinders):
            cy = obstacles.cylinders
            r = cy.radii_m[:, None]
            lo[:2] = np.minimum(lo[:2], (cy.axes_ne_m - r).min(axis=0))
            hi[:2] = np.maximum(hi[:2], (cy.axes_ne_m + r).max(axis=0))
        lo, hi = lo - p.margin_m, hi + p.margin_m
        if geofence is not None:
            lo = np.maximum(lo, np.asarray(geofence.min_ned_m, float))
            hi = np.minimum(hi, np.asarray(geofence.max_ned_m, float))
        self.lo, self.cell, self.shape = _grid(lo, hi, p)
        axes = [self.lo[k] + self.cell * np.arange(self.shape[k]) for k in range(3)]
        grid = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        if len(obstacles):
            clear = obstacles.clearance(grid)[0].min(axis=1).reshape(self.shape)
        else:
            clear = np.full(self.shape, np.inf)
        blocked_static = clear < p.clearance_m
        self.goals = goals
        self.distance = np.zeros((len(goals), *self.shape), dtype=np.float32)
        self.grad = np.zeros((len(goals), *self.shape, 3), dtype=np.float32)
        self.reachable = np.ones(len(goals), dtype=bool)
        r0 = self.cell
        cell_index = np.indices(self.shape)
        for gi, goal in enumerate(goals):
            # |cell - goal| from the axes, broadcast: the same sums in the same order as a norm over the
            # (cells, 3) grid, so the same values, without a (cells, 3) temporary per goal (~20x faster)
            sq = [(axes[k] - goal[k]) ** 2 for k in range(3)]
            dgoal = np.sqrt((sq[0][:, None, None] + sq[1][None, :, None]) + sq[2][None, None, :])
            # never block the goal's own neighbourhood (only the solid itself)
            blocked = blocked_static & ~((dgoal < p.clearance_m + 2 * self.cell) & (clear > 0.0))
            phi = np.ma.MaskedArray(dgoal - r0, blocked)
            try:
                d = skfmm.distance(phi, dx=self.cell)
            except ValueError:       # the goal is outside the grid's free space: no field
                self.reachable[gi] = False
                self.distance[gi] = dgoal
                continue
            d_free = np.ma.filled(d, np.nan) + r0
            d_free = np.where(dgoal <= r0, dgoal, d_free)
            unreached = ~np.isfinite(d_free)
            if unreached.all():
                self.reachable[gi] = False
                self.distance[gi] = dgoal
                continue
            idx = ndimage.distance_transform_edt(unreached, return_distances=False, return_indices=True)
            near = tuple(idx)
            fill = d_free[near] + self.cell * np.sqrt(sum((idx[k] - cell_index[k]) ** 2 for k in range(3)))
            full = np.where(unreached, fill, d_free)
            self.distance[gi] = full
            gx, gy, gz = np.gradient(full, self.cell)
            self.grad[gi] = np.stack([gx, gy, gz], axis=-1)

    def _interp(self, goal_index: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Trilinear D (N,), grad D (N,3) at pos (N,3) for each row's goal; inside (N,) bool."""
        f = (pos - self.lo) / self.cell
        hi = np.array(self.shape) - 1
        inside = np.all((f >= 0) & (f <= hi), axis=1)
        f = np.clip(f, 0, hi - 1e-9)
        i0 = np.floor(f).astype(np.intp)
        t = f - i0
        i1 = np.minimum(i0 + 1, hi)
        d = np.zeros(len(pos))
        g = np.zeros((len(pos), 3))
        for cx in (0, 1):
            wx = t[:, 0] if cx else 1 - t[:, 0]
            ix = i1[:, 0] if cx else i0[:, 0]
            for cy in (0, 1):
                wy = t[:, 1] if cy else 1 - t[:, 1]
                iy = i1[:, 1] if cy else i0[:, 1]
                for cz in (0, 1):
                    wz = t[:, 2] if cz else 1 - t[:, 2]
                    iz = i1[:, 2] if cz else i0[:, 2]
                    w = wx * wy * wz
                    d += w * self.distance[goal_index, ix, iy, iz]
                    g += w[:, None] * self.grad[goal_index, ix, iy, iz]
        return d, g, inside

    def attraction(self, pos_m: np.ndarray, goal_index: np.ndarray, k_att: float) -> tuple[np.ndarray, np.ndarray]:
        """Attraction force (N,3) for vehicles at pos_m (N,3) going to goals[goal_index] (N,), and the
        geodesic weight w (N,) in [0, 1] (0: exactly the paper's -K_att e)."""
        pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
        gi = np.asarray(goal_index, dtype=np.intp).reshape(-1)
        e = pos - self.goals[gi]
        f_euclid = -k_att * e
        d, g, inside = self._interp(gi, pos)
        excess = d - np.linalg.norm(e, axis=1)
        w = np.clip((excess - 2.0 * self.cell) / self.params.blend_m, 0.0, 1.0)
        w = np.where(inside & self.reachable[gi], w, 0.0)
        gn = np.linalg.norm(g, axis=1)
        w = np.where(gn > 1e-6, w, 0.0)
        f_geo = -k_att * d[:, None] * g / np.maximum(gn, 1e-12)[:, None]
        return (1.0 - w)[:, None] * f_euclid + w[:, None] * f_geo, w


class GoalNavigation:
    """The geodesic attraction of a known set of goals looked up by the goal's position: what a guidance
    node flies, whose goals are its own slots of the config's formations (and its take-off point), known
    before it arms. A goal not in the set (farther than ``match_m`` from every goal of the field) gets the
    paper's attraction, exactly as without navigation."""

    def __init__(self, field: NavigationField, match_m: float = 1e-6) -> None:
        self.field = field
        self.goals = field.goals
        self.match_m = match_m
        # each goal by its coordinates rounded to 1e-9 m: a batch's rows hit it without a search over all
        # goals (a many-node process's field holds 200 of them: the search was ~4 % of its CPU)
        self._rows = {g.tobytes(): i for i, g in enumerate(np.round(self.goals, 9))}

    def index_of(self, goal_m: np.ndarray) -> np.ndarray:
        """Row of each goal (N,3) in the field's goal set (the nearest within ``match_m``), -1 where it is not
        one of them."""
        goal = np.asarray(goal_m, dtype=float).reshape(-1, 3)
        out = np.fromiter((self._rows.get(k.tobytes(), -1) for k in np.round(goal, 9)), dtype=np.intp,
                          count=len(goal))
        miss = np.flatnonzero(out < 0)
        if len(miss):
            g = goal[miss]
            d2 = np.einsum("ngk,ngk->ng", g[:, None, :] - self.goals[None], g[:, None, :] - self.goals[None])
            best = np.argmin(d2, axis=1)
            out[miss] = np.where(d2[np.arange(len(g)), best] <= self.match_m ** 2, best, -1)
        return out


class RowNavigation:
    """Per-row geodesic attraction for a batch of vehicles, each with its own :class:`GoalNavigation` (or
    None) and its goal; duck-types :meth:`NavigationField.attraction` for ``method.safe`` with the row numbers
    as ``goal_index``. Rows without a field, or whose goal is not in theirs, get the paper's ``-K_att e`` and
    weight 0."""

    def __init__(self, navigations: list[GoalNavigation | None], goals_m: np.ndarray) -> None:
        self.navigations = navigations
        self.goals = np.asarray(goals_m, dtype=float).reshape(-1, 3)

    def attraction(self, pos_m: np.ndarray, rows: np.ndarray, k_att: float) -> tuple[np.ndarray, np.ndarray]:
        pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
        rows = np.asarray(rows, dtype=np.intp).reshape(-1)
        goals = self.goals[rows]
        force = -k_att * (pos - goals)
        weight = np.zeros(len(pos))
        navs = [self.navigations[r] for r in rows]
        distinct = {id(x): x for x in navs if x is not None}
        for nav in distinct.values():
            # one field shared by every row (the many-node process builds one for all its nodes): no search
            sel = (np.arange(len(rows)) if len(distinct) == 1 and None not in navs
                   else np.flatnonzero([x is nav for x in navs]))
            idx = nav.index_of(goals[sel])
            ok = idx >= 0
            if ok.any():
                f, w = nav.field.attraction(pos[sel[ok]], idx[ok], k_att)
                force[sel[ok]], weight[sel[ok]] = f, w
        return force, weight

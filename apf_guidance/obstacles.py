"""Obstacle geometry: clearance to an obstacle's surface and the outward unit normal.

The paper treats obstacles as points; in 3D their volume matters, so the field uses the clearance
``rho_m = distance to the surface`` (spec, "Potentials and forces"). For a convex solid the gradient of
that distance is the outward unit normal at the nearest surface point, so ``F = -dU/drho * n`` stays
the exact negative gradient of the repulsive potential.

Frame: any right-handed Cartesian frame in metres; the project passes local NED (z down), which is what
the cylinder's ``top_down_m``/``bottom_down_m`` refer to.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.distance import cdist

from .vector_norm import norm as row_norm


def _zeros(*shape: int) -> np.ndarray:
    return np.zeros(shape, dtype=float)


@dataclass(frozen=True)
class Spheres:
    """Spheres (static obstacles or moving threats at one instant): centres (M,3) NED m, radii (M,) m."""

    centres_m: np.ndarray = field(default_factory=lambda: _zeros(0, 3))
    radii_m: np.ndarray = field(default_factory=lambda: _zeros(0))

    def __post_init__(self) -> None:
        object.__setattr__(self, "centres_m", np.asarray(self.centres_m, dtype=float).reshape(-1, 3))
        object.__setattr__(self, "radii_m", np.asarray(self.radii_m, dtype=float).reshape(-1))
        if len(self.centres_m) != len(self.radii_m):
            raise ValueError("Spheres: centres_m and radii_m differ in length")

    def __len__(self) -> int:
        return len(self.radii_m)


@dataclass(frozen=True)
class Cylinders:
    """Vertical solid cylinders (buildings, masts) in NED.

    Axis at ``axes_ne_m`` (M,2: north, east), radius ``radii_m``; the solid spans down-coordinates from
    ``tops_down_m`` (e.g. -30: 30 m above the origin) to ``bottoms_down_m`` (e.g. 0: the ground).
    """

    axes_ne_m: np.ndarray = field(default_factory=lambda: _zeros(0, 2))
    radii_m: np.ndarray = field(default_factory=lambda: _zeros(0))
    tops_down_m: np.ndarray = field(default_factory=lambda: _zeros(0))
    bottoms_down_m: np.ndarray = field(default_factory=lambda: _zeros(0))

    def __post_init__(self) -> None:
        object.__setattr__(self, "axes_ne_m", np.asarray(self.axes_ne_m, dtype=float).reshape(-1, 2))
        for name in ("radii_m", "tops_down_m", "bottoms_down_m"):
            object.__setattr__(self, name, np.asarray(getattr(self, name), dtype=float).reshape(-1))
        n = len(self.radii_m)
        if not (len(self.axes_ne_m) == len(self.tops_down_m) == len(self.bottoms_down_m) == n):
            raise ValueError("Cylinders: arrays differ in length")

    def __len__(self) -> int:
        return len(self.radii_m)


def sphere_clearance(pos_m: np.ndarray, spheres: Spheres) -> tuple[np.ndarray, np.ndarray]:
    """Clearance (N,M) from each point to each sphere's surface, and the outward normal (N,M,3)."""
    diff = pos_m[:, None, :] - spheres.centres_m[None, :, :]
    dist = row_norm(diff)
    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(dist[..., None] > 0.0, diff / dist[..., None], 0.0)
    return dist - spheres.radii_m[None, :], normal


def _sphere_near_mask(pos_m: np.ndarray, spheres: Spheres, reach_m: float) -> np.ndarray:
    reach = reach_m * (1.0 + 1e-9) + 1e-9
    d2 = cdist(pos_m, spheres.centres_m, "sqeuclidean")
    return (d2 <= (spheres.radii_m + reach) ** 2).any(axis=1)


def _cylinder_near_mask(pos_m: np.ndarray, cylinders: Cylinders, reach_m: float) -> np.ndarray:
    reach = reach_m * (1.0 + 1e-9) + 1e-9
    d2 = cdist(pos_m[:, :2], cylinders.axes_ne_m, "sqeuclidean")
    z = pos_m[:, 2:3]
    near = ((d2 <= (cylinders.radii_m + reach) ** 2) & (z >= cylinders.tops_down_m - reach)
            & (z <= cylinders.bottoms_down_m + reach))
    return near.any(axis=1)


def sphere_rows_near(pos_m: np.ndarray, spheres: Spheres, reach_m: float) -> np.ndarray:
    """Rows of ``pos_m`` (N,3) whose clearance to some sphere may be <= ``reach_m`` (conservative)."""
    if not len(spheres) or not len(pos_m):
        return np.zeros(0, dtype=np.intp)
    return np.flatnonzero(_sphere_near_mask(pos_m, spheres, reach_m))


def cylinder_rows_near(pos_m: np.ndarray, cylinders: Cylinders, reach_m: float) -> np.ndarray:
    """Rows of ``pos_m`` (N,3) whose clearance to some cylinder may be <= ``reach_m`` (conservative:
    the clearance is at least the horizontal and at least the vertical distance to the solid)."""
    if not len(cylinders) or not len(pos_m):
        return np.zeros(0, dtype=np.intp)
    return np.flatnonzero(_cylinder_near_mask(pos_m, cylinders, reach_m))


def cylinder_clearance(pos_m: np.ndarray, cylinders: Cylinders) -> tuple[np.ndarray, np.ndarray]:
    """Clearance (N,M) from each point to each vertical cylinder, and the outward normal (N,M,3).

    Outside the solid: distance to its nearest point. Inside: minus the depth to the nearest face,
    normal pointing out through that face (the core floors the clearance there anyway).
    """
    horiz = pos_m[:, None, :2] - cylinders.axes_ne_m[None, :, :]
    r_h = row_norm(horiz)
    with np.errstate(invalid="ignore", divide="ignore"):
        radial = np.where(r_h[..., None] > 0.0, horiz / r_h[..., None], 0.0)
    radius = cylinders.radii_m[None, :]
    top, bottom = cylinders.tops_down_m[None, :], cylinders.bottoms_down_m[None, :]
    z = pos_m[:, None, 2]

    # Outside: vector from the nearest point of the solid.
    dh = np.maximum(r_h - radius, 0.0)
    dz = np.where(z < top, z - top, np.where(z > bottom, z - bottom, 0.0))
    out_vec = np.concatenate([radial * dh[..., None], dz[..., None]], axis=2)
    out_dist = np.hypot(dh, dz)

    with np.errstate(invalid="ignore", divide="ignore"):
        normal = np.where(out_dist[..., None] > 0.0, out_vec / out_dist[..., None], 0.0)
    clearance = out_dist
    inside = out_dist <= 0.0
    if inside.any():   # rare (the field floors the clearance there): only then the depth to each face
        depth_side, depth_top, depth_bottom = radius - r_h, z - top, bottom - z
        depth = np.minimum(depth_side, np.minimum(depth_top, depth_bottom))
        up = np.broadcast_to(np.array([0.0, 0.0, -1.0]), out_vec.shape)
        down = np.broadcast_to(np.array([0.0, 0.0, 1.0]), out_vec.shape)
        side = np.concatenate([radial, np.zeros_like(r_h)[..., None]], axis=2)  # (N,M,3) for any M
        in_normal = np.where((depth == depth_top)[..., None], up,
                             np.where((depth == depth_bottom)[..., None], down, side))
        clearance = np.where(inside, -depth, out_dist)
        normal = np.where(inside[..., None], in_normal, normal)
    return clearance, normal


@dataclass(frozen=True)
class ObstacleSet:
    """All static obstacles of a scenario."""

    spheres: Spheres = field(default_factory=Spheres)
    cylinders: Cylinders = field(default_factory=Cylinders)

    def __len__(self) -> int:
        return len(self.spheres) + len(self.cylinders)

    def rows_near(self, pos_m: np.ndarray, reach_m: float) -> np.ndarray:
        """Indices of the rows of ``pos_m`` that may be within ``reach_m`` of any obstacle's surface.

        A cheap conservative filter (never misses a row whose clearance is <= ``reach_m``; may include a few
        more): the field computes clearances and normals only for these rows.
        """
        if not len(pos_m) or not len(self):
            return np.zeros(0, dtype=np.intp)
        if not len(self.cylinders):
            return np.flatnonzero(_sphere_near_mask(pos_m, self.spheres, reach_m))
        near = _cylinder_near_mask(pos_m, self.cylinders, reach_m)
        if len(self.spheres):
            near |= _sphere_near_mask(pos_m, self.spheres, reach_m)
        return np.flatnonzero(near)

    def clearance(self, pos_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Clearance (N,M) and outward normal (N,M,3) for all obstacles, spheres first."""
        rho_s, n_s = sphere_clearance(pos_m, self.spheres)
        if not len(self.cylinders):
            return rho_s, n_s
        rho_c, n_c = cylinder_clearance(pos_m, self.cylinders)
        return np.concatenate([rho_s, rho_c], axis=1), np.concatenate([n_s, n_c], axis=1)

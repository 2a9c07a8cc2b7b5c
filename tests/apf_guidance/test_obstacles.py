"""Obstacle geometry (apf_guidance.obstacles): clearances and outward normals at known points."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres, cylinder_clearance, sphere_clearance

S2 = 1 / math.sqrt(2)
# Axis at N=0, E=0, radius 1, from the ground (down 0) to 5 m up (down -5); NED, z down.
CYL = Cylinders([[0.0, 0.0]], [1.0], [-5.0], [0.0])

CYL_CASES = {
    "outside_beside": ([3.0, 0.0, -2.0], 2.0, [1.0, 0.0, 0.0]),
    "outside_beside_diag": ([0.0, -2.0, -2.5], 1.0, [0.0, -1.0, 0.0]),
    "above_top_on_axis": ([0.0, 0.0, -7.0], 2.0, [0.0, 0.0, -1.0]),
    "above_top_off_axis": ([0.6, 0.3, -5.5], 0.5, [0.0, 0.0, -1.0]),
    "below_bottom": ([0.5, 0.0, 1.0], 1.0, [0.0, 0.0, 1.0]),
    "corner_top": ([4.0, 0.0, -9.0], 5.0, [0.6, 0.0, -0.8]),
    "corner_bottom": ([0.0, -4.0, 3.0], math.sqrt(18.0), [0.0, -S2, S2]),
    "on_side_surface": ([1.0, 0.0, -2.0], 0.0, [1.0, 0.0, 0.0]),
    "on_top_face": ([0.2, 0.2, -5.0], 0.0, [0.0, 0.0, -1.0]),
    "inside_near_side": ([0.8, 0.0, -2.5], -0.2, [1.0, 0.0, 0.0]),
    "inside_near_top": ([0.1, 0.0, -4.9], -0.1, [0.0, 0.0, -1.0]),
    "inside_near_bottom": ([0.0, 0.1, -0.05], -0.05, [0.0, 0.0, 1.0]),
    "inside_on_axis_near_top": ([0.0, 0.0, -4.5], -0.5, [0.0, 0.0, -1.0]),
}


@pytest.mark.parametrize("case", list(CYL_CASES))
def test_cylinder_known_points(case):
    point, clearance, normal = CYL_CASES[case]
    rho, n = cylinder_clearance(np.array([point]), CYL)
    assert rho.shape == (1, 1) and n.shape == (1, 1, 3)
    np.testing.assert_allclose(rho[0, 0], clearance, atol=1e-12)
    np.testing.assert_allclose(n[0, 0], normal, atol=1e-12)


def test_cylinder_inside_on_axis_is_finite():
    # On the axis with the side the nearest face every horizontal direction is equally near:
    # the clearance is -radius and the normal is finite (the core floors the clearance there).
    rho, n = cylinder_clearance(np.array([[0.0, 0.0, -2.5]]), CYL)
    np.testing.assert_allclose(rho[0, 0], -1.0)
    assert np.all(np.isfinite(n))
    assert np.linalg.norm(n[0, 0]) in (0.0, pytest.approx(1.0))


def test_cylinder_normal_is_gradient_of_clearance_outside(rng, fd_gradient):
    pts = rng.uniform([-4, -4, -9], [4, 4, 3], size=(300, 3))
    rho, n = cylinder_clearance(pts, CYL)
    pts, n = pts[rho[:, 0] > 0.05], n[rho[:, 0] > 0.05]
    assert len(pts) > 100
    grad = fd_gradient(lambda x: float(cylinder_clearance(x, CYL)[0].sum()), pts, h=1e-7)
    np.testing.assert_allclose(grad, n[:, 0], atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(n[:, 0], axis=1), 1.0, atol=1e-12)


def test_cylinder_clearance_is_distance_to_the_solid(rng):
    """Outside: compare with a brute-force nearest point over a dense sample of the solid's surface."""
    pts = rng.uniform([-3, -3, -8], [3, 3, 2], size=(40, 3))
    rho = cylinder_clearance(pts, CYL)[0][:, 0]
    ang = np.linspace(0, 2 * np.pi, 721)[:-1]
    z = np.linspace(-5, 0, 201)
    side = np.array([[math.cos(a), math.sin(a), zz] for a in ang[::4] for zz in z])
    rr = np.linspace(0, 1, 101)
    caps = np.array([[r * math.cos(a), r * math.sin(a), zz] for a in ang[::8] for r in rr for zz in (-5.0, 0.0)])
    surf = np.vstack([side, caps])
    brute = np.linalg.norm(pts[:, None] - surf[None], axis=2).min(axis=1)
    outside = rho > 0
    np.testing.assert_allclose(rho[outside], brute[outside], atol=0.03)


def test_several_cylinders_shapes_and_values():
    cyls = Cylinders([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]], [1.0, 2.0, 0.5], [-5.0, -20.0, -3.0],
                     [0.0, 0.0, -1.0])
    pts = np.array([[3.0, 0.0, -2.0], [10.0, 0.0, -22.0], [0.0, 10.0, 0.0], [0.0, 10.0, -2.0]])
    rho, n = cylinder_clearance(pts, cyls)
    assert rho.shape == (4, 3) and n.shape == (4, 3, 3)
    np.testing.assert_allclose(rho[0, 0], 2.0)
    np.testing.assert_allclose(rho[1, 1], 2.0)
    np.testing.assert_allclose(n[1, 1], [0.0, 0.0, -1.0])
    np.testing.assert_allclose(rho[2, 2], 1.0)   # below a cylinder that stops 1 m above the ground
    np.testing.assert_allclose(n[2, 2], [0.0, 0.0, 1.0])
    np.testing.assert_allclose(rho[3, 2], -0.5)  # inside, on the axis: side depth 0.5 < top/bottom 1
    np.testing.assert_allclose(rho[0, 1], math.hypot(7.0, 0.0) - 2.0)


SPHERE_CASES = {
    "outside": ([1.0, 7.0, -3.0], 3.0, [0.0, 1.0, 0.0]),
    "outside_diag": ([4.0, 6.0, -3.0], 3.0, [0.6, 0.8, 0.0]),
    "surface": ([1.0, 2.0, -5.0], 0.0, [0.0, 0.0, -1.0]),
    "inside": ([1.0, 2.0, -2.0], -1.0, [0.0, 0.0, 1.0]),
    "centre": ([1.0, 2.0, -3.0], -2.0, [0.0, 0.0, 0.0]),
}


@pytest.mark.parametrize("case", list(SPHERE_CASES))
def test_sphere_known_points(case):
    point, clearance, normal = SPHERE_CASES[case]
    rho, n = sphere_clearance(np.array([point]), Spheres([[1.0, 2.0, -3.0]], [2.0]))
    np.testing.assert_allclose(rho[0, 0], clearance, atol=1e-12)
    np.testing.assert_allclose(n[0, 0], normal, atol=1e-12)


def test_obstacle_set_spheres_first_and_empty():
    obs = ObstacleSet(Spheres([[0.0, 0.0, 0.0]], [1.0]), CYL)
    assert len(obs) == 2
    rho, n = obs.clearance(np.array([[3.0, 0.0, -2.0]]))
    np.testing.assert_allclose(rho[0], [math.sqrt(13.0) - 1.0, 2.0])
    rho, n = ObstacleSet().clearance(np.zeros((4, 3)))
    assert rho.shape == (4, 0) and n.shape == (4, 0, 3)
    assert len(ObstacleSet()) == 0


def test_length_mismatch_rejected():
    with pytest.raises(ValueError):
        Spheres([[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]], [1.0])
    with pytest.raises(ValueError):
        Cylinders([[0.0, 0.0]], [1.0, 2.0], [-5.0], [0.0])

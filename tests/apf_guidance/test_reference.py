"""The slow per-pair reference transcription (apf_guidance.reference) and the vectorised core
(field.accelerations) give the same accelerations on random inputs: all three variants, spheres,
cylinders (points inside included), threats, the cluster and the node (others_m) forms."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.field import accelerations
from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres
from apf_guidance.params import VARIANTS, ApfParams
from apf_guidance.reference import reference_accelerations


def _random_case(rng: np.random.Generator, n: int):
    pos = rng.uniform(-6, 6, (n, 3)) + [0, 0, -10]
    vel = rng.normal(0, 1.5, (n, 3))
    goal = pos + rng.normal(0, 4, (n, 3))
    goal[: n // 3] = pos[: n // 3] + rng.normal(0, 0.2, (n // 3, 3))       # some close to their goal
    spheres = Spheres(rng.uniform(-6, 6, (3, 3)) + [0, 0, -10], rng.uniform(0.3, 1.5, 3))
    cylinders = Cylinders(rng.uniform(-6, 6, (2, 2)), rng.uniform(0.5, 1.5, 2),
                          rng.uniform(-16, -10, 2), rng.uniform(-9, 0, 2))
    threats = Spheres(rng.uniform(-6, 6, (2, 3)) + [0, 0, -10], rng.uniform(0.3, 0.8, 2))
    return pos, vel, goal, ObstacleSet(spheres, cylinders), threats


def _close(a: np.ndarray, b: np.ndarray) -> None:
    scale = max(1.0, float(np.abs(b).max()))
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9 * scale)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("seed", range(6))
def test_reference_matches_field_cluster(variant, seed):
    rng = np.random.default_rng([7, seed])
    n = int(rng.integers(1, 21))
    pos, vel, goal, obstacles, threats = _random_case(rng, n)
    p = ApfParams(variant=variant, beta=float(10 ** rng.uniform(-2, 1)),
                  gaussian_radius_m=float(rng.uniform(1, 5)), goal_factor_on_threats=bool(seed % 2),
                  interaction_range_m=None if seed < 3 else float(rng.uniform(2, 5)))
    out = accelerations(pos, vel, goal, p, obstacles, threats)
    raw, cmd = reference_accelerations(pos, vel, goal, p, obstacles, threats)
    _close(out.accel_raw_mps2, raw)
    _close(out.accel_mps2, cmd)


def test_reference_matches_field_inside_obstacles_and_on_goal():
    rng = np.random.default_rng(11)
    spheres = Spheres([[0.0, 0.0, -10.0]], [1.0])
    cylinders = Cylinders([[5.0, 0.0], [-5.0, 0.0]], [1.0, 1.0], [-12.0, -15.0], [0.0, -8.0])
    obstacles = ObstacleSet(spheres, cylinders)
    pos = np.array([[0.2, 0.1, -10.0],       # inside the sphere
                    [5.1, 0.2, -6.0],        # inside cylinder 1 (near its side)
                    [-5.0, 0.0, -14.8],      # inside cylinder 2, next to its top face
                    [-5.0, 0.1, -8.1],       # inside cylinder 2, next to its bottom face
                    [0.0, 2.5, -10.0],       # outside, within rho0, exactly on its goal
                    [5.0, 0.0, -13.0]])      # above cylinder 1
    goal = pos.copy()
    goal[:4] += rng.normal(0, 2, (4, 3))
    vel = rng.normal(0, 1, pos.shape)
    for variant in VARIANTS:
        p = ApfParams(variant=variant)
        out = accelerations(pos, vel, goal, p, obstacles, None)
        raw, cmd = reference_accelerations(pos, vel, goal, p, obstacles, None)
        _close(out.accel_raw_mps2, raw)
        _close(out.accel_mps2, cmd)


@pytest.mark.parametrize("variant", VARIANTS)
def test_reference_matches_field_node_form(variant):
    """A guidance node: one vehicle pushed by listed neighbours (others_m), including a coincident one."""
    rng = np.random.default_rng(3)
    for _ in range(5):
        pos, vel, goal, obstacles, threats = _random_case(rng, 1)
        others = np.vstack([pos + rng.normal(0, 1.0, (6, 3)), pos])
        p = ApfParams(variant=variant)
        out = accelerations(pos, vel, goal, p, obstacles, threats, others_m=others)
        raw, cmd = reference_accelerations(pos, vel, goal, p, obstacles, threats, others_m=others)
        _close(out.accel_raw_mps2, raw)
        _close(out.accel_mps2, cmd)

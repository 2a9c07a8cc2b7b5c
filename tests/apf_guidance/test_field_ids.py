"""Self-exclusion by id in the field core: ``accelerations(..., self_ids, others_ids)``.

A many-vehicle guidance process computes the ticks of all its due vehicles in one call against one
shared neighbour list, which holds each vehicle's own GLOBAL_POSITION_INT track; pairs with equal ids
are dropped. The batched result must equal one single-row call per vehicle without its own track.
"""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance import field
from apf_guidance.neighbours import cross_pairs_within
from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres
from apf_guidance.params import ApfParams


def _world(rng, n=12):
    pos = rng.uniform(-4, 4, size=(n, 3))
    vel = rng.uniform(-1, 1, size=(n, 3))
    goal = pos + rng.uniform(-3, 3, size=(n, 3))
    # the shared picture: each vehicle's own track (slightly stale), in a shuffled order, plus two strangers
    ids = np.arange(1, n + 1)
    order = rng.permutation(n)
    others = np.vstack([pos[order] + rng.normal(0, 0.05, size=(n, 3)), rng.uniform(-4, 4, size=(2, 3))])
    others_ids = np.concatenate([ids[order], [200, 201]])
    obstacles = ObstacleSet(Spheres(np.array([[0.0, 0, 0]]), np.array([1.0])),
                            Cylinders(np.array([[3.0, 3.0]]), np.array([0.8]), np.array([-10.0]), np.array([0.0])))
    threats = Spheres(np.array([[-2.0, 1.0, -1.0]]), np.array([0.5]))
    return pos, vel, goal, ids, others, others_ids, obstacles, threats


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_batched_equals_single_rows_without_own_track(seed):
    rng = np.random.default_rng(seed)
    pos, vel, goal, ids, others, others_ids, obstacles, threats = _world(rng)
    params = ApfParams(interaction_range_m=5.0)   # attractive too, so every row has several neighbours
    batch = field.accelerations(pos, vel, goal, params, obstacles, threats, others, ids, others_ids)
    for i, sid in enumerate(ids):
        mine = others[others_ids != sid]
        one = field.accelerations(pos[i], vel[i], goal[i], params, obstacles, threats, mine)
        for name in ("attraction", "repulsion_obstacles", "repulsion_threats", "interaction", "friction",
                     "accel_raw_mps2", "accel_mps2"):
            np.testing.assert_allclose(getattr(batch, name)[i], getattr(one, name)[0], rtol=0, atol=1e-12,
                                       err_msg=f"{name} row {i}")


def test_a_batch_of_one_with_ids_equals_the_plain_call():
    rng = np.random.default_rng(5)
    pos, vel, goal, ids, others, others_ids, obstacles, threats = _world(rng, n=3)
    p = ApfParams()
    with_ids = field.accelerations(pos[:1], vel[:1], goal[:1], p, obstacles, threats, others, ids[:1], others_ids)
    plain = field.accelerations(pos[:1], vel[:1], goal[:1], p, obstacles, threats, others[others_ids != ids[0]])
    assert np.array_equal(with_ids.accel_mps2, plain.accel_mps2)


def test_own_track_is_excluded_even_when_coincident():
    p = ApfParams()
    pos = np.array([[0.0, 0, -5], [1.0, 0, -5]])
    others = pos.copy()          # both own tracks, exactly where the vehicles are
    f = field.interaction_force(pos, p, others, np.array([1, 2]), np.array([1, 2]))
    f_ref = field.interaction_force(pos, p)          # the two vehicles push each other, nothing else
    np.testing.assert_allclose(f, f_ref, atol=1e-12)
    assert f[0, 0] < 0 < f[1, 0]


def test_without_ids_behaviour_is_unchanged():
    p = ApfParams()
    pos = np.array([[0.0, 0, -5]])
    others = np.array([[1.0, 0, -5], [0.0, 1.0, -5]])
    assert np.array_equal(field.interaction_force(pos, p, others),
                          field.interaction_force(pos, p, others, np.array([9]), np.array([1, 2])))
    a, b = cross_pairs_within(pos, others, 2.0)
    assert a.tolist() == [0, 0] and b.tolist() == [0, 1]
    a, b = cross_pairs_within(pos, others, 2.0, np.array([7]), np.array([7, 8]))
    assert a.tolist() == [0] and b.tolist() == [1]


def test_ids_are_validated():
    p = ApfParams()
    pos, others = np.zeros((2, 3)), np.ones((3, 3))
    with pytest.raises(ValueError):
        field.accelerations(pos, pos, pos, p, others_m=others, self_ids=np.array([1, 2]))
    with pytest.raises(ValueError):
        field.accelerations(pos, pos, pos, p, others_m=others, self_ids=np.array([1]), others_ids=np.array([1, 2, 3]))
    with pytest.raises(ValueError):
        field.accelerations(pos, pos, pos, p, self_ids=np.array([1, 2]), others_ids=np.array([1, 2, 3]))
    with pytest.raises(ValueError):
        cross_pairs_within(pos, others, 1.0, np.array([1, 2]), None)

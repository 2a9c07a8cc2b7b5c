"""The reference velocity of method: safe: a bounded double integrator anchored to the measured velocity."""

import numpy as np
import pytest

from apf_guidance.velocity_reference import reference_velocity


def test_integrates_the_acceleration():
    v = reference_velocity(np.array([[0.5, 0, 0]]), np.array([[0.5, 0, 0]]), np.array([[1.0, -2.0, 0]]), 0.02,
                           5.0, 1.0)
    np.testing.assert_allclose(v, [[0.52, -0.04, 0.0]])


def test_starts_from_the_measured_velocity():
    meas = np.array([[0.3, 0.1, 0.0], [0.0, -0.2, 0.1]])
    prev = np.array([[np.nan, 0, 0], [1.0, 0, 0]])
    v = reference_velocity(prev, meas, np.zeros((2, 3)), 0.02, 5.0, 2.0)
    np.testing.assert_allclose(v[0], meas[0])
    np.testing.assert_allclose(v[1], [1.0, 0, 0])
    np.testing.assert_allclose(reference_velocity(None, meas, np.zeros((2, 3)), 0.02, 5.0, 2.0), meas)


def test_stays_within_the_slack_of_the_vehicle():
    v = reference_velocity(np.array([[1.0, 0, 0]]), np.array([[0.0, 0, 0]]), np.array([[2.0, 0, 0]]), 0.1,
                           5.0, 0.4)
    np.testing.assert_allclose(v, [[0.4, 0, 0]])


def test_never_exceeds_v_max_and_changes_no_faster_than_a_max():
    rng = np.random.default_rng(3)
    v_ref = np.zeros((50, 3))
    a_max, dt = 2.5, 0.02
    for _ in range(200):
        a = rng.normal(size=(50, 3))
        a *= np.minimum(1.0, a_max / np.linalg.norm(a, axis=1))[:, None]
        meas = v_ref + rng.normal(scale=0.05, size=(50, 3))
        nxt = reference_velocity(v_ref, meas, a, dt, 1.05, 0.5)
        assert np.all(np.linalg.norm(nxt, axis=1) <= 1.05 + 1e-9)
        # only the anchor may move it further than a_max dt (towards the measured velocity)
        moved = np.linalg.norm(nxt - v_ref, axis=1)
        assert np.all((moved <= a_max * dt + 1e-9) | (np.linalg.norm(v_ref - meas, axis=1) > 0.5 - 1e-9)
                      | (np.linalg.norm(v_ref + a * dt, axis=1) > 1.05))
        v_ref = nxt


@pytest.mark.parametrize("dt", [-1.0, 0.0])
def test_no_time_no_change(dt):
    v = reference_velocity(np.array([[0.2, 0, 0]]), np.array([[0.2, 0, 0]]), np.array([[3.0, 0, 0]]), dt, 5.0, 1.0)
    np.testing.assert_allclose(v, [[0.2, 0, 0]])

"""Acceleration saturation and the velocity-keeping rule (apf_guidance.limits), property-style over many
random vectors from a seeded generator."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.limits import clip_norm, limit_acceleration

DT, V_MAX, A_MAX = 0.02, 2.0, 9.8
TOL = 1e-9


def _random_vectors(rng: np.random.Generator, n: int, scale: float) -> np.ndarray:
    """Directions uniform on the sphere, magnitudes log-spread over many decades up to ``scale``."""
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return d * (scale * 10 ** rng.uniform(-6, 0, size=n))[:, None]


def _inside_ball(rng: np.random.Generator, n: int, radius: float) -> np.ndarray:
    v = _random_vectors(rng, n, radius)
    v[: n // 10] *= radius / np.linalg.norm(v[: n // 10], axis=1, keepdims=True)  # some exactly on the sphere
    return v


def test_acceleration_never_exceeds_a_max(rng):
    a = _random_vectors(rng, 20000, 1e4)
    v = _random_vectors(rng, 20000, 10.0)  # also above v_max
    out = limit_acceleration(a, v, DT, V_MAX, A_MAX)
    assert np.all(np.linalg.norm(out, axis=1) <= A_MAX * (1 + TOL))
    assert np.all(np.isfinite(out))


@pytest.mark.parametrize("dt", [0.001, 0.02, 0.5])
def test_next_velocity_within_v_max_when_current_is(rng, dt):
    a = _random_vectors(rng, 20000, 1e4)
    v = _inside_ball(rng, 20000, V_MAX)
    out = limit_acceleration(a, v, dt, V_MAX, A_MAX)
    assert np.all(np.linalg.norm(v + out * dt, axis=1) <= V_MAX * (1 + TOL))
    assert np.all(np.linalg.norm(out, axis=1) <= A_MAX * (1 + TOL))


def test_unchanged_within_limits(rng):
    v = _inside_ball(rng, 5000, 0.5 * V_MAX)
    a = _random_vectors(rng, 5000, A_MAX * 0.99)
    ok = np.linalg.norm(v + a * DT, axis=1) <= V_MAX
    assert ok.all()
    np.testing.assert_allclose(limit_acceleration(a, v, DT, V_MAX, A_MAX), a, rtol=1e-12, atol=1e-12)
    np.testing.assert_array_equal(limit_acceleration(np.zeros((3, 3)), np.zeros((3, 3)), DT, V_MAX, A_MAX), 0.0)


def test_saturation_preserves_direction(rng):
    # From rest (and whenever the velocity rule is inactive) only the a_max scaling acts: same direction.
    a = _random_vectors(rng, 5000, 1e4)
    a = a[np.linalg.norm(a, axis=1) > A_MAX]
    for v in (np.zeros_like(a), 0.1 * a / np.linalg.norm(a, axis=1, keepdims=True)):
        out = limit_acceleration(a, v, DT, V_MAX, A_MAX)
        unit_in = a / np.linalg.norm(a, axis=1, keepdims=True)
        unit_out = out / np.linalg.norm(out, axis=1, keepdims=True)
        np.testing.assert_allclose(unit_out, unit_in, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(out, axis=1), A_MAX, rtol=1e-9)


def test_clip_norm(rng):
    x = _random_vectors(rng, 2000, 100.0)
    out = clip_norm(x, 1.5)
    n_in, n_out = np.linalg.norm(x, axis=1), np.linalg.norm(out, axis=1)
    np.testing.assert_allclose(n_out, np.minimum(n_in, 1.5), rtol=1e-12)
    np.testing.assert_allclose(out / n_out[:, None], x / n_in[:, None], atol=1e-12)
    np.testing.assert_array_equal(clip_norm(np.zeros((2, 3)), 1.0), 0.0)


def test_vehicle_above_v_max_decelerates(rng):
    v = _random_vectors(rng, 5000, 1.0)
    v *= (V_MAX * rng.uniform(1.01, 5.0, size=len(v)) / np.linalg.norm(v, axis=1))[:, None]
    a = _random_vectors(rng, 5000, 1e3)
    for accel in (a, np.zeros_like(a), v * 100.0):  # any request, even one pushing harder forwards
        out = limit_acceleration(accel, v, DT, V_MAX, A_MAX)
        assert np.all(np.linalg.norm(v + out * DT, axis=1) < np.linalg.norm(v, axis=1))
        assert np.all(np.linalg.norm(out, axis=1) <= A_MAX * (1 + TOL))
    # With no request it brakes straight back along -v, as hard as allowed (down to v_max).
    out = limit_acceleration(np.zeros_like(v), v, DT, V_MAX, A_MAX)
    speed = np.linalg.norm(v, axis=1)
    np.testing.assert_allclose(np.linalg.norm(v + out * DT, axis=1),
                               np.maximum(speed - A_MAX * DT, V_MAX), rtol=1e-9)
    np.testing.assert_allclose(np.cross(out, v), 0.0, atol=1e-9)


def test_repeated_steps_converge_to_v_max():
    v = np.array([[10.0, 0.0, 0.0]])
    for _ in range(200):
        v = v + limit_acceleration(np.array([[50.0, 0.0, 0.0]]), v, DT, V_MAX, A_MAX) * DT
    np.testing.assert_allclose(np.linalg.norm(v), V_MAX, rtol=1e-9)

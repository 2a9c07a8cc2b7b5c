"""Physics: exact double integrator, limits, ground; config validation."""

import numpy as np
import pytest

from sim_autopilot import physics
from sim_autopilot.config import EmulatorConfigError, build_config


def _accel_targets(acc):
    n = len(acc)
    t = physics.empty_targets(n, 100.0)
    t.acc_ned_mps2[:] = acc
    t.idle[:] = False
    return t


def test_constant_acceleration_matches_analytic_to_1e6():
    n, dt, steps = 5, 1 / 200, 2000  # 10 s
    rng = np.random.default_rng(1)
    p0 = rng.uniform(-20, 20, (n, 3)) - np.array([0, 0, 100.0])
    v0 = rng.uniform(-1, 1, (n, 3))
    a = rng.uniform(-0.5, 0.5, (n, 3))
    t = _accel_targets(a)
    pos, vel = p0.copy(), v0.copy()
    for _ in range(steps):
        cmd = physics.command_accel(pos, vel, t, np.full(n, 10.0))
        pos, vel, _ = physics.step(pos, vel, cmd, dt, np.full(n, 100.0), t.idle)
    tt = steps * dt
    np.testing.assert_allclose(pos, p0 + v0 * tt + 0.5 * a * tt**2, atol=1e-6, rtol=0)
    np.testing.assert_allclose(vel, v0 + a * tt, atol=1e-6, rtol=0)


def test_limits_and_ground():
    t = _accel_targets(np.array([[50.0, 0, 0], [0, 0, 5.0]]))
    pos = np.array([[0, 0, -10.0], [0, 0, -0.01]])
    vel = np.zeros((2, 3))
    a_max, v_max = np.array([2.0, 2.0]), np.array([3.0, 3.0])
    for _ in range(2000):
        cmd = physics.command_accel(pos, vel, t, a_max)
        assert np.all(np.linalg.norm(cmd, axis=1) <= 2.0 + 1e-12)
        pos, vel, _ = physics.step(pos, vel, cmd, 0.005, v_max, t.idle)
        assert np.all(np.linalg.norm(vel, axis=1) <= 3.0 + 1e-9)
    assert pos[1, 2] == 0.0 and np.all(vel[1] == 0.0)  # pushed into the ground: rests there


def test_position_target_converges():
    t = physics.empty_targets(1, 2.0)
    t.pos_ned_m[:] = (5.0, -3.0, -4.0)
    t.idle[:] = False
    pos, vel = np.zeros((1, 3)), np.zeros((1, 3))
    for _ in range(4000):
        pos, vel, _ = physics.step(pos, vel, physics.command_accel(pos, vel, t, np.array([3.0])), 0.005,
                                   np.array([2.0]), t.idle)
    np.testing.assert_allclose(pos[0], (5, -3, -4), atol=1e-3)


def test_config_errors_name_the_key():
    with pytest.raises(EmulatorConfigError, match=r"x.yaml: emulator.loss"):
        build_config({"loss": 2}, {}, "x.yaml")
    with pytest.raises(EmulatorConfigError, match=r"emulator.bogus: unknown key"):
        build_config({"bogus": 1}, {}, "x.yaml")
    cfg = build_config({"flavor": "ardupilot", "speedup": 2}, {"speedup": 3.0, "seed": None})
    assert cfg.flavor == "ardupilot" and cfg.speedup == 3.0

"""The autopilot's limits -> the node's flight limits and its stopping bound (issue 7)."""

import math

import numpy as np
import pytest

from apf_guidance.node.autopilot_limits import (
    flight_limits,
    safe_speed_mps,
    stop_distance_m,
    timeout_fix,
)
from apf_guidance.node.controller import velocity_targets
from apf_guidance.node.flavours import BY_NAME
from apf_guidance.scenario import Geofence

STOCK_AP = BY_NAME["ardupilot"].limits_from_params({})
STOCK_PX4 = BY_NAME["px4"].limits_from_params({})


def test_stock_values_in_si_units():
    assert STOCK_AP.lean_acc_mps2 == pytest.approx(9.80665 * math.tan(math.radians(30)))
    assert (STOCK_AP.track_acc_mps2, STOCK_AP.speed_mps, STOCK_AP.timeout_s) == (2.5, 10.0, 3.0)
    assert STOCK_PX4.lean_acc_mps2 == pytest.approx(9.80665) and STOCK_PX4.timeout_s == 1.0
    assert STOCK_PX4.brake_acc_mps2 == 3.0 and STOCK_PX4.track_acc_mps2 == pytest.approx(0.8 * 9.80665)
    assert BY_NAME["ardupilot"].limits_from_params({"GUID_TIMEOUT": 1.0, "ANGLE_MAX": 4500}).timeout_s == 1.0


def test_flight_limits_stay_inside_the_autopilot():
    assert flight_limits(9.8, 2.0, STOCK_AP, "velocity") == (2.5, 2.0)     # WPNAV_ACCEL
    a, v = flight_limits(9.8, 2.0, STOCK_AP, "accel")
    assert a == pytest.approx(0.8 * STOCK_AP.lean_acc_mps2) and v == 2.0
    assert flight_limits(1.0, 20.0, STOCK_AP, "velocity") == (1.0, 10.0)    # WPNAV_SPEED 10 m/s


def test_safety_distance_caps_the_speed():
    # Eq. 21 with the autopilot's response: at 2.5 m/s^2 and 0.5 s, rho0 2 m and c 0.5 m allow ~1.05 m/s
    v = safe_speed_mps(2.0, 0.5, 2.5, 0.5)
    assert v ** 2 / 5.0 + 0.5 * v == pytest.approx(0.75) and 1.0 < v < 1.1
    assert flight_limits(9.8, 2.0, STOCK_AP, "velocity", 2.0, 0.5, 0.5)[1] == pytest.approx(v)
    assert safe_speed_mps(2.0, 0.5, 9.8, 0.0) > 3.8     # the ideal vehicle of the paper: no cap at 2 m/s


def test_stop_distance_of_the_issue():
    # velocity targets at 2 m/s, GUID_TIMEOUT 3 s: about v T + braking, ~7 m (the issue's estimate)
    d = stop_distance_m("velocity", 2.0, 2.5, STOCK_AP)
    assert 6.8 < d < 7.5
    assert stop_distance_m("velocity", 2.0, 2.5, STOCK_AP, 0.5, 0.5) == pytest.approx(d + 2.0)
    # acceleration targets held 3 s at the lean limit: tens of metres (62 m were flown on SITL)
    assert stop_distance_m("accel", 2.0, 9.8, STOCK_AP) > 40.0
    # ArduCopter integrates a velocity target's acceleration feed-forward; PX4 holds it
    assert stop_distance_m("velaccel", 2.0, 2.5, STOCK_AP) > stop_distance_m("velaccel", 2.0, 2.5, STOCK_PX4)


def test_timeout_fix_names_a_timeout_that_keeps_the_bound():
    line = timeout_fix(STOCK_AP, "accel", 2.0, 4.0, 10.0)
    t = float(line.split("GUID_TIMEOUT <= ")[1].split(" s")[0])
    assert stop_distance_m("accel", 2.0, 4.0, STOCK_AP.with_timeout(t)) <= 10.0
    assert "guidance.setpoint: velocity" in line


def velocity_target(pos, v, *args):
    return velocity_targets(np.reshape(pos, (1, 3)), np.reshape(v, (1, 3)), *args)[0]


def test_velocity_target_is_the_field_velocity_within_limits():
    v = velocity_target(np.zeros(3), np.array([0.5, 0.25, 0]), 2.0, None, 0.5, 0.02, 3.0)
    np.testing.assert_allclose(v, [0.5, 0.25, 0.0])
    v = velocity_target(np.zeros(3), np.array([9.0, 9.0, 0]), 2.0, None, 0.5, 0.02, 3.0)
    assert np.linalg.norm(v) == pytest.approx(2.0)
    fence = Geofence(np.array([-10.0, -10, -20]), np.array([10.0, 10, 0]))
    v = velocity_target(np.array([9.0, 0, -5]), np.array([2.0, 0, 0]), 2.0, fence, 0.5, 0.02, 2.5, 0.5)
    d = 0.5    # to the face less the margin: stoppable from v within d: v^2/(2a) + v (T + response) <= d
    assert v[0] ** 2 / 5.0 + v[0] * 0.52 <= d + 1e-9 and v[0] >= 0


def test_field_velocity_brakes_at_v_max_near_a_neighbour():
    """Two vehicles 0.8 m apart head-on: the field velocity points away at v_max (the autopilot then brakes
    at its limit), whatever the current velocity."""
    from apf_guidance.field import accelerations
    from apf_guidance.node.controller import field_velocities
    from apf_guidance.obstacles import ObstacleSet, Spheres
    from apf_guidance.params import ApfParams

    p = ApfParams(a_max_mps2=2.5, v_max_mps=1.05)
    out = accelerations(np.array([[0.0, 0, -10]]), np.array([[1.0, 0, 0]]), np.array([[10.0, 0, -10]]), p,
                        ObstacleSet(), Spheres(), np.array([[0.8, 0, -10]]))
    v = velocity_target(np.zeros(3), field_velocities(out, p.k_fri)[0], p.v_max_mps, None, 0.5, 0.02, 2.5)
    assert v[0] == pytest.approx(-1.05)


def test_velocity_targets_keep_every_row_stoppable_inside_the_fence():
    rng = np.random.default_rng(5)
    fence = Geofence(np.array([-10.0, -10, -20]), np.array([10.0, 10, 0]))
    lo, hi = fence.min_ned_m + 0.5, fence.max_ned_m - 0.5
    pos = rng.uniform(lo, hi, (200, 3))
    v = velocity_targets(pos, rng.normal(0, 3, (200, 3)), 2.0, fence, 0.5, 0.02, 2.5, 0.5)
    assert np.all(np.linalg.norm(v, axis=1) <= 2.0 + 1e-9)
    for k in range(3):   # towards each face: v^2/(2a) + v (T + response) <= distance to the shrunk face
        for d, comp in ((hi[k] - pos[:, k], v[:, k]), (pos[:, k] - lo[k], -v[:, k])):
            c = np.maximum(comp, 0.0)
            assert np.all(c ** 2 / 5.0 + c * 0.52 <= np.maximum(d, 0) + 1e-9)

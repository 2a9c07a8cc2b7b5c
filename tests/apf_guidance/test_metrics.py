"""Run metrics (apf_guidance.metrics) on small hand-made trajectories."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance import metrics
from apf_guidance.obstacles import ObstacleSet, Spheres

C, RHO0, VMAX, AMAX = 0.5, 2.0, 2.0, 9.8


def _summ(pos, *, vel=None, acc=None, goal=None, obstacles=None, threats=None, radii=None, dt=0.1, tol=0.3):
    pos = np.asarray(pos, dtype=float)
    k, n, _ = pos.shape
    t = np.arange(k) * dt
    vel = np.zeros_like(pos) if vel is None else np.asarray(vel, float)
    acc = np.zeros_like(pos) if acc is None else np.asarray(acc, float)
    goal = np.broadcast_to(pos[-1], pos.shape) if goal is None else np.asarray(goal, float)
    threats = np.zeros((k, 0, 3)) if threats is None else np.asarray(threats, float)
    radii = np.zeros(threats.shape[1]) if radii is None else np.asarray(radii, float)
    return metrics.summarize(t, pos, vel, acc, goal, tuple(range(1, n + 1)), obstacles or ObstacleSet(),
                             threats, radii, arrival_tolerance_m=tol, body_size_m=C, rho0_m=RHO0,
                             v_max_mps=VMAX, a_max_mps2=AMAX)


# ------------------------------------------------------------------------------------------- arrival


def test_arrival_time_semantics():
    t = np.arange(6) * 1.0
    at = metrics.arrival_time
    assert at(t, np.array([5, 4, 0.2, 0.5, 0.1, 0.1]), 0.3) == 4.0, "last entry into tolerance, not the first"
    assert at(t, np.array([0.1] * 6), 0.3) == 0.0, "inside all along: the first sample"
    assert at(t, np.array([5, 4, 3, 0.1, 0.1, 0.4]), 0.3) is None, "outside at the end"
    assert at(t, np.array([5, 4, 3, 2, 1, 0.29]), 0.3) == 5.0
    assert at(t, np.array([5, 4, 3, 2, 1, 0.3]), 0.3) is None, "strictly below the tolerance"
    assert at(np.zeros(0), np.zeros(0), 0.3) is None


def test_arrival_judged_in_the_final_goal_phase():
    # The vehicle sits at the final goal from the start, but that goal only becomes active at k = 3.
    k = 6
    pos = np.zeros((k, 1, 3))
    goal = np.zeros((k, 1, 3))
    goal[:3] = [10.0, 0.0, 0.0]
    s = _summ(pos, goal=goal, dt=0.5)
    assert s.vehicles[0].arrival_time_s == pytest.approx(1.5)
    assert s.all_arrived and s.ok


def test_not_arrived_and_final_error():
    pos = np.zeros((4, 1, 3))
    goal = np.broadcast_to([[3.0, 4.0, 0.0]], (4, 1, 3))
    s = _summ(pos, goal=goal)
    v = s.vehicles[0]
    assert v.arrival_time_s is None and v.final_error_m == pytest.approx(5.0)
    assert not s.all_arrived and not s.ok
    assert v.sysid == 1 and v.min_uav_distance_m == np.inf and v.time_inside_rho0_s == 0.0


# ---------------------------------------------------------------------------------------- collisions


def _three(k: int = 5) -> np.ndarray:
    pos = np.zeros((k, 3, 3))
    pos[:, 1] = [10.0, 0.0, 0.0]
    pos[:, 2] = [0.0, 20.0, 0.0]
    return pos


def test_uav_pair_collision_counted_once():
    pos = _three()
    pos[1:4, 1] = [0.4, 0.0, 0.0]       # vehicle 2 within c of vehicle 1 for three samples
    s = _summ(pos)
    assert s.uav_collisions == 1
    assert [v.collided for v in s.vehicles] == [True, True, False]
    assert s.vehicles[0].min_uav_distance_m == pytest.approx(0.4)
    assert s.collisions == 1 and not s.ok
    assert s.min_uav_distance_m == pytest.approx(0.4)


def test_three_vehicles_together_are_three_pairs():
    pos = _three()
    pos[2] = [[0.0, 0.0, 0.0], [0.3, 0.0, 0.0], [0.0, 0.3, 0.0]]
    assert _summ(pos).uav_collisions == 3


def test_distance_equal_to_body_size_is_no_collision():
    pos = _three()
    pos[2, 1] = [C, 0.0, 0.0]
    s = _summ(pos)
    assert s.uav_collisions == 0 and not any(v.collided for v in s.vehicles)
    assert s.vehicles[0].min_uav_distance_m == pytest.approx(C)


def test_obstacle_collision_at_half_body_size():
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 5.0, 0.0]], [1.0]))
    pos = _three()
    pos[2, 0] = [0.0, 5.0 - 1.0 - 0.2, 0.0]     # 0.2 m from the surface < c/2
    s = _summ(pos, obstacles=obstacles)
    assert s.obstacle_collisions == 1 and s.uav_collisions == 0 and s.threat_collisions == 0
    assert s.vehicles[0].collided and s.vehicles[0].min_obstacle_clearance_m == pytest.approx(0.2)
    pos[2, 0] = [0.0, 5.0 - 1.0 - 0.3, 0.0]     # 0.3 m: clear
    s = _summ(pos, obstacles=obstacles)
    assert s.obstacle_collisions == 0 and s.ok


def test_threat_collision_uses_the_moving_centre():
    k = 5
    pos = _three(k)
    threats = np.zeros((k, 1, 3))
    threats[:, 0, 0] = np.linspace(-10.0, 10.0, k)  # passes through (0,0,0) and (10,0,0) at k = 2 and 4
    threats[:, 0, 1] = 0.7                          # 0.7 m beside the vehicles' line
    s = _summ(pos, threats=threats, radii=[0.5])    # clearance 0.2 < c/2 at k=2 (vehicle 1), k=4 (vehicle 2)
    assert s.threat_collisions == 2 and s.obstacle_collisions == 0 and s.uav_collisions == 0
    assert s.vehicles[0].min_threat_clearance_m == pytest.approx(0.2)
    assert s.collisions == 2
    threats[:, 0, 1] = 0.8
    s = _summ(pos, threats=threats, radii=[0.5])
    assert s.threat_collisions == 0 and s.vehicles[2].min_threat_clearance_m > 10


# ------------------------------------------------------------------------------------------- limits


def test_limit_flags():
    pos = np.zeros((3, 1, 3))
    vel = np.zeros_like(pos)
    acc = np.zeros_like(pos)
    vel[1, 0] = [VMAX, 0.0, 0.0]
    acc[1, 0] = [0.0, AMAX, 0.0]
    s = _summ(pos, vel=vel, acc=acc)
    assert not s.speed_limit_broken and not s.accel_limit_broken, "exactly at the limit is kept"
    assert s.vehicles[0].max_speed_mps == pytest.approx(VMAX) and s.vehicles[0].max_accel_mps2 == pytest.approx(AMAX)
    vel[1, 0] = [VMAX * 1.001, 0.0, 0.0]
    s = _summ(pos, vel=vel, acc=acc)
    assert s.speed_limit_broken and not s.accel_limit_broken
    acc[2, 0] = [0.0, 0.0, AMAX * 1.001]
    s = _summ(pos, vel=vel, acc=acc)
    assert s.speed_limit_broken and s.accel_limit_broken


# ---------------------------------------------------------------------------------------- rho0 time


def test_time_inside_rho0():
    k, dt = 8, 0.1
    pos = np.zeros((k, 2, 3))
    pos[:, 1, 0] = [5, 5, 1.5, 1.5, 1.5, 5, 5, 1.0]   # within rho0 at samples 2, 3, 4 and the last one
    s = _summ(pos, dt=dt)
    # Each sample counts for the interval up to the next; the last sample has no interval.
    assert s.vehicles[0].time_inside_rho0_s == pytest.approx(0.3)
    assert s.vehicles[1].time_inside_rho0_s == pytest.approx(0.3)
    assert s.uav_collisions == 0


def test_nearest_neighbour_distance_over_many_chunks(rng):
    pos = rng.uniform(0, 10, size=(150, 6, 3))     # more steps than one time block
    nn = metrics.nearest_neighbour_distance(pos)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=3)
    d[:, np.arange(6), np.arange(6)] = np.inf
    np.testing.assert_allclose(nn, d.min(axis=2))
    assert np.all(metrics.nearest_neighbour_distance(pos[:, :1]) == np.inf)


def test_collision_in_a_late_chunk_is_found():
    pos = np.zeros((200, 2, 3))
    pos[:, 1] = [10.0, 0.0, 0.0]
    pos[170, 1] = [0.1, 0.0, 0.0]
    assert _summ(pos).uav_collisions == 1


def test_format_table_mentions_result():
    pos = _three()
    ok = metrics.format_table(_summ(pos))
    assert "result: OK" in ok and ok.count("\n") == 4
    pos[2, 1] = [0.1, 0.0, 0.0]
    assert "result: FAIL" in metrics.format_table(_summ(pos))

"""The offline roll-out (apf_guidance.rollout): Eq. 1 update order, limits at every step, arrival, the
formation schedule and a head-on swap."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.rollout import rollout, summarize_rollout
from apf_guidance.scenario import parse_scenario


def _scenario(minimal_config, **over):
    return parse_scenario(minimal_config(**over))


def _check_limits_every_step(log) -> None:
    p = log.scenario.params
    speed = np.linalg.norm(log.vel_ned_mps, axis=2)
    accel = np.linalg.norm(log.accel_ned_mps2, axis=2)
    assert speed.max() <= p.v_max_mps * (1 + 1e-9)
    assert accel.max() <= p.a_max_mps2 * (1 + 1e-9)


def test_single_uav_arrives_and_obeys_limits(minimal_config):
    sc = _scenario(minimal_config, run={"duration_s": 20.0, "arrival_tolerance_m": 0.3})
    log = rollout(sc)
    k = int(round(20.0 / sc.params.dt_s))
    assert log.t_s.shape == (k + 1,) and log.pos_ned_m.shape == (k + 1, 1, 3)
    np.testing.assert_allclose(log.t_s[-1], 20.0)
    np.testing.assert_array_equal(log.pos_ned_m[0], sc.starts_ned_m)
    np.testing.assert_array_equal(log.vel_ned_mps[0], 0.0)
    _check_limits_every_step(log)
    s = summarize_rollout(log)
    assert s.ok and s.all_arrived and s.collisions == 0
    assert not s.speed_limit_broken and not s.accel_limit_broken
    v = s.vehicles[0]
    # 10 m at <= 2 m/s: no earlier than 5 s.
    assert 5.0 <= v.arrival_time_s < 15.0
    assert v.final_error_m < 0.05
    # It actually reached cruise speed on the way (the velocity rule, not a crawl).
    assert v.max_speed_mps > 0.99 * sc.params.v_max_mps
    # Straight line: no lateral or vertical drift without obstacles.
    np.testing.assert_allclose(log.pos_ned_m[:, 0, 1:], [[0.0, -10.0]] * len(log.t_s), atol=1e-9)


def test_eq1_update_order(minimal_config):
    sc = _scenario(minimal_config)
    log = rollout(sc, steps=200)
    dt = sc.params.dt_s
    # X(k+1) = X(k) + v(k) T  (the velocity before this step's command), v(k+1) = v(k) + u(k) T.
    np.testing.assert_allclose(log.pos_ned_m[1:], log.pos_ned_m[:-1] + log.vel_ned_mps[:-1] * dt, atol=1e-12)
    np.testing.assert_allclose(log.vel_ned_mps[1:], log.vel_ned_mps[:-1] + log.accel_ned_mps2[:-1] * dt,
                               atol=1e-12)
    # So the first step does not move the vehicle (v(0) = 0) although it is commanded to accelerate.
    np.testing.assert_array_equal(log.pos_ned_m[1], log.pos_ned_m[0])
    assert np.linalg.norm(log.accel_ned_mps2[0]) > 0
    assert not np.allclose(log.pos_ned_m[1:], log.pos_ned_m[:-1] + log.vel_ned_mps[1:] * dt)


def test_record_false_keeps_the_final_state(minimal_config):
    sc = _scenario(minimal_config)
    full = rollout(sc, steps=150)
    last = rollout(sc, steps=150, record=False)
    assert last.pos_ned_m.shape == (1, 1, 3)
    np.testing.assert_array_equal(last.pos_ned_m[0], full.pos_ned_m[-1])
    np.testing.assert_array_equal(last.vel_ned_mps[0], full.vel_ned_mps[-1])
    np.testing.assert_allclose(last.t_s, [150 * sc.params.dt_s])
    seen = []
    rollout(sc, steps=5, record=False, on_step=seen.append)
    assert seen == [0, 1, 2, 3, 4]


def test_formation_change_after_arrival(minimal_config):
    vehicles = [{"sysid": 1, "start_ned_m": [0.0, 0.0, -10.0]}, {"sysid": 2, "start_ned_m": [0.0, 4.0, -10.0]}]
    formations = {"a": {"shape": "explicit", "slots_ned_m": [[4.0, 0.0, -10.0], [4.0, 4.0, -10.0]]},
                  "b": {"shape": "explicit", "slots_ned_m": [[4.0, -4.0, -10.0], [4.0, 8.0, -10.0]]}}
    schedule = [{"formation": "a"}, {"formation": "b", "after_arrival": True, "hold_s": 1.5}]
    sc = _scenario(minimal_config, vehicles=vehicles, formations=formations, schedule=schedule,
                   run={"duration_s": 25.0, "arrival_tolerance_m": 0.3})
    log = rollout(sc)
    steps = log.step_index
    assert steps[0] == 0 and steps[-1] == 1
    assert np.all(np.diff(steps) >= 0), "the schedule never goes back"
    k_switch = int(np.argmax(steps == 1))
    t_switch = log.t_s[k_switch]
    # Before the switch the goals are a's slots, after it b's.
    np.testing.assert_array_equal(log.goal_ned_m[:k_switch], np.broadcast_to(sc.formations["a"], (k_switch, 2, 3)))
    np.testing.assert_array_equal(log.goal_ned_m[k_switch:], np.broadcast_to(sc.formations["b"],
                                                                              (len(steps) - k_switch, 2, 3)))
    # Every vehicle was within tolerance of a's slots for the whole hold before the switch.
    err = np.linalg.norm(log.pos_ned_m - sc.formations["a"][None], axis=2).max(axis=1)
    hold_k = int(round(1.5 / sc.params.dt_s))
    assert np.all(err[k_switch - hold_k:k_switch + 1] < 0.3)
    # ... and it switched as soon as the hold was over, not later.
    inside = err < 0.3
    first_in = int(np.nonzero(~inside[:k_switch])[0][-1]) + 1
    assert k_switch == first_in + hold_k
    assert t_switch > 1.5
    s = summarize_rollout(log)
    assert s.ok, "both arrive at b and nobody collides"
    assert all(v.arrival_time_s > t_switch for v in s.vehicles)


def test_timed_formation_change(minimal_config):
    formations = {"a": {"shape": "explicit", "slots_ned_m": [[5.0, 0.0, -10.0]]},
                  "b": {"shape": "explicit", "slots_ned_m": [[0.0, 5.0, -10.0]]}}
    schedule = [{"formation": "a"}, {"formation": "b", "at_s": 1.0}]
    sc = _scenario(minimal_config, formations=formations, schedule=schedule)
    log = rollout(sc, steps=100)
    k = int(round(1.0 / sc.params.dt_s))
    assert np.all(log.step_index[:k] == 0) and np.all(log.step_index[k:] == 1)


@pytest.mark.parametrize("lateral", [0.0, 0.3], ids=["exactly_head_on", "offset_0.3m"])
def test_head_on_swap_does_not_collide(minimal_config, lateral):
    vehicles = [{"sysid": 1, "start_ned_m": [0.0, 0.0, -10.0]},
                {"sysid": 2, "start_ned_m": [12.0, lateral, -10.0]}]
    formations = {"swap": {"shape": "explicit", "slots_ned_m": [[12.0, 0.0, -10.0], [0.0, lateral, -10.0]]}}
    sc = _scenario(minimal_config, vehicles=vehicles, formations=formations, schedule=[{"formation": "swap"}],
                   run={"duration_s": 30.0, "arrival_tolerance_m": 0.3})
    log = rollout(sc)
    _check_limits_every_step(log)
    s = summarize_rollout(log)
    assert s.uav_collisions == 0 and s.collisions == 0
    d = np.linalg.norm(log.pos_ned_m[:, 0] - log.pos_ned_m[:, 1], axis=1)
    assert d.min() >= sc.params.body_size_m
    assert np.all(np.isfinite(log.pos_ned_m))
    if lateral:
        assert s.all_arrived, "with any asymmetry they pass each other"


def test_threats_move_in_the_log(minimal_config):
    threats = [{"start_ned_m": [0.0, 20.0, -10.0], "velocity_ned_mps": [0.0, -1.0, 0.0]}]
    sc = _scenario(minimal_config, threats=threats)
    log = rollout(sc, steps=50)
    assert log.threats_ned_m.shape == (51, 1, 3)
    for k in (0, 10, 50):
        np.testing.assert_allclose(log.threats_ned_m[k, 0], sc.threats[0].state_at(log.t_s[k], sc.params.dt_s)[0])


def test_shipped_formation_change_scenario(repo_root):
    """configs/formation_change.yaml end to end (paper scenario 4): rectangle, then cross after arrival."""
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(repo_root / "configs" / "formation_change.yaml")
    log = rollout(sc)
    _check_limits_every_step(log)
    assert log.step_index[0] == 0 and log.step_index[-1] == 1
    k_switch = int(np.argmax(log.step_index == 1))
    err = np.linalg.norm(log.pos_ned_m[k_switch - 1] - sc.slots(0), axis=1)
    assert np.all(err < sc.arrival_tolerance_m), "switched only once all were at the rectangle"
    s = summarize_rollout(log)
    assert s.ok, "all arrive at the cross, no collision"

"""The selectable methods (apf_guidance.method, params.method): the paper's APF unchanged, and short offline
roll-outs of the safe method on the cases the paper's APF fails (swap, fast threat, concave cup)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.field import accelerations
from apf_guidance.method import METHODS, CommandOutput, Method, command
from apf_guidance.metrics import arrival_time
from apf_guidance.params import ApfParams
from apf_guidance.rollout import rollout, summarize_rollout
from apf_guidance.scenario import ScenarioError, load_scenario, parse_scenario

ALT = -10.0
CONFIGS = Path(__file__).resolve().parents[2] / "configs"


def _scenario(vehicles, goals, method, duration_s, **extra):
    return parse_scenario({
        "name": "unit", "params": {"method": method, **extra.pop("params", {})},
        "run": {"duration_s": duration_s, "arrival_tolerance_m": 0.3},
        "vehicles": [{"sysid": k + 1, "start_ned_m": list(map(float, s))} for k, s in enumerate(vehicles)],
        "formations": {"goal": {"shape": "explicit", "slots_ned_m": np.asarray(goals).tolist()}},
        "schedule": [{"formation": "goal"}], **extra})


def test_paper_method_is_the_field_exactly(rng):
    pos = rng.normal(0, 3, (9, 3))
    vel = rng.normal(0, 1, (9, 3))
    goal = pos + [10.0, 0.0, 0.0]
    p = ApfParams()
    assert p.method == "paper", "ApfParams() is the paper's method"
    out = command("paper", pos, vel, goal, p)
    np.testing.assert_array_equal(out.accel_mps2, accelerations(pos, vel, goal, p).accel_mps2)
    assert out.safety is None


def test_method_key_default_and_validation():
    base = {"name": "u", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -10]}],
            "formations": {"a": {"shape": "explicit", "slots_ned_m": [[5, 0, -10]]}}, "schedule": [{"formation": "a"}]}
    assert parse_scenario(base).params.method == "safe", "a new scenario gets the safe method"
    with pytest.raises(ScenarioError, match=r"x.yaml: params.method: Input should be 'paper' or 'safe'"):
        parse_scenario({**base, "params": {"method": "safest"}}, "x.yaml")
    with pytest.raises(ScenarioError, match=r"x.yaml: safety.kappa_per_s: Input should be greater than 0"):
        parse_scenario({**base, "safety": {"kappa_per_s": -1}}, "x.yaml")
    with pytest.raises(ScenarioError, match=r"x.yaml: navigation.cel_m: unknown key"):
        parse_scenario({**base, "navigation": {"cel_m": 0.3}}, "x.yaml")
    sc = parse_scenario({**base, "safety": {"pair_distance_m": 1.2}, "navigation": {"enabled": False}})
    assert sc.safety.pair_distance_m == 1.2 and not sc.navigation.enabled


def test_a_method_is_one_registry_entry(monkeypatch):
    """Adding a method: one function and one method.METHODS entry; ApfParams, the schema, command() and the
    roll-out take it from there (here: a method that halves the paper's command)."""
    seen = []

    def halved(out, pos_m, vel_mps, params, **inputs):
        seen.append(sorted(inputs))
        return CommandOutput(out, 0.5 * out.accel_mps2, out.accel_mps2)

    monkeypatch.setitem(METHODS, "halved", Method(halved))
    sc = _scenario([[0, 0, ALT]], [[6, 0, ALT]], "halved", 2.0)
    assert sc.params.method == "halved"
    pos, vel, goal = np.array([[0.0, 0, ALT]]), np.zeros((1, 3)), np.array([[6.0, 0, ALT]])
    np.testing.assert_allclose(command("halved", pos, vel, goal, sc.params).accel_mps2,
                               0.5 * accelerations(pos, vel, goal, sc.params).accel_mps2)
    log = rollout(sc, steps=3)
    np.testing.assert_allclose(log.accel_ned_mps2[0], 0.5 * accelerations(pos, vel, goal, sc.params).accel_mps2)
    assert "threats" in seen[0] and "geofence" in seen[0], "every input reaches a method"
    assert log.safety_modified is None, "no safety layer: nothing of it logged"
    with pytest.raises(ValueError, match="method must be one of"):
        command("nope", pos, vel, goal, sc.params)


@pytest.mark.parametrize("name", ["local_minimum", "static_obstacles", "moving_threats", "formation_change",
                                  "hundred_uavs"])
def test_paper_configs_select_the_paper_method(name):
    assert load_scenario(CONFIGS / f"{name}.yaml").params.method == "paper"


def _swap(n, radius):
    ang = 2 * math.pi * np.arange(n) / n
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, ALT)])
    return ring, -ring + [0.0, 0.0, 2 * ALT]


def test_coplanar_swap_of_16_safe_arrives_without_collision():
    starts, goals = _swap(16, 8.0)
    sc = _scenario(starts, goals, "safe", 30.0)
    log = rollout(sc)
    s = summarize_rollout(log)
    assert s.collisions == 0 and s.all_arrived, (s.collisions, [v.sysid for v in s.vehicles if not v.arrival_time_s])
    assert not s.speed_limit_broken and not s.accel_limit_broken
    assert np.all(np.abs(log.pos_ned_m[:, :, 2] - ALT) < 1e-9), "exactly coplanar stays coplanar"
    last = max(v.arrival_time_s for v in s.vehicles)
    assert last < 2.0 * (16.0 / sc.params.v_max_mps), f"last arrival {last:.1f} s within 2x the straight line"


def _hover_3x3_with_threat(speed, method):
    k = np.arange(9)
    slots = np.column_stack([(k // 3 - 1) * 3.0, (k % 3 - 1) * 3.0, np.full(9, ALT)])
    threat = {"start_ned_m": [0.0, 25.0, ALT], "velocity_ned_mps": [0.0, -speed, 0.0], "radius_m": 0.5}
    t_pass = (25.0 + 3.0 + 2.0) / speed
    return _scenario(slots, slots, method, t_pass + 12.0, threats=[threat]), slots, t_pass


def test_fast_threat_through_a_hovering_formation():
    """A threat at 1.5 v_max aimed exactly at the middle row's centres: the paper's APF is hit, the safe
    method escapes sideways, no UAV-UAV collision, everyone back within 0.3 m of its slot in 10 s."""
    sc, slots, t_pass = _hover_3x3_with_threat(1.5 * 2.0, "safe")
    log = rollout(sc)
    s = summarize_rollout(log)
    assert s.threat_collisions == 0 and s.uav_collisions == 0 and s.obstacle_collisions == 0
    k0 = int(np.searchsorted(log.t_s, t_pass))
    err = np.linalg.norm(log.pos_ned_m[k0:] - slots[None], axis=2).max(axis=1)
    back = arrival_time(log.t_s[k0:], err, 0.3)
    assert back is not None and back - t_pass <= 10.0
    sc_p, _, _ = _hover_3x3_with_threat(1.5 * 2.0, "paper")
    assert summarize_rollout(rollout(sc_p)).threat_collisions > 0, "the case is real: the paper's APF is hit"


def test_concave_cup_solved_by_the_safe_method(cup_spheres):
    cup = cup_spheres(apex_n=12.0)
    starts, goals = [[0.0, 0.2, ALT]], [[16.0, 0.0, ALT]]
    safe = summarize_rollout(rollout(_scenario(starts, goals, "safe", 40.0, obstacles=cup)))
    assert safe.ok, (safe.vehicles[0].final_error_m, safe.collisions)
    paper = summarize_rollout(rollout(_scenario(starts, goals, "paper", 40.0, obstacles=cup)))
    assert not paper.all_arrived and paper.collisions == 0, "the paper's APF is trapped in the cup"

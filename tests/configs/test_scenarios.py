"""The paper's five scenarios (configs/*.yaml): all pass with the improved APF at the default parameters;
local_minimum fails with the traditional APF, and it is UAV5 that is trapped."""

from __future__ import annotations

from functools import cache
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.params import ApfParams
from apf_guidance.rollout import rollout, summarize_rollout
from apf_guidance.scenario import load_scenario

CONFIGS = Path(__file__).resolve().parents[2] / "configs"
SCENARIOS = ("local_minimum", "static_obstacles", "moving_threats", "formation_change", "hundred_uavs")


@cache
def _run(name: str, **changes):
    sc = load_scenario(CONFIGS / f"{name}.yaml")
    if changes:
        sc = sc.with_params(**changes)
    log = rollout(sc)
    return sc, log, summarize_rollout(log)


@pytest.mark.parametrize("name", SCENARIOS)
def test_scenario_passes_with_improved(name):
    sc, _, s = _run(name)
    assert sc.params.variant == "improved"
    assert sc.params.beta == ApfParams().beta, "the configs use the default beta"
    assert s.all_arrived, [v.sysid for v in s.vehicles if v.arrival_time_s is None]
    assert s.collisions == 0
    assert not s.speed_limit_broken and not s.accel_limit_broken
    assert s.ok


def test_scenario_sizes_match_the_paper():
    n = {name: load_scenario(CONFIGS / f"{name}.yaml") for name in SCENARIOS}
    assert [n[k].n for k in SCENARIOS] == [9, 9, 9, 9, 100]
    assert len(n["static_obstacles"].obstacles) == 3
    assert len(n["formation_change"].obstacles) == 4 and len(n["formation_change"].threats) == 2
    assert len(n["moving_threats"].threats) == 2 and len(n["moving_threats"].obstacles) >= 1
    assert len(n["hundred_uavs"].obstacles) >= 1
    for sc in n.values():
        assert np.all(sc.starts_ned_m[:, 2] < 0), "NED: altitude is negative down"


def test_local_minimum_traps_uav5_with_traditional():
    sc, _, s = _run("local_minimum", variant="traditional")
    assert not s.ok
    trapped = [v.sysid for v in s.vehicles if v.arrival_time_s is None]
    assert trapped == [5]
    uav5 = s.vehicles[sc.index_of(5)]
    assert uav5.final_error_m > 2 * sc.arrival_tolerance_m, "it settles clearly short, not just slowly"
    assert s.collisions == 0


def test_local_minimum_is_a_true_trap_not_a_saddle():
    """UAV5's goal lies inside the obstacle's influence zone (the spec's true-minimum case)."""
    sc = load_scenario(CONFIGS / "local_minimum.yaml")
    goal = sc.slots(0)[sc.index_of(5)][None]
    clearance = sc.obstacles.clearance(goal)[0].min()
    assert 0.0 < clearance < sc.params.rho0_m
    _, log, s = _run("local_minimum")
    assert s.vehicles[sc.index_of(5)].arrival_time_s is not None
    # The trapped traditional UAV5 is at rest: its velocity at the end is ~0 (a minimum, not a slow crawl).
    _, log_t, _ = _run("local_minimum", variant="traditional")
    assert np.linalg.norm(log_t.vel_ned_mps[-1, sc.index_of(5)]) < 1e-3


def test_moving_threats_really_come_close():
    """Threats cross the block: several UAVs get within rho0 of a threat, and without any repulsion or
    interaction (k_rep = k_u = 0) some UAV would hit one: the avoidance is exercised, not a geometric miss."""
    sc, _, s = _run("moving_threats")
    close = [v for v in s.vehicles if v.min_threat_clearance_m < sc.params.rho0_m]
    assert len(close) >= 3
    _, _, blind = _run("moving_threats", k_rep=0.0, k_u=0.0)
    assert blind.threat_collisions >= 1


def test_formation_change_ends_in_the_cross():
    sc, log, s = _run("formation_change")
    assert log.step_index[-1] == 1
    assert np.allclose(log.goal_ned_m[-1], sc.formations["cross"])
    assert s.ok


def test_hundred_uavs_arrive_within_a_minute():
    sc, _, s = _run("hundred_uavs")
    assert sc.duration_s <= 60.0
    assert max(v.arrival_time_s for v in s.vehicles) < 60.0


@pytest.mark.parametrize("name", SCENARIOS)
def test_friction_is_the_critical_damping_of_the_config_gains(name):
    """k_fri is derived from the k_att and mass a config gives (none of the five sets k_fri)."""
    p = load_scenario(CONFIGS / f"{name}.yaml").params
    assert p.k_fri_derived
    assert p.k_fri == pytest.approx(2.0 * np.sqrt(p.k_att * p.mass_kg))

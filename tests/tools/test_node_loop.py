"""The node's tick closed through the emulator's ArduCopter airframe offline (tools/node_loop.py): the threat
at 1.5 x v_max aimed at the UAV centres keeps a margin, and a goal behind a concave cup is reached with the
node's own navigation field (and not without it). Slow: seconds of simulated flight per case."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))

import bench_random  # noqa: E402
import node_loop  # noqa: E402

from apf_guidance.scenario import parse_scenario  # noqa: E402

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]


def test_knife_edge_threat_keeps_a_margin_through_the_airframe():
    """Seed 1 hit (0.02 m) before the tracking margin moved the hard distances too; 0.25 m is a hit."""
    for seed in (1, 2):
        r = node_loop.fly(seed)
        assert r.min_threat_clearance_m >= 0.3, r
        assert r.min_pair_m > 0.5, r


def test_goal_behind_a_cup_is_reached_with_the_nodes_navigation_field():
    pytest.importorskip("skfmm")
    d = bench_random._cup(np.random.default_rng(1))
    sc = parse_scenario({"name": "cup", "vehicles": d["vehicles"], "formations": d["formations"],
                         "schedule": [{"formation": "goal"}], "obstacles": d["obstacles"]})
    knobs = node_loop.LoopKnobs(stale_fraction=0.0)
    geo = node_loop.fly(0, knobs, sc, duration_s=40.0)
    assert geo.final_err_m < 0.3 and geo.min_obstacle_m > 0.25, geo
    plain = node_loop.fly(0, node_loop.LoopKnobs(stale_fraction=0.0, navigation=False), sc, duration_s=40.0)
    assert plain.final_err_m > 2.0, plain                     # the straight-line attraction is trapped

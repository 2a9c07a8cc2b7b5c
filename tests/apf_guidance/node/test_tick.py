"""The pure tick: rows + one swarm snapshot -> accelerations / velocity targets; one row equals a batch row."""

import numpy as np

from apf_guidance.node.controller import tick_rows
from apf_guidance.node.tick import NeighbourView, TickSetup, barrier_params, compute
from apf_guidance.node.world import SwarmSnapshot
from apf_guidance.obstacles import ObstacleSet, Spheres
from apf_guidance.params import ApfParams
from apf_guidance.scenario import Geofence

P = ApfParams()
FENCE = Geofence(np.array([-10.0, -10, -20]), np.array([20.0, 20, 0]))


def _setup(mode="velocity", barrier=True):
    return TickSetup(P, ObstacleSet(), FENCE, 0.5, mode, barrier, barrier_params(2.5, 0.5, P.body_size_m, P.v_max_mps),
                     0.5)


def _snap(ids=(), pos=()):
    k = len(ids)
    return SwarmSnapshot(1.0, np.array(ids, dtype=np.int64), np.array(pos, float).reshape(k, 3), np.zeros((k, 3)),
                         Spheres(), np.zeros((0, 3)))


def test_a_row_alone_equals_the_same_row_in_a_batch():
    ids = np.array([1, 2])
    pos = np.array([[0.0, -0.6, -5], [0.0, 0.6, -5]])   # inside rho0 (2 m)
    vel = np.array([[0.2, 0, 0], [0.0, 0, 0]])
    goal = pos + [6, 0, 0]
    snap = _snap([1, 2], pos)
    both = compute(ids, pos, vel, goal, _setup(), snap)
    one = compute(ids[1:], pos[1:], vel[1:], goal[1:], _setup(), snap)
    np.testing.assert_allclose(both.vel_target_ned_mps[1], one.vel_target_ned_mps[0], atol=1e-12)
    np.testing.assert_allclose(both.accel_ned_mps2[1], one.accel_ned_mps2[0], atol=1e-12)
    assert np.all(np.linalg.norm(both.vel_target_ned_mps, axis=1) <= P.v_max_mps + 1e-9)
    assert both.vel_target_ned_mps[0, 1] < 0 < both.vel_target_ned_mps[1, 1]     # pushed apart, own id ignored


def test_accel_mode_is_the_controller_and_has_no_velocity():
    ids, pos, vel = np.array([1]), np.array([[0.0, 0, -5]]), np.zeros((1, 3))
    goal = np.array([[6.0, 0, -5]])
    res = compute(ids, pos, vel, goal, _setup("accel"), _snap())
    _, acc, _ = tick_rows(pos, vel, goal, P, ObstacleSet(), Spheres(), np.zeros((0, 3)), FENCE, 0.5, ids,
                          np.zeros(0, np.int64))
    assert res.vel_target_ned_mps is None
    np.testing.assert_array_equal(res.accel_ned_mps2, acc)


def test_non_finite_rows_raise_for_the_batcher_to_split():
    import pytest

    with pytest.raises(ValueError):
        compute(np.array([1]), np.array([[np.nan, 0, -5]]), np.zeros((1, 3)), np.zeros((1, 3)), _setup(), _snap())


def test_neighbour_view_maps_sysids_and_aligns():
    v = NeighbourView(_snap([4, 7], [[1, 0, 0], [2, 0, 0]]))
    assert 4 in v and 5 not in v and v[7][0] == 2 and v.get(5) is None
    al = v.aligned((7, 5, 4))
    assert al[0, 0] == 2 and np.isnan(al[1]).all() and al[2, 0] == 1


# ------------------------------------------------------------------------------------------ method: safe
from apf_guidance.safety import SafetyParams  # noqa: E402

PS = P.with_(method="safe", a_max_mps2=2.5, v_max_mps=1.05)


def _safe_setup(mode="velocity"):
    return TickSetup(PS, ObstacleSet(), FENCE, 0.5, mode, True, barrier_params(2.5, 0.5, PS.body_size_m, PS.v_max_mps),
                     0.5, safety=SafetyParams(pair_distance_m=1.5), reference_slack_mps=0.5)


def _head_on(neighbour_vel):
    ids, pos = np.array([1]), np.array([[0.0, 0, -5]])
    vel, goal = np.array([[1.0, 0, 0]]), np.array([[10.0, 0, -5]])
    snap = SwarmSnapshot(1.0, np.array([2]), np.array([[2.5, 0, -5]]), np.array([neighbour_vel], float),
                         Spheres(), np.zeros((0, 3)))
    return compute(ids, pos, vel, goal, _safe_setup("accel"), snap)


def test_safe_uses_the_neighbours_velocity_from_mavlink():
    closing, leaving = _head_on([-1.0, 0, 0]), _head_on([1.0, 0, 0])
    # the same neighbour position: only an approaching neighbour makes the layer brake and veer
    assert closing.barrier_cut[0] and not leaving.barrier_cut[0]
    assert closing.accel_ned_mps2[0, 0] < leaving.accel_ned_mps2[0, 0]
    assert np.linalg.norm(closing.accel_ned_mps2[0]) <= PS.a_max_mps2 + 1e-9


def test_safe_velocity_targets_integrate_the_layer_into_the_reference():
    ids, pos = np.array([1]), np.array([[0.0, 0, -5]])
    vel, goal = np.array([[0.5, 0, 0]]), np.array([[10.0, 0, -5]])
    snap = _snap()
    first = compute(ids, pos, vel, goal, _safe_setup(), snap)             # no reference yet: from the vehicle
    assert np.linalg.norm(first.vel_target_ned_mps[0] - vel[0]) < 1e-9
    ref = first.vel_target_ned_mps.copy()
    nxt = compute(ids, pos, vel, goal, _safe_setup(), snap, ref, np.array([0.02]))
    step = np.linalg.norm(nxt.vel_target_ned_mps[0] - ref[0])
    assert 0 < step <= PS.a_max_mps2 * 0.02 + 1e-9                      # a double integrator within a_max
    assert nxt.vel_target_ned_mps[0, 0] > ref[0, 0]                     # towards the goal
    # a reference far from what the vehicle does is pulled back to within the slack
    far = compute(ids, pos, vel, goal, _safe_setup(), snap, np.array([[-1.0, 0, 0]]), np.array([0.02]))
    assert np.linalg.norm(far.vel_target_ned_mps[0] - vel[0]) <= 0.5 + 1e-9


def test_safe_drops_absurd_neighbour_velocities():
    res = _head_on([np.nan, 0, 0])
    assert np.all(np.isfinite(res.accel_ned_mps2))


def test_tick_setup_widens_the_margins_for_velocity_targets_only():
    from apf_guidance.node.config import load_guidance
    from apf_guidance.node.tick import tick_setup
    from apf_guidance.scenario import parse_scenario

    sc = parse_scenario({"name": "margins", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -5]}],
                         "formations": {"f": {"shape": "explicit", "slots_ned_m": [[5, 0, -5]]}},
                         "schedule": [{"formation": "f"}], "guidance": {"tracking_margin_m": 0.4}})
    cfg = load_guidance(sc)
    vel = tick_setup(sc.params, sc, cfg)
    acc = tick_setup(sc.params, sc, cfg.model_copy(update={"setpoint": "accel"}))
    paper = tick_setup(sc.params.with_(method="paper"), sc, cfg)
    assert sc.params.method == "safe" and paper.safety is None
    assert vel.safety.pair_distance_m == sc.safety.pair_distance_m + 0.4
    assert vel.safety.threat_margin_m == sc.safety.threat_margin_m + 0.4
    assert vel.safety.hard_margin_m == sc.safety.hard_margin_m + 0.4    # the hard distances move too
    assert acc.safety == sc.safety


def test_one_field_for_many_nodes_is_each_nodes_own_field():
    """The many-node process builds one geodesic field of all its nodes' goals (``goals_navigation``): every goal's
    distance and gradient are bit for bit those of the node's own field (same grid), so its nodes fly the same
    attraction as one node per process, and a batch over the shared field is one vectorised lookup."""
    from pathlib import Path

    import pytest

    pytest.importorskip("skfmm")
    from apf_guidance.navigation import RowNavigation
    from apf_guidance.node.mission import takeoff_slots
    from apf_guidance.node.tick import goals_navigation, node_goals, node_navigation
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[2] / "e2e" / "configs" / "cup_e2e.yaml")
    for alt in (None, 3.0):                   # --takeoff-alt moves the take-off goals off the config's starts
        takeoff = takeoff_slots(sc, alt)
        rows = range(sc.n)
        shared = goals_navigation(sc.params, sc, np.vstack([node_goals(sc, i, takeoff[i]) for i in rows]))
        own = [node_navigation(sc.params, sc, i, takeoff[i]) for i in rows]
        for nav in own:
            assert np.array_equal(nav.field.lo, shared.field.lo) and nav.field.shape == shared.field.shape
            for g, goal in enumerate(nav.goals):
                s = shared.index_of(goal[None])[0]
                assert s >= 0
                np.testing.assert_array_equal(nav.field.distance[g], shared.field.distance[s])
                np.testing.assert_array_equal(nav.field.grad[g], shared.field.grad[s])
        goals = np.array([sc.formations["goal"][i] for i in rows])
        pos = np.asarray(sc.starts_ned_m) + [[5.0, 0.3, 0.0]]         # inside the cup
        f_own, w_own = RowNavigation(own, goals).attraction(pos, np.arange(sc.n), 1.5)
        f_sh, w_sh = RowNavigation([shared] * sc.n, goals).attraction(pos, np.arange(sc.n), 1.5)
        np.testing.assert_array_equal(f_own, f_sh)
        np.testing.assert_array_equal(w_own, w_sh)
        assert sc.n >= 2 and (w_sh > 0).all()     # in the cup: the geodesic part is in use


def test_a_slot_inside_the_layers_obstacle_margin_is_named_at_start_up():
    """A slot nearer an obstacle's surface than the margin the layer keeps (beyond the arrival tolerance)
    cannot be reached: the node names the formation, the slot, both distances and the fix; a slot short of
    it by less than the tolerance, or without the layer, is not reported."""
    import dataclasses

    from apf_guidance.node.tick import slots_inside_margin
    from apf_guidance.scenario import parse_scenario

    sc = parse_scenario({
        "name": "near", "params": {"method": "safe"}, "run": {"duration_s": 10, "arrival_tolerance_m": 0.3},
        "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -5]}, {"sysid": 2, "start_ned_m": [0, 4, -5]}],
        "formations": {"goal": {"shape": "explicit", "slots_ned_m": [[10, 0, -5], [10, 4, -5]]}},
        "schedule": [{"formation": "goal"}],
        "obstacles": [{"kind": "sphere", "center_ned_m": [11.3, 0, -5], "radius_m": 1.0}]})   # slot 0: 0.3 m away
    wide = dataclasses.replace(sc.safety, obstacle_margin_m=1.0)
    (text,) = slots_inside_margin(sc, 0, wide)
    assert "formation goal" in text and "(10.00, 0.00, -5.00)" in text and "0.30 m from" in text
    assert "inside the 1.00 m" in text and "at least 0.70 m short" in text and "obstacle_margin_m" in text
    assert "tracking_margin_m" in text                     # the margin is wider than the config's own
    assert slots_inside_margin(sc, 1, wide) == []          # 4 m away
    assert slots_inside_margin(sc, 0, dataclasses.replace(sc.safety, obstacle_margin_m=0.55)) == []  # 0.25 < 0.3
    assert slots_inside_margin(sc, 0, None) == []

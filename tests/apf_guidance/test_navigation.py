"""Geodesic attraction (apf_guidance.navigation): a path around a concave cup exists, the gradient follows it,
and with the goal in sight the attraction is exactly the paper's."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.navigation import NavigationField, NavigationParams
from apf_guidance.obstacles import ObstacleSet, Spheres

pytest.importorskip("skfmm")

ALT = -10.0


def _obstacles(spheres: list[dict]) -> ObstacleSet:
    return ObstacleSet(Spheres(np.array([s["center_ned_m"] for s in spheres]), np.array([s["radius_m"] for s in spheres])))


@pytest.fixture
def cup_field(cup_spheres):
    obs = _obstacles(cup_spheres())
    start = np.array([0.0, 0.0, ALT])
    goal = np.array([16.0, 0.0, ALT])
    nav = NavigationField(obs, goal[None], start[None], NavigationParams(cell_m=0.3))
    return obs, start, goal, nav


def test_geodesic_goes_around_the_cup(cup_field):
    obs, start, goal, nav = cup_field
    assert nav.reachable.all()
    d, _, inside = nav._interp(np.array([0]), start[None])
    assert inside[0]
    straight = np.linalg.norm(goal - start)
    assert d[0] > straight + 1.0, "the straight line is blocked: the geodesic is longer"
    assert d[0] < straight + 12.0


def test_following_the_gradient_reaches_the_goal_without_touching(cup_field):
    obs, start, goal, nav = cup_field
    p = start.copy()
    min_clear = np.inf
    for _ in range(1000):
        f, w = nav.attraction(p[None], np.array([0]), k_att=1.0)
        step = f[0] / max(np.linalg.norm(f[0]), 1e-9)
        p = p + 0.1 * step
        min_clear = min(min_clear, obs.clearance(p[None])[0].min())
        if np.linalg.norm(p - goal) < 0.2:
            break
    assert np.linalg.norm(p - goal) < 0.2, "descending D reaches the goal"
    assert min_clear > 0.5, f"the path keeps clear of the cup (min clearance {min_clear:.2f} m)"


def test_inside_the_cup_gradient_points_out_of_it(cup_field):
    obs, start, goal, nav = cup_field
    inside_cup = np.array([[10.0, 0.3, ALT]])          # in the concave pocket, goal straight ahead north
    f, w = nav.attraction(inside_cup, np.array([0]), k_att=1.0)
    assert w[0] == 1.0
    assert f[0, 0] < 0, "the attraction leads back out (south), not into the cup wall (the APF trap)"


def test_goal_in_sight_is_exactly_the_paper_attraction():
    obs = _obstacles([{"kind": "sphere", "center_ned_m": [0.0, 20.0, ALT], "radius_m": 1.0}])
    goal = np.array([[10.0, 0.0, ALT]])
    nav = NavigationField(obs, goal, np.array([[0.0, 0.0, ALT]]), NavigationParams(cell_m=0.3))
    pos = np.array([[0.0, 0.0, ALT], [5.0, -2.0, ALT - 1.0]])
    f, w = nav.attraction(pos, np.array([0, 0]), k_att=10.0)
    np.testing.assert_array_equal(w, 0.0)
    np.testing.assert_array_equal(f, -10.0 * (pos - goal))


def test_params_are_validated():
    with pytest.raises(ValueError, match="cell_m"):
        NavigationParams(cell_m=0.0)
    with pytest.raises(ValueError, match="max_cells"):
        NavigationParams(max_cells=10)


def test_goal_navigation_looks_goals_up_and_rows_without_one_fly_the_paper(cup_field):
    """A node's field is found by its goal; a row whose goal is not in it (or that has none) gets exactly the
    paper's attraction and weight 0, and a row whose goal is in it the field's own answer."""
    from apf_guidance.navigation import GoalNavigation, RowNavigation

    obs, start, goal, nav = cup_field
    gn = GoalNavigation(nav)
    other = goal + [0.0, 5.0, 0.0]
    np.testing.assert_array_equal(gn.index_of(np.array([goal, other, goal + 1e-9])), [0, -1, 0])
    pos = np.array([start, start, start])
    rows = RowNavigation([gn, gn, None], np.array([goal, other, goal]))
    f, w = rows.attraction(pos, np.arange(3), k_att=2.0)
    f0, w0 = nav.attraction(start[None], np.array([0]), k_att=2.0)
    np.testing.assert_array_equal(f[0], f0[0])
    assert w[0] == w0[0] > 0                                    # behind the cup: geodesic
    np.testing.assert_array_equal(f[1:], -2.0 * (pos[1:] - np.array([other, goal])))
    np.testing.assert_array_equal(w[1:], 0.0)


def test_goal_lookup_by_rounded_coordinates_is_the_nearest_goal_within_the_match():
    """``GoalNavigation.index_of`` finds a batch's goals by their rounded coordinates and searches only the
    rest: the same rows as the nearest goal within ``match_m`` for exact goals, goals off by 1e-9 m (a hit
    after the search), 1 mm (none) and -0.0 for 0.0."""
    from types import SimpleNamespace

    from apf_guidance.navigation import GoalNavigation

    rng = np.random.default_rng(3)
    goals = np.vstack([np.round(rng.uniform(-50, 50, (200, 3)), 3), [0.0, 0.0, 0.0]])
    nav = GoalNavigation(SimpleNamespace(goals=goals))
    q = goals[rng.integers(0, len(goals), 60)]
    q = np.vstack([q, q[:20] + 1e-9, q[:20] + 1e-3, [[-0.0, 0.0, -0.0]]])
    d2 = ((q[:, None, :] - goals[None]) ** 2).sum(axis=2)
    best = d2.argmin(axis=1)
    expect = np.where(d2[np.arange(len(q)), best] <= nav.match_m ** 2, best, -1)
    got = nav.index_of(q)
    np.testing.assert_array_equal(got, expect)
    assert (got[:80] >= 0).all() and (got[80:100] == -1).all() and got[-1] == len(goals) - 1

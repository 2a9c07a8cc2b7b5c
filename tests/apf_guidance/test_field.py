"""The field core (apf_guidance.field): every force is the negative gradient of its potential (central
finite differences), the goal factors' limits, the cut-offs at rho0, the input checks and the node path."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance import field
from apf_guidance.goal_factors import GOAL_FACTORS, variant_names
from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres, sphere_clearance
from apf_guidance.params import ApfParams
from apf_guidance.scenario import ScenarioError, parse_scenario

VARIANT_PARAMS = {
    "traditional": ApfParams(variant="traditional"),
    "improved": ApfParams(variant="improved"),
    "improved_beta50": ApfParams(variant="improved", beta=50.0),
    "gaussian": ApfParams(variant="gaussian", gaussian_radius_m=3.0),
}
ALL_VARIANTS = pytest.mark.parametrize("params", list(VARIANT_PARAMS.values()), ids=list(VARIANT_PARAMS))

# A building: axis at N=0, E=0, radius 1 m, from the ground (down 0) to 5 m up (down -5).
CYL = Cylinders([[0.0, 0.0]], [1.0], [-5.0], [0.0])
CYL_POINTS = {
    "beside": [1.5, 0.3, -2.5],
    "beside_near_top_edge": [1.6, 0.2, -4.98],
    "above_top": [0.2, -0.1, -6.0],
    "above_near_edge": [0.95, 0.1, -5.4],
    "corner_top": [1.4, 0.5, -5.6],
    "below_bottom": [0.3, 0.2, 0.8],
    "corner_bottom": [-1.2, 0.9, 0.7],
}


def _assert_is_neg_gradient(force: np.ndarray, grad: np.ndarray, rtol: float = 1e-6) -> None:
    scale = max(1.0, float(np.max(np.abs(force))))
    np.testing.assert_allclose(force, -grad, rtol=0, atol=rtol * scale)


def _rep_pair(obstacles: ObstacleSet, goal: np.ndarray, params: ApfParams):
    def potential(pos: np.ndarray) -> float:
        rho, _ = obstacles.clearance(pos)
        return float(field.repulsion_potential(pos, goal, rho, params).sum())

    def force(pos: np.ndarray) -> np.ndarray:
        rho, n = obstacles.clearance(pos)
        return field.repulsion_force(pos, goal, rho, n, params)

    return potential, force


# ----------------------------------------------------------------------------------------- attraction


def test_attraction_is_negative_gradient(fd_gradient, rng):
    params = ApfParams()
    pos, goal = rng.normal(size=(5, 3)) * 10, rng.normal(size=(5, 3)) * 10
    grad = fd_gradient(lambda x: field.attraction_potential(x, goal, params).sum(), pos)
    _assert_is_neg_gradient(field.attraction_force(pos, goal, params), grad)
    np.testing.assert_allclose(field.attraction_force(pos, goal, params), -params.k_att * (pos - goal))


# ----------------------------------------------------------------------------------------- repulsion


@ALL_VARIANTS
def test_repulsion_sphere_is_negative_gradient(params, fd_gradient, rng):
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]))
    # Points at clearances 0.1 .. 1.9 m in random directions; goals near and far.
    dirs = rng.normal(size=(12, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    pos = dirs * (1.0 + np.linspace(0.1, 1.9, 12))[:, None]
    goal = pos + rng.normal(size=(12, 3)) * np.linspace(0.2, 6.0, 12)[:, None]
    potential, force = _rep_pair(obstacles, goal, params)
    f = force(pos)
    assert np.all(np.linalg.norm(f, axis=1) > 0)
    _assert_is_neg_gradient(f, fd_gradient(potential, pos))


@ALL_VARIANTS
@pytest.mark.parametrize("where", list(CYL_POINTS))
def test_repulsion_cylinder_is_negative_gradient(params, where, fd_gradient):
    obstacles = ObstacleSet(cylinders=CYL)
    pos = np.array([CYL_POINTS[where]])
    goal = np.array([[4.0, -3.0, -3.0]])
    rho, _ = obstacles.clearance(pos)
    assert 0.0 < rho[0, 0] < params.rho0_m
    potential, force = _rep_pair(obstacles, goal, params)
    _assert_is_neg_gradient(force(pos), fd_gradient(potential, pos))


@ALL_VARIANTS
def test_repulsion_several_obstacles_is_negative_gradient(params, fd_gradient, rng):
    obstacles = ObstacleSet(
        spheres=Spheres([[0.0, 0.0, -3.0], [2.5, 0.5, -3.5]], [0.8, 0.6]),
        cylinders=Cylinders([[1.0, 2.8], [-1.5, 1.5]], [0.7, 0.5], [-6.0, -4.0], [0.0, 0.0]),
    )
    pos = np.array([[1.2, 0.3, -3.2], [0.9, 1.6, -3.9], [-0.6, 1.2, -4.4], [0.3, 1.6, -4.3]])
    rho, _ = obstacles.clearance(pos)
    assert np.all(rho > 0.05)
    assert np.all(np.sum(rho < params.rho0_m, axis=1) >= 2), "each point should feel several obstacles"
    goal = pos + rng.normal(size=pos.shape) * 2.0
    potential, force = _rep_pair(obstacles, goal, params)
    _assert_is_neg_gradient(force(pos), fd_gradient(potential, pos))


def test_improved_repulsion_splits_into_push_and_pull_towards_goal():
    params = ApfParams(beta=0.05)
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]))
    pos, goal = np.array([[1.5, 0.0, 0.0]]), np.array([[0.0, 4.0, 0.0]])
    rho, n = obstacles.clearance(pos)
    f_total = field.repulsion_force(pos, goal, rho, n, params)
    push = field.repulsion_force(pos, goal, rho, n, params, apply_factor=False)
    p, _ = field.goal_factor(pos - goal, params)
    f1, f2 = p[:, None] * push, f_total - p[:, None] * push
    assert np.dot(f1[0], n[0, 0]) > 0, "F1 points away from the obstacle"
    assert np.dot(f2[0], (goal - pos)[0]) > 0, "F2 points towards the goal"
    np.testing.assert_allclose(np.cross(f2[0], (goal - pos)[0]), 0.0, atol=1e-12)
    # Traditional: F = F_rep exactly (P = 1, F2 = 0).
    trad = params.with_(variant="traditional")
    np.testing.assert_array_equal(field.repulsion_force(pos, goal, rho, n, trad), push)


@ALL_VARIANTS
def test_repulsion_zero_beyond_rho0_and_continuous_at_rho0(params):
    rho0 = params.rho0_m
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]))
    goal = np.array([[0.0, 10.0, 0.0]])
    for clearance in (rho0 + 1e-9, rho0 + 0.1, rho0 + 5.0, 1e3):
        pos = np.array([[1.0 + clearance, 0.0, 0.0]])
        rho, n = obstacles.clearance(pos)
        np.testing.assert_array_equal(field.repulsion_force(pos, goal, rho, n, params), 0.0)
        np.testing.assert_array_equal(field.repulsion_potential(pos, goal, rho, params), 0.0)
    mags = []
    for eps in (1e-2, 1e-4, 1e-6, 1e-8):
        pos = np.array([[1.0 + rho0 - eps, 0.0, 0.0]])
        rho, n = obstacles.clearance(pos)
        mag = np.linalg.norm(field.repulsion_force(pos, goal, rho, n, params))
        # |F_rep| = K_rep (1/rho - 1/rho0)/rho^2 = K_rep eps / (rho0 rho^3) with rho = rho0 - eps.
        assert 0.0 < mag <= params.k_rep * eps / (rho0 * (rho0 - eps) ** 3) * 1.05
        assert field.repulsion_potential(pos, goal, rho, params)[0] <= 0.5 * params.k_rep * (eps / (rho0 * (rho0 - eps))) ** 2 * (1 + 1e-6)
        mags.append(mag)
    assert mags == sorted(mags, reverse=True)


def test_repulsion_stays_finite_inside_an_obstacle():
    params = ApfParams()
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]), cylinders=CYL)
    pos = np.array([[0.0, 0.0, 0.0], [0.5, 0.0, 0.0], [0.2, 0.1, -2.0], [1.0, 0.0, 0.0]])
    rho, n = obstacles.clearance(pos)
    f = field.repulsion_force(pos, np.array([[5.0, 5.0, 5.0]] * 4), rho, n, params)
    assert np.all(np.isfinite(f))
    # Off-centre inside a sphere the push is outwards.
    assert f[1, 0] > 0


# ------------------------------------------------------------------------------------------ goal factors


@pytest.mark.parametrize("params", [ApfParams(variant="improved", beta=b) for b in (0.01, 0.05, 1.0, 50.0)]
                         + [ApfParams(variant="gaussian", gaussian_radius_m=r) for r in (0.5, 3.0, 10.0)],
                         ids=lambda p: f"{p.variant}-b{p.beta}-R{p.gaussian_radius_m}")
def test_goal_factor_limits_and_monotone(params):
    radii = np.concatenate([[0.0], np.geomspace(1e-4, 1e4, 400)])
    e = np.column_stack([radii, np.zeros_like(radii), np.zeros_like(radii)])
    p, grad = field.goal_factor(e, params)
    assert p[0] == 0.0, "exactly zero at the goal"
    np.testing.assert_array_equal(grad[0], 0.0)
    assert np.all(np.diff(p) >= 0) and p[-1] > p[0]
    assert np.all((p >= 0) & (p <= 1))
    assert p[-1] > 1 - 1e-6, "tends to 1 far from the goal"
    # Direction-independent: the same at the same distance in any direction.
    d = np.array([[0.0, 3.0, 4.0], [-5.0, 0.0, 0.0], [3.0, 0.0, -4.0]])
    np.testing.assert_allclose(field.goal_factor(d, params)[0], field.goal_factor(d, params)[0][0])


def test_goal_factor_formulas():
    e = np.array([[1.0, 2.0, 2.0]])  # rho_g = 3
    p, _ = field.goal_factor(e, ApfParams(variant="improved", beta=0.5))
    np.testing.assert_allclose(p, 1 - 1 / (1 + 0.5 * 9))
    g, _ = field.goal_factor(e, ApfParams(variant="gaussian", gaussian_radius_m=2.0))
    np.testing.assert_allclose(g, 1 - np.exp(-9 / 4))
    t, tg = field.goal_factor(e, ApfParams(variant="traditional"))
    np.testing.assert_array_equal(t, 1.0)
    np.testing.assert_array_equal(tg, 0.0)
    # The spec's measured property: at beta = 50, P > 0.9 beyond 0.5 m from the goal.
    p50, _ = field.goal_factor(np.array([[0.5, 0.0, 0.0]]), ApfParams(beta=50.0))
    assert p50[0] > 0.9


@pytest.mark.parametrize("params", [ApfParams(variant="improved", beta=b) for b in (0.05, 50.0)]
                         + [ApfParams(variant="gaussian")], ids=["improved0.05", "improved50", "gaussian"])
def test_goal_factor_gradient_vs_finite_differences(params, fd_gradient, rng):
    e = np.vstack([rng.normal(size=(8, 3)) * s for s in (0.05, 1.0, 5.0)])
    _, grad = field.goal_factor(e, params)
    fd = fd_gradient(lambda x: field.goal_factor(x, params)[0].sum(), e, h=1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)


# ---------------------------------------------------------------------------------------- interaction


def _interaction_potential_total(pos: np.ndarray, params: ApfParams) -> float:
    i, j = np.triu_indices(len(pos), k=1)
    d = np.linalg.norm(pos[i] - pos[j], axis=1)
    d = d[d < params.interaction_range]
    return float(field.interaction_potential(d, params).sum())


@pytest.mark.parametrize("rng_m", [None, 6.0], ids=["range_rho0", "range_6m"])
def test_interaction_is_negative_gradient(rng_m, fd_gradient):
    params = ApfParams(interaction_range_m=rng_m)
    # Pairs at distances well away from the cut-off: 0.4 .. 1.7 m and > 2.5 m (some beyond rho0 = 2).
    pos = np.array([[0.0, 0.0, 0.0], [0.8, 0.3, 0.1], [0.2, 1.1, -0.5], [3.3, 0.2, 0.4], [3.4, 1.6, -0.6]])
    i, j = np.triu_indices(len(pos), k=1)
    d = np.linalg.norm(pos[i] - pos[j], axis=1)
    assert np.all(np.abs(d - params.interaction_range) > 0.1)
    f = field.interaction_force(pos, params)
    grad = fd_gradient(lambda x: _interaction_potential_total(x, params), pos)
    _assert_is_neg_gradient(f, grad)
    np.testing.assert_allclose(f.sum(axis=0), 0.0, atol=1e-9)  # Newton's third law


def test_interaction_pair_formula():
    params = ApfParams(k_u=3.0, rho0_m=2.0)
    pos = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    f = field.interaction_force(pos, params)
    # F_0 = -K_u (1 - rho0^2/d^2) (X0 - X1)/d = -3 (1 - 4) (-1, 0, 0) = (-9, 0, 0)
    np.testing.assert_allclose(f, [[-9.0, 0.0, 0.0], [9.0, 0.0, 0.0]])


def _pair_force_on_first(d: float, params: ApfParams) -> float:
    """Force on vehicle 0 along the direction from vehicle 1 to 0 (positive: repulsive)."""
    pos = np.array([[d, 0.0, 0.0], [0.0, 0.0, 0.0]])
    return float(field.interaction_force(pos, params)[0, 0])


def test_interaction_repulsive_within_rho0_zero_beyond():
    params = ApfParams()
    for d in np.linspace(0.01, params.rho0_m * 0.999, 50):
        assert _pair_force_on_first(d, params) > 0
    for d in (params.rho0_m, params.rho0_m + 1e-9, 2.5, 10.0, 1e4):
        assert _pair_force_on_first(d, params) == 0.0
    # Continuous at the cut-off: the force vanishes as d -> rho0 from below.
    assert _pair_force_on_first(params.rho0_m * (1 - 1e-9), params) < 1e-6


def test_interaction_attractive_beyond_rho0_with_a_larger_range():
    params = ApfParams(interaction_range_m=6.0)
    assert _pair_force_on_first(1.0, params) > 0
    for d in (2.1, 3.0, 5.9):
        assert _pair_force_on_first(d, params) < 0
    assert _pair_force_on_first(6.1, params) == 0.0


def test_coincident_vehicles_give_finite_forces():
    params = ApfParams()
    pos = np.array([[1.0, 1.0, -5.0], [1.0, 1.0, -5.0], [1.3, 1.0, -5.0], [1.3, 1.0, -5.0]])
    f = field.interaction_force(pos, params)
    assert np.all(np.isfinite(f))
    out = field.accelerations(pos, np.zeros_like(pos), pos + 1.0, params)
    assert np.all(np.isfinite(out.accel_mps2))
    assert np.all(np.linalg.norm(out.accel_mps2, axis=1) <= params.a_max_mps2 * (1 + 1e-12))
    # Nearly coincident (below the clearance floor): still finite and repulsive.
    near = np.array([[0.0, 0.0, 0.0], [1e-9, 0.0, 0.0]])
    f = field.interaction_force(near, params)
    assert np.all(np.isfinite(f)) and f[1, 0] > 0 > f[0, 0]


# --------------------------------------------------------------------------------------- the whole tick


def test_total_raw_acceleration_is_negative_gradient_of_total_potential(fd_gradient):
    params = ApfParams(k_fri=0.0, mass_kg=2.0)
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, -3.0]], [0.8]), cylinders=CYL)
    threats = Spheres([[3.0, 2.0, -3.0]], [0.5])
    pos = np.array([[1.3, 0.6, -3.1], [1.9, 1.1, -3.3], [2.2, 1.3, -2.9], [0.7, -0.6, -5.8]])
    goal = np.array([[6.0, 1.0, -3.0], [6.0, 3.0, -3.0], [2.0, 2.0, -6.0], [-4.0, 0.0, -3.0]])

    def total(x: np.ndarray) -> float:
        rho_o, _ = obstacles.clearance(x)
        dist = np.linalg.norm(x[:, None] - threats.centres_m[None], axis=2) - threats.radii_m
        return float(field.attraction_potential(x, goal, params).sum()
                     + field.repulsion_potential(x, goal, rho_o, params).sum()
                     + field.repulsion_potential(x, goal, dist, params, params.goal_factor_on_threats).sum()
                     + _interaction_potential_total(x, params))

    out = field.accelerations(pos, np.zeros_like(pos), goal, params, obstacles, threats)
    _assert_is_neg_gradient(out.accel_raw_mps2 * params.mass_kg, fd_gradient(total, pos))
    assert np.all(np.linalg.norm(out.repulsion_obstacles, axis=1) > 0)
    assert np.linalg.norm(out.repulsion_threats[2]) > 0


def test_friction_and_mass():
    params = ApfParams(mass_kg=2.0, a_max_mps2=1e6, v_max_mps=1e6)
    vel = np.array([[1.0, -2.0, 0.5]])
    out = field.accelerations(np.zeros((1, 3)), vel, np.zeros((1, 3)), params)
    np.testing.assert_allclose(out.friction, -params.k_fri * vel)
    np.testing.assert_allclose(out.accel_raw_mps2, -params.k_fri * vel / 2.0)
    np.testing.assert_allclose(out.accel_mps2, out.accel_raw_mps2)


@ALL_VARIANTS
def test_vehicle_at_goal_without_obstacles_gets_zero_command(params):
    goal = np.array([[3.0, -2.0, -10.0], [7.0, 5.0, -10.0]])
    out = field.accelerations(goal.copy(), np.zeros_like(goal), goal, params)
    np.testing.assert_array_equal(out.accel_mps2, 0.0)
    np.testing.assert_array_equal(out.accel_raw_mps2, 0.0)


def test_goal_inside_influence_zone_has_zero_command_with_the_factor_only():
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, -10.0]], [1.0]))
    goal = np.array([[2.0, 0.0, -10.0]])  # clearance 1 m < rho0
    for name in ("improved", "gaussian"):
        out = field.accelerations(goal, np.zeros((1, 3)), goal, VARIANT_PARAMS[name], obstacles)
        np.testing.assert_array_equal(out.accel_mps2, 0.0)
    out = field.accelerations(goal, np.zeros((1, 3)), goal, VARIANT_PARAMS["traditional"], obstacles)
    assert out.accel_mps2[0, 0] > 0, "traditional APF pushes the vehicle off its goal"


def _valid_inputs() -> dict[str, object]:
    return {"pos_m": np.zeros((2, 3)), "vel_mps": np.zeros((2, 3)), "goal_m": np.ones((2, 3)),
            "others_m": np.array([[5.0, 0.0, 0.0]]), "threats": Spheres([[0.0, 3.0, 0.0]], [0.5])}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("name", ["pos_m", "vel_mps", "goal_m", "others_m", "threats", "threat_radius"])
def test_non_finite_inputs_rejected(name, bad):
    kw = _valid_inputs()
    if name == "threats":
        kw["threats"] = Spheres([[0.0, bad, 0.0]], [0.5])
    elif name == "threat_radius":
        kw["threats"] = Spheres([[0.0, 3.0, 0.0]], [bad])
    else:
        arr = np.array(kw[name], dtype=float)
        arr[0, 1] = bad
        kw[name] = arr
    with pytest.raises(ValueError, match="NaN or infinite"):
        field.accelerations(kw["pos_m"], kw["vel_mps"], kw["goal_m"], ApfParams(), threats=kw["threats"],
                            others_m=kw["others_m"])


@pytest.mark.parametrize("name,value", [
    ("vel_mps", np.zeros((3, 3))),          # row count differs
    ("goal_m", np.zeros((1, 3))),           # no broadcasting of a single goal
    ("pos_m", np.zeros((3, 2))),            # 6 numbers, but not (N,3): must not be reshaped to (2,3)
    ("vel_mps", np.zeros(6)),
    ("goal_m", np.zeros((2, 3, 1))),
    ("others_m", np.zeros((2, 2))),
], ids=["vel_rows", "goal_rows", "pos_3x2", "vel_flat6", "goal_3d", "others_2cols"])
def test_mismatched_shapes_rejected(name, value):
    kw = _valid_inputs()
    kw[name] = value
    with pytest.raises(ValueError):
        field.accelerations(kw["pos_m"], kw["vel_mps"], kw["goal_m"], ApfParams(), others_m=kw["others_m"])


def test_single_vector_and_empty_neighbours_accepted():
    params = ApfParams()
    a = field.accelerations([0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, 0.0, 0.0], params, others_m=np.zeros((0, 3)))
    b = field.accelerations(np.zeros((1, 3)), np.zeros((1, 3)), [[1.0, 0.0, 0.0]], params)
    np.testing.assert_array_equal(a.accel_mps2, b.accel_mps2)
    assert a.accel_mps2.shape == (1, 3)


@pytest.mark.parametrize("rng_m", [None, 5.0], ids=["range_rho0", "range_5m"])
@pytest.mark.parametrize("include_self", [False, True])
def test_node_path_matches_cluster_path(rng_m, include_self, rng):
    params = ApfParams(interaction_range_m=rng_m)
    obstacles = ObstacleSet(spheres=Spheres([[2.0, 2.0, -10.0]], [0.7]), cylinders=CYL)
    threats = Spheres([[0.0, 3.0, -10.0]], [0.5])
    pos = np.array([[0.0, 0.0, -10.0], [1.2, 0.4, -10.1], [0.5, 1.5, -9.6], [1.8, -1.0, -10.3],
                    [6.0, 0.0, -10.0], [1.5, 0.8, -6.2]])
    vel = rng.normal(size=pos.shape)
    goal = pos + rng.normal(size=pos.shape) * 5
    cluster = field.accelerations(pos, vel, goal, params, obstacles, threats)
    assert np.count_nonzero(np.linalg.norm(cluster.interaction, axis=1)) >= 4
    for i in range(len(pos)):
        others = pos if include_self else np.delete(pos, i, axis=0)
        node = field.accelerations(pos[i], vel[i], goal[i], params, obstacles, threats, others_m=others)
        for comp in ("attraction", "repulsion_obstacles", "repulsion_threats", "interaction", "friction",
                     "accel_raw_mps2", "accel_mps2"):
            np.testing.assert_allclose(getattr(node, comp)[0], getattr(cluster, comp)[i], rtol=1e-12,
                                       atol=1e-12, err_msg=f"vehicle {i}, {comp}")


def test_threat_factor_switch():
    pos, goal = np.array([[0.0, 0.0, 0.0]]), np.array([[0.3, 0.0, 0.0]])
    threats = Spheres([[-1.5, 0.0, 0.0]], [0.5])
    on = field.accelerations(pos, np.zeros((1, 3)), goal, ApfParams(goal_factor_on_threats=True), threats=threats)
    off = field.accelerations(pos, np.zeros((1, 3)), goal, ApfParams(goal_factor_on_threats=False), threats=threats)
    rho = np.array([[1.0]])
    n = np.array([[[1.0, 0.0, 0.0]]])
    np.testing.assert_allclose(off.repulsion_threats, field.repulsion_force(pos, goal, rho, n, ApfParams(),
                                                                            apply_factor=False))
    assert np.linalg.norm(on.repulsion_threats) < np.linalg.norm(off.repulsion_threats)


# ------------------------------------------------------------------------------ the variant registry


@pytest.mark.parametrize("variant", variant_names())
def test_every_registered_variant_is_a_factor_with_its_gradient(variant, fd_gradient, rng):
    """The contract a new entry of goal_factors.GOAL_FACTORS must meet: a factor in [0, 1] whose gradient
    is the finite-difference one, so the improved repulsion stays the negative gradient of its potential."""
    params = ApfParams(variant=variant)
    e = np.vstack([rng.normal(size=(8, 3)) * s for s in (0.05, 1.0, 5.0)])
    p, grad = field.goal_factor(e, params)
    assert p.shape == (len(e),) and grad.shape == e.shape
    assert np.all((p >= 0) & (p <= 1))
    fd = fd_gradient(lambda x: field.goal_factor(x, params)[0].sum(), e, h=1e-5)
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]))
    dirs = rng.normal(size=(6, 3))
    pos = dirs / np.linalg.norm(dirs, axis=1, keepdims=True) * 1.8
    goal = pos + rng.normal(size=(6, 3)) * 2.0
    potential, force = _rep_pair(obstacles, goal, params)
    _assert_is_neg_gradient(force(pos), fd_gradient(potential, pos))


def test_a_variant_is_one_registry_entry(monkeypatch):
    """Adding a variant: one function in goal_factors.GOAL_FACTORS; ApfParams, the field and the scenario
    schema take it from there."""
    def half(error_m, params):
        return np.full(len(error_m), 0.5), np.zeros_like(error_m)

    monkeypatch.setitem(GOAL_FACTORS, "half", half)
    assert "half" in variant_names()
    p = ApfParams(variant="half")
    obstacles = ObstacleSet(spheres=Spheres([[0.0, 0.0, 0.0]], [1.0]))
    pos, goal = np.array([[1.5, 0.0, 0.0]]), np.array([[9.0, 0.0, 0.0]])
    rho, normal = sphere_clearance(pos, obstacles.spheres)
    np.testing.assert_allclose(field.repulsion_force(pos, goal, rho, normal, p),
                               0.5 * field.repulsion_force(pos, goal, rho, normal, p, apply_factor=False))
    data = {"name": "u", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -10]}], "params": {"variant": "half"},
            "formations": {"a": {"shape": "explicit", "slots_ned_m": [[5, 0, -10]]}}, "schedule": [{"formation": "a"}]}
    assert parse_scenario(data).params.variant == "half"
    monkeypatch.delitem(GOAL_FACTORS, "half")
    with pytest.raises(ScenarioError, match=r"params.variant: Input should be 'improved', 'traditional' or 'gaussian'"):
        parse_scenario(data)

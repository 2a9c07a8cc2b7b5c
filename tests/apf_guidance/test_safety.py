"""The safety layer (apf_guidance.safety): barrier math, the small QP, the fallback, input rejection, batch vs
single vehicle, threat tubes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize

from apf_guidance.obstacles import ObstacleSet, Spheres
from apf_guidance.params import ApfParams
from apf_guidance.safety import SafetyParams, barrier_row, safe_accelerations, solve_qp

P = ApfParams()
SP = SafetyParams()


def _check_rows(out, tol=1e-7):
    """Every barrier row of a vehicle that was not flagged infeasible holds for the command."""
    a = out.accel_mps2[out.barrier_owner]
    ok = ~out.infeasible[out.barrier_owner]
    lhs = np.einsum("ij,ij->i", out.barrier_g, a)
    assert np.all(lhs[ok] <= out.barrier_b[ok] + tol * (1 + np.abs(out.barrier_b[ok])))


def test_nominal_unchanged_when_already_safe():
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 30.0, -10.0], [30.0, 0.0, -10.0]])
    vel = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.5, 0.0]])
    nom = np.array([[2.0, 1.0, 0.0], [0.0, -3.0, 0.5], [-1.0, 0.0, 0.0]])
    out = safe_accelerations(pos, vel, nom, P, SP)
    np.testing.assert_array_equal(out.accel_mps2, nom)
    assert not out.modified.any() and not out.infeasible.any() and out.active.sum() == 0


def test_head_on_pair_constraint_holds_after_filter():
    pos = np.array([[0.0, 0.0, -10.0], [1.5, 0.05, -10.0]])
    vel = np.array([[1.5, 0.0, 0.0], [-1.5, 0.0, 0.0]])
    nom = np.array([[9.0, 0.0, 0.0], [-9.0, 0.0, 0.0]])       # the APF pushing them together
    out = safe_accelerations(pos, vel, nom, P, SP)
    assert out.active.sum() == 2 and out.modified.all() and not out.infeasible.any()
    _check_rows(out)
    # both brake (reciprocal halves): each one's acceleration points away from the other
    assert out.accel_mps2[0, 0] < 0 < out.accel_mps2[1, 0]
    assert np.all(np.linalg.norm(out.accel_mps2, axis=1) <= P.a_max_mps2 * (1 + 1e-12))


def test_barrier_derivative_matches_finite_difference(rng):
    """The linear constraint is hdot + kappa h >= 0 with hdot = n.a_rel + curvature + A rho_dot/sqrt(...):
    compare the G a - b form with a finite difference of h along the double-integrator motion."""
    a_brake, d_margin = 7.0, 1.0
    for _ in range(20):
        p = rng.normal(0, 3, 3) + [4, 0, 0]
        v, a = rng.normal(0, 1.5, 3), rng.normal(0, 3, 3)

        def h_of(p_, v_):
            d = np.linalg.norm(p_)
            return np.sqrt(2 * a_brake * (d - d_margin)) + p_ @ v_ / d

        if np.linalg.norm(p) < d_margin + 0.5:
            continue
        eps = 1e-6
        hdot_fd = (h_of(p + v * eps + 0.5 * a * eps**2, v + a * eps) - h_of(p, v)) / eps
        d = np.linalg.norm(p)
        n = p / d
        rdot = n @ v
        curv = (v @ v - rdot**2) / d
        g, b, h = barrier_row(n[None], np.array([d]), np.array([rdot]), np.array([curv]), d_margin, 0.6,
                              a_brake, 0.0, 1.0, a_brake)         # kappa = 0: G a <= b  <=>  hdot >= 0
        np.testing.assert_allclose(h[0], h_of(p, v), rtol=1e-12)
        hdot_form = -(g[0] @ a - b[0])                          # = n.a + curvature + A rdot/sqrt(..)
        np.testing.assert_allclose(hdot_form, hdot_fd, rtol=1e-4, atol=1e-4)


def test_single_constraint_closed_form_matches_qp():
    rng = np.random.default_rng(3)
    for _ in range(50):
        g = rng.normal(size=3)
        b = rng.normal()
        a_nom = rng.normal(size=3) * 3
        a, ok = solve_qp(a_nom[None], g[None, None], np.array([[b]]), 1e6)   # ball far away
        expect = a_nom - g * max(0.0, g @ a_nom - b) / (g @ g)
        assert ok[0]
        np.testing.assert_allclose(a[0], expect, atol=1e-9)


def test_qp_against_scipy_slsqp():
    rng = np.random.default_rng(7)
    m, k, a_max = 60, 4, 9.8
    g = rng.normal(size=(m, k, 3))
    b = rng.normal(size=(m, k)) * 2
    a_nom = rng.normal(size=(m, 3)) * 5
    a, ok = solve_qp(a_nom, g, b, a_max)
    for i in range(m):
        cons = [{"type": "ineq", "fun": lambda x, i=i, j=j: b[i, j] - g[i, j] @ x} for j in range(k)]
        cons.append({"type": "ineq", "fun": lambda x: a_max**2 - x @ x})
        r = minimize(lambda x, i=i: np.sum((x - a_nom[i]) ** 2), np.zeros(3), constraints=cons, method="SLSQP",
                     options={"ftol": 1e-12, "maxiter": 300})
        feasible_ref = all(c["fun"](r.x) >= -1e-6 for c in cons)
        assert ok[i] == feasible_ref, i
        if ok[i]:
            assert np.all(g[i] @ a[i] <= b[i] + 1e-8) and a[i] @ a[i] <= a_max**2 * (1 + 1e-8)
            np.testing.assert_allclose(a[i], r.x, atol=1e-4)


def test_infeasible_falls_back_to_bounded_braking_and_is_reported():
    # a UAV squeezed between two fast neighbours closing from both sides, already inside the margin
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 0.8, -10.0], [0.0, -0.8, -10.0]])
    vel = np.array([[0.0, 0.0, 0.0], [0.0, -2.0, 0.0], [0.0, 2.0, 0.0]])
    nom = np.zeros((3, 3))
    p = P.with_(a_max_mps2=3.0)
    out = safe_accelerations(pos, vel, nom, p, SP)
    assert out.infeasible.any() and out.infeasible_count >= 1
    assert np.all(np.isfinite(out.accel_mps2))
    assert np.all(np.linalg.norm(out.accel_mps2, axis=1) <= p.a_max_mps2 * (1 + 1e-9))
    # the outer two brake away from the middle one (as hard as allowed), not towards it
    assert out.accel_mps2[1, 1] > 0.5 * p.a_max_mps2 and out.accel_mps2[2, 1] < -0.5 * p.a_max_mps2


@pytest.mark.parametrize("bad", [np.nan, np.inf, 1e3], ids=["nan", "inf", "absurd"])
def test_bad_neighbour_velocity_is_rejected_before_use(bad):
    own_p, own_v, nom = np.array([[0.0, 0.0, -10.0]]), np.array([[1.0, 0.0, 0.0]]), np.array([[3.0, 0.0, 0.0]])
    others = np.array([[2.5, 0.0, -10.0], [0.0, 9.0, -10.0]])
    vel_bad = np.array([[bad, 0.0, 0.0], [0.0, -1.0, 0.0]])
    vel_zero = np.array([[0.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    out = safe_accelerations(own_p, own_v, nom, P, SP, others_m=others, others_vel_mps=vel_bad)
    ref = safe_accelerations(own_p, own_v, nom, P, SP, others_m=others, others_vel_mps=vel_zero)
    assert out.rejected_neighbours == 1 and ref.rejected_neighbours == 0
    np.testing.assert_array_equal(out.accel_mps2, ref.accel_mps2)
    assert np.all(np.isfinite(out.accel_mps2))


def test_bad_tracks_and_own_state():
    own_p, own_v, nom = np.array([[0.0, 0.0, -10.0]]), np.zeros((1, 3)), np.array([[1.0, 0.0, 0.0]])
    out = safe_accelerations(own_p, own_v, nom, P, SP, others_m=np.array([[np.nan, 0.0, -10.0]]),
                             others_vel_mps=np.zeros((1, 3)))
    assert out.rejected_neighbours == 1
    np.testing.assert_array_equal(out.accel_mps2, nom)
    thr = Spheres(np.array([[3.0, 0.0, -10.0]]), np.array([0.5]))
    out = safe_accelerations(own_p, own_v, nom, P, SP, threats=thr, threat_vel_mps=np.array([[np.nan, 0, 0]]))
    assert out.rejected_threats == 1
    assert np.all(np.isfinite(out.accel_mps2))
    with pytest.raises(ValueError, match="NaN"):
        safe_accelerations(np.array([[np.nan, 0, 0]]), own_v, nom, P, SP)


def test_batch_equals_single_vehicle_with_neighbours(rng):
    n = 12
    pos = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-4, 4, n), -10 + rng.uniform(-0.5, 0.5, n)])
    vel = rng.normal(0, 1.0, (n, 3))
    nom = rng.normal(0, 4.0, (n, 3))
    obstacles = ObstacleSet(Spheres(np.array([[0.0, 6.0, -10.0]]), np.array([1.0])))
    thr = Spheres(np.array([[-6.0, 0.0, -10.0]]), np.array([0.5]))
    tv = np.array([[2.5, 0.0, 0.0]])
    fence = (np.array([-8.0, -8.0, -20.0]), np.array([8.0, 8.0, 0.0]))
    batch = safe_accelerations(pos, vel, nom, P, SP, obstacles, thr, tv, fence)
    assert batch.active.sum() > 0, "the test exercises the filter"
    ids = np.arange(n)
    for i in range(n):
        one = safe_accelerations(pos[i], vel[i], nom[i], P, SP, obstacles, thr, tv, fence, others_m=pos,
                                 others_vel_mps=vel, self_ids=[i], others_ids=ids)
        np.testing.assert_allclose(one.accel_mps2[0], batch.accel_mps2[i], atol=1e-9)
        assert one.infeasible[0] == batch.infeasible[i]


def test_obstacle_and_geofence_rows_hold():
    pos = np.array([[0.0, 0.0, -10.0], [0.0, 8.0, -0.9]])
    vel = np.array([[1.9, 0.0, 0.0], [0.0, 0.0, 1.9]])          # towards a sphere; towards the ground
    nom = np.array([[9.0, 0.0, 0.0], [0.0, 0.0, 9.0]])
    obstacles = ObstacleSet(Spheres(np.array([[2.0, 0.0, -10.0]]), np.array([1.0])))
    fence = (np.array([-50.0, -50.0, -40.0]), np.array([50.0, 50.0, 0.0]))
    out = safe_accelerations(pos, vel, nom, P, SP, obstacles, geofence=fence)
    assert out.active.tolist() == [1, 1] and not out.infeasible.any()
    _check_rows(out)
    assert out.accel_mps2[0, 0] < 0 and out.accel_mps2[1, 2] < 0     # brakes


def test_threat_ahead_escapes_sideways_not_ahead():
    """A UAV exactly on the path of a threat faster than v_max: the command has no component along the
    threat's heading and escapes to the right of it (z_down x u: heading west -> north)."""
    pos, vel = np.array([[0.0, 0.0, -10.0]]), np.zeros((1, 3))
    nom = np.array([[0.0, -6.0, 0.0]])                          # APF repulsion: run ahead (west)
    thr = Spheres(np.array([[0.0, 8.0, -10.0]]), np.array([0.5]))
    out = safe_accelerations(pos, vel, nom, P, SP, threats=thr, threat_vel_mps=np.array([[0.0, -4.0, 0.0]]))
    a = out.accel_mps2[0]
    assert a[1] >= -1e-9, "never accelerates ahead of the threat"
    assert a[0] > 0.5 * P.a_max_mps2, "escapes sideways, to the right of the threat's heading"


def test_hard_margin_moves_the_hard_distance_inside_the_margin():
    """A node's tracking margin also moves the hard distance (``hard_margin_m``): 0.5 m beside a threat's
    path (inside its widened margin) the slot's pull back towards the path is allowed without it (the hard
    distance 0.3 m is still ahead) and refused with it (0.8 m: below, so the row pushes out at a_brake)."""
    pos, vel = np.array([[1.0, 0.0, -10.0]]), np.zeros((1, 3))   # 1 m north of the path: 0.5 m to the surface
    nom = np.array([[-3.0, 0.0, 0.0]])                          # the slot's attraction, back to the path
    thr = Spheres(np.array([[0.0, 8.0, -10.0]]), np.array([0.5]))
    tv = np.array([[0.0, -3.0, 0.0]])
    loose = safe_accelerations(pos, vel, nom, P, SafetyParams(threat_margin_m=1.1), threats=thr, threat_vel_mps=tv)
    hard = safe_accelerations(pos, vel, nom, P, SafetyParams(threat_margin_m=1.1, hard_margin_m=0.5), threats=thr,
                              threat_vel_mps=tv)
    assert loose.accel_mps2[0, 0] < 0.0                          # drifts back towards the path
    assert hard.accel_mps2[0, 0] >= SP.braking_fraction * P.a_max_mps2 - 1e-9   # pushed out, away from it
    _check_rows(hard)


@pytest.mark.parametrize("node", [False, True])
def test_pair_filter_by_relative_speed_drops_only_pairs_without_terms(monkeypatch, node):
    """The layer keeps a pair only within base reach or |v_i - v_j| T + 2 D (``safety._veer_reach``). Keeping
    every pair instead gives the same outputs bit for bit: the dropped pairs had no term. Scenes with fast
    convoys (equal velocities, far apart: dropped) and glancing pairs at the edge of the veer's reach (kept)."""
    import apf_guidance.safety as safety_mod

    rng = np.random.default_rng(11)
    p, sp = ApfParams(), SafetyParams()
    for _ in range(20):
        n = 40
        pos = rng.uniform(-25.0, 25.0, (n, 3)) * [1, 1, 0.2] + [0, 0, -10]
        vel = rng.normal(0, rng.uniform(0.2, 2.0), (n, 3))
        vel[:10] = vel[0]                                   # a convoy: relative speed 0
        # a glancing pair near the veer's reach: closest approach just inside T = 4 s, miss just inside 2 D
        along, miss = 2.0 * rng.uniform(3.8, 3.99), rng.uniform(1.5, 1.95)
        pos[10], pos[11] = [0, 0, -10], [along, miss, -10]
        vel[10], vel[11] = [1.0, 0, 0], [-1.0, 0, 0]
        nominal = rng.normal(0, 3.0, (n, 3))
        kw = {}
        if node:
            kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": np.arange(n), "others_ids": np.arange(n)}
        got = safe_accelerations(pos, vel, nominal, p, sp, **kw)
        with monkeypatch.context() as m:
            m.setattr(safety_mod, "_veer_reach", lambda w2, base, sp: np.full(np.shape(w2), np.inf))
            every_pair = safe_accelerations(pos, vel, nominal, p, sp, **kw)
        for k in ("accel_mps2", "nominal_mps2", "active", "min_barrier_mps", "barrier_owner", "barrier_b"):
            np.testing.assert_array_equal(getattr(got, k), getattr(every_pair, k), err_msg=k)

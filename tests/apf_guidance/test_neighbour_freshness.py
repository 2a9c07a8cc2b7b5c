"""Fresh/stale neighbours and the hold for stale ones, on simulated clocks (no sockets, no sleeps)."""

from __future__ import annotations

import numpy as np
import pytest

from apf_guidance.neighbour_freshness import (
    FreshnessParams,
    brake_accelerations,
    extrapolated,
    is_fresh,
    reach_m,
    stale_hold,
    stopping,
)

DT = 0.02        # the node's tick period T
P = FreshnessParams(timeout_s=1.0, v_max_mps=2.0, a_max_mps2=2.0, response_s=DT + 0.5, clearance_m=1.5)


def _ages_at_ticks(rng, duration_s, rate_hz, loss, latency_s, jitter_s):
    """Ages of the newest arrived report at every tick of a simulated clock: reports sent at ``rate_hz``,
    each lost with probability ``loss``, the others delayed by latency +- jitter (uniform)."""
    sent = np.arange(0.0, duration_s, 1.0 / rate_hz)
    kept = sent[rng.random(len(sent)) >= loss]
    arrive = np.sort(kept + latency_s + rng.uniform(-jitter_s, jitter_s, len(kept)))
    ticks = np.arange(arrive[0], duration_s, DT)
    last = arrive[np.searchsorted(arrive, ticks, side="right") - 1]   # the newest report that has arrived
    return ticks - last


def test_loss_and_jitter_of_a_mesh_never_make_a_neighbour_stale():
    rng = np.random.default_rng(7)
    # 2 h of a 10 Hz GLOBAL_POSITION_INT stream with 5 % loss and 50 +- 20 ms delay, ticked at 50 Hz
    ages = _ages_at_ticks(rng, 7200.0, 10.0, 0.05, 0.05, 0.02)
    assert is_fresh(ages, P.timeout_s).all()
    # the worst gap is a few lost reports (0.05^10 per report to reach the 1 s timeout), far from it
    assert ages.max() < 0.6 * P.timeout_s, ages.max()


def test_a_silent_neighbour_goes_stale_after_the_timeout_and_never_heard_is_not_fresh():
    ages = np.array([0.0, 0.99, 1.0, 1.01, 5.0, np.nan])
    assert is_fresh(ages, 1.0).tolist() == [True, True, True, False, False, False]


def test_extrapolation_moves_on_by_velocity_but_no_further_than_the_timeout():
    pos = np.array([[0.0, 0, -5], [10, 0, -5]])
    vel = np.array([[1.0, 2.0, 0], [0, 0, -1]])
    out = extrapolated(pos, vel, np.array([0.5, 3.0]), timeout_s=1.0)
    np.testing.assert_allclose(out, [[0.5, 1.0, -5], [10, 0, -6]])
    np.testing.assert_allclose(extrapolated(pos, vel, np.array([-0.1, 0.0]), 1.0), pos)   # never backwards


def test_near_stale_neighbour_holds_far_one_does_not_and_own_track_is_ignored():
    own = np.array([[0.0, 0, -5], [30.0, 0, -5], [0.0, 0, -5]])
    speed = np.array([2.0, 2.0, 0.0])
    ids = np.array([1, 2, 3])
    # one neighbour (sysid 9) stale for 1.2 s, last heard 3 m from vehicle 1 and 27 m from vehicle 2;
    # vehicle 3's own track (sysid 3, in a shared picture) is stale too: it holds vehicle 1, never vehicle 3
    res = stale_hold(ids, own, speed, np.zeros(3, bool), np.array([9, 3]), np.array([[3.0, 0, -5], [0.0, 0, -5]]),
                     np.array([1.2, 1.2]), P)
    assert res.hold.tolist() == [True, False, True]
    assert res.near.tolist() == [[True, True], [False, False], [True, False]]
    # the threshold is the reach ball at the end of this vehicle's stop: v_max (age + t_stop) + d_stop + clearance
    t_stop, d_stop = stopping(np.array(2.0), P)
    edge = float(reach_m(1.2 + t_stop, 2.0) + d_stop + P.clearance_m)
    inside = stale_hold([1], [[0, 0, 0]], [2.0], [False], [9], [[edge - 0.01, 0, 0]], [1.2], P)
    outside = stale_hold([1], [[0, 0, 0]], [2.0], [False], [9], [[edge + 0.01, 0, 0]], [1.2], P)
    assert inside.hold[0] and not outside.hold[0]
    empty = stale_hold(ids, own, speed, np.zeros(3, bool), np.zeros(0, int), np.zeros((0, 3)), np.zeros(0), P)
    assert empty.hold.shape == (3,) and not empty.hold.any() and empty.near.shape == (3, 0)


def _fly(x0, v0, goal_dir, t_end, heard, p=P):
    """Two vehicles on a line, each with this rule: fly at v_max along ``goal_dir`` unless holding, then
    brake at a_max after ``response_s`` of dead time. ``heard(t)``: whether the vehicles hear each other's
    reports at t. Returns the time series (t, x (2,), v (2,), hold (2,))."""
    x, v = np.array(x0, float), np.array(v0, float)
    last_pos, last_t = x.copy(), np.zeros(2)
    holding = np.zeros(2, bool)
    delay = int(round(p.response_s / DT))
    queue = [np.zeros(2, bool)] * delay
    out = []
    for k in range(int(t_end / DT)):
        t = k * DT
        if heard(t):
            last_pos, last_t = x.copy(), np.full(2, t)
        age = t - last_t
        for i in range(2):
            j = 1 - i
            if is_fresh(age[j:j + 1], p.timeout_s)[0]:
                holding[i] = False
            else:
                holding[i] = stale_hold([i], [[x[i], 0, 0]], [abs(v[i])], [holding[i]], [j], [[last_pos[j], 0, 0]],
                                        [age[j]], p).hold[0]
        queue.append(holding.copy())
        acting = queue.pop(0)
        for i in range(2):
            if acting[i]:
                v[i] = brake_accelerations([[v[i], 0, 0]], p.a_max_mps2, DT)[0, 0] * DT + v[i]
            else:
                v[i] = np.clip(v[i] + goal_dir[i] * p.a_max_mps2 * DT, -p.v_max_mps, p.v_max_mps)
        x = x + v * DT
        out.append((t, x.copy(), v.copy(), holding.copy()))
    return out


def test_two_vehicles_cut_off_head_on_both_stop_clear_of_each_other_and_resume_when_heard():
    # head-on at v_max, 20 m apart; the link between them drops for 5 s at t = 1 s (after it, what keeps
    # them apart is the safety layer, which this line model does not have: the gap is checked until then)
    run = _fly([0.0, 20.0], [2.0, -2.0], [1.0, -1.0], 6.5, heard=lambda t: not 1.0 <= t < 6.0)
    t = np.array([r[0] for r in run])
    gap = np.array([r[1][1] - r[1][0] for r in run])
    assert gap[t <= 6.0].min() >= P.clearance_m, gap.min()
    held = np.array([r[3] for r in run])
    assert held[(t > 4.5) & (t < 6.0)].all(), "both hold for the rest of the partition"
    assert not held[t >= 6.0].any(), "both resume on the first fresh report"
    stopped = np.array([np.abs(r[2]).max() for r in run])[(t > 5.0) & (t < 6.0)]
    assert stopped.max() < 1e-9, "held at zero velocity"
    # the hold never flickered: one start and one end per vehicle
    assert (np.diff(held.astype(int), axis=0) != 0).sum(axis=0).tolist() == [2, 2]


@pytest.mark.parametrize("start_gap_m", [11.0, 12.0, 20.0, 40.0])
def test_a_vehicle_is_at_rest_before_the_reach_ball_of_a_silent_neighbour_can_touch_it(start_gap_m):
    # vehicle 0 flies at v_max towards where vehicle 1 was last heard; vehicle 1 goes silent at t = 0 and
    # flies straight at vehicle 0 at v_max for ever (it breaks the protocol: the worst the ball allows).
    # The guarantee starts when the neighbour goes stale: vehicle 0 must then be outside the hold distance
    # (closer, the neighbour could have closed in unseen during its fresh window: docs/science.md)
    t_stop, d_stop = stopping(np.array(P.v_max_mps), P)
    onset = start_gap_m - P.v_max_mps * P.timeout_s
    assert onset > reach_m(P.timeout_s + t_stop, P.v_max_mps) + d_stop + P.clearance_m
    x0, xn = 0.0, start_gap_m
    v0, holding = P.v_max_mps, False
    delay = [False] * int(round(P.response_s / DT))
    for k in range(int(30.0 / DT)):
        t = k * DT
        if t > P.timeout_s:      # stale: may it hold?
            holding = bool(stale_hold([1], [[x0, 0, 0]], [v0], [holding], [2], [[start_gap_m, 0, 0]], [t], P).hold[0])
        delay.append(holding)
        if delay.pop(0):
            v0 = max(0.0, v0 - P.a_max_mps2 * DT)
        x0 += v0 * DT
        xn -= P.v_max_mps * DT
        if v0 == 0.0:
            break
        assert xn - x0 > 0.0, "met the neighbour while still moving"
    assert v0 == 0.0, "never stopped"
    assert xn - x0 >= P.clearance_m - P.v_max_mps * DT, (t, xn - x0)


def test_brake_is_at_most_a_max_and_stops_within_one_tick_when_slow():
    v = np.array([[2.0, 0, 0], [0.01, 0.0, 0.0], [0.0, 0.0, 0.0], [1.0, -1.0, 0.5]])
    a = brake_accelerations(v, 2.0, DT)
    assert np.all(np.linalg.norm(a, axis=1) <= 2.0 + 1e-12)
    np.testing.assert_allclose(v[1] + a[1] * DT, 0.0, atol=1e-15)
    np.testing.assert_allclose(a[2], 0.0)
    np.testing.assert_allclose(np.cross(a[3], v[3]), 0.0, atol=1e-12)     # straight against the velocity
    assert np.dot(a[3], v[3]) < 0


@pytest.mark.parametrize("field,value", [("timeout_s", 0.0), ("v_max_mps", float("nan")), ("a_max_mps2", -1.0),
                                         ("response_s", -0.1), ("clearance_m", float("inf"))])
def test_params_are_checked(field, value):
    kw = dict(timeout_s=1.0, v_max_mps=2.0, a_max_mps2=2.0, response_s=0.5, clearance_m=1.0)
    kw[field] = value
    with pytest.raises(ValueError, match=field):
        FreshnessParams(**kw)

"""Stale formation neighbours in the node: the picture keeps them, the tick holds near them, the node says so.

World and tick on simulated clocks; the node end to end against the fake autopilot, with a fake neighbour
whose GLOBAL_POSITION_INT stream loses 5 % and jitters 50 +- 20 ms, then falls silent for 5 s.
"""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from apf_guidance.frames import GeoOrigin, ned_to_geodetic
from apf_guidance.neighbour_freshness import FreshnessParams
from apf_guidance.node.config import GuidanceSection
from apf_guidance.node.link import make_mav
from apf_guidance.node.tick import TickSetup, barrier_params, compute, hold_for_stale, tick_setup
from apf_guidance.node.world import SwarmFrame, SwarmSnapshot, Traffic
from apf_guidance.obstacles import ObstacleSet, Spheres
from apf_guidance.params import ApfParams
from apf_guidance.safety import SafetyParams
from apf_guidance.scenario import Geofence

from .conftest import one_vehicle_scenario

HOME = GeoOrigin(47.397742, 8.545594, 488.0)
P = ApfParams()
FENCE = Geofence(np.array([-10.0, -10, -20]), np.array([20.0, 20, 0]))
STALE = FreshnessParams(timeout_s=1.0, v_max_mps=P.v_max_mps, a_max_mps2=P.a_max_mps2, response_s=0.52,
                        clearance_m=1.0)


def _gpi(ned):
    lat, lon, alt = ned_to_geodetic(np.array([ned], float), HOME)
    return int(lat[0] * 1e7), int(lon[0] * 1e7), int(alt[0] * 1000)


# ------------------------------------------------------------------------------------------ the picture


def test_formation_members_go_stale_and_stay_other_sysids_are_dropped():
    tr = Traffic(SwarmFrame(HOME), neighbour_timeout_s=1.0, threat_timeout_s=3.0, members=frozenset({3, 5}))
    assert len(tr.snapshot(10.0).stale_ids) == 0            # never heard: not a neighbour, not stale
    assert tr.update_neighbour(5, *_gpi([10, 0, -5]), 100, 0, 0, now_s=10.0)     # member, 1 m/s north
    assert tr.update_neighbour(9, *_gpi([0, 10, -5]), 0, 0, 0, now_s=10.0)       # not in the formation
    snap = tr.snapshot(10.9)
    assert snap.neighbour_ids.tolist() == [5, 9] and len(snap.stale_ids) == 0
    np.testing.assert_allclose(snap.neighbour_pos_ned_m[0], [10.9, 0, -5], atol=0.02)   # moved on 0.9 s
    snap = tr.snapshot(12.0)
    assert len(snap.neighbour_ids) == 0
    assert snap.stale_ids.tolist() == [5]                                         # a member: stale, kept
    np.testing.assert_allclose(snap.stale_pos_ned_m[0], [10, 0, -5], atol=0.02)   # where it was last heard
    assert snap.stale_age_s.tolist() == pytest.approx([2.0])
    assert [tr.key for _, tr in tr.prune(12.0)] == [9] and list(tr.neighbours) == [5]
    assert tr.update_neighbour(5, *_gpi([11, 0, -5]), 0, 0, 0, now_s=12.5)       # heard again: fresh
    snap = tr.snapshot(12.5)
    assert snap.neighbour_ids.tolist() == [5] and len(snap.stale_ids) == 0


# ------------------------------------------------------------------------------------------ the tick


def _setup(mode="velocity", safe=False):
    p = P.with_(method="safe") if safe else P
    return TickSetup(p, ObstacleSet(), FENCE, 0.5, mode, True, barrier_params(2.5, 0.5, p.body_size_m, p.v_max_mps),
                     0.5, safety=SafetyParams(pair_distance_m=1.5) if safe else None, stale=STALE)


def _snap(stale_pos, age, fresh=()):
    k = len(fresh)
    return SwarmSnapshot(5.0, np.arange(10, 10 + k, dtype=np.int64), np.array(fresh, float).reshape(k, 3),
                         np.zeros((k, 3)), Spheres(), np.zeros((0, 3)), np.array([7]), np.array([stale_pos], float),
                         np.array([age]))


def _tick(setup, snap, holding=False, ref=None, dt=None):
    ids, pos = np.array([1, 2]), np.array([[0.0, 0, -5], [0.0, 15, -5]])
    vel, goal = np.array([[1.5, 0, 0], [1.5, 0, 0]]), np.array([[10.0, 0, -5], [10.0, 15, -5]])
    res = compute(ids, pos, vel, goal, setup, snap, ref, dt)
    return res, hold_for_stale(res, ids, pos, vel, setup, snap, np.array([holding, False]), ref, dt)


@pytest.mark.parametrize("mode", ["velocity", "accel", "velaccel"])
def test_the_row_near_a_stale_neighbour_brakes_the_far_one_flies_the_field(mode):
    before, res = _tick(_setup(mode), _snap([3.0, 1.0, -5], age=1.2))
    assert res.stale_hold.tolist() == [True, False] and res.stale_ids.tolist() == [7]
    a = res.accel_ned_mps2[0]
    assert np.linalg.norm(a) == pytest.approx(P.a_max_mps2) and a[0] < 0        # full brake against v
    np.testing.assert_array_equal(res.accel_ned_mps2[1], before.accel_ned_mps2[1])
    if mode != "accel":
        np.testing.assert_array_equal(res.vel_target_ned_mps[0], 0.0)          # hold: velocity target zero
        np.testing.assert_array_equal(res.vel_target_ned_mps[1], before.vel_target_ned_mps[1])


def test_no_stale_neighbour_leaves_the_tick_untouched():
    snap = SwarmSnapshot(5.0, np.array([7]), np.array([[3.0, 1, -5]]), np.zeros((1, 3)), Spheres(), np.zeros((0, 3)))
    before, res = _tick(_setup(), snap)
    assert res is before


def test_method_safe_ramps_the_reference_down_at_a_max_and_keeps_the_layer():
    setup = _setup(safe=True)
    ref, dt = np.array([[1.5, 0, 0], [1.5, 0, 0]]), np.array([0.02, 0.02])
    _, res = _tick(setup, _snap([3.0, 1.0, -5], age=1.2), ref=ref, dt=dt)
    # the reference falls by a_max dt (within the layer's velocity ball), never jumps to zero
    np.testing.assert_allclose(res.vel_target_ned_mps[0], [1.5 - P.a_max_mps2 * 0.02, 0, 0], atol=1e-9)
    # a fresh neighbour right ahead: the layer still shapes the brake (here it veers right, as its
    # right-hand rule does), within a_max, and the reference still slows down
    _, crowded = _tick(setup, _snap([3.0, 1.0, -5], age=1.2, fresh=[[1.6, 0, -5]]), ref=ref, dt=dt)
    assert crowded.stale_hold[0]
    assert abs(crowded.accel_ned_mps2[0, 1]) > 0.1 and np.linalg.norm(crowded.accel_ned_mps2[0]) <= P.a_max_mps2 + 1e-9
    assert np.linalg.norm(crowded.vel_target_ned_mps[0]) < 1.5


def test_a_hold_lasts_while_the_neighbour_is_stale_even_once_stopped():
    # stopped (speed 0) the plain test would let go at 4 m; the hold keeps to the worst case (v_max)
    setup = _setup()
    ids, pos, vel = np.array([1]), np.array([[0.0, 0, -5]]), np.zeros((1, 3))
    snap = SwarmSnapshot(5.0, np.zeros(0, np.int64), np.zeros((0, 3)), np.zeros((0, 3)), Spheres(), np.zeros((0, 3)),
                         np.array([7]), np.array([[6.0, 0, -5]]), np.array([1.2]))
    res = compute(ids, pos, vel, pos + [5, 0, 0], setup, snap)
    assert not hold_for_stale(res, ids, pos, vel, setup, snap, np.array([False])).stale_hold[0]
    assert hold_for_stale(res, ids, pos, vel, setup, snap, np.array([True])).stale_hold[0]


def test_tick_setup_takes_the_timeout_from_the_config_and_the_pair_distance_of_the_layer():
    sc = one_vehicle_scenario(params={"method": "safe"})
    cfg = GuidanceSection(neighbour_timeout_s=0.8, tracking_margin_m=0.5)
    st = tick_setup(sc.params, sc, cfg).stale
    assert st.timeout_s == 0.8 and st.v_max_mps == sc.params.v_max_mps
    assert st.clearance_m == pytest.approx(sc.safety.pair_distance_m + 0.5)
    assert st.response_s == pytest.approx(sc.params.dt_s + cfg.velocity_response_s)
    with pytest.raises(ValueError):
        GuidanceSection(neighbour_timeout_s=0)


# ------------------------------------------------------------------------------------------ the node


def _two_vehicle_scenario():
    # vehicle 3 (the node) flies 12 m north past vehicle 4 (a fake neighbour hovering 2.5 m east of its path)
    return one_vehicle_scenario(
        vehicles=[{"sysid": 3, "start_ned_m": [0, 0, -5]}, {"sysid": 4, "start_ned_m": [6, 2.5, -5]}],
        formations={"a": {"shape": "explicit", "slots_ned_m": [[12, 0, -5], [6, 2.5, -5]]}},
        geofence={"min_ned_m": [-10, -10, -20], "max_ned_m": [20, 20, 0]})


async def _fly(node, ap, link, sim_s, heard, rng, dt=0.02, loss=0.05, latency_s=0.05, jitter_s=0.02):
    """Step the fake autopilot; the neighbour (sysid 4, at its slot) sends GLOBAL_POSITION_INT at 10 Hz
    while ``heard(t)``, each lost with ``loss`` or delivered latency +- jitter later (autopilot time)."""
    mav4, parser = make_mav(4, 1), make_mav(255, 0)
    lat, lon, alt = _gpi([6, 2.5, -5])
    queue: list[tuple[float, object]] = []
    speeds = []
    for k in range(int(round(sim_s / dt))):
        ap.step(dt)
        t = ap.t
        if k % 5 == 0 and heard(t) and rng.random() >= loss:
            msg = mav4.global_position_int_encode(int(t * 1000), lat, lon, alt, 5000, 0, 0, 0, 0)
            queue.append((t + latency_s + rng.uniform(-jitter_s, jitter_s), msg))
        for item in [q for q in queue if q[0] <= t]:
            queue.remove(item)
            for m in parser.parse_buffer(item[1].pack(mav4)) or []:
                link.on_message(m, ap.wall_s, ("127.0.0.1", 2))
        speeds.append((t, float(np.linalg.norm(ap.vel)), ap.pos.copy(), node.holding_stale))
        await asyncio.sleep(dt / ap.speedup)
    return speeds


@pytest.mark.timeout(60)
async def test_node_never_holds_under_loss_and_jitter_then_holds_while_a_neighbour_is_silent(make_node):
    sc = _two_vehicle_scenario()
    node, ap, link = make_node("px4", arm=True, scenario=sc, cfg=GuidanceSection.model_validate(sc.guidance))
    rng = np.random.default_rng(3)
    await node.start()
    # take-off and the first metres north, the neighbour heard through a lossy, jittery mesh
    run = await _fly(node, ap, link, 13.0, lambda t: True, rng)
    assert node.stats.stale_holds == 0 and node.stats.neighbours_stale == 0, node.events
    assert run[-1][1] > 0.3, "flying north when the neighbour falls silent"
    t_mute = ap.t
    run += await _fly(node, ap, link, 5.0, lambda t: False, rng)                  # 5 s of silence
    run += await _fly(node, ap, link, 10.0, lambda t: True, rng)                  # heard again
    t = np.array([r[0] for r in run])
    speed = np.array([r[1] for r in run])
    held = np.array([r[3] for r in run])
    silent = (t > t_mute) & (t < t_mute + 5.0)
    # stale 1 s after the last report arrived (up to a report period + jitter before the silence began),
    # then the node brakes and holds at zero until it hears the neighbour again
    onset = t[held][0]
    assert 0.8 < onset - t_mute <= 1.02, onset - t_mute
    assert held[(t > onset) & (t < t_mute + 5.0)].all()
    assert speed[silent & (t > onset + 2.0)].max() < 0.05
    assert not held[t > t_mute + 5.3].any(), "resumed when heard again"
    stale = [text for _, kind, text in node.events if kind == "stale" and "neighbour(s) 4" in text]
    resumed = [text for _, kind, text in node.events if kind == "resume" and "neighbours heard again" in text]
    assert len(stale) == 1 and len(resumed) == 1, node.events
    held_s = t[held][-1] - onset
    assert node.stats.stale_holds == 1 and node.stats.hold_stale_s == pytest.approx(held_s, abs=0.05)
    assert 4.0 < held_s < 4.4                     # 5 s of silence less the 1 s timeout, plus the first report's delay
    assert "stale_holds=1 " in node.stats.line(3) and f"hold_stale_s={node.stats.hold_stale_s:.1f}" in node.stats.line(3)
    gap = min(float(np.linalg.norm(r[2] - [6, 2.5, -5])) for r in run)
    assert gap > 1.5, gap
    assert np.linalg.norm(ap.pos - [12, 0, -5]) < 1.0, ap.pos                     # and flew on to its slot
    await node.close()

"""The world picture with explicit autopilot times: the clock's rate and delay estimate, the swarm snapshot
(positions with velocities), pruning, and who decodes the swarm traffic."""

import numpy as np
import pytest

from apf_guidance.frames import GeoOrigin, ned_to_geodetic
from apf_guidance.node.world import AutopilotClock, OwnPicture, SwarmFrame, SwarmRole, Traffic, swarm_roles

HOME = GeoOrigin(47.397742, 8.545594, 488.0)


def test_clock_rate_follows_a_speedup_and_now_extrapolates():
    c = AutopilotClock()
    assert c.now(5.0) is None
    for k in range(30):
        c.update(1.0 + 0.5 * k, 10.0 + 0.05 * k)      # 10 autopilot s per wall s
    assert c.rate == pytest.approx(10.0, rel=1e-6)
    assert c.now(c.wall_s + 0.1) == pytest.approx(c.boot_s + 1.0)


def test_clock_delay_is_measured_against_the_least_delayed_sample():
    c = AutopilotClock()
    for k in range(200):                       # 4 s on time: the rate's baseline has settled
        c.update(1.0 + 0.02 * k, 100.0 + 0.02 * k)
    assert c.settled and c.delay_s == pytest.approx(0.0, abs=1e-9)
    # the next sample arrives 0.1 s late; one that arrives early becomes the new reference
    assert c.delay_of(5.0, 104.10) == pytest.approx(0.1)
    c.update(5.0, 104.10)
    assert c.delay_s == pytest.approx(0.1, abs=2e-3)
    c.update(5.12, 104.12)                     # on time again
    assert c.delay_s == pytest.approx(0.0, abs=0.01)
    c.update(5.20, 104.18)                     # 20 ms earlier than the reference predicts: the new reference
    assert c.delay_s == 0.0 and c.delay_of(5.22, 104.20) == pytest.approx(0.0, abs=5e-3)


def test_a_start_up_burst_of_queued_samples_does_not_bias_the_rate():
    """The first samples queued while the node started (150 ms late) at a speed-up of 0.5: once settled, on-time
    samples read as on time (a biased rate read tens of ms of false delay and refused a node's start)."""
    rng = np.random.default_rng(0)
    c = AutopilotClock()
    worst = 0.0
    for k in range(1500):
        boot = 1.0 + 0.02 * k
        c.update(boot, 100.0 + boot / 0.5 + rng.exponential(0.003) + (0.15 if k < 8 else 0.0))
        if c.settled:
            worst = max(worst, c.delay_s)
    assert c.settled and c.rate == pytest.approx(0.5, rel=1e-3)
    assert worst < 0.02                        # the arrival jitter (exp 3 ms wall = 1.5 ms autopilot), not 60 ms


def test_clock_reboot_resets_the_estimates():
    c = AutopilotClock()
    for k in range(20):
        c.update(100.0 + 0.02 * k, 0.02 * k)
    c.update(0.5, 1.0)                         # time_boot jumped back: a reboot
    assert c.rate == 1.0 and c.delay_s == 0.0


def test_own_picture_rejects_nan_duplicates_and_waits_for_the_origin():
    own = OwnPicture(SwarmFrame(HOME))
    assert own.update(1000, 1, 2, -3, 0, 0, 0, 1.0) is None and own.rejected == 0   # no origin yet
    own.set_origin(int(HOME.lat_deg * 1e7), int(HOME.lon_deg * 1e7), int(HOME.alt_m * 1e3))
    st = own.update(1020, 1, 2, -3, 0.5, 0, 0, 1.02)
    assert st is not None and st.t_s == pytest.approx(1.02)
    np.testing.assert_allclose(st.pos_ned_m, [1, 2, -3], atol=0.02)
    assert own.update(1020, 1, 2, -3, 0, 0, 0, 1.03) is None          # duplicate stamp
    assert own.update(1040, np.nan, 2, -3, 0, 0, 0, 1.04) is None      # NaN
    assert own.rejected == 2
    assert own.age_s(1.12) == pytest.approx(0.1)


def _gpi(frame_home, ned):
    lat, lon, alt = ned_to_geodetic(np.array([ned], float), frame_home)
    return int(lat[0] * 1e7), int(lon[0] * 1e7), int(alt[0] * 1000)


def test_snapshot_keeps_velocities_beside_positions_and_prunes_by_age():
    tr = Traffic(SwarmFrame(HOME), neighbour_timeout_s=2.0, threat_timeout_s=3.0, threat_radii_m={"t1": 1.5})
    assert tr.update_neighbour(5, *_gpi(HOME, [10, 0, -5]), 100, -200, 50, now_s=10.0)
    assert tr.update_threat(0xABC, "t1", *_gpi(HOME, [0, 20, -5]), 9000, 300, 100, 1 | 2 | 4 | 8 | 128, now_s=10.0)
    assert not tr.update_threat(0xABD, "x", 0, 0, 0, 0, 0, 0, 1, now_s=10.0)    # no altitude flag: rejected
    snap = tr.snapshot(10.5, extrapolate=True)
    assert snap.neighbour_ids.tolist() == [5]
    np.testing.assert_allclose(snap.neighbour_vel_ned_mps[0], [1.0, -2.0, 0.5])
    np.testing.assert_allclose(snap.neighbour_pos_ned_m[0], [10.5, -1.0, -4.75], atol=0.02)   # moved on 0.5 s
    np.testing.assert_allclose(snap.threat_vel_ned_mps[0], [0.0, 3.0, -1.0], atol=1e-9)     # heading 90 deg, up 1
    assert snap.threats.radii_m.tolist() == [1.5]
    assert tr.snapshot(10.5, True) is snap                                      # shared per instant
    assert not snap.neighbour_pos_ned_m.flags.writeable
    dropped = tr.prune(12.5)
    assert [k for k, _ in dropped] == ["neighbour"] and len(tr.threats) == 1
    assert len(tr.snapshot(12.5).neighbour_ids) == 0


def test_roles_one_node_decodes_the_swarm():
    roles = swarm_roles([4, 5, 6])
    assert [r.owner for r, _, _ in roles] == [True, False, False]
    assert roles[1][0].hears(4) and not roles[1][0].hears(6) and not roles[2][0].hears(4)
    assert roles[0][1] == frozenset() and roles[2][1] == frozenset({33, 246}) and roles[1][2] == frozenset({4})
    assert SwarmRole().hears(-1) and not SwarmRole(False, frozenset({4})).hears(-1)
    assert swarm_roles([9])[0][0].owner


def test_delay_estimate_holds_under_arrival_jitter_at_a_speedup_and_sees_a_late_sample():
    """Speed-up 2, LOCAL_POSITION_NED every 20 ms of autopilot time, each arriving 0-15 ms (wall) late: the
    estimate never reads more than the jitter (< 3 T), and a sample 50 ms late reads as ~0.1 s."""
    rng = np.random.default_rng(3)
    c = AutopilotClock()
    worst = 0.0
    for k in range(1000):                       # 20 s of autopilot time
        boot = 1.0 + 0.02 * k
        c.update(boot, 50.0 + boot / 2.0 + rng.uniform(0.0, 0.015))
        if k > 100:
            worst = max(worst, c.delay_s)
    assert worst < 0.045                        # the 30 ms of jitter and a little rate error; 3 T = 0.06
    assert c.delay_of(boot + 0.02, 50.0 + (boot + 0.02) / 2.0 + 0.05) == pytest.approx(0.1, abs=0.03)

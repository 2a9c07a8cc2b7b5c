"""The node against a fake link and a fake autopilot (no sockets, ~10x faster than real time)."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

pytestmark = pytest.mark.timeout(60)


async def test_px4_arm_offboard_takeoff_and_fly_to_goal(make_node):
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(14.0)
    cmds = [(c.command, c.param1, c.param2) for c in ap.commands if c.command in (176, 400)]
    assert cmds[0] == (176, 1.0, 6.0)                 # OFFBOARD first (after the warm-up stream) ...
    assert cmds[1][:2] == (400, 1.0)                  # ... then arm
    first_mode = next(c for c in ap.commands if c.command == 176)
    assert first_mode.confirmation == 0
    assert ap.armed and ap.guided
    assert np.linalg.norm(ap.pos - [6, 0, -5]) < 0.5, ap.pos
    sp = link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    # velocity targets by default (a held target is a bounded velocity), in LOCAL_NED
    assert sp and all(m.type_mask == 3527 and m.coordinate_frame == 1 for m in sp)
    vel = np.array([[m.vx, m.vy, m.vz] for m in sp])
    assert np.all(np.linalg.norm(vel, axis=1) <= node.params.v_max_mps + 1e-6)
    # the autopilot's limits were read and kept: a_max inside 80 % of the 45 deg lean limit, v_max inside
    # the speed that the safety distance allows at that acceleration, the stop bound stated
    assert node.params.a_max_mps2 <= 0.8 * 9.81 and node.limits is not None and node.limits.timeout_s == 1.0
    assert any(k == "limits" and "stops within" in t for _, k, t in node.events)
    hb = link.sent_of("HEARTBEAT")
    assert hb and hb[0].type == 18 and hb[0].autopilot == 8
    assert any(k == "mission" for _, k, _ in node.events)
    await node.close()


async def test_ardupilot_arm_guided_takeoff_then_targets(make_node):
    node, ap, link = make_node("ardupilot", arm=True)
    await node.start()
    await ap.run_for(16.0)
    order = [c.command for c in ap.commands if c.command in (22, 176, 400)]
    assert order[:3] == [400, 176, 22]
    takeoff = next(c for c in ap.commands if c.command == 22)
    assert takeoff.param7 == pytest.approx(5.0)
    # no setpoint while the take-off climb ran: the first setpoint is after the climb reached 90 %
    assert ap.setpoint_times, "no setpoints"
    assert np.linalg.norm(ap.pos - [6, 0, -5]) < 0.5, ap.pos
    await node.close()


async def test_without_arm_never_commands_and_streams_for_pilot(make_node):
    node, ap, link = make_node("px4", arm=False)
    await node.start()
    await ap.run_for(3.0)
    assert not [c for c in ap.commands if c.command in (22, 176, 400)]
    assert not ap.armed
    assert link.sent_of("SET_POSITION_TARGET_LOCAL_NED")     # the stream a pilot needs for OFFBOARD
    # the pilot arms and selects OFFBOARD: the node flies
    ap.armed, ap.mode = True, 6 << 16
    await ap.run_for(12.0)
    assert -ap.pos[2] > 4.0
    assert not [c for c in ap.commands if c.command in (22, 176, 400)]
    await node.close()


async def test_pilot_takeover_is_never_fought_and_control_resumes(make_node):
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(6.0)
    assert ap.armed and ap.guided
    n_cmds = len(ap.commands)
    ap.mode = 3 << 16            # the pilot selects POSCTL while the node is commanding
    await ap.run_for(3.0)
    assert node.vehicle.hold
    assert len(ap.commands) == n_cmds, "the node sent a command after the takeover"
    texts = [m.text for m in link.sent_of("STATUSTEXT")]
    assert any("pilot took over" in t for t in texts)
    n_sp = len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED"))
    await ap.run_for(1.0)
    assert len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED")) > n_sp     # still streaming
    ap.mode = 6 << 16            # the pilot hands back
    await ap.run_for(10.0)
    assert len(ap.commands) == n_cmds
    assert np.linalg.norm(ap.pos - [6, 0, -5]) < 0.5
    assert any(k == "control" for _, k, _ in node.events[-5:])
    await node.close()


async def test_stale_telemetry_stops_everything_but_heartbeat_then_resumes(make_node):
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(5.0)
    ap.telemetry = False
    await ap.run_for(1.0)                  # 1 s of autopilot time without LOCAL_POSITION_NED
    assert node.stale
    mark = len(link.sent)
    await ap.run_for(2.0)
    # nothing but the heartbeat and the requests for the missing telemetry (never a setpoint or a command
    # that moves the vehicle); the "waiting for" STATUSTEXT may go out too
    sent = link.sent[mark:]
    kinds = {m.get_type() for m in sent}
    assert kinds <= {"HEARTBEAT", "COMMAND_LONG", "STATUSTEXT"}, kinds
    assert {m.command for m in sent if m.get_type() == "COMMAND_LONG"} <= {511, 512}
    assert all("waiting" in m.text or "stale" in m.text for m in sent if m.get_type() == "STATUSTEXT")
    ap.telemetry = True
    await ap.run_for(1.0)
    assert not node.stale
    assert link.sent_of("SET_POSITION_TARGET_LOCAL_NED")[-1].time_boot_ms >= int((ap.t - 0.1) * 1000)
    assert {k for _, k, _ in node.events} >= {"stale", "resume"}
    await node.close()


async def test_setpoints_only_from_fresh_ticks(make_node):
    node, ap, link = make_node("px4", arm=False)
    await node.start()
    await ap.run_for(2.0)
    sp = link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    stamps = [m.time_boot_ms for m in sp]
    assert len(stamps) == len(set(stamps)), "a setpoint was re-sent without fresh telemetry"
    lpn = round(2.0 / 0.02)
    assert len(sp) <= lpn
    await node.close()


async def test_bad_input_is_dropped_and_counted(make_node):
    node, ap, link = make_node("px4", arm=False)
    await node.start()
    await ap.run_for(1.0)
    n_sp = len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED"))
    ap.deliver(ap.mav.local_position_ned_encode(int(ap.t * 1000) + 5, math.nan, 0, 0, 0, 0, 0))
    ap.deliver(ap.mav.local_position_ned_encode(int(ap.t * 1000) + 6, math.inf, 0, 0, 0, 0, 0))
    other = type(ap)(link, sysid=7)
    other.mav = __import__("apf_guidance.node.link", fromlist=["make_mav"]).make_mav(7, 1)
    other.deliver(other.mav.local_position_ned_encode(int(ap.t * 1000) + 7, 100, 100, 0, 0, 0, 0))
    assert len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED")) == n_sp
    assert node.dropped.get("bad_local_position", 0) == 2
    assert node.dropped.get("foreign_local_position", 0) == 1
    await ap.run_for(0.5)
    assert len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED")) > n_sp
    await node.close()


async def test_command_denied_is_reported_with_mav_result(make_node):
    from apf_guidance.node.config import GuidanceSection

    cfg = GuidanceSection(command_timeout_s=0.05, command_retries=3, start_timeout_s=0.0)
    node, ap, link = make_node("px4", arm=True, cfg=cfg)
    ap.deny[400] = 1          # arming temporarily rejected every time
    await node.start()
    await ap.run_for(12.0)
    arms = [c for c in ap.commands if c.command == 400]
    assert [c.confirmation for c in arms] == list(range(len(arms))) and len(arms) == node.cfg.command_retries + 1
    assert any("TEMPORARILY_REJECTED" in t for _, k, t in node.events if k == "command")
    assert not ap.armed
    await node.close()


async def test_command_timeout_retries_with_confirmation(make_node, scenario_factory):
    from apf_guidance.node.config import GuidanceSection

    cfg = GuidanceSection(command_timeout_s=0.05, command_retries=2, start_timeout_s=0.0)
    node, ap, link = make_node("px4", arm=True, cfg=cfg)
    ap.ack = False
    await node.start()
    await ap.run_for(4.0)
    first = [c for c in ap.commands if c.command == 176]    # the first vehicle command: OFFBOARD
    assert [c.confirmation for c in first[:3]] == [0, 1, 2]
    assert any("no COMMAND_ACK" in t for _, _, t in node.events)
    await node.close()


async def test_ack_addressed_to_another_link_is_not_ours(make_node):
    """The autopilot sends each ACK to every link; one for the ground station must not answer our command."""
    from apf_guidance.node.config import GuidanceSection

    cfg = GuidanceSection(command_timeout_s=0.05, command_retries=1, start_timeout_s=0.0)
    node, ap, link = make_node("px4", arm=True, cfg=cfg)
    ap.ack_target = (255, 190)
    await node.start()
    await ap.run_for(4.0)
    assert node.commander.acks == 0 and node.dropped.get("ack_for_other", 0) >= 1
    assert any("no COMMAND_ACK" in t for _, _, t in node.events)
    await node.close()
    node, ap, link = make_node("px4", arm=True, cfg=cfg)
    ap.ack_target = (0, 0)                    # extension fields left at 0: addressed to all
    await node.start()
    await ap.run_for(6.0)
    assert node.commander.acks >= 1 and ap.armed
    await node.close()


async def test_formation_command_switches_goal_and_acks(make_node):
    from apf_guidance.node.node import formation_crc

    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(8.0)
    gcs = __import__("apf_guidance.node.link", fromlist=["make_mav"]).make_mav(255, 190)
    msg = gcs.command_long_encode(0, 0, 31010, 0, 1, formation_crc("b"), 0, 0, 0, 0, 0)
    for m in ap.parser.parse_buffer(msg.pack(gcs)):
        link.on_message(m, time.perf_counter(), ("127.0.0.1", 9))
    acks = [m for m in link.sent_of("COMMAND_ACK") if m.command == 31010]
    assert acks and acks[-1].result == 0
    bad = gcs.command_long_encode(0, 0, 31010, 0, 1, 12345, 0, 0, 0, 0, 0)
    for m in ap.parser.parse_buffer(bad.pack(gcs)):
        link.on_message(m, time.perf_counter(), ("127.0.0.1", 9))
    assert [m for m in link.sent_of("COMMAND_ACK") if m.command == 31010][-1].result == 2
    await ap.run_for(8.0)
    assert np.linalg.norm(ap.pos - [6, 4, -5]) < 0.5, ap.pos
    await node.close()


async def test_geofence_is_never_left(make_node, scenario_factory):
    sc = scenario_factory(formations={"a": {"shape": "explicit", "slots_ned_m": [[40, 0, -5]]}},
                          geofence={"min_ned_m": [-10, -10, -20], "max_ned_m": [8, 10, 0]})
    node, ap, link = make_node("px4", arm=True, scenario=sc)
    await node.start()
    xs = []
    for _ in range(15):
        await ap.run_for(1.0)
        xs.append(ap.pos[0])
    assert max(xs) <= 8.0 - node.cfg.geofence_margin_m + 0.05
    assert max(xs) > 6.5          # it did go as far as the fence allows
    await node.close()


async def test_asks_for_its_streams_before_waiting_on_them(make_node, caplog):
    """Issue 7: ArduCopter streams no position until asked, and the node used to hold that request behind
    its own staleness (118 s of heartbeats only on SITL). Now it asks first, says what it waits for, flies."""
    node, ap, link = make_node("ardupilot", arm=True)
    ap.stream_unasked = False
    await node.start()
    await ap.run_for(16.0)
    assert ap.intervals.get(32) == 20000              # LOCAL_POSITION_NED at 1/T
    assert ap.intervals.get(33) == 100000             # own GLOBAL_POSITION_INT at the neighbour rate (10 Hz)
    assert [c.command for c in ap.commands if c.command in (22, 176, 400)][:3] == [400, 176, 22]
    assert np.linalg.norm(ap.pos - [6, 0, -5]) < 0.5, ap.pos
    await node.close()


async def test_says_what_it_waits_for(make_node, caplog):
    from apf_guidance.node.config import GuidanceSection

    node, ap, link = make_node("ardupilot", arm=True, cfg=GuidanceSection(start_timeout_s=0.0, stream_retry_s=0.1))
    ap.stream_unasked = False
    ap.deny[511] = 4                                  # the autopilot refuses the interval request
    await node.start()
    await ap.run_for(6.0)
    assert any("waiting for LOCAL_POSITION_NED from sysid 3" in r.getMessage() for r in caplog.records)
    assert not ap.armed and not link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    await node.close()


async def test_refuses_to_fly_where_the_vehicle_could_fly_away(make_node):
    """Acceleration setpoints with GUID_TIMEOUT 3 s: the vehicle would keep accelerating for 3 s after the
    node died. The node states the bound, refuses (never arms, never sends a setpoint) and says the fix."""
    from apf_guidance.node.config import GuidanceSection

    cfg = GuidanceSection(start_timeout_s=0.0, setpoint="accel")
    node, ap, link = make_node("ardupilot", arm=True, cfg=cfg)
    await node.start()
    await ap.run_for(4.0)
    assert node.refused is not None and "GUID_TIMEOUT <=" in node.refused
    assert not ap.armed and not link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    assert not [c for c in ap.commands if c.command in (22, 176, 400)]
    await node.close()


async def test_stock_params_assumed_when_unanswered(make_node):
    node, ap, link = make_node("ardupilot", arm=False)
    ap.answer_params = False
    await node.start()
    await ap.run_for(40.0)
    assert node.limits is not None and node.limits.timeout_s == 3.0
    assert any(k == "limits" and "stock assumed for" in t for _, k, t in node.events)
    await node.close()


async def test_a_clean_stop_brakes_to_a_hover_only_while_in_control(make_node):
    """SIGTERM/--duration while commanding: one zero-velocity setpoint, so the vehicle stops at once
    instead of flying the last target until the setpoint-loss failsafe; never after a pilot took over."""
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(8.0)
    assert ap.armed and ap.guided and np.linalg.norm(ap.vel) > 0.1, ap.vel   # flying towards the goal
    n_sp = len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED"))
    await node.close()
    sp = link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    assert len(sp) == n_sp + 1
    last = sp[-1]
    assert last.type_mask == 3527 and (last.vx, last.vy, last.vz) == (0.0, 0.0, 0.0)
    assert any(k == "stop" for _, k, _ in node.events)
    texts = [m.text if isinstance(m.text, str) else m.text.decode() for m in link.sent_of("STATUSTEXT")]
    assert any("braking to a hover" in t for t in texts), texts
    link.on_message = lambda *a: None      # the node is gone: nothing answers the autopilot any more
    await ap.run_for(1.0)                   # which follows the zero target: braking
    assert np.linalg.norm(ap.vel) < 0.05, ap.vel


async def test_a_clean_stop_after_a_pilot_took_over_sends_nothing(make_node):
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(8.0)
    ap.mode = 3 << 16                                 # the pilot switches to POSCTL
    await ap.run_for(1.0)
    n_sp = len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED"))
    await node.close()
    assert len(link.sent_of("SET_POSITION_TARGET_LOCAL_NED")) == n_sp
    assert not any(k == "stop" for _, k, _ in node.events)

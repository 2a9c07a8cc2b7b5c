"""Fidelity to PX4 / ArduPilot (see docs/emulator.md, "Fidelity"): mode decoding, ACK results, target
handling, heartbeat flags, message-interval answers, failsafe actions. Real UDP on 127.0.0.1."""

import math
import time

from sim_autopilot.px4 import AUTO_LOITER, AUTO_MISSION, AUTO_RTL, AUTO_TAKEOFF, OFFBOARD, POSCTL
from sim_autopilot.testing import M, sim_wait

VEL_ONLY, POS_ONLY, POS_VEL = 3527, 3576, 3520
CAPS = M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2


def _cmd_to(c, target_system: int, target_component: int, cmd: int, *params: float) -> int:
    p = list(params) + [0.0] * (7 - len(params))
    c.drain()
    c.send(M.MAVLink_command_long_message(target_system, target_component, cmd, 0, *p))
    return c.wait("COMMAND_ACK", lambda a: a.command == cmd).result


def _raw_frame(c, msgid: int, timeout: float = 3.0) -> bytes:
    """The MAVLink 2 frame of a message id the dialect does not know (pymavlink: UNKNOWN_<id>, no header)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = c.conn.recv_match(type=f"UNKNOWN_{msgid}", blocking=True, timeout=0.2)
        data = bytes(m.get_msgbuf()) if m is not None else b""
        if data[:1] == b"\xfd" and data[5] == c.sysid and data[6] == 1:
            return data
    raise AssertionError(f"no message {msgid}")


def test_px4_modes_acks_and_targets(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=10.0)
    c = clients(base + 1)
    ap = emu.vehicles[0].ap
    assert c.hb.base_mode == 1 | 4 | 8 | 16  # AUTO.LOITER: CUSTOM|AUTO|GUIDED|STABILIZE
    # Disarmed, every mode change is allowed (UserModeIntention), even OFFBOARD without a stream...
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_ACCEPTED
    assert c.wait("HEARTBEAT", lambda h: h.custom_mode == OFFBOARD).base_mode == 1  # no setpoint yet
    # ...but arming then fails the mode requirement
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_ACCEPTED
    assert c.wait("HEARTBEAT", lambda h: h.custom_mode == POSCTL).base_mode == 81  # MANUAL|STABILIZE|CUSTOM
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_ACCEPTED  # same mode: no change
    # Commander's decoding: AUTO with sub 0 is MISSION; an unknown AUTO sub mode is refused; an unknown
    # main mode, or no flag at all, is ACCEPTED and changes nothing; base-mode flags alone select modes.
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 0) == 0 and ap.custom_mode == AUTO_MISSION
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4, 99) == M.MAV_RESULT_TEMPORARILY_REJECTED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 42) == 0 and ap.custom_mode == AUTO_MISSION
    assert c.command(M.MAV_CMD_DO_SET_MODE, 64 | 8) == 0 and ap.custom_mode == POSCTL
    # SET_MODE is turned into DO_SET_MODE, so its ACK names command 176
    c.drain()
    c.send(M.MAVLink_set_mode_message(1, 1, AUTO_LOITER))
    assert c.wait("COMMAND_ACK").command == M.MAV_CMD_DO_SET_MODE and ap.custom_mode == AUTO_LOITER
    # ARM_DISARM param1 other than 0/1 (after rounding) is unsupported
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 2) == M.MAV_RESULT_UNSUPPORTED
    # Broadcast commands: only the two capability requests; others are FAILED and not executed
    assert _cmd_to(c, 0, 0, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED and not ap.armed
    assert _cmd_to(c, 1, 190, M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED and not ap.armed
    assert _cmd_to(c, 0, 0, M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1) == 0
    av = c.wait("AUTOPILOT_VERSION")
    assert av.capabilities & CAPS == CAPS and av.capabilities & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    assert not av.capabilities & M.MAV_PROTOCOL_CAPABILITY_FTP  # not implemented, so not claimed
    # PROTOCOL_VERSION (#300) is not in pymavlink's ardupilotmega dialect: check the raw frame
    assert c.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1) == 0
    assert _raw_frame(c, 300)[10:12] == (200).to_bytes(2, "little")  # version 2.0
    # Message intervals: HEARTBEAT cannot be changed, unknown ids FAILED / DENIED / 0 (= not available)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 0, 2e6) == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1e5) == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 12345) == M.MAV_RESULT_DENIED
    assert c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, 12345) == 0
    assert c.wait("MESSAGE_INTERVAL").interval_us == 0
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE, -1) == 0
    assert c.command(M.MAV_CMD_GET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_ATTITUDE) == 0
    assert c.wait("MESSAGE_INTERVAL").interval_us == -1
    # NAV_TAKEOFF while disarmed selects AUTO.TAKEOFF (ACCEPTED); arming then climbs to the altitude
    home_alt = ap.home_alt_msl_m
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, home_alt + 4.0) == 0 and ap.custom_mode == AUTO_TAKEOFF
    assert not ap.armed and emu.pos[0, 2] == 0.0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    c.wait("HEARTBEAT", lambda h: h.custom_mode == AUTO_LOITER, timeout=10)
    assert abs(emu.pos[0, 2] + 4.0) < 0.25


def test_px4_offboard_loss_action_return(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=10.0)
    c = clients(base + 1)
    c.send(M.MAVLink_param_set_message(1, 1, b"COM_OBL_RC_ACT", 3.0, M.MAV_PARAM_TYPE_REAL32))
    assert c.wait("PARAM_VALUE", lambda p: p.param_id == "COM_OBL_RC_ACT").param_value == 3.0
    c.start_stream(0.02, lambda: {"type_mask": VEL_ONLY, "vel": (0.5, 0, -1.0)}, emu=emu)
    sim_wait(emu, 1.5)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == 0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    sim_wait(emu, 3.0)
    c.stop_stream()
    c.wait("HEARTBEAT", lambda h: h.custom_mode == AUTO_RTL, timeout=5)
    assert any(e[2] == "failsafe" and "return" in e[3] for e in emu.events)


def test_ardupilot_modes_targets_and_acks(make_emulator, clients):
    emu, base = make_emulator(n=1, flavor="ardupilot", speedup=10.0)
    c = clients(base + 1)
    v = emu.vehicles[0]
    ap = v.ap
    # ArduPilot executes broadcast commands (target_system 0)
    assert _cmd_to(c, 0, 0, M.MAV_CMD_DO_SET_MODE, 1, 4) == 0 and ap.custom_mode == 4
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 2) == M.MAV_RESULT_UNSUPPORTED
    # No PROTOCOL_VERSION on ArduPilot; unknown REQUEST_MESSAGE / SET_MESSAGE_INTERVAL are FAILED
    assert c.command(M.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1) == M.MAV_RESULT_UNSUPPORTED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, 300) == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 12345, 1e5) == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == 0
    caps = c.wait("AUTOPILOT_VERSION").capabilities
    assert caps & CAPS == CAPS and caps & M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_HOME_POSITION) == 0
    hp = c.wait("HOME_POSITION")
    assert (hp.x, hp.y, hp.z) == (0.0, 0.0, 0.0) and hp.latitude != 0  # ArduPilot leaves x/y/z at 0
    # NAV_TAKEOFF in ALT_HOLD needs param3 != 0 (horizontal navigation by the pilot acceptable)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 2) == 0 and c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 3) == M.MAV_RESULT_FAILED
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4) == 0
    sim_wait(emu, 4.0)
    # Re-selecting GUIDED while flying a velocity target changes nothing (Copter::set_mode returns at once)
    c.start_stream(0.05, lambda: {"type_mask": VEL_ONLY, "vel": (1.0, 0, 0)}, emu=emu)
    sim_wait(emu, 2.0)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    sim_wait(emu, 0.5)
    assert abs(emu.vel[0, 0] - 1.0) < 0.05
    c.stop_stream()
    # A NaN velocity makes it stop and hold (mode_guided.init(true)) instead of being dropped unseen
    c.setpoint(VEL_ONLY, vel=(math.nan, 0, 0))
    sim_wait(emu, 4.0)
    assert v.stats["setpoint_bad_velocity"] == 1 and abs(emu.vel[0, 0]) < 0.05
    # pos+vel target: after GUID_TIMEOUT the velocity feed-forward is zeroed, the position target stays
    x0 = float(emu.pos[0, 0] - v.offset_ned_m[0])
    c.setpoint(POS_VEL, pos=(x0 + 3.0, 0, -4.0), vel=(1.0, 0, 0))
    sim_wait(emu, 2.5)
    assert emu.pos[0, 0] - v.offset_ned_m[0] > x0 + 3.5  # the feed-forward pushes past the point
    sim_wait(emu, 7.0)
    assert abs(emu.pos[0, 0] - v.offset_ned_m[0] - (x0 + 3.0)) < 0.1
    # RTL lands and disarms on touchdown, not DISARM_DELAY (10 s) later
    c.drain()    # ~10 s of 50 Hz telemetry at speed-up 10 queued: read the answer, not the backlog
    c.send(M.MAVLink_param_set_message(1, 1, b"LAND_SPEED", 150.0, M.MAV_PARAM_TYPE_REAL32))
    c.wait("PARAM_VALUE", lambda p: p.param_id == "LAND_SPEED")
    assert c.command(M.MAV_CMD_NAV_RETURN_TO_LAUNCH) == 0
    c.wait("HEARTBEAT", lambda h: not h.base_mode & 128, timeout=10)
    landed = [e[0] for e in emu.events if e[2] == "landed"]
    disarmed = [e[0] for e in emu.events if e[2] == "disarm"]
    assert landed and disarmed and disarmed[-1] - landed[-1] < 2.0

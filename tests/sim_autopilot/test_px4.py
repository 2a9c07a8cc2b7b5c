"""PX4 flavour over real UDP with a plain pymavlink client."""

import socket
import time

import numpy as np

from sim_autopilot.px4 import AUTO_LOITER, AUTO_TAKEOFF, OFFBOARD, POSCTL
from sim_autopilot.testing import M, free_base_port, sim_steps, sim_wait

ACC_ONLY = 3135
VEL_ONLY = 3527
POS_ONLY = 3576


def test_first_packet_is_mavlink2_and_heartbeat_is_px4(make_emulator, clients):
    base = free_base_port(4)
    raw = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    raw.bind(("127.0.0.1", base + 2))
    raw.settimeout(5)
    emu, _ = make_emulator(n=2, speedup=1.0, base=base)
    first, _ = raw.recvfrom(2048)
    raw.close()
    assert first[0] == 0xFD  # MAVLink 2 from the very first packet
    c = clients(base + 2, sysid=2)
    hb = c.hb
    assert hb.get_srcComponent() == 1
    assert (hb.type, hb.autopilot, hb.custom_mode) == (2, 12, AUTO_LOITER)
    assert hb.base_mode & 1 and not hb.base_mode & 128
    assert hb.get_msgbuf()[0] == 0xFD
    for t in ("SYS_STATUS", "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "EXTENDED_SYS_STATE", "ATTITUDE",
              "GLOBAL_POSITION_INT"):
        c.wait(t, timeout=3)
    # Neighbour 1's position is relayed on vehicle 2's link, with sysid 1.
    end = time.monotonic() + 3
    got = None
    while time.monotonic() < end and got is None:
        m = c.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == 1:
            got = m
    assert got is not None


def test_ground_station_services(make_emulator, clients):
    emu, base = make_emulator(n=1)
    c = clients(base + 1)
    assert c.command(M.MAV_CMD_REQUEST_MESSAGE, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION) == M.MAV_RESULT_ACCEPTED
    av = c.wait("AUTOPILOT_VERSION")
    assert av.capabilities & M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    c.send(M.MAVLink_param_request_list_message(1, 1))
    names = set()
    first = c.wait("PARAM_VALUE")
    names.add(first.param_id)
    while len(names) < first.param_count:
        names.add(c.wait("PARAM_VALUE").param_id)
    assert "COM_OF_LOSS_T" in names
    c.send(M.MAVLink_param_set_message(1, 1, b"COM_DISARM_PRFLT", 30.0, M.MAV_PARAM_TYPE_REAL32))
    assert c.wait("PARAM_VALUE", lambda p: p.param_id == "COM_DISARM_PRFLT").param_value == 30.0
    c.send(M.MAVLink_param_request_read_message(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert c.wait("PARAM_VALUE", lambda p: p.param_id == "MIS_TAKEOFF_ALT").param_value == 2.5
    c.send(M.MAVLink_mission_request_list_message(1, 1, 0))
    assert c.wait("MISSION_COUNT").count == 0
    assert c.command(31337) == M.MAV_RESULT_UNSUPPORTED


def _count_lpn(c, sim_s):
    """LPN messages over ``sim_s`` simulated seconds (from time_boot_ms)."""
    t0 = c.lpn().time_boot_ms
    n = 0
    while True:
        m = c.lpn()
        if m.time_boot_ms - t0 > sim_s * 1000:
            return n
        n += 1


def test_message_interval(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=2.0)
    c = clients(base + 1)
    assert 45 <= _count_lpn(c, 1.0) <= 55
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 100_000) == 0
    c.drain()
    assert 9 <= _count_lpn(c, 2.0) / 2 <= 11
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, 999999, 100_000) != 0


def test_arm_offboard_exact_acceleration_and_failsafe(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=4.0)
    c = clients(base + 1)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED  # already armed: accepted
    c.wait("HEARTBEAT", lambda h: h.base_mode & 128)
    # takeoff (PX4: param7 is AMSL; NaN means MIS_TAKEOFF_ALT)
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, float("nan")) == 0
    c.wait("HEARTBEAT", lambda h: h.custom_mode == AUTO_TAKEOFF)
    c.wait("HEARTBEAT", lambda h: h.custom_mode == AUTO_LOITER, timeout=10)
    assert abs(c.lpn().z + 2.5) < 0.25
    # armed: OFFBOARD needs the setpoint stream first
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == M.MAV_RESULT_TEMPORARILY_REJECTED
    # setpoint stream: hover (zero acceleration) then OFFBOARD; base_mode 145 (armed + CUSTOM + STABILIZE)
    c.start_stream(0.02, lambda: {"type_mask": ACC_ONLY, "acc": (0, 0, 0)}, emu=emu)
    sim_wait(emu, 1.5)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 157, 6) == 0
    assert c.wait("HEARTBEAT", lambda h: h.custom_mode == OFFBOARD).base_mode == 145
    # constant acceleration: LPN samples follow p0 + v0 t + a t^2 / 2 (float32 telemetry)
    a = np.array([0.4, -0.3, -0.1])
    c.start_stream(0.02, lambda: {"type_mask": ACC_ONLY, "acc": tuple(a)}, emu=emu)
    sim_wait(emu, 0.3)
    c.drain()
    s0 = c.lpn()
    samples = [c.lpn() for _ in range(60)]
    for s in samples:
        dt = (s.time_boot_ms - s0.time_boot_ms) / 1000
        p0, v0 = np.array([s0.x, s0.y, s0.z]), np.array([s0.vx, s0.vy, s0.vz])
        np.testing.assert_allclose([s.x, s.y, s.z], p0 + v0 * dt + 0.5 * a * dt**2, atol=2e-4)
        np.testing.assert_allclose([s.vx, s.vy, s.vz], v0 + a * dt, atol=1e-5)
    # velocity and position setpoints through the internal controller
    c.start_stream(0.02, lambda: {"type_mask": VEL_ONLY, "vel": (0.5, 0.0, 0.0)}, emu=emu)
    sim_wait(emu, 4.0)
    c.drain()
    assert abs(c.lpn().vx - 0.5) < 0.05
    c.start_stream(0.02, lambda: {"type_mask": POS_ONLY, "pos": (1.0, 2.0, -3.0)}, emu=emu)
    sim_wait(emu, 10.0)
    c.drain()
    m = c.lpn()
    assert np.allclose([m.x, m.y, m.z], [1, 2, -3], atol=0.05)
    # setpoint loss: after COM_OF_LOSS_T the vehicle holds position in POSCTL
    c.start_stream(0.02, lambda: {"type_mask": VEL_ONLY, "vel": (1.0, 0.0, 0.0)}, emu=emu)
    sim_wait(emu, 2.0)
    c.stop_stream()
    c.wait("STATUSTEXT", lambda s: "offboard" in s.text.lower(), timeout=5)
    c.wait("HEARTBEAT", lambda h: h.custom_mode == POSCTL)
    sim_wait(emu, 4.0)
    c.drain()
    m = c.lpn()
    assert abs(m.vx) < 0.05 and abs(m.z + 3.0) < 0.1
    assert any(e[2] == "failsafe" for e in emu.events)


def test_failsafe_land_and_auto_disarm(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=8.0, failsafe_action="land")
    c = clients(base + 1)
    c.start_stream(0.02, lambda: {"type_mask": VEL_ONLY, "vel": (0, 0, -1.0)}, emu=emu)
    sim_wait(emu, 1.5)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 6) == 0  # disarmed: OFFBOARD once the stream runs
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    sim_wait(emu, 3.0)
    c.drain()
    assert c.lpn().z < -2.0  # PX4 offboard takes off from the ground with setpoints
    c.stop_stream()
    c.wait("HEARTBEAT", lambda h: h.custom_mode == (4 << 16 | 6 << 24))  # AUTO.LAND
    c.wait("HEARTBEAT", lambda h: not h.base_mode & 128, timeout=15)  # landed, then disarmed
    assert c.lpn().z == 0.0


def test_preflight_auto_disarm_and_denials(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=10.0)
    c = clients(base + 1)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    t_arm = emu.t_s
    c.wait("HEARTBEAT", lambda h: not h.base_mode & 128, timeout=10)
    assert 9.0 <= emu.t_s - t_arm <= 12.0  # COM_DISARM_PRFLT = 10 s
    # a setpoint for another sysid, a NaN setpoint and an unsupported frame are counted, nothing moves
    c.setpoint(ACC_ONLY, acc=(1, 0, 0), target=7)
    c.setpoint(ACC_ONLY, acc=(float("nan"), 0, 0))
    c.setpoint(ACC_ONLY, acc=(1, 0, 0), frame=21)
    sim_steps(emu)  # the barrier: everything sent is handled
    v = emu.vehicles[0]
    assert v.stats["wrong_target"] == 1 and v.stats["setpoint_not_finite_or_huge"] == 1
    assert v.stats["setpoint_unsupported_frame"] == 1
    assert np.all(emu.pos[0] == [0, 0, 0])
    # mode command without CUSTOM_MODE_ENABLED or any base-mode flag: ACCEPTED, nothing changes (PX4 commander)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 0, 3) == M.MAV_RESULT_ACCEPTED and v.ap.custom_mode == AUTO_LOITER
    assert c.set_mode(1, POSCTL) == 0
    # commands from an unexpected source address are dropped and counted
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rogue.bind(("127.0.0.1", 0))
    port = emu.ports()[1]
    mav = M.MAVLink(None, 255, 190)
    rogue.sendto(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav), ("127.0.0.1", port))
    sim_steps(emu)  # the barrier: everything sent is handled
    rogue.close()
    assert v.stats["unexpected_source"] == 1 and not v.ap.armed

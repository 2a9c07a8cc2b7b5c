"""ArduPilot flavour over real UDP: GUIDED, takeoff, targets only when airborne, GUID_TIMEOUT."""

import numpy as np

from sim_autopilot.testing import M, sim_steps, sim_wait

ACC_ONLY, VEL_ONLY, POS_ONLY = 3135, 3527, 3576


def test_guided_takeoff_targets_and_timeout(make_emulator, clients):
    emu, base = make_emulator(n=1, flavor="ardupilot", speedup=6.0)
    c = clients(base + 1)
    assert (c.hb.autopilot, c.hb.custom_mode, c.hb.base_mode) == (3, 0, 81)
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == M.MAV_RESULT_FAILED  # disarmed
    assert c.set_mode(1, 4) == 0  # SET_MODE GUIDED, acked with command 11
    assert c.command(M.MAV_CMD_DO_SET_MODE, 0, 4) == M.MAV_RESULT_DENIED  # no CUSTOM_MODE_ENABLED: invalid
    assert c.command(M.MAV_CMD_DO_SET_MODE, 89, 4) == 0
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 3) == M.MAV_RESULT_FAILED  # AUTO without a mission
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    hb = c.wait("HEARTBEAT", lambda h: h.base_mode & 128)
    assert hb.base_mode == 81 | 128 and hb.custom_mode == 4  # GUIDED_ENABLED only once airborne
    # targets are ignored while landed
    c.setpoint(VEL_ONLY, vel=(1, 0, 0))
    sim_steps(emu)  # the barrier: everything sent is handled
    assert np.all(emu.pos[0] == 0) and emu.vehicles[0].stats["setpoint_ignored_disarmed_or_landed"] >= 1
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4) == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 4) == M.MAV_RESULT_FAILED  # not landed any more
    sim_wait(emu, 7.0)
    c.drain()
    assert abs(c.lpn().z + 4.0) < 0.1
    assert c.wait("HEARTBEAT").base_mode == 81 | 8 | 128  # position controller active
    # velocity target, then silence: GUID_TIMEOUT (3 s) brakes and holds
    c.start_stream(0.1, lambda: {"type_mask": VEL_ONLY, "vel": (1.0, 0.5, 0.0)}, emu=emu)
    sim_wait(emu, 4.0)
    c.drain()
    m = c.lpn()
    assert abs(m.vx - 1.0) < 0.05 and abs(m.vy - 0.5) < 0.05
    c.stop_stream()
    sim_wait(emu, 2.0)
    c.drain()
    assert abs(c.lpn().vx - 1.0) < 0.05  # still flying the last target before the timeout
    sim_wait(emu, 4.0)
    c.drain()
    m = c.lpn()
    assert abs(m.vx) < 0.05 and abs(m.vy) < 0.05
    assert any(e[2] == "guided_timeout" for e in emu.events)
    # a position target does not time out
    c.setpoint(POS_ONLY, pos=(2.0, -1.0, -6.0))
    sim_wait(emu, 12.0)
    c.drain()
    m = c.lpn()
    assert np.allclose([m.x, m.y, m.z], [2, -1, -6], atol=0.05)
    # a bad type_mask combination (pos + acc without vel) stops and holds
    c.setpoint(0b110000111000 | 0, pos=(9, 9, -9), acc=(1, 1, 1))
    sim_steps(emu)  # the barrier: everything sent is handled
    assert emu.vehicles[0].stats["setpoint_unsupported_type_mask_combination"] == 1
    # acceleration-only target (Copter 4.1+), then land
    c.start_stream(0.02, lambda: {"type_mask": ACC_ONLY, "acc": (0.2, 0.0, 0.0)}, emu=emu)
    sim_wait(emu, 1.0)
    c.stop_stream()
    assert emu.vel[0, 0] > 0.1
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 0) == M.MAV_RESULT_FAILED  # flying: refused
    assert c.command(M.MAV_CMD_NAV_LAND) == 0
    c.wait("HEARTBEAT", lambda h: h.custom_mode == 9)
    c.wait("HEARTBEAT", lambda h: not h.base_mode & 128, timeout=20)
    assert emu.pos[0, 2] == 0.0


def test_arming_refused_in_land_mode(make_emulator, clients):
    emu, base = make_emulator(n=1, flavor="ardupilot")
    c = clients(base + 1)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 9) == 0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_FAILED
    c.wait("STATUSTEXT", lambda s: "armable" in s.text)

"""The emulator's defaults model the firmware (issue 7): ArduCopter streams nothing until asked, accelerations
go through the airframe's limits, and a held acceleration target flies on for GUID_TIMEOUT."""

import numpy as np

from sim_autopilot.testing import M, sim_wait

LPN, GPI = M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
ACC_ONLY = 0x0C3F


def _types(c, emu, sim_s):
    """The message types our vehicle sent over ``sim_s`` simulated seconds (however slow the machine)."""
    import time
    seen = set()
    end_t, deadline = emu.t_s + sim_s, time.monotonic() + 30
    while emu.t_s < end_t and time.monotonic() < deadline:
        m = c.conn.recv_match(blocking=True, timeout=0.1)
        if m is not None and m.get_srcSystem() == c.sysid:
            seen.add(m.get_type())
    while (m := c.conn.recv_match(blocking=False)) is not None:  # what is queued counts too
        if m.get_srcSystem() == c.sysid:
            seen.add(m.get_type())
    return seen


def test_ardupilot_streams_only_heartbeat_until_asked(make_emulator, clients):
    emu, base = make_emulator(n=2, flavor="ardupilot", streams="firmware", speedup=4.0)
    c = clients(base + 1)
    sim_wait(emu, 2.0)
    assert _types(c, emu, 1.0) <= {"HEARTBEAT"}
    # neighbour 2 is not relayed either: its own link streams no GLOBAL_POSITION_INT
    assert not any(m.get_srcSystem() == 2 for m in [c.conn.recv_match(blocking=True, timeout=0.3)] if m)
    assert c.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, LPN, 20000) == 0
    lpn = c.lpn()
    assert lpn.get_srcSystem() == 1
    c2 = clients(base + 2, sysid=2)
    assert c2.command(M.MAV_CMD_SET_MESSAGE_INTERVAL, GPI, 100000) == 0
    c.wait("GLOBAL_POSITION_INT", lambda m: True) if False else None
    got = None
    import time
    end = time.monotonic() + 5
    while time.monotonic() < end and got is None:
        m = c.conn.recv_match(type="GLOBAL_POSITION_INT", blocking=True, timeout=0.2)
        if m is not None and m.get_srcSystem() == 2:
            got = m
    assert got is not None      # relayed once vehicle 2's own link streams it


def test_px4_streams_unasked(make_emulator, clients):
    emu, base = make_emulator(n=1, flavor="px4", streams="firmware", speedup=4.0)
    c = clients(base + 1)
    assert c.lpn() is not None


def test_ardupilot_held_acceleration_flies_on_until_guid_timeout(make_emulator, clients):
    """What made the real vehicle fly 62 m: an acceleration target is kept for GUID_TIMEOUT, unlimited in
    speed by the autopilot; then it brakes and holds. The exact integrator capped the speed at v_max."""
    emu, base = make_emulator(n=1, flavor="ardupilot", streams="firmware", response="airframe", speedup=8.0)
    c = clients(base + 1)
    assert c.command(M.MAV_CMD_DO_SET_MODE, 1, 4) == 0
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0
    assert c.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5) == 0
    sim_wait(emu, 8.0)
    assert emu.pos[0, 2] < -4.0
    x0 = float(emu.pos[0, 0])
    c.setpoint(ACC_ONLY, acc=(3.0, 0, 0))        # one target, then silence (the node died)
    sim_wait(emu, 2.8)
    speed = float(np.linalg.norm(emu.vel[0]))
    assert speed > 2.0 * emu.v_max              # far above the scenario's v_max: nothing capped it
    sim_wait(emu, 6.0)
    assert float(np.linalg.norm(emu.vel[0])) < 0.3   # GUID_TIMEOUT: braked and holding
    assert emu.pos[0, 0] - x0 > 10.0

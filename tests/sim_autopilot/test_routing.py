"""The firmware's forwarding of the companion's messages to the ground station (routing.py, the flavours'
``forwards_to_gcs``): a node on the guidance link sends DEBUG_VECT, STATUSTEXT, NAMED_VALUE_*; a ground
station on the GCS port sees them with the node's own source once it has spoken on that link, as on PX4
(MAV_x_FORWARD, component_was_seen) and ArduPilot (MAVLink_routing's learned routes)."""

from __future__ import annotations

import time

import pytest
from pymavlink import mavutil

from sim_autopilot.testing import free_base_port, sim_steps

M = mavutil.mavlink
NODE_COMPID = 191


def _node(base: int, sysid: int):
    """A companion on the vehicle's guidance port, as the guidance node listens (udpin)."""
    conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base + sysid}", source_system=sysid,
                                      source_component=NODE_COMPID, dialect="ardupilotmega")
    assert conn.recv_match(type="HEARTBEAT", blocking=True, timeout=10) is not None   # learns the vehicle
    return conn


def _from_nodes(gcs, sysids, timeout_s: float = 3.0, until: set[str] | None = None) -> dict[int, dict[str, list]]:
    """Per sysid, the messages from (sysid, 191) arriving at the GCS within ``timeout_s`` (or until every
    sysid sent all of ``until``)."""
    got: dict[int, dict[str, list]] = {s: {} for s in sysids}
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        m = gcs.conn.recv_match(blocking=True, timeout=0.1)
        if m is None or m.get_srcSystem() not in got or m.get_srcComponent() != NODE_COMPID:
            continue
        got[m.get_srcSystem()].setdefault(m.get_type(), []).append(m)
        if until is not None and all(until <= set(g) for g in got.values()):
            break
    return got


def _send_companion_traffic(node, sysid: int) -> None:
    mav = node.mav
    mav.debug_vect_send(b"APF_ATT", 123456, 1.5, -2.0, 0.25)
    mav.statustext_send(6, b"APF test")
    mav.named_value_float_send(1000, b"apf_gap", 0.75)
    mav.set_position_target_local_ned_send(0, sysid, 1, 1, 3527, 0, 0, 0, 0.0, 0.0, 0.0, 0, 0, 0, 0, 0)
    mav.adsb_vehicle_send(0xABCDEF, 0, 0, 0, 1000, 0, 0, 0, b"TEST", 0, 1, 3, 0)


@pytest.mark.parametrize("flavor", ["px4", "ardupilot"])
def test_companion_messages_reach_the_ground_station_once_it_has_spoken(make_emulator, clients, flavor):
    emu, base = make_emulator(n=2, flavor=flavor)
    gcs = clients(base, sysid=2)
    nodes = {s: _node(base, s) for s in (1, 2)}
    try:
        # no route to the GCS link yet: nothing heard on it, so nothing is forwarded (both firmwares)
        for s, node in nodes.items():
            _send_companion_traffic(node, s)
        sim_steps(emu, 3)
        assert _from_nodes(gcs, (1, 2), 0.5) == {1: {}, 2: {}}
        # the GCS speaks: its HEARTBEAT from the GCS port to each vehicle's socket (as a ground station
        # answering every vehicle it hears does)
        hb = M.MAVLink_heartbeat_message(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3).pack(gcs.mav)
        for v in emu.vehicles:
            gcs.conn.port.sendto(hb, ("127.0.0.1", v.endpoint.port))
        sim_steps(emu, 3)
        gcs.drain()
        for s, node in nodes.items():
            _send_companion_traffic(node, s)
            node.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID, 0, 1, M.MAV_STATE_ACTIVE)
        sim_steps(emu, 3)
        want = {"DEBUG_VECT", "STATUSTEXT", "NAMED_VALUE_FLOAT", "HEARTBEAT"}
        per = _from_nodes(gcs, (1, 2), 5.0, want if flavor == "ardupilot" else want | {"ADSB_VEHICLE"})
        for s, got in per.items():
            assert want <= set(got), (s, got.keys())
            dv = got["DEBUG_VECT"][0]
            assert (dv.name, dv.time_usec, dv.x, dv.y, dv.z) == ("APF_ATT", 123456, 1.5, -2.0, 0.25)
            assert got["STATUSTEXT"][0].text == "APF test"
            assert got["HEARTBEAT"][0].type == M.MAV_TYPE_ONBOARD_CONTROLLER
            # what is only for the autopilot (its setpoint) is never forwarded; ADS-B only by PX4
            assert "SET_POSITION_TARGET_LOCAL_NED" not in got
            assert ("ADSB_VEHICLE" in got) == (flavor == "px4")
            assert emu.vehicles[s - 1].stats["forwarded_to_gcs"] >= 4
    finally:
        for node in nodes.values():
            node.close()


def test_px4_forwards_nothing_with_mav_1_forward_off(make_emulator, clients):
    """A flight controller's stock MAV_1_FORWARD is 0: the companion's messages stay on its link."""
    emu, base = make_emulator(n=1, flavor="px4")
    gcs = clients(base, sysid=1)
    node = _node(base, 1)
    try:
        gcs.send(M.MAVLink_param_set_message(1, 1, b"MAV_1_FORWARD", 0.0, M.MAV_PARAM_TYPE_REAL32))
        gcs.wait("PARAM_VALUE", lambda p: p.param_id == "MAV_1_FORWARD" and p.param_value == 0.0)
        gcs.drain()
        _send_companion_traffic(node, 1)
        sim_steps(emu, 3)
        assert _from_nodes(gcs, (1,), 0.5) == {1: {}}
        gcs.send(M.MAVLink_param_set_message(1, 1, b"MAV_1_FORWARD", 1.0, M.MAV_PARAM_TYPE_REAL32))
        gcs.wait("PARAM_VALUE", lambda p: p.param_id == "MAV_1_FORWARD" and p.param_value == 1.0)
        _send_companion_traffic(node, 1)
        sim_steps(emu, 3)
        assert "DEBUG_VECT" in _from_nodes(gcs, (1,), 3.0, {"DEBUG_VECT"})[1]
    finally:
        node.close()


def test_relay_listeners_get_the_relay_and_the_other_links_do_not(make_emulator):
    """``relay_listeners``: only those vehicles' guidance links carry the neighbours' GLOBAL_POSITION_INT
    (spawn_cluster --single-process: the two links that feed the process's shared swarm picture); every
    link still carries its own vehicle's telemetry."""
    import socket

    from pymavlink.dialects.v20 import ardupilotmega as mav2

    socks = {}
    for _ in range(20):                 # the four node ports must be free together
        base = free_base_port(6)
        try:
            for s in (1, 2, 3, 4):
                sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                sk.bind(("127.0.0.1", base + s))
                sk.setblocking(False)
                socks[s] = sk
            break
        except OSError:
            for sk in socks.values():
                sk.close()
            socks = {}
    assert socks, "no four free ports in a row"
    emu, _ = make_emulator(n=4, base=base, relay_listeners=(1, 2), relay_rate_hz=10)
    try:
        heard: dict[int, set[int]] = {s: set() for s in socks}
        own: dict[int, int] = {s: 0 for s in socks}
        parsers = {s: mav2.MAVLink(None, 255, 0) for s in socks}
        for _ in range(10):
            sim_steps(emu, 40)          # 0.2 simulated s: two relays
            for s, sk in socks.items():
                while True:
                    try:
                        data = sk.recv(65536)
                    except BlockingIOError:
                        break
                    for m in parsers[s].parse_buffer(data) or []:
                        if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() != s:
                            heard[s].add(m.get_srcSystem())
                        elif m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == s:
                            own[s] += 1
        assert heard == {1: {2, 3, 4}, 2: {1, 3, 4}, 3: set(), 4: set()}
        assert all(n > 10 for n in own.values()), own
    finally:
        for sk in socks.values():
            sk.close()

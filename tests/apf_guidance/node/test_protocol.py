"""The protocol layer: which messages concern the node, the events they become, and the encoders."""

import math

import pytest

from apf_guidance.node import protocol as pr
from apf_guidance.node.link import make_mav
from apf_guidance.node.world import SwarmRole

PARSER = make_mav(255, 0)


def _msg(sysid, compid, build):
    mav = make_mav(sysid, compid)
    return PARSER.parse_buffer(build(mav).pack(mav))[0]


OWNER = SwarmRole()


def _decoder(role=OWNER):
    return pr.Decoder(3, 191, role.hears, frozenset({1, 2, 3}))


def test_own_local_position_and_foreign_ones():
    d = _decoder()
    ev = d.decode(_msg(3, 1, lambda m: m.local_position_ned_encode(1234, 1.5, -2.0, -5.0, 0.1, 0.2, 0.3)))
    assert ev == pr.OwnPosition(1234, 1.5, -2.0, -5.0, pytest.approx(0.1), pytest.approx(0.2), pytest.approx(0.3))
    assert d.decode(_msg(7, 1, lambda m: m.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0))) == \
        pr.Dropped("foreign_local_position")


def test_neighbours_and_threats_follow_the_swarm_role():
    gpi = _msg(2, 1, lambda m: m.global_position_int_encode(5, 473977420, 85455940, 493000, 5000, 10, -20, 30, 0))
    adsb = _msg(2, 1, lambda m: m.adsb_vehicle_encode(0xABC, 1, 2, 0, 3, 9000, 400, -50, b"t1", 0, 1, 3, 0))
    own_gpi = _msg(3, 1, lambda m: m.global_position_int_encode(5, 1, 1, 1, 1, 0, 0, 0, 0))
    assert _decoder().decode(gpi) == pr.NeighbourPosition(2, 473977420, 85455940, 493000, 10, -20, 30)
    assert _decoder().decode(own_gpi) is None                       # the own vehicle is not a neighbour
    th = _decoder().decode(adsb)
    assert th.icao == 0xABC and th.callsign == "t1" and th.ver_vel_cms == -50 and th.flags == 3
    listener = SwarmRole(False, frozenset({1}))
    assert _decoder(listener).decode(gpi) is None and _decoder(listener).decode(adsb) is None


def test_heartbeats_of_the_autopilot_of_peer_nodes_and_of_others():
    d = _decoder()
    assert d.decode(_msg(3, 1, lambda m: m.heartbeat_encode(2, 12, 157, 6 << 16, 4))) == \
        pr.AutopilotHeartbeat(12, 157, 6 << 16, 4)
    assert d.decode(_msg(2, 191, lambda m: m.heartbeat_encode(18, 8, 0, 2, 4))) == pr.PeerStep(2, 2)
    assert d.decode(_msg(9, 191, lambda m: m.heartbeat_encode(18, 8, 0, 2, 4))) is None   # not of the config
    assert d.decode(_msg(255, 190, lambda m: m.heartbeat_encode(6, 8, 0, 0, 4))) is None  # a GCS


def test_acks_commands_params_origin():
    d = _decoder()
    assert d.decode(_msg(3, 1, lambda m: m.command_ack_encode(400, 0, 0, 0, 3, 191))) == pr.Ack(400, 0)
    assert d.decode(_msg(3, 1, lambda m: m.command_ack_encode(400, 0, 0, 0, 0, 0))) == pr.Ack(400, 0)
    assert d.decode(_msg(3, 1, lambda m: m.command_ack_encode(400, 0, 0, 0, 255, 190))) == pr.Dropped("ack_for_other")
    cmd = _msg(255, 190, lambda m: m.command_long_encode(0, 0, 31010, 0, 1, 77, 0, 0, 0, 0, 0))
    assert d.decode(cmd) == pr.FormationCommand(1.0, 77.0, 255, 190)
    assert d.decode(_msg(255, 190, lambda m: m.command_long_encode(4, 0, 31010, 0, 1, 77, 0, 0, 0, 0, 0))) is None
    pv = _msg(3, 1, lambda m: m.param_value_encode(b"GUID_TIMEOUT", 3.0, 9, 5, 0))
    assert d.decode(pv) == pr.ParamValue("GUID_TIMEOUT", 3.0)
    assert d.decode(_msg(3, 1, lambda m: m.gps_global_origin_encode(1, 2, 3, 0))) == pr.Origin(1, 2, 3)


def test_encoders_use_the_masks_and_frame_of_the_setpoint_mode():
    enc = pr.Encoder(make_mav(3, 191), 3)
    assert pr.TYPE_MASK == {"accel": 3135, "velocity": 3527, "velaccel": 3079}
    for mode in pr.TYPE_MASK:
        raw = enc.setpoint(12.345, mode, (1.0, 2.0, 3.0), (4.0, 5.0, 6.0))
        m = PARSER.parse_buffer(raw.pack(enc.mav))[0]
        assert m.time_boot_ms == 12345 and m.type_mask == pr.TYPE_MASK[mode] and m.coordinate_frame == 1
        assert m.target_system == 3 and m.target_component == 1
        assert (m.vx, m.afx) == ((0.0 if mode == "accel" else 1.0), (0.0 if mode == "velocity" else 4.0))
    hb = PARSER.parse_buffer(enc.heartbeat(True, 2).pack(enc.mav))[0]
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.system_status) == (18, 8, 2, 4)
    ack = PARSER.parse_buffer(enc.ack(31010, False, 255, 190).pack(enc.mav))[0]
    assert (ack.result, ack.target_system, ack.target_component) == (2, 255, 190)
    assert pr.stream_requests(0.02, 10.0) == {"LOCAL_POSITION_NED": (32, 20000), "GLOBAL_POSITION_INT": (33, 100000)}


def test_formation_crc_is_exact_in_a_float32_parameter():
    import numpy as np

    c = pr.formation_crc("rectangle")
    assert c < 2 ** 24 and int(np.float32(c)) == c and not math.isnan(c)

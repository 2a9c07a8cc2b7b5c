"""tools/mavlink_router.py: mavlink-router's routing rules on the configuration tools/deploy_config.py writes (the
same plan tests/tools/test_deploy.py runs through a real mavlink-routerd), the header parse, and its refusals."""

from __future__ import annotations

import importlib.util
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sim_autopilot.testing import free_base_port  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import mavlink_frames  # noqa: E402
import mavlink_router  # noqa: E402

_spec = importlib.util.spec_from_file_location("deploy_config", REPO / "tools" / "deploy_config.py")
deploy = importlib.util.module_from_spec(_spec)
sys.modules.setdefault("deploy_config", deploy)
_spec.loader.exec_module(deploy)


def _enc(sysid: int, compid: int) -> mavlink.MAVLink:
    return mavlink.MAVLink(None, sysid, compid)


def test_header_parse_finds_every_frame_and_its_target():
    a = _enc(3, 191)
    cmd = mavlink.MAVLink_command_long_message(7, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(a)
    sp = mavlink.MAVLink_set_position_target_local_ned_message(0, 3, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0).pack(a)
    hb = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(a)
    bcast = mavlink.MAVLink_command_long_message(0, 0, 400, 0, 0, 0, 0, 0, 0, 0, 0).pack(a)   # targets truncated away
    fr, junk = mavlink_frames.frames(b"\x00\x01" + cmd + sp + hb + bcast + cmd[:7])
    assert junk == 2 + 7
    assert [(f.msgid, f.sysid, f.compid, f.target_sys, f.target_comp) for f in fr] == [
        (76, 3, 191, 7, 1), (84, 3, 191, 3, 1), (0, 3, 191, mavlink_frames.NO_TARGET, mavlink_frames.NO_TARGET),
        (76, 3, 191, 0, 0)]
    assert len(bcast) < len(cmd)                                  # MAVLink 2 did truncate the zero targets


def _conf_text(plan) -> str:
    return deploy.router_conf(plan)


class _Udp:
    """A fake flight controller, node or peer. It hears only datagrams from the router's own sockets
    (``from_ports``): a port probed free may still be another test's send target (an emulator in another
    xdist worker streaming to a ground-station port nobody binds), and its traffic is not the router's."""

    def __init__(self, port: int, sysid: int, compid: int, from_ports: frozenset[int]) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        self.peer = None
        self.from_ports = from_ports
        self.foreign = 0                     # datagrams from elsewhere, dropped

    def send(self, msg, addr=None) -> None:
        self.sock.sendto(msg.pack(self.mav), addr or self.peer)

    def heard(self, seconds: float) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            if addr[1] not in self.from_ports:
                self.foreign += 1
                continue
            self.peer = addr
            out += self.mav.parse_buffer(data) or []
        return out

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def routed(tmp_path):
    """The deploy plan of vehicle 1 on loopback, routed by the Python router in a thread."""
    base = free_base_port(4)
    p_fc, p_node, p_mesh, p_peer = base, base + 1, base + 2, base + 3
    plan = deploy.DeployPlan(sysid=1, fc_udp=deploy.Endpoint("127.0.0.1", p_fc), node_port=p_node,
                             mesh_in=deploy.Endpoint("127.0.0.1", p_mesh), peers=(deploy.Endpoint("127.0.0.1", p_peer),))
    router = mavlink_router.Router(mavlink_router.parse_conf(_conf_text(plan), "plan.conf"))
    stop = threading.Event()
    th = threading.Thread(target=router.run, args=(stop.is_set, tmp_path / "router.json"), daemon=True)
    th.start()
    ports = frozenset(ep.sock.getsockname()[1] for ep in router.endpoints)
    fc, node, peer = _Udp(0, 1, 1, ports), _Udp(p_node, 1, 191, ports), _Udp(p_peer, 2, 1, ports)
    try:
        yield router, fc, node, peer, ("127.0.0.1", p_fc), ("127.0.0.1", p_mesh), tmp_path / "router.json"
    finally:
        stop.set()
        th.join(5)
        router.close()
        for s in (fc, node, peer):
            s.close()


def _gpi(lat: int):
    return mavlink.MAVLink_global_position_int_message(0, lat, 0, 0, 0, 0, 0, 0, 0)


def test_the_python_router_forwards_per_the_deploy_plan(routed):
    """The assertions of test_deploy.py::test_a_real_router_forwards_per_the_plan (mavlink-routerd), here always."""
    router, fc, node, peer, fc_addr, mesh_addr, stats_file = routed
    fc.send(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3), fc_addr)
    fc.send(mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0), fc_addr)
    fc.send(_gpi(11), fc_addr)
    got_node = [(m.get_srcSystem(), m.get_type()) for m in node.heard(0.5)]
    got_peer = [(m.get_srcSystem(), m.get_type()) for m in peer.heard(0.3)]
    assert {(1, "HEARTBEAT"), (1, "ATTITUDE"), (1, "GLOBAL_POSITION_INT")} <= set(got_node)
    assert set(got_peer) == {(1, "HEARTBEAT"), (1, "GLOBAL_POSITION_INT")}     # only what a neighbour needs
    # a neighbour's position from the mesh reaches the node, never the flight controller or back to the mesh
    for _ in range(3):
        peer.send(_gpi(22), mesh_addr)
    heard = [(m.get_srcSystem(), m.get_type(), getattr(m, "lat", None)) for m in node.heard(0.5)]
    assert heard.count((2, "GLOBAL_POSITION_INT", 22)) == 3
    assert all(m.get_srcSystem() != 2 for m in fc.heard(0.3))
    assert all(m.get_srcSystem() != 2 for m in peer.heard(0.2))
    # the node's own messages reach the flight controller and the peer (its HEARTBEAT is on the mesh: the swarm's
    # schedule step travels in it); its setpoint, addressed to (1, 1), only the flight controller
    node.send(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3))
    node.send(mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0))
    at_fc = [(m.get_srcComponent(), m.get_type()) for m in fc.heard(0.5)]
    assert (191, "HEARTBEAT") in at_fc and (191, "SET_POSITION_TARGET_LOCAL_NED") in at_fc
    at_peer = [(m.get_srcComponent(), m.get_type()) for m in peer.heard(0.3)]
    assert at_peer == [(191, "HEARTBEAT")]
    # a message for a system never seen goes nowhere, and is counted
    node.send(mavlink.MAVLink_command_long_message(9, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    assert not [m for m in fc.heard(0.3) if m.get_type() == "COMMAND_LONG"]
    stats = router.stats()
    assert stats["guidance"]["no_route"] == 1
    assert stats["mesh_in"]["systems"] == [2] and stats["fc"]["systems"] == [1]


def test_echoes_and_loops_never_go_back():
    """A frame never returns to the endpoint it came from, nor to one behind which its source was seen."""
    base = free_base_port(3)
    text = "\n".join(["[UdpEndpoint a]", "Mode = Server", "Address = 127.0.0.1", f"Port = {base}", "",
                      "[UdpEndpoint b]", "Mode = Server", "Address = 127.0.0.1", f"Port = {base + 1}", "",
                      "[UdpEndpoint c]", "Mode = Server", "Address = 127.0.0.1", f"Port = {base + 2}", ""])
    router = mavlink_router.Router(mavlink_router.parse_conf(text))
    try:
        a, b, c = router.endpoints
        hb = mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3).pack(_enc(5, 1))
        for e, port in ((b, 40001), (c, 40002)):
            e.remote = ("127.0.0.1", port)
        router.route(a, hb, ("127.0.0.1", 40000))
        assert a.stats["rx_frames"] == 1 and b.stats["tx_frames"] == 1 and c.stats["tx_frames"] == 1
        router.route(b, hb, ("127.0.0.1", 40001))      # the same system heard through b too (a loop)
        assert a.stats["tx_frames"] == 0                # a has system 5 behind it: not sent back there
        assert c.stats["tx_frames"] == 2
    finally:
        router.close()


@pytest.mark.parametrize("text, fix", [
    ("[UartEndpoint fc]\nDevice = /dev/ttyS0\n", "mavlink-routerd"),
    ("[UdpEndpoint a]\nMode = Client\nAddress = 127.0.0.1\nPort = 1\n", "Mode = Normal or Mode = Server"),
    ("[UdpEndpoint a]\nMode = Normal\nAddress = 127.0.0.1\nPort = 99999\n", "1..65535"),
    ("[UdpEndpoint a]\nMode = Normal\nAddress = 127.0.0.1\nPort = 1\nAllowMsgIdOut = 0,x\n", "comma-separated"),
    ("[UdpEndpoint a]\nMode = Normal\nAddress = 127.0.0.1\nPort = 1\nFlowControl = true\n", "unknown key"),
    ("[General]\nTcpServerPort = 5760\n", "TcpServerPort = 0"),
    ("[UdpEndpoint a]\nMode = Normal\nAddress = 127.0.0.1\nPort = 1\n", "at least two"),
])
def test_configurations_it_cannot_run_are_refused_with_the_fix(text, fix):
    with pytest.raises(mavlink_router.ConfError, match=fix):
        mavlink_router.parse_conf(text, "x.conf")


def test_the_cli_reports_a_bad_file_in_one_line(tmp_path):
    conf = tmp_path / "bad.conf"
    conf.write_text("[UartEndpoint fc]\nDevice = /dev/ttyS0\n")
    r = subprocess.run([sys.executable, str(REPO / "tools" / "mavlink_router.py"), "-c", str(conf)],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "bad.conf [UartEndpoint fc]" in r.stderr and "Traceback" not in r.stderr

"""tools/vehicle_network.py: the namespaced vehicle network's layout and router configurations (pure), and, as root,
the namespaces themselves: built, carrying MAVLink from a flight controller through its serial line, router, the
mesh radio and the other vehicle's router to that vehicle's node, and removed without a trace."""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import mavlink_router  # noqa: E402
import vehicle_network as vn  # noqa: E402

PREFIX = vn.own_prefix("t")      # per process: xdist workers and other suites keep apart
NO_NETNS = vn.netns_unavailable_reason(PREFIX) if sys.platform == "linux" else "network namespaces are Linux only"
needs_netns = pytest.mark.skipif(NO_NETNS is not None, reason=f"no network namespaces here: {NO_NETNS}")


def test_layout_builds_everything_inside_its_own_namespaces():
    lay = vn.Layout("net-", (1, 2, 5))
    assert lay.namespaces() == ["net-fc", "net-mesh", "net-v1", "net-v2", "net-v5"]
    for cmd in lay.setup_commands():
        # every command names a namespace of the layout: nothing is created in the host's
        assert cmd[:3] == ["ip", "netns", "add"] and cmd[3] in lay.namespaces() or \
            cmd[:2] == ["ip", "-n"] and cmd[2] in lay.namespaces(), cmd
    addrs = [c[c.index("add") + 1] for c in lay.setup_commands() if "addr" in c]
    assert addrs and all(a.startswith(("10.211.0.", "10.212.")) for a in addrs)
    assert vn.Layout.fc_line(5) == ("10.212.5.1", "10.212.5.2") and vn.Layout.mesh_host(5) == "10.211.0.5"
    assert all(c[:4] == ["ip", "netns", "exec", "net-mesh"] and "netem" in c
               for c in lay.netem_commands(0.05, 50, 20))
    assert lay.netem_commands(0.05, 50, 20)[0][-6:] == ["netem", "delay", "50ms", "20ms", "loss", "5%"]


@pytest.mark.parametrize("prefix, sysids", [("Net-", (1,)), ("net-toolongprefix", (1,)), ("net-", (0,)),
                                            ("net-", (1, 1)), ("net-", (251,))])
def test_impossible_layouts_are_refused(prefix, sysids):
    with pytest.raises(ValueError):
        vn.Layout(prefix, sysids)


def test_each_vehicles_router_runs_the_deployment_recipe():
    """The configurations are tools/deploy_config.py's, and the Python router reads them."""
    loop = vn.ClusterNetwork("loopback", (1, 2, 3), 20000)
    eps = {e.name: e for e in mavlink_router.parse_conf(loop.router_conf(2))}
    assert (eps["fc"].host, eps["fc"].port, eps["fc"].server) == ("127.0.0.1", 20002, True)   # where the emulator sends
    assert (eps["guidance"].port, loop.node_port(2)) == (22002, 22002)
    assert (eps["mesh_in"].port, eps["mesh_in"].out.allow[1]) == (23002, frozenset({0}))
    assert sorted(e.port for n, e in eps.items() if n.startswith("mesh_peer")) == [23001, 23003]
    radio = vn.ClusterNetwork("loopback", (1, 2, 3), 20000, vn.MeshImpairment(loss=0.05))
    eps = {e.name: e for e in mavlink_router.parse_conf(radio.router_conf(2))}
    assert [(e.host, e.port) for n, e in eps.items() if n.startswith("mesh_peer")] == [("127.0.0.1", 23000)]
    ns = vn.ClusterNetwork("netns", (1, 2), 20000, vn.MeshImpairment(loss=0.05), prefix="net-")
    eps = {e.name: e for e in mavlink_router.parse_conf(ns.router_conf(1))}
    assert (eps["fc"].host, eps["fc"].port) == ("10.212.1.2", vn.FC_PORT)
    assert (eps["mesh_in"].host, eps["guidance"].port) == ("10.211.0.1", vn.NODE_PORT)
    assert [(e.host, e.port) for n, e in eps.items() if n.startswith("mesh_peer")] == [(vn.RADIO_HOST, vn.MESH_PORT)]
    kids, files = ns.children("python3", Path("/run"), None)
    assert [k.kind for k in kids] == ["router", "router", "serial", "radio"]
    assert kids[0].cmd[:4] == ["ip", "netns", "exec", "net-v1"] and kids[3].cmd[:4] == ["ip", "netns", "exec", "net-mesh"]
    assert kids[2].cmd[:2] == ["python3", str(REPO / "tools" / "serial_link.py")]      # from the fc namespace
    assert ns.node_wrap(2, ["apf-guidance"]) == ["ip", "netns", "exec", "net-v2", "apf-guidance"]
    with pytest.raises(ValueError, match="partitions"):
        vn.ClusterNetwork("netns", (1, 2), 20000, vn.MeshImpairment(partitions=("1@1+1",)), netem=True)


@needs_netns
def test_netem_detection_says_what_the_kernel_has():
    why = vn.netem_unavailable_reason(PREFIX)
    assert why is None or "netem" in why
    assert vn.leftover_namespaces(PREFIX) == []                # the scratch namespace is gone


@needs_netns
def test_a_failure_half_way_leaves_no_namespace(monkeypatch):
    lay = vn.Layout(PREFIX, (1, 2))
    real = lay.setup_commands()
    monkeypatch.setattr(vn.Layout, "setup_commands", lambda self: real[:6] + [["ip", "-n", PREFIX + "fc", "bogus"]])
    with pytest.raises(vn.NetworkError, match="bogus"), vn.VehicleNetwork(lay):
        pass
    assert vn.leftover_namespaces(PREFIX) == []


@contextlib.contextmanager
def _in(ns: str):
    back = vn.enter_netns(ns)
    try:
        yield
    finally:
        back()


def _udp(host: str, port: int) -> socket.socket:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind((host, port))
    s.settimeout(0.05)
    return s


def _heard(sock: socket.socket, seconds: float) -> list:
    mav = mavlink.MAVLink(None)
    mav.robust_parsing = True
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        try:
            data, addr = sock.recvfrom(4096)
        except TimeoutError:
            continue
        out += [(m, addr) for m in mav.parse_buffer(data) or []]
    return out


@needs_netns
def test_mavlink_crosses_the_namespaced_network_and_nothing_is_left(tmp_path):
    base = 20000
    plan = vn.ClusterNetwork("netns", (1, 2), base, vn.MeshImpairment(delay_ms=5), prefix=PREFIX)
    procs: list[subprocess.Popen] = []
    socks: list[socket.socket] = []
    with vn.VehicleNetwork(plan.layout) as net:
        assert sorted(vn.leftover_namespaces(PREFIX)) == sorted(plan.layout.namespaces())
        kids, files = plan.children(sys.executable, tmp_path, None)
        for path, text in files.items():
            path.write_text(text)
        try:
            with _in(plan.layout.fc_ns):           # the flight controllers (here: two sockets) and the serial lines
                fcs = {s: _udp("127.0.0.1", base + 1000 + s) for s in (1, 2)}
                for k in kids:
                    procs.append(subprocess.Popen(k.cmd, stdout=open(tmp_path / f"{k.name}.log", "wb"),  # noqa: SIM115
                                                  stderr=subprocess.STDOUT, start_new_session=True))
            socks += fcs.values()
            nodes = {}
            for s in (1, 2):
                with _in(plan.layout.vehicle_ns(s)):
                    nodes[s] = _udp("127.0.0.1", vn.NODE_PORT)
            socks += nodes.values()
            enc = {s: mavlink.MAVLink(None, s, 1) for s in (1, 2)}
            gpi = {s: mavlink.MAVLink_global_position_int_message(100, s * 11, 0, 0, 0, 0, 0, 0, 0) for s in (1, 2)}
            got: dict[int, set] = {1: set(), 2: set()}
            router_addr = {}
            end = time.monotonic() + 30
            while time.monotonic() < end and not (got[1] >= {1, 2} and got[2] >= {1, 2}):
                for s in (1, 2):               # the autopilots stream, as real ones do, until every node heard both
                    fcs[s].sendto(gpi[s].pack(enc[s]), ("127.0.0.1", base + s))
                for s in (1, 2):
                    for m, addr in _heard(nodes[s], 0.1):
                        got[s].add(m.get_srcSystem())
                        router_addr[s] = addr
            assert got == {1: {1, 2}, 2: {1, 2}}, f"heard {got}; logs in {tmp_path}"
            # node 1 answers its router; the setpoint reaches flight controller 1 from the address it expects
            sp = mavlink.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3527, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0, 0)
            for _ in range(3):
                fcs[1].sendto(gpi[1].pack(enc[1]), ("127.0.0.1", base + 1))
                nodes[1].sendto(sp.pack(mavlink.MAVLink(None, 1, 191)), router_addr[1])
            at_fc = [(m.get_type(), a) for m, a in _heard(fcs[1], 0.5)]
            assert ("SET_POSITION_TARGET_LOCAL_NED", ("127.0.0.1", base + 1)) in at_fc
            assert not [m for m, _ in _heard(fcs[2], 0.3) if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]
        finally:
            for s in socks:
                s.close()
            for p in procs:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
            for p in procs:
                p.wait(10)
        assert net.made                           # removed on leaving the block
    assert vn.leftover_namespaces(PREFIX) == []
    assert all(p.returncode == 0 for p in procs), [p.returncode for p in procs]

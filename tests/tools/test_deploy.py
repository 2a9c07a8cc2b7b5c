"""The companion deployment: the router configuration tools/deploy_config.py writes, what a real mavlink-routerd
does with it, and the node started from the systemd unit's own command line."""

from __future__ import annotations

import configparser
import importlib.util
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from sim_autopilot.testing import free_base_port  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
UNIT = REPO / "configs" / "deploy" / "apf-guidance@.service"
_spec = importlib.util.spec_from_file_location("deploy_config", REPO / "tools" / "deploy_config.py")
deploy = importlib.util.module_from_spec(_spec)
sys.modules["deploy_config"] = deploy      # dataclasses look their module up while the class is built
_spec.loader.exec_module(deploy)


def _ini(text: str) -> configparser.ConfigParser:
    cp = configparser.ConfigParser(interpolation=None, strict=True)
    cp.optionxform = str
    cp.read_string(text)
    return cp


def _plan(**kw) -> deploy.DeployPlan:
    base = dict(sysid=3, fc_device="/dev/ttyAMA0", fc_baud=921600, mesh_in=deploy.Endpoint("0.0.0.0", 14600),
                peers=(deploy.Endpoint("10.10.0.1", 14600), deploy.Endpoint("10.10.0.2", 14600)))
    base.update(kw)
    return deploy.DeployPlan(**base)


def test_router_conf_routes_only_what_each_link_needs():
    cp = _ini(deploy.router_conf(_plan(gcs=deploy.Endpoint("0.0.0.0", 14550))))
    assert cp["UartEndpoint fc"]["Device"] == "/dev/ttyAMA0" and cp["UartEndpoint fc"]["Baud"] == "921600"
    assert cp["UartEndpoint fc"]["AllowSrcSysOut"] == "3,255"          # own companion + ground station only
    assert cp["UdpEndpoint guidance"]["Port"] == str(deploy.DEFAULT_NODE_PORT)
    assert "AllowSrcSysOut" not in cp["UdpEndpoint guidance"]           # the node hears everything
    assert cp["UdpEndpoint mesh_in"]["AllowSrcSysOut"] == "0"           # nothing goes back on the input
    for k in (1, 2):
        peer = cp[f"UdpEndpoint mesh_peer_{k}"]
        assert peer["Mode"] == "Normal" and peer["AllowSrcSysOut"] == "3"  # never relays other vehicles
        assert peer["AllowMsgIdOut"] == f"{mavlink.MAVLINK_MSG_ID_HEARTBEAT},{mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT}"
    assert cp["UdpEndpoint gcs"]["Mode"] == "Server"
    assert cp["General"]["TcpServerPort"] == "0"


@pytest.mark.parametrize("kw, fix", [
    (dict(sysid=0), "1..250"),
    (dict(fc_device=None), "exactly one"),
    (dict(mesh_in=None), "--mesh"),
    (dict(gcs=deploy.Endpoint("0.0.0.0", 14600)), "collide"),
])
def test_impossible_plans_are_refused_with_the_fix(kw, fix):
    with pytest.raises(deploy.PlanError, match=fix):
        deploy.router_conf(_plan(**kw))


@pytest.mark.parametrize("argv, fix", [
    (["--fc", "COM3"], "serial device"),
    (["--fc", "/dev/ttyS0:fast"], "baud"),
    (["--fc", "/dev/ttyS0", "--mesh", "0.0.0.0:99999"], "out of range"),
])
def test_cli_errors_name_the_option(tmp_path, argv, fix, capsys):
    with pytest.raises(SystemExit) as ex:
        deploy.main(["--sysid", "3", "--out", str(tmp_path), *argv])
    assert ex.value.code == 2 and fix in capsys.readouterr().err


def test_cli_writes_both_files(tmp_path):
    assert deploy.main(["--sysid", "4", "--fc", "/dev/ttyACM0:115200", "--mesh", "0.0.0.0", "--peer", "10.1.0.9",
                        "--out", str(tmp_path)]) == 0
    cp = _ini((tmp_path / "mavlink-router.conf").read_text())
    assert cp["UdpEndpoint mesh_peer_1"]["Address"] == "10.1.0.9"
    env = dict(line.split("=", 1) for line in (tmp_path / "apf-guidance.env").read_text().splitlines()
               if line and not line.startswith("#"))
    assert env["APF_UDP_PORT"] == str(deploy.DEFAULT_NODE_PORT) and env["APF_MISSION"].endswith(".yaml")


def _free_udp_ports(n: int) -> list[int]:
    base = free_base_port(n)
    return list(range(base, base + n))


class _Udp:
    """A test endpoint on 127.0.0.1 speaking MAVLink 2 as one (sysid, compid)."""

    def __init__(self, port: int, sysid: int, compid: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.1)
        self.mav = mavlink.MAVLink(None, sysid, compid)
        self.mav.robust_parsing = True
        self.peer: tuple | None = None

    def send(self, msg, addr=None) -> None:
        self.sock.sendto(msg.pack(self.mav), addr or self.peer)

    def heard(self, seconds: float, keep=lambda m: True) -> list:
        out, end = [], time.monotonic() + seconds
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(4096)
            except TimeoutError:
                continue
            self.peer = addr
            out += [m for m in (self.mav.parse_buffer(data) or []) if keep(m)]
        return out

    def close(self) -> None:
        self.sock.close()


def _gpi(sysid_lat: int):
    return mavlink.MAVLink_global_position_int_message(0, sysid_lat, 0, 0, 0, 0, 0, 0, 0)


@pytest.mark.slow
@pytest.mark.skipif(not os.environ.get("APF_MAVLINK_ROUTERD"), reason="set APF_MAVLINK_ROUTERD to a mavlink-routerd "
                    "binary (tools/sitl/build_mavlink_router.sh builds one)")
def test_a_real_router_forwards_per_the_plan(tmp_path):
    p_fc, p_node, p_mesh, p_peer = _free_udp_ports(4)
    plan = deploy.DeployPlan(sysid=1, fc_udp=deploy.Endpoint("127.0.0.1", p_fc), node_port=p_node,
                             mesh_in=deploy.Endpoint("127.0.0.1", p_mesh), peers=(deploy.Endpoint("127.0.0.1", p_peer),))
    conf = tmp_path / "router.conf"
    conf.write_text(deploy.router_conf(plan))
    fc, node, peer = _Udp(0, 1, 1), _Udp(p_node, 1, 191), _Udp(p_peer, 2, 1)
    router = subprocess.Popen([os.environ["APF_MAVLINK_ROUTERD"], "-c", str(conf)], stdout=subprocess.DEVNULL,
                              stderr=subprocess.STDOUT)
    try:
        def src(m):
            return (m.get_srcSystem(), m.get_type())
        # the vehicle's own traffic reaches the node and, filtered, the peer (routerd needs a moment to bind:
        # the autopilot repeats, as a real one streams)
        got_node, got_peer = [], []
        end = time.monotonic() + 20
        while time.monotonic() < end and not (got_node and got_peer):
            fc.send(mavlink.MAVLink_heartbeat_message(2, 3, 0, 0, 0, 3), ("127.0.0.1", p_fc))
            fc.send(mavlink.MAVLink_attitude_message(0, 0, 0, 0, 0, 0, 0), ("127.0.0.1", p_fc))
            fc.send(_gpi(11), ("127.0.0.1", p_fc))
            got_node += [src(m) for m in node.heard(0.2)]
            got_peer += [src(m) for m in peer.heard(0.05)]
        assert (1, "GLOBAL_POSITION_INT") in got_node and (1, "ATTITUDE") in got_node + node.heard(0.3)
        got_peer += [src(m) for m in peer.heard(0.5)]
        assert (1, "GLOBAL_POSITION_INT") in got_peer and (1, "HEARTBEAT") in got_peer
        assert (1, "ATTITUDE") not in got_peer                      # only what a neighbour needs
        # a neighbour's position from the mesh reaches the node, never the flight controller or back to the mesh
        for _ in range(5):
            peer.send(_gpi(22), ("127.0.0.1", p_mesh))
        heard = [(m.get_srcSystem(), m.get_type(), getattr(m, "lat", None)) for m in node.heard(1.0)]
        assert (2, "GLOBAL_POSITION_INT", 22) in heard
        assert all(m.get_srcSystem() != 2 for m in fc.heard(0.5))
        assert all(m.get_srcSystem() != 2 for m in peer.heard(0.3))
        # the node's own messages reach the flight controller and the peer
        node.send(mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3))
        assert any(src(m) == (1, "HEARTBEAT") and m.get_srcComponent() == 191 for m in fc.heard(1.0))
    finally:
        router.terminate()
        router.wait(5)
        for s in (fc, node, peer):
            s.close()


def _exec_start(env: dict[str, str], sysid: int) -> list[str]:
    """The unit's ExecStart as systemd expands it: %i, ${VAR} (one word) and $VAR (split on spaces)."""
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str
    cp.read_string(UNIT.read_text())
    words = []
    for w in shlex.split(cp["Service"]["ExecStart"].replace("%i", str(sysid))):
        if w.startswith("$") and not w.startswith("${"):
            words += env.get(w[1:], "").split()
            continue
        for k, v in env.items():
            w = w.replace("${" + k + "}", v)
        words.append(w)
    return words


def test_unit_is_a_notify_service_with_a_watchdog_that_never_arms():
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str
    cp.read_string(UNIT.read_text())
    s = cp["Service"]
    assert s["Type"] == "notify" and float(s["WatchdogSec"]) > 0 and s["Restart"] == "on-failure"
    assert "--arm" not in s["ExecStart"]


@pytest.mark.slow
def test_node_runs_from_the_units_command_line(tmp_path):
    """The unit's ExecStart, with the environment tools/deploy_config.py writes, against the emulator: the node
    tells systemd READY=1, pings the watchdog from its loop, writes its log and stops cleanly on SIGTERM."""
    base = free_base_port(4)
    scenario = REPO / "tests" / "e2e" / "configs" / "one_step.yaml"
    assert deploy.main(["--sysid", "1", "--fc", f"udpserver:127.0.0.1:{base + 3}", "--node-port", str(base + 1),
                        "--mission", str(scenario), "--out", str(tmp_path)]) == 0
    env = dict(line.split("=", 1) for line in (tmp_path / "apf-guidance.env").read_text().splitlines()
               if line and not line.startswith("#"))
    words = _exec_start(env, 1)
    assert words[:2] == ["/usr/bin/env", "apf-guidance"]
    args = words[2:]
    log_at = args.index("--log") + 1
    assert "{utc}" in args[log_at]
    args[log_at] = str(tmp_path / Path(args[log_at]).name)     # /var/log is the unit's LogsDirectory
    notify = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(notify))
    ns.settimeout(1.0)
    emu = subprocess.Popen([sys.executable, "-m", "sim_autopilot", "--scenario", str(scenario), "--base-port",
                            str(base), "--flavor", "ardupilot", "--duration", "120"], cwd=REPO,
                           stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    node = subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", *args], cwd=REPO,
                            env={**os.environ, "NOTIFY_SOCKET": str(notify), "WATCHDOG_USEC": "400000"},
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        got: list[bytes] = []
        end = time.monotonic() + 60
        while time.monotonic() < end and got.count(b"WATCHDOG=1") < 3:
            try:
                got.append(ns.recv(512))
            except TimeoutError:
                assert node.poll() is None, node.communicate()[0]
        assert any(g.startswith(b"READY=1") for g in got), got
        assert got.count(b"WATCHDOG=1") >= 3, got
        node.send_signal(signal.SIGTERM)
        out, _ = node.communicate(timeout=30)
        assert node.returncode == 0, out
        logs = list(tmp_path.glob("node_1_*.mcap"))
        assert len(logs) == 1 and "{utc}" not in logs[0].name and logs[0].stat().st_size > 0
    finally:
        for p in (node, emu):
            if p.poll() is None:
                p.kill()
                p.wait(10)
        ns.close()

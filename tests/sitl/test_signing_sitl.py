"""MAVLink 2 signing against real ArduCopter SITL (issue 11 item 3): run with ``pytest -m sitl`` when
APF_SITL_ARDUCOPTER names the arducopter binary (tools/sitl/build_arducopter.sh builds it outside this
repository); skipped otherwise, like the other SITL tests.

Wiring (127.0.0.1, ports from the OS, no router): SITL's serial0 -- ArduPilot's channel 0, which it treats as
the secure USB link and on which it always accepts unsigned packets -- goes to this test's ground station, which
sets the key up there with SETUP_SIGNING, as MAVProxy's ``signing setup`` does; serial1 (channel 1, MAVLink 2)
is the companion link. On it: an unsigned command is never answered and a signed one is; a node without the
key never gets the vehicle armed; the node with the key flies it."""

from __future__ import annotations

import os
import re
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
CONFIG = REPO / "tests" / "e2e" / "configs" / "one_step.yaml"
ARDUCOPTER = os.environ.get("APF_SITL_ARDUCOPTER")
pytestmark = [
    pytest.mark.sitl, pytest.mark.slow, pytest.mark.timeout(600),
    pytest.mark.skipif(not (ARDUCOPTER and os.access(ARDUCOPTER, os.X_OK)),
                       reason="set APF_SITL_ARDUCOPTER (tools/sitl/build_arducopter.sh)"),
]
sys.path.insert(0, str(REPO / "tools"))
os.environ.setdefault("MAVLINK20", "1")
KEY = bytes(range(101, 133))
REQUEST_MESSAGE, AUTOPILOT_VERSION = 512, 148


def _udp_ports(n: int) -> list[int]:
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(n)]
    for s in socks:
        s.bind(("127.0.0.1", 0))
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


class Companion:
    """A raw client on the companion port: the vehicle sends to it; it answers the vehicle's address."""

    def __init__(self, port: int, key: bytes | None) -> None:
        from apf_guidance.node.link import make_mav
        from apf_guidance.node.signing import LinkSigning

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.2)
        self.mav = make_mav(1, 191)
        self.signing = None if key is None else LinkSigning(key)
        if self.signing is not None:
            self.signing.attach(self.mav)
        self.addr = None
        self.signed_seen = False           # a MAVLink 2 frame with the signed flag (incompat_flags 0x01) arrived

    def messages(self, seconds: float):
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            try:
                data, self.addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            self.signed_seen |= len(data) > 2 and data[0] == 0xFD and bool(data[2] & 0x01)
            yield from self.mav.parse_buffer(data) or []

    def ack_for(self, command: int, seconds: float) -> int | None:
        """Send COMMAND_LONG ``command`` (REQUEST_MESSAGE AUTOPILOT_VERSION) and return its ACK's result."""
        for _ in self.messages(10.0):
            if self.addr is not None:
                break
        assert self.addr is not None, "SITL sent nothing to the companion port"
        if self.signing is not None:
            self.signing.before_send()
        self.sock.sendto(self.mav.command_long_encode(1, 1, command, 0, AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)
                         .pack(self.mav), self.addr)
        for m in self.messages(seconds):
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return m.result
        return None

    def close(self) -> None:
        self.sock.close()


def test_arducopter_with_a_key_refuses_unsigned_and_flies_signed(tmp_path):
    from sitl_cluster import Ground, Procs

    from apf_guidance.node.signing import signing_now
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(CONFIG)
    key_file = tmp_path / "swarm.key"
    key_file.write_bytes(KEY)
    extra = tmp_path / "serial1.parm"
    extra.write_text("SERIAL1_PROTOCOL 2\n")          # the companion link speaks MAVLink 2 (signing needs it)
    defaults = Path(ARDUCOPTER).resolve().parents[3] / "Tools/autotest/default_params/copter.parm"
    gcs_port, companion_port = _udp_ports(2)
    ground = Ground(gcs_port, sc, [1])
    procs = Procs(tmp_path)
    (tmp_path / "sitl").mkdir()
    try:
        procs.start("sitl", [ARDUCOPTER, "--model", "+", "--speedup", "1", "--defaults", f"{defaults},{extra}",
                             "-I", "90", "--sysid", "1", "--home", f"{sc.home_lat_deg},{sc.home_lon_deg},"
                             f"{sc.home_alt_msl_m},0", "--serial0", f"udpclient:127.0.0.1:{gcs_port}",
                             "--serial1", f"udpclient:127.0.0.1:{companion_port}"], cwd=tmp_path / "sitl")
        t_end = time.monotonic() + 60
        while ground.router_addr is None and time.monotonic() < t_end:
            ground.poll(0.5)
        assert ground.router_addr is not None, "no MAVLink from SITL on serial0"
        # the key, on the secure channel (as MAVProxy's "signing setup"); SITL keeps it in its eeprom.bin (tmp_path)
        setup = ground.mav.setup_signing_encode(1, 1, list(KEY), signing_now())
        ground.sock.sendto(setup.pack(ground.mav), ground.router_addr)

        unsigned = Companion(companion_port, None)
        try:
            for _ in unsigned.messages(5.0):
                pass
            assert unsigned.signed_seen, "SITL does not sign after SETUP_SIGNING"
            assert unsigned.ack_for(REQUEST_MESSAGE, 5.0) is None          # refused: never answered
        finally:
            unsigned.close()
        signed = Companion(companion_port, KEY)
        try:
            assert signed.ack_for(REQUEST_MESSAGE, 5.0) == 0               # ACCEPTED
        finally:
            signed.close()

        t_end = time.monotonic() + 180
        while not ground.prearm.get(1) and time.monotonic() < t_end:
            ground.poll(0.5)
        assert ground.prearm.get(1), "pre-arm checks not passing after 180 s"
        node = [sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1", "--udp", str(companion_port),
                "--config", str(CONFIG), "--arm"]
        # without the key: the node hears the (signed) telemetry and asks for GUIDED and arming, unsigned
        procs.start("node_nokey", node)
        ground.poll(30.0)
        procs.signal("node_nokey", signal.SIGINT)
        procs.procs["node_nokey"][0].wait(20)
        assert ground.pos[1][2] > -0.5, "the vehicle left the ground for a node without the key"
        log = (tmp_path / "node_nokey.log").read_text(errors="replace")
        assert "in control" not in log, log[-2000:]
        # with the key: it flies
        procs.start("node", [*node, "--signing-key", str(key_file)])
        t_end = time.monotonic() + 120
        while time.monotonic() < t_end and not (1 in ground.pos and ground.pos[1][2] < -3.0
                                                 and np.linalg.norm(ground.pos[1][:2]) > 3.0):
            ground.poll(0.5)
        assert ground.pos[1][2] < -3.0 and np.linalg.norm(ground.pos[1][:2]) > 3.0, ground.pos
        procs.signal("node", signal.SIGINT)
        procs.procs["node"][0].wait(20)
        log = (tmp_path / "node.log").read_text(errors="replace")
        m = re.search(r"node 1 stats .* signing_rejected=(\d+)", log)
        assert m is not None, log[-2000:]
    finally:
        procs.stop_all()

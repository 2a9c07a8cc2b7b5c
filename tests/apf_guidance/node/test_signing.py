"""MAVLink 2 signing on the node's link (issue 11): the key file (the emulator reads it the same way), the
timestamps, refusal of unsigned and wrongly signed input on both link kinds, and the node against the signing
emulator over real UDP: the same key flies; no key or another key never moves the vehicle."""

from __future__ import annotations

import asyncio
import hashlib
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")

from apf_guidance.node import signing as sg  # noqa: E402
from apf_guidance.node.config import NodeSettings, load_guidance  # noqa: E402
from apf_guidance.node.link import UdpServerLink, make_mav, open_link  # noqa: E402
from apf_guidance.node.node import GuidanceNode  # noqa: E402
from apf_guidance.node.protocol import MAV_CMD_USER_1  # noqa: E402
from apf_guidance.scenario import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
ONE_STEP = REPO / "tests" / "e2e" / "configs" / "one_step.yaml"
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
KEY = bytes(range(1, 33))


def _key_file(tmp_path: Path, data: bytes, name: str = "key") -> Path:
    f = tmp_path / name
    f.write_bytes(data)
    return f


def _signed_mav(sysid: int, compid: int, key: bytes, link_id: int = 0):
    mav = make_mav(sysid, compid)
    sg.LinkSigning(key, link_id).attach(mav)
    return mav


# ------------------------------------------------------------------------------------------ key file
def test_key_file_formats_match_mavproxy(tmp_path):
    assert sg.load_signing_key(_key_file(tmp_path, KEY)) == KEY                                  # 32 raw bytes
    assert sg.load_signing_key(_key_file(tmp_path, (KEY.hex() + "\n").encode())) == KEY           # 64 hex digits
    assert sg.load_signing_key(_key_file(tmp_path, KEY.hex().upper().encode())) == KEY
    # anything else is a passphrase: MAVProxy's "signing setup PASS" sends SHA-256(PASS) as the key
    assert sg.load_signing_key(_key_file(tmp_path, b"swarm-secret\n")) == hashlib.sha256(b"swarm-secret").digest()
    assert sg.load_signing_key(_key_file(tmp_path, b"ab" * 31)) == hashlib.sha256(b"ab" * 31).digest()


@pytest.mark.parametrize(("content", "needle"), [
    (None, "No such file"), (b"", "empty"), (b" \n", "empty"), (bytes(32), "all-zero"),
    (b"00" * 32, "all-zero"), (b"\xff\xfe\x00" * 20, "binary"), ("dir", "directory"),
])
def test_a_bad_key_file_is_one_line_naming_the_file_never_the_key(tmp_path, content, needle):
    f = tmp_path / "k"
    if content == "dir":
        f.mkdir()
    elif content is not None:
        f.write_bytes(content)
    with pytest.raises(sg.SigningKeyError) as err:
        sg.load_signing_key(f)
    text = str(err.value)
    assert str(f) in text and needle in text and "\n" not in text, text


def test_the_emulator_reads_key_files_with_the_same_function(tmp_path):
    from sim_autopilot import network

    assert network.load_signing_key is sg.load_signing_key
    bad = _key_file(tmp_path, b"")
    res = subprocess.run([sys.executable, "-m", "sim_autopilot", "--n", "1", "--signing-key", str(bad), "--duration",
                          "1"], capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    assert res.returncode == 2 and res.stderr.strip().splitlines() == [
        f"sim-autopilot: signing key file {bad}: empty; write 32 bytes, 64 hex digits or a passphrase"], res.stderr


def test_cli_bad_key_file_exits_2_with_one_line(tmp_path):
    bad = _key_file(tmp_path, bytes(32))
    res = subprocess.run([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1", "--config", str(ONE_STEP),
                          "--signing-key", str(bad)], capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("apf-guidance: signing key file ") and str(bad) in lines[0]


def test_config_key_file_is_relative_to_the_config(tmp_path):
    from apf_guidance.node import cli

    cfg = tmp_path / "site.yaml"
    cfg.write_text(ONE_STEP.read_text().replace("guidance: {start_timeout_s: 3}",
                                                "guidance: {start_timeout_s: 3, signing_key_file: keys/swarm.key}"))
    sc = load_scenario(cfg)
    assert cli._config_key_file(sc, load_guidance(sc)) == str(tmp_path / "keys" / "swarm.key")
    assert cli._config_key_file(load_scenario(ONE_STEP), load_guidance(load_scenario(ONE_STEP))) is None


# ------------------------------------------------------------------------------------------ timestamps
def test_timestamps_never_go_backwards_and_follow_the_clock():
    clock = [1000]
    s = sg.LinkSigning(KEY, clock=lambda: clock[0])
    mav = make_mav(1, 191)
    s.attach(mav)
    stamps = []
    for t in (1000, 1000, 5000, 2000, 2000):     # the clock is stepped back after 5000
        clock[0] = t
        s.before_send()
        buf = mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)
        stamps.append(int.from_bytes(buf[-12:-6], "little"))
    assert stamps == [1000, 1001, 5000, 5001, 5002]
    assert sg.signing_now(sg.EPOCH_2015_S + 1.5) == 150_000 and sg.signing_now(0.0) == 0


def test_the_state_file_restarts_past_the_last_timestamp(tmp_path):
    state = tmp_path / "sig.state"
    clock = [10_000_000]
    a = sg.LinkSigning(KEY, state_file=state, clock=lambda: clock[0])
    mav = make_mav(1, 191)
    a.attach(mav)
    for _ in range(5):
        a.before_send()
        mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)
    a.save()                                       # as at close
    last = int(state.read_text())
    clock[0] = 1                                   # restarted with a clock far behind (no RTC)
    b = sg.LinkSigning(KEY, state_file=state, clock=lambda: clock[0])
    mav2 = make_mav(1, 191)
    b.attach(mav2)
    assert mav2.signing.timestamp == last + sg.RESTART_MARGIN > 10_000_004


# ------------------------------------------------------------------------------------------ the UDP link
async def _until(cond, timeout_s: float = 5.0) -> None:
    t_end = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < t_end, "condition not met in time"
        await asyncio.sleep(0.01)


async def test_udp_link_refuses_forged_unsigned_wrongly_signed_and_replayed_input(unused_udp_port):
    port = unused_udp_port
    link = UdpServerLink(3, 191, "127.0.0.1", port)
    link.enable_signing(sg.LinkSigning(KEY))
    got = []
    await link.start(lambda m, wall, addr: got.append(m.get_type()))
    ap, forger = (socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(2))
    for s in (ap, forger):
        s.bind(("127.0.0.1", 0))
    try:
        good = _signed_mav(3, 1, KEY)
        hb = good.heartbeat_encode(2, 12, 0, 0, 3).pack(good)
        ap.sendto(hb, ("127.0.0.1", port))
        await _until(lambda: got == ["HEARTBEAT"])
        plain, wrong = make_mav(3, 1), _signed_mav(3, 1, b"\x05" * 32)
        to_node = ("127.0.0.1", port)
        forger.sendto(plain.command_long_encode(3, 191, MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0).pack(plain), to_node)
        forger.sendto(plain.set_position_target_local_ned_encode(0, 3, 1, 1, 3527, 0, 0, 0, 5, 0, 0, 0, 0, 0, 0, 0)
                      .pack(plain), to_node)
        forger.sendto(wrong.command_long_encode(3, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(wrong), to_node)
        forger.sendto(hb, to_node)                                     # a replay: its timestamp is not new
        forger.sendto(plain.radio_status_encode(0, 0, 0, 0, 0, 0, 0).pack(plain), to_node)  # let through, unused
        await _until(lambda: link.signing_rejected() >= 4)
        ap.sendto(good.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0).pack(good), to_node)
        await _until(lambda: got[-1:] == ["LOCAL_POSITION_NED"])
        assert got == ["HEARTBEAT", "LOCAL_POSITION_NED"]
        assert link.signing_rejected() == 4 and link.stats.as_dict()["rx_signing_rejected"] == 4
        assert link.peer == ap.getsockname()                           # the forger never took the link
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))           # what leaves is signed with the key
        ap.settimeout(5)
        data = ap.recv(1000)
        assert data[2] & 0x01
        check = make_mav(255, 0)
        sg.LinkSigning(KEY).attach(check)
        check.signing.timestamp = 0
        assert [m.get_type() for m in check.parse_buffer(data)] == ["HEARTBEAT"]
        assert check.signing.goodsig_count == 1
    finally:
        link.close()
        ap.close()
        forger.close()


async def test_mavutil_link_signs_and_refuses_unsigned(unused_udp_port):
    port = unused_udp_port
    link = open_link(3, 191, f"udpin:127.0.0.1:{port}", signing=sg.LinkSigning(KEY))
    got = []
    await link.start(lambda m, wall, addr: got.append(m.get_type()))
    peer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    peer.bind(("127.0.0.1", 0))
    try:
        good, plain = _signed_mav(3, 1, KEY), make_mav(3, 1)
        peer.sendto(plain.command_long_encode(3, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(plain), ("127.0.0.1", port))
        peer.sendto(good.heartbeat_encode(2, 12, 0, 0, 3).pack(good), ("127.0.0.1", port))
        await _until(lambda: got == ["HEARTBEAT"] and link.signing_rejected() == 1)
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        peer.settimeout(5)
        data = peer.recv(1000)
        check = make_mav(255, 0)
        sg.LinkSigning(KEY).attach(check)
        check.signing.timestamp = 0
        assert data[2] & 0x01 and [m.get_type() for m in check.parse_buffer(data)] == ["HEARTBEAT"]
    finally:
        link.close()
        peer.close()


def test_without_a_key_the_link_is_unchanged():
    link = UdpServerLink(3, 191, "127.0.0.1", 1)
    assert link.signing_rejected() is None and "rx_signing_rejected" not in link.stats.as_dict()
    mav = link.mav
    assert not mav.signing.sign_outgoing and mav.signing.secret_key is None
    assert not mav.heartbeat_encode(18, 8, 0, 0, 4).pack(mav)[2] & 0x01


# ------------------------------------------------------------------------------------------ vs the emulator
@pytest.fixture
def signed_emulator(tmp_path):
    """The emulator (PX4 flavour, one_step scenario) with the signing key KEY, in a thread, on OS ports."""
    from sim_autopilot.config import build_config
    from sim_autopilot.emulator import Emulator, EmulatorThread
    from sim_autopilot.testing import free_base_port

    sc = load_scenario(ONE_STEP)
    base = free_base_port(4)
    cfg = build_config({}, {"base_port": base, "vehicle_port_base": 0, "speedup": 1.0, "stats_interval_s": 0,
                            "signing_key_file": str(_key_file(tmp_path, KEY.hex().encode(), "emu.key"))})
    emu = Emulator(cfg, sc, None)
    with EmulatorThread(emu):
        yield emu, sc, base


async def _fly(emu, sc, base: int, key: bytes | None, connect: str, until, timeout_s: float):
    """Run a node (``--arm``) against ``emu`` until ``until(emu, node)`` or the timeout; the node and its link."""
    url = connect.format(port=base + 1)
    st = NodeSettings(sysid=1, connect=url, arm=True)
    link = open_link(1, 191, url, signing=None if key is None else sg.LinkSigning(key))
    node = GuidanceNode(st, sc, load_guidance(sc), link)
    await node.start()
    try:
        t_end = time.monotonic() + timeout_s
        while not until(emu, node) and time.monotonic() < t_end:
            await asyncio.sleep(0.05)
    finally:
        await node.close()
    return node, link


@pytest.mark.parametrize("connect", ["udpserver:127.0.0.1:{port}", "udpin:127.0.0.1:{port}"])
async def test_same_key_the_vehicle_flies(signed_emulator, connect):
    emu, sc, base = signed_emulator
    v = emu.vehicles[0]
    start = emu.pos[0].copy()

    def flown(emu, node):
        return v.ap.armed and np.linalg.norm(emu.pos[0] - start) > 2.0

    node, link = await _fly(emu, sc, base, KEY, connect, flown, 60.0)
    assert flown(emu, node), (dict(v.stats), link.stats.as_dict(), node.events[-10:])
    assert v.stats["rx_SET_POSITION_TARGET_LOCAL_NED"] > 0 and v.stats["rx_COMMAND_LONG"] > 0
    assert v.stats["signing_rejected"] == 0 and link.signing_rejected() == 0
    assert node.vehicle.in_control


async def test_no_key_on_the_node_its_commands_and_setpoints_are_refused(signed_emulator):
    from sim_autopilot.testing import sim_steps

    emu, sc, base = signed_emulator
    v = emu.vehicles[0]
    start = emu.pos[0].copy()
    # the node hears the (signed) telemetry, streams setpoints and asks for OFFBOARD and arming, unsigned
    node, link = await _fly(emu, sc, base, None, "udpserver:127.0.0.1:{port}",
                            lambda emu, node: v.stats["signing_rejected"] >= 100 and node.stats.setpoints >= 50, 60.0)
    sim_steps(emu)                                  # the barrier: everything the node sent has been handled
    assert node.stats.setpoints >= 50 and v.stats["signing_rejected"] >= 100, dict(v.stats)
    assert v.stats["rx_SET_POSITION_TARGET_LOCAL_NED"] == 0 and v.stats["rx_COMMAND_LONG"] == 0
    assert not v.ap.armed and np.linalg.norm(emu.pos[0] - start) == 0.0


async def test_another_key_on_the_node_it_refuses_the_vehicle_and_sends_nothing(signed_emulator):
    emu, sc, base = signed_emulator
    v = emu.vehicles[0]
    start = emu.pos[0].copy()
    node, link = await _fly(emu, sc, base, b"\x07" * 32, "udpserver:127.0.0.1:{port}",
                            lambda emu, node: (node.link.signing_rejected() or 0) >= 200, 60.0)
    assert link.signing_rejected() >= 200 and link.stats.rx_messages == 0
    assert link.stats.tx_messages == 0 and node.vehicle.status is None     # never heard its autopilot
    assert not v.ap.armed and np.linalg.norm(emu.pos[0] - start) == 0.0
    assert sum(n for k, n in v.stats.items() if k.startswith("rx_")) == 0


async def test_forged_unsigned_command_and_setpoint_at_a_flying_node_are_dropped_and_counted(signed_emulator,
                                                                                               caplog):
    emu, sc, base = signed_emulator
    v = emu.vehicles[0]
    url = f"udpserver:127.0.0.1:{base + 1}"
    link = open_link(1, 191, url, signing=sg.LinkSigning(KEY))
    node = GuidanceNode(NodeSettings(sysid=1, connect=url, arm=True), sc, load_guidance(sc), link)
    await node.start()
    forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forger.bind(("127.0.0.1", 0))
    forger.settimeout(0.0)
    try:
        await _until(lambda: node.vehicle.in_control and node.stats.setpoints > 10, 60.0)
        step, before = node.mission.step, link.signing_rejected()
        plain = make_mav(255, 190)       # a ground station without the key: a formation command and a setpoint
        forger.sendto(plain.command_long_encode(1, 191, MAV_CMD_USER_1, 0, 0, 0, 0, 0, 0, 0, 0).pack(plain),
                      ("127.0.0.1", base + 1))
        forger.sendto(plain.set_position_target_local_ned_encode(0, 1, 191, 1, 3527, 0, 0, 0, 9, 9, 0, 0, 0, 0, 0, 0)
                      .pack(plain), ("127.0.0.1", base + 1))
        await _until(lambda: link.signing_rejected() >= before + 2)
        sent = node.stats.setpoints
        await _until(lambda: node.stats.setpoints > sent + 10, 30.0)   # it kept flying meanwhile
        assert link.signing_rejected() == before + 2 and node.mission.step == step
        with pytest.raises(BlockingIOError):
            forger.recv(1000)                                              # no COMMAND_ACK to the forger
        assert v.stats["signing_rejected"] == 0 and node.vehicle.in_control
    finally:
        forger.close()
        await node.close()
    final = [r.getMessage() for r in caplog.records if r.getMessage().startswith("node 1 stats ")]
    assert final and final[-1].endswith(f" signing_rejected={before + 2}"), final     # the node's stats line


def test_the_emulator_signs_at_least_at_the_clock_so_a_node_started_later_hears_it():
    """A node started over a minute after the emulator (or restarted) is a new stream's receiver: it refuses a
    stream more than a minute behind its own timestamp. The emulator keeps its timestamps at the clock, as an
    ArduPilot with GPS time does."""
    from sim_autopilot.network import new_encoder, pack

    enc = new_encoder(1, 1, KEY)
    enc.signing.timestamp -= 3 * 60 * 100_000          # as if the emulator had run for 3 minutes at +1 a message
    data = pack(enc, enc.heartbeat_encode(2, 12, 0, 0, 3))
    node = make_mav(255, 0)
    sg.LinkSigning(KEY).attach(node)                   # starts at the clock
    assert [m.get_type() for m in node.parse_buffer(data)] == ["HEARTBEAT"] and node.signing.reject_count == 0


def test_a_forged_packet_with_a_future_timestamp_does_not_shut_out_the_genuine_stream():
    rx = make_mav(3, 191)
    sg.LinkSigning(KEY).attach(rx)
    good = _signed_mav(3, 1, KEY)
    forged = _signed_mav(3, 1, b"\x05" * 32)            # same stream (link 0, sysid 3, compid 1), wrong key
    forged.signing.timestamp += 10 ** 9                 # ... and far in the future
    data = (good.heartbeat_encode(2, 12, 0, 0, 3).pack(good)
            + forged.command_long_encode(3, 191, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(forged)
            + good.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0).pack(good))
    # pymavlink 2.4's own check would record the forged timestamp first and refuse the LOCAL_POSITION_NED too
    assert [m.get_type() for m in rx.parse_buffer(data)] == ["HEARTBEAT", "BAD_DATA", "LOCAL_POSITION_NED"]


def test_the_waiting_message_names_refused_signatures():
    from apf_guidance.node.startup import waiting_message

    text = waiting_message(3, "udp 127.0.0.1:1", 5, [], 40, signing_rejected=40)
    assert "refused 40 message(s) unsigned or wrongly signed: is --signing-key the autopilot's key" in text
    assert "refused" not in waiting_message(3, "udp 127.0.0.1:1", 5, [], 40)


def test_signing_state_files_per_sysid(tmp_path):
    import argparse

    from apf_guidance.node import cli

    def state(path, sysid, many):
        a = argparse.Namespace(signing_key_bytes=KEY, signing_state=path)
        s = cli._link_signing(a, sysid, many)
        return None if s.state_file is None else str(s.state_file)

    assert state(None, 3, False) is None
    assert state(str(tmp_path / "ts"), 3, False) == str(tmp_path / "ts")
    assert state(str(tmp_path / "ts"), 3, True) == str(tmp_path / "ts.3")
    assert state(str(tmp_path / "ts_{sysid}"), 7, True) == str(tmp_path / "ts_7")
    assert cli._link_signing(argparse.Namespace(signing_key_bytes=None, signing_state=None), 3, False) is None
    res = subprocess.run([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1", "--config", str(ONE_STEP),
                          "--signing-state", str(tmp_path / "ts")], capture_output=True, text=True, timeout=60,
                         cwd=REPO, env=ENV)
    assert res.returncode == 2 and "--signing-state needs a signing key" in res.stderr, res.stderr


async def test_a_restarted_node_is_not_refused_as_a_replay(signed_emulator, tmp_path):
    """The emulator keeps the node's stream timestamp across the node's restart: the new process must start
    past it (the clock, and here also the state file's +20 s), and must hear the vehicle (not too far ahead)."""
    emu, sc, base = signed_emulator
    v = emu.vehicles[0]
    state = tmp_path / "node.state"
    url = f"udpserver:127.0.0.1:{base + 1}"
    for run in range(2):
        link = open_link(1, 191, url, signing=sg.LinkSigning(KEY, state_file=state))
        node = GuidanceNode(NodeSettings(sysid=1, connect=url, arm=True), sc, load_guidance(sc), link)
        before = v.stats["rx_SET_POSITION_TARGET_LOCAL_NED"]
        await node.start()
        try:
            await _until(lambda b=before: v.stats["rx_SET_POSITION_TARGET_LOCAL_NED"] > b + 20 and v.ap.armed, 60.0)
        finally:
            await node.close()
        assert link.signing_rejected() == 0 and v.stats["signing_rejected"] == 0, (run, dict(v.stats))
        assert int(state.read_text()) > 0

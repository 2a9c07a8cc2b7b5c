"""``apf-guidance`` as an operator meets it: one-line errors naming the bad value, what it says while it
waits for its autopilot, state changes at the default log level, a fast ``--help`` and ``--version``."""

from __future__ import annotations

import logging
import os
import socket
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from apf_guidance.node import cli

REPO = Path(__file__).resolve().parents[3]
ENV = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}


def _node(*args: str, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "apf_guidance.node.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env=ENV)


def _one_line_error(res: subprocess.CompletedProcess, *needles: str) -> str:
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr, res.stderr
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith("apf-guidance: "), res.stderr
    for n in needles:
        assert n in last, last
    return last


@pytest.mark.parametrize(("args", "needles"), [
    (["--udp", "99999"], ["--udp", "99999", "1..65535"]),
    (["--connect", "udpin:127.0.0.1:99999"], ["--connect", "99999", "1..65535"]),
    (["--connect", "bogus://x"], ["bogus://x", "udpin:", "tcp:"]),
    (["--connect", "bogus:x"], ["unknown scheme 'bogus'"]),
    (["--connect", "udpout:14550"], ["udpout:HOST:PORT"]),
    (["--connect", "/dev/no-such-autopilot"], ["/dev/no-such-autopilot", "no such serial device"]),
    (["--sysid", "9", "--base-port", "65530"], ["--base-port", "65530", "at most 65526"]),
    (["--sysid", "0"], ["--sysid", "1..250"]),
])
def test_bad_values_give_one_line_naming_the_value_and_the_fix(args, needles):
    sysid = [] if "--sysid" in args else ["--sysid", "3"]
    _one_line_error(_node(*sysid, *args), *needles)


def test_connect_strings_that_pymavlink_opens_are_accepted(tmp_path):
    dev = tmp_path / "ttyFAKE"
    dev.write_text("")
    for url in ("udpin:0.0.0.0:14540", "tcp:127.0.0.1:5760", "udpout:192.168.1.10:14550", "127.0.0.1:14550",
                str(dev)):
        assert cli.check_connect(url) == url


def test_address_in_use_names_the_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as holder:
        holder.bind(("127.0.0.1", 0))
        port = holder.getsockname()[1]
        res = _node("--sysid", "3", "--udp", str(port), "--duration", "5")
    _one_line_error(res, f"udp 127.0.0.1:{port} is already in use", "--udp")


def test_bad_log_path_names_the_path(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    res = _node("--sysid", "3", "--udp", str(_free_udp_port()), "--log", str(blocker / "node.mcap"),
                "--duration", "5")
    _one_line_error(res, "--log", str(blocker))


def test_version_and_help_import_nothing_heavy():
    res = _node("--version")
    assert res.returncode == 0 and res.stdout.startswith("apf-guidance "), res
    # --help must stay fast: none of the heavy modules may load before the arguments are parsed
    res = subprocess.run([sys.executable, "-X", "importtime", "-m", "apf_guidance.node.cli", "--help"],
                         capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    assert res.returncode == 0 and "--connect-timeout" in res.stdout
    loaded = {line.split("|")[-1].strip() for line in res.stderr.splitlines() if line.startswith("import time:")}
    for heavy in ("numpy", "scipy", "pymavlink", "pydantic", "matplotlib", "asyncio", "apf_guidance.scenario"):
        assert heavy not in loaded, heavy


def _beat(port: int, sysids: list[int], stop: threading.Event) -> None:
    """Autopilot HEARTBEATs of other sysids to the node's port, 5 Hz, until ``stop``."""
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        mavs = {sid: mavlink.MAVLink(None, sid, 1) for sid in sysids}
        while not stop.wait(0.2):
            for mav in mavs.values():
                s.sendto(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav), ("127.0.0.1", port))


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_nothing_answering_is_said_at_the_default_level_and_connect_timeout_exits_1():
    port = _free_udp_port()
    res = _node("--sysid", "3", "--udp", str(port), "--connect-timeout", "6")
    assert res.returncode == 1, res.stderr
    assert f"no HEARTBEAT from sysid 3 on udp 127.0.0.1:{port} after 5 s; nothing received" in res.stderr
    assert "giving up (--connect-timeout 6)" in res.stderr
    assert "Traceback" not in res.stderr


def test_wrong_sysid_names_the_sysids_heard_instead():
    port = _free_udp_port()
    stop = threading.Event()
    t = threading.Thread(target=_beat, args=(port, [1, 2], stop), daemon=True)
    t.start()
    try:
        res = _node("--sysid", "3", "--udp", str(port), "--connect-timeout", "6")
    finally:
        stop.set()
        t.join(2)
    assert res.returncode == 1, res.stderr
    assert f"no HEARTBEAT from sysid 3 on udp 127.0.0.1:{port} after 5 s; heard sysids [1, 2] instead" \
        in res.stderr, res.stderr


def test_waiting_message_texts():
    assert cli.waiting_message(3, "udp 127.0.0.1:1", 5, [], 0).endswith("nothing received: is the autopilot "
                                                                         "(or emulator) running and sending to "
                                                                         "this address?")
    assert "received 4 datagram(s) but no autopilot HEARTBEAT" in cli.waiting_message(3, "x", 5, [], 4)
    heard = {(1, 1): 2, (2, 1): 2, (3, 191): 18, (255, 190): 6, (4, 1): 6}
    assert cli.heard_autopilots(heard, own=3) == [1, 2]


def test_state_changes_print_at_the_default_level(make_node, capsys):
    """The node's state changes (GuidanceNode.report) pass the default filter; routine events do not."""
    root = logging.getLogger()
    saved = root.handlers[:], root.level
    try:
        cli.setup_logging(0)
        node, _ap, _link = make_node()
        node.report("control", "in control (OFFBOARD)")
        node.report("takeover", "pilot took over (POSCTL); not commanding modes")
        node.report("error", "refusing to fly: the vehicle could travel 12 m")
        node.report("drop", "neighbour 4 lost (no update for 2.1 s)")
        logging.getLogger("apf_guidance.node").debug("sysid 3: debug detail")
        logging.getLogger("somewhere.else").info("library chatter")
    finally:
        root.handlers[:], _ = saved[0], root.setLevel(saved[1])
    err = capsys.readouterr().err
    assert "sysid 3: control: in control (OFFBOARD)" in err
    assert "sysid 3: takeover: pilot took over" in err
    assert "sysid 3: error: refusing to fly" in err
    assert "neighbour 4 lost" not in err and "debug detail" not in err and "library chatter" not in err


def test_parse_sysids():
    assert cli.parse_sysids("3") == [3]
    assert cli.parse_sysids("1-3,7") == [1, 2, 3, 7]
    for bad in ("0", "251", "1,1", "x", "3-1", ""):
        with pytest.raises(ValueError):
            cli.parse_sysids(bad)

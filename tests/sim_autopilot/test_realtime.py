"""Newest wins, stale setpoints refused, router copies acted on once, and the honest lag report.

These tests drive the emulator themselves (``emu.open()`` then ``emu.step(n)`` in the test thread): no
event loop, no clock, so they hold however loaded the machine is. Datagrams on loopback are queued in the
receiving socket before ``sendto`` returns, so the next step reads them.
"""

import json
import math
import socket
import subprocess
import sys

import numpy as np
import pytest

from sim_autopilot.config import build_config
from sim_autopilot.emulator import Emulator
from sim_autopilot.px4 import OFFBOARD
from sim_autopilot.realtime import RealTime
from sim_autopilot.testing import M, free_base_port

VEL_ONLY = 3527


class Peer:
    """A raw UDP socket standing in for a guidance node or a ground station, and its MAVLink encoder."""

    def __init__(self, port: int, sysid: int = 245) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.setblocking(False)
        self.mav = M.MAVLink(None, sysid, 190)

    def packet(self, msg) -> bytes:
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return data

    def send(self, data: bytes, port: int) -> None:
        self.sock.sendto(data, ("127.0.0.1", port))

    def received(self) -> list:
        out, parser = [], M.MAVLink(None)
        while True:
            try:
                data, _ = self.sock.recvfrom(65536)
            except BlockingIOError:
                return out
            out += parser.parse_buffer(data) or []

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def manual():
    """``manual(n=1, flavor='px4') -> (emu, guidance Peer per sysid, gcs Peer)``, opened, stepped by the test."""
    made = []

    def make(n: int = 1, **opts):
        base = free_base_port(n + 2)
        cfg = build_config({}, {"base_port": base, "vehicle_port_base": 0, "stats_interval_s": 0,
                                "response": "exact", "streams": "all", **opts})
        emu = Emulator(cfg, None, n)
        emu.open()
        nodes = {s: Peer(base + s) for s in range(1, n + 1)}
        gcs = Peer(base, sysid=255)
        made.append((emu, [*nodes.values(), gcs]))
        return emu, nodes, gcs

    yield make
    for emu, peers in made:
        emu.close()
        for p in peers:
            p.close()


def _setpoint(emu, vel, sysid: int = 1):
    return M.MAVLink_set_position_target_local_ned_message(emu.time_boot_ms, sysid, 1, 1, VEL_ONLY, 0, 0, 0,
                                                           *vel, 0, 0, 0, 0, 0)


def _command(sysid: int, cmd: int, *p: float, confirmation: int = 0):
    p = list(p) + [0.0] * (7 - len(p))
    return M.MAVLink_command_long_message(sysid, 1, cmd, confirmation, *p)


def _acks(peer, sysid: int, cmd: int) -> list:
    return [m for m in peer.received() if m.get_type() == "COMMAND_ACK" and m.get_srcSystem() == sysid
            and m.command == cmd]


def test_only_the_newest_of_a_burst_of_setpoints_is_applied(manual):
    emu, nodes, _ = manual()
    port, node, ap = emu.ports()[1], nodes[1], emu.vehicles[0].ap
    for k in range(20):  # 20 setpoints queued while the emulator was busy
        node.send(node.packet(_setpoint(emu, (0.1 * k, 0.0, 0.0))), port)
    emu.step(1)
    assert emu.realtime.setpoints_superseded == 19
    assert ap.sp_target.vel_ned_mps == pytest.approx((1.9, 0.0, 0.0))
    assert emu.setpoint_age_hist.sum() == 1  # one applied
    # A command between two setpoints keeps the order: OFFBOARD sees the setpoint before it.
    assert ap.arm_disarm(True, False, emu.t_s, emu.view(emu.vehicles[0])) == M.MAV_RESULT_ACCEPTED
    emu.sync(emu.vehicles[0])
    emu.step(int(1.5 / emu.dt_s))  # longer than COM_OF_LOSS_T: no offboard signal any more
    node.received()
    for msg in (_setpoint(emu, (0.5, 0, 0)), _command(1, M.MAV_CMD_DO_SET_MODE, 1, 6), _setpoint(emu, (0.7, 0, 0))):
        node.send(node.packet(msg), port)
    emu.step(1)
    assert [a.result for a in _acks(node, 1, M.MAV_CMD_DO_SET_MODE)] == [M.MAV_RESULT_ACCEPTED]
    assert ap.custom_mode == OFFBOARD and ap.target.vel_ned_mps == pytest.approx((0.7, 0, 0))
    assert emu.realtime.setpoints_superseded == 19


@pytest.mark.parametrize("flavor, param", [("px4", "COM_OF_LOSS_T"), ("ardupilot", "GUID_TIMEOUT")])
def test_a_setpoint_older_than_the_offboard_timeout_is_never_applied(manual, flavor, param):
    emu, nodes, _ = manual(flavor=flavor)
    port, node, v = emu.ports()[1], nodes[1], emu.vehicles[0]
    timeout_s = v.ap.params[param]
    assert v.ap.offboard_timeout_s() == timeout_s
    handled = sum(v.stats.values())
    for wait_s, applied in ((0.9 * timeout_s, True), (timeout_s + 0.1, False)):
        node.send(node.packet(_setpoint(emu, (1.0, 0, 0))), port)
        emu.step(1, process=False)          # read (stamped now) but held back, as by a stalled step
        emu.step(int(round(wait_s / emu.dt_s)), process=False)
        before = (emu.setpoint_age_hist.sum(), emu.realtime.setpoints_expired)
        emu.step(1)
        counted = emu.setpoint_age_hist.sum() - before[0]  # age histogrammed = went on to the flavour
        assert (counted, emu.realtime.setpoints_expired - before[1]) == ((1, 0) if applied else (0, 1))
    assert emu.realtime.setpoints_expired == 1
    assert sum(v.stats.values()) > handled  # the fresh one reached the flavour (PX4 took it, ArduPilot ignored it)


def test_input_is_read_at_every_step_of_a_catch_up_batch(manual):
    emu, nodes, _ = manual()
    nodes[1].send(nodes[1].packet(_command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1)), emu.ports()[1])
    emu.step(100)  # a 0.5-s catch-up batch: the command acts in its first step, not after it
    arm = [t for t, _, kind, _ in emu.events if kind == "arm"]
    assert arm == [0.0]


def test_a_ground_station_fan_out_is_acted_on_once_and_a_retransmission_again(manual):
    emu, _, gcs = manual(n=3)
    ports = emu.ports()
    ap = emu.by_sysid[1].ap
    arm = gcs.packet(_command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1))
    for s in (1, 2, 3):  # a udpin ground station answers every vehicle socket it heard
        gcs.send(arm, ports[s])
    emu.step(1)
    assert ap.armed
    assert emu.realtime.commands_deduplicated == 2
    assert [a.result for a in _acks(gcs, 1, 400)] == [M.MAV_RESULT_ACCEPTED]  # answered once
    assert not emu.by_sysid[2].ap.armed and not emu.by_sysid[3].ap.armed
    # a copy that a lagging path delivers later (still within the window) is still a copy
    emu.step(100)
    gcs.send(arm, ports[3])
    emu.step(1)
    assert emu.realtime.commands_deduplicated == 3 and _acks(gcs, 1, 400) == []
    assert len([e for e in emu.events if e[1] == 1 and e[2] == "command"]) == 1
    # the sender's retransmission (confirmation 1, its next sequence number) is executed and answered
    gcs.send(gcs.packet(_command(1, M.MAV_CMD_COMPONENT_ARM_DISARM, 1, confirmation=1)), ports[1])
    emu.step(1)
    assert [a.result for a in _acks(gcs, 1, 400)] == [M.MAV_RESULT_ACCEPTED]
    assert emu.realtime.commands_deduplicated == 3
    assert len([e for e in emu.events if e[1] == 1 and e[2] == "command"]) == 2


def test_lag_accounting():
    rt = RealTime(lag_bound_s=0.04)
    for k in range(101):  # 10 s of wall time sampled every 0.1 s; 2 s of it 0.5 s behind
        rt.sample(0.1 * k, 0.5 if 30 < k <= 50 else 0.005)
    assert rt.lag_max_s == 0.5
    assert rt.over_bound_frac == pytest.approx(0.2)
    rep = rt.report(10.0, np.zeros(10))
    assert rep["real_time"] is False and rep["setpoint_age_ms_p50"] is None
    rt2 = RealTime(lag_bound_s=0.04)
    for k in range(1001):
        rt2.sample(0.01 * k, 0.005 if k != 500 else 0.2)  # one 10-ms hiccup in 10 s: 0.1 %
    assert rt2.report(10.0, np.zeros(10))["real_time"] is True


def test_cli_writes_the_stats_file(tmp_path):
    base = free_base_port(4)
    out = tmp_path / "stats.json"
    proc = subprocess.run([sys.executable, "-m", "sim_autopilot", "--n", "2", "--base-port", str(base),
                           "--vehicle-port-base", "0", "--speedup", "4", "--duration", "2", "--stats-file", str(out)],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(out.read_text())
    assert rep["t_sim_s"] == pytest.approx(2.0, abs=0.01)
    assert rep["wall_s"] > 0.0 and rep["lag_bound_s"] == 0.04 and math.isfinite(rep["lag_max_s"])
    assert 0.0 <= rep["lag_over_bound_frac"] <= 1.0
    assert rep["real_time"] == (rep["lag_over_bound_frac"] <= 0.01)
    assert rep["setpoint_age_ms_p50"] is None and rep["setpoint_age_ms_p99"] is None  # nobody sent any
    for key in ("setpoints_superseded", "setpoints_expired", "commands_deduplicated"):
        assert rep[key] == 0
    assert "sim_autopilot t=" in proc.stderr  # the status line is still there
    assert not list(tmp_path.glob(".*tmp"))  # written atomically: no temporary left behind


def test_a_stalled_run_loop_is_reported_as_lag(make_emulator):
    """Block the emulator's event loop for 0.3 wall-s: the lag it reports is at least that (x speedup)."""
    import threading
    import time

    from sim_autopilot.testing import sim_wait

    emu, _ = make_emulator(n=1, speedup=2.0)
    sim_wait(emu, 0.2)

    def stall() -> None:
        blocked = threading.Event()
        emu.loop.call_soon_threadsafe(lambda: (blocked.set(), time.sleep(0.3)))
        assert blocked.wait(10)
        sim_wait(emu, 1.0)  # it catches up and goes on

    stall()                 # every vehicle disarmed: nothing moves, the lag is not held against the run
    rep = emu.stats_report()
    assert rep["lag_max_s"] == 0.0 and rep["lag_over_bound_frac"] == 0.0
    emu.swarm.targets.idle[:] = False   # motors running (as after ARM): now it counts
    stall()
    rep = emu.stats_report()
    assert rep["lag_max_s"] >= 0.3 * 2.0 - 2 * emu.dt_s
    assert rep["lag_over_bound_frac"] > 0.0 and rep["t_sim_s"] >= 2.2

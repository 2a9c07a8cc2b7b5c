"""End-to-end flights over real UDP on 127.0.0.1: the emulator plus guidance processes.

Each test takes its base port from the OS (the ground station at BASE, node S at BASE+S, vehicle S at
BASE+1000+S: ``cluster_base``), so tests never collide; every child process runs in its own process group and is killed
in a finally. These are slow (tens of seconds each) and marked so.
"""

from __future__ import annotations

import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.scenario import load_scenario
from sim_autopilot.testing import free_base_port, ports_free

from .conftest import skip_if_not_real_time

REPO = Path(__file__).resolve().parents[2]
CONFIGS = Path(__file__).resolve().parent / "configs"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
# the emulator's speed-up where the point of a test is not the per-process deployment in real time
# (the autopilot failsafes, ages and timeouts are all in autopilot time, so they scale with it)
SPEEDUP = 2.0


def _spawn(tmp_path: Path, *args: str, timeout_s: float = 200) -> tuple[int, str]:
    out = tmp_path / "run"
    p = subprocess.Popen([sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--out", str(out), "--quiet",
                          "--no-figures", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         cwd=REPO, start_new_session=True)
    try:
        text, _ = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        p.send_signal(signal.SIGINT)
        text, _ = p.communicate(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    return p.returncode, text


def cluster_base(n: int) -> int:
    """A base port B with B..B+n and B+1000..B+1000+n free on 127.0.0.1 (spawn_cluster's layout)."""
    for _ in range(100):
        base = free_base_port(n + 1)
        if base + 1000 + n < 65535 and ports_free(base + 1000, n + 1):
            return base
    raise RuntimeError("no free port layout for a cluster")


def _assert_ok(rc: int, text: str, n: int) -> None:
    """The run arrived with 0 collisions in the emulator's truth, or it says honestly that it was not real
    time (a loaded machine): then it tested the machine, not the algorithm, and the test is skipped with
    the emulator's own numbers."""
    skip_if_not_real_time(rc, text)
    assert rc == 0, text[-3000:]
    assert f"arrived {n}/{n}" in text and "result: OK" in text, text[-3000:]
    truth = [ln for ln in text.splitlines() if ln.startswith("truth:")]
    assert truth and truth[-1].startswith("truth: 0 collisions"), truth


def test_formation_change_px4_per_vehicle_processes(tmp_path):
    rc, text = _spawn(tmp_path, "--n", "9", "--flavor", "px4", "--base-port", str(cluster_base(9)))
    _assert_ok(rc, text, 9)
    assert len(list((tmp_path / "run").glob("node_*.mcap"))) == 9
    assert (tmp_path / "run" / "emulator.mcap").exists()


def test_formation_change_ardupilot_single_process_per_vehicle_origins(tmp_path):
    rc, text = _spawn(tmp_path, "--n", "9", "--flavor", "ardupilot", "--single-process", "--origins",
                      "per-vehicle", "--speedup", str(SPEEDUP), "--base-port", str(cluster_base(9)))
    _assert_ok(rc, text, 9)


def test_moving_threats(tmp_path):
    rc, text = _spawn(tmp_path, "--scenario", "configs/moving_threats.yaml", "--single-process",
                      "--speedup", str(SPEEDUP), "--base-port", str(cluster_base(9)))
    _assert_ok(rc, text, 9)
    table = text[text.index(" sysid  arrive_s"):]
    min_thr = [float(line.split()[5]) for line in table.splitlines()[1:10]]
    assert min(min_thr) > 0.25          # every UAV kept clear of both threats


@pytest.mark.extended   # 80 s that the 2-core CI machine spends only to be told "not real time": tools/bench_hundred.py measures it
def test_hundred_vehicles_single_process(tmp_path):
    # real time: the many-vehicle process ticks its due vehicles in one vectorised field call
    rc, text = _spawn(tmp_path, "--scenario", str(CONFIGS / "hundred_short.yaml"), "--single-process",
                      "--base-port", str(cluster_base(100)), "--timeout", "60", timeout_s=200)
    _assert_ok(rc, text, 100)
    assert len(list((tmp_path / "run").glob("node_*.mcap"))) == 100


def _table(text: str, n: int) -> list[list[str]]:
    rows = text[text.index(" sysid  arrive_s"):].splitlines()[1:n + 1]
    return [r.split() for r in rows]


def test_dense_swap_flies_the_safety_layer(tmp_path):
    """Issue 8: sixteen coplanar UAVs swap through the circle's centre (the paper's field collides here) on
    stock ArduCopter limits (v_max 1.05 m/s): 0 collisions in the emulator's truth."""
    rc, text = _spawn(tmp_path, "--scenario", str(CONFIGS / "swap16.yaml"), "--flavor", "ardupilot",
                      "--single-process", "--base-port", str(cluster_base(16)), timeout_s=220)
    _assert_ok(rc, text, 16)


def test_threat_crossing_the_formation_is_dodged(tmp_path):
    """Issue 8: a threat at 1.5 x v_max aimed at the centre UAV of a hovering 3x3 formation: no hit, no
    UAV-UAV collision, all back in their slots (the run completes only after 25 s back in place; the threat
    reaches the formation ~27 s after the start, after the take-off climb even on a loaded machine)."""
    rc, text = _spawn(tmp_path, "--scenario", str(CONFIGS / "threat_cross.yaml"), "--flavor", "ardupilot",
                      "--single-process", "--hold", "25", "--base-port", str(cluster_base(9)), timeout_s=220)
    _assert_ok(rc, text, 9)
    min_thr = [float(r[5]) for r in _table(text, 9)]
    assert 0.25 < min(min_thr) < 3.0, min_thr        # it did come through the formation, and hit nobody


def _in_slots(g, sc, tol=0.5, formation: str | None = None) -> bool:
    slots = sc.formations[formation or sc.schedule[-1].formation]
    return all(s in g.pos and np.linalg.norm(g.pos[s] - slots[k]) < tol for k, s in enumerate(sc.sysids))


def test_pilot_takeover_is_not_fought_and_control_resumes(tmp_path, procs, gcs_factory):
    base = cluster_base(9)
    cfg = CONFIGS / "three_short.yaml"
    sc = load_scenario(cfg)
    g = gcs_factory(base)
    procs.start("emulator", ["-m", "sim_autopilot", "--scenario", str(cfg), "--base-port", str(base),
                             "--speedup", str(SPEEDUP), "-v"])
    time.sleep(0.5)
    procs.start("nodes", ["-m", "apf_guidance.node.cli", "--sysid", "1-3", "--base-port", str(base),
                          "--config", str(cfg), "--arm", "-v"])
    g.wait(lambda: 2 in g.pos and g.pos[2][0] > 3.0, 40, "vehicle 2 under way")
    g.command(2, 176, 1, 4, 3)                     # the pilot selects AUTO.LOITER (Hold)
    g.wait(lambda: (g.mode.get(2, 0) >> 16) & 0xFF == 4, 5, "vehicle 2 in Hold")
    g.wait_sim(3.0, 30, "braking into the Hold")
    held = g.pos[2].copy()
    g.wait_sim(SPEEDUP, 30, "holding")
    assert np.linalg.norm(g.pos[2] - held) < 0.3, "vehicle 2 kept moving under the pilot's Hold"
    assert (g.mode[2] >> 16) & 0xFF == 4, "the node switched the mode back"
    log = procs.log("nodes")
    assert "sysid 2: takeover: pilot took over" in log
    g.command(2, 176, 1, 6, 0)                     # the pilot hands back: OFFBOARD
    g.wait(lambda: _in_slots(g, sc), 40, "all three at their slots")
    emu = procs.log("emulator")
    # after the takeover, no mode/arm/take-off command from the node for vehicle 2 (only the pilot's own)
    after = emu[emu.index("p2=4"):]
    assert not re.search(r"sysid 2 command: cmd (400|22) ", after)
    assert len(re.findall(r"sysid 2 command: cmd 176 p1=1 p2=6", after)) == 1     # the pilot's hand-back
    log = procs.log("nodes")
    assert "sysid 2: control: in control" in log[log.index("sysid 2: takeover"):]   # flies again


class _Proxy(threading.Thread):
    """Sits between vehicle 1 (emulator) and its node; can drop the vehicle->node direction (an outage)."""

    def __init__(self, base: int, node_port: int) -> None:
        super().__init__(daemon=True)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", base + 1))
        self.sock.settimeout(0.05)
        self.node = ("127.0.0.1", node_port)
        self.vehicle: tuple | None = None
        self.outage = False
        self.stop = False
        self.from_node: list[tuple[float, int, bool]] = []   # (time, msgid, outage)
        self.commands: list[tuple[float, int]] = []          # (time, COMMAND_LONG command)
        from apf_guidance.node.link import make_mav

        self.parser = make_mav(255, 0)

    def run(self) -> None:
        while not self.stop:
            try:
                data, addr = self.sock.recvfrom(65536)
            except TimeoutError:
                continue
            except OSError:
                return
            if addr == self.node:
                for m in self.parser.parse_buffer(data) or []:
                    self.from_node.append((time.monotonic(), m.get_msgId(), self.outage))
                    if m.get_msgId() == 76:
                        self.commands.append((time.monotonic(), m.command))
                if self.vehicle is not None:
                    self.sock.sendto(data, self.vehicle)
            else:
                self.vehicle = addr
                if not self.outage:
                    self.sock.sendto(data, self.node)


def test_telemetry_outage_stops_commanding_then_resumes(tmp_path, procs, gcs_factory):
    base = cluster_base(9)
    cfg = CONFIGS / "one_short.yaml"
    sc = load_scenario(cfg)
    g = gcs_factory(base)
    proxy = _Proxy(base, base + 500)
    proxy.start()
    try:
        procs.start("emulator", ["-m", "sim_autopilot", "--scenario", str(cfg), "--base-port", str(base), "-v"])
        time.sleep(0.5)
        procs.start("node", ["-m", "apf_guidance.node.cli", "--sysid", "1", "--udp", str(base + 500),
                             "--config", str(cfg), "--arm", "-v"])
        g.wait(lambda: 1 in g.pos and g.pos[1][0] > 3.0, 40, "vehicle under way")
        proxy.outage = True
        t0 = time.monotonic()
        time.sleep(2.0)
        proxy.outage = False
        t1 = time.monotonic()
        g.wait(lambda: _in_slots(g, sc), 40, "arrival after the outage")
        during = [mid for t, mid, out in proxy.from_node if t0 + 0.7 < t < t1]
        # heartbeats, and the requests for the missing telemetry (SET_MESSAGE_INTERVAL, REQUEST_MESSAGE): no
        # setpoint, no command that moves the vehicle
        assert during and set(during) <= {0, 76}, f"sent during the outage: {set(during)}"
        asked = {c for t, c in proxy.commands if t0 + 0.7 < t < t1}
        assert asked <= {511, 512}, asked
        after = [mid for t, mid, _ in proxy.from_node if t > t1]
        assert 84 in after, "setpoints did not resume"
        log = procs.log("node")
        assert "stale: telemetry stale" in log and "resume: telemetry back" in log
    finally:
        proxy.stop = True
        proxy.sock.close()


def test_guidance_killed_mid_flight_fails_safe_then_cluster_completes(tmp_path, procs, gcs_factory):
    base = cluster_base(9)
    cfg = CONFIGS / "three_short.yaml"
    sc = load_scenario(cfg)
    g = gcs_factory(base)
    procs.start("emulator", ["-m", "sim_autopilot", "--scenario", str(cfg), "--base-port", str(base), "-v"])
    time.sleep(0.5)
    for s in sc.sysids:
        procs.start(f"node{s}", ["-m", "apf_guidance.node.cli", "--sysid", str(s), "--base-port", str(base),
                                 "--config", str(cfg), "--arm", "-v", "--log", str(tmp_path / f"node_{s}.mcap")])
    g.wait(lambda: 2 in g.pos and g.pos[2][0] > 3.0, 40, "vehicle 2 under way")
    procs.stop("node2", signal.SIGKILL)             # the guidance process dies
    g.wait(lambda: (g.mode.get(2, 0) >> 16) & 0xFF != 6, 5, "the autopilot's offboard-loss failsafe")
    g.wait_sim(1.0, 30, "braking after the failsafe")
    held = g.pos[2].copy()
    g.wait_sim(1.0, 30, "holding")
    assert np.linalg.norm(g.pos[2] - held) < 0.3, "vehicle 2 did not hold after losing its guidance"
    procs.start("node2b", ["-m", "apf_guidance.node.cli", "--sysid", "2", "--base-port", str(base), "--config",
                           str(cfg), "--arm", "-v", "--log", str(tmp_path / "node_2_restarted.mcap")])
    g.wait(lambda: _in_slots(g, sc), 45, "all three at their slots after the restart")
    assert "failsafe" in procs.log("emulator")
    assert "resumed in flight" in procs.log("node2b")


def test_set_formation_changes_the_formation_of_a_live_cluster(tmp_path, procs, gcs_factory):
    base = cluster_base(9)
    cfg = CONFIGS / "three_formations.yaml"
    sc = load_scenario(cfg)
    g = gcs_factory(base)
    procs.start("emulator", ["-m", "sim_autopilot", "--scenario", str(cfg), "--base-port", str(base),
                             "--speedup", str(SPEEDUP), "-v"])
    time.sleep(0.5)
    procs.start("nodes", ["-m", "apf_guidance.node.cli", "--sysid", "1-3", "--base-port", str(base),
                          "--config", str(cfg), "--arm", "-v"])
    g.wait(lambda: _in_slots(g, sc, formation="line"), 60, "all three in the scheduled line")
    p = subprocess.run([sys.executable, str(REPO / "tools" / "set_formation.py"), "column", "--config", str(cfg),
                        "--base-port", str(base)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert p.returncode == 0, p.stdout + p.stderr
    assert p.stdout.count("ACCEPTED") == 3, p.stdout
    g.wait(lambda: _in_slots(g, sc, formation="column"), 60, "all three in the commanded column")
    log = procs.log("nodes")
    for s in sc.sysids:
        assert f"sysid {s}: formation: formation column commanded by ground station" in log
    # a formation the config does not have is refused before anything is sent
    bad = subprocess.run([sys.executable, str(REPO / "tools" / "set_formation.py"), "nope", "--config", str(cfg),
                          "--base-port", str(base)], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert bad.returncode == 2


def test_goal_behind_a_concave_cup_is_reached_over_mavlink(tmp_path):
    """Issue 8: two UAVs to goals 2.5 m behind a concave cup of 34 spheres. Without the geodesic field
    (the scenario with ``navigation: {enabled: false}``, measured by hand: docs/science.md, too slow for a
    test) the straight-line attraction leads into the cup: one UAV alone stays trapped, these two circled in
    it for ~25 s before their pair veers carried them out. The nodes build their geodesic fields at start-up,
    before they arm, and fly around the rim on stock ArduCopter limits (v_max 1.05 m/s): every UAV arrives,
    and the emulator's ground truth (which knows the config's spheres) has 0 collisions and 0 obstacle
    penetrations. The widest hole in the cup passes a UAV centre at ~0.43 m from the nearest surface, so a
    minimum clearance above 0.5 m on a UAV that arrived means it went around the cup, not through it."""
    pytest.importorskip("skfmm")
    cfg = CONFIGS / "cup_e2e.yaml"
    sc = load_scenario(cfg)
    assert sc.params.method == "safe" and sc.navigation.enabled and len(sc.obstacles) == 34
    rc, text = _spawn(tmp_path, "--scenario", str(cfg), "--flavor", "ardupilot", "--single-process",
                      "--base-port", str(cluster_base(2)), timeout_s=220)
    _assert_ok(rc, text, 2)
    truth = [ln for ln in text.splitlines() if ln.startswith("truth:")][-1]
    assert re.match(r"truth: 0 collisions, 0 obstacle penetrations,", truth), truth
    rows = _table(text, 2)
    assert all(float(r[4]) > 0.5 for r in rows), rows           # min_obs_m: centre to the nearest sphere surface
    assert all(float(r[2]) <= sc.arrival_tolerance_m for r in rows), rows

"""DEBUG_VECT APF_ATT / APF_REP / APF_SAF: the parts of the command that left, from the same tick; rate
limited; off with --debug-vectors 0; through the emulator's forwarding to a ground station for every sysid."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.node.debug_vectors import NAMES, DebugVectors, components_mps2
from apf_guidance.node.link import make_mav
from apf_guidance.node.tick import compute, tick_setup
from apf_guidance.node.world import SwarmSnapshot
from apf_guidance.obstacles import Spheres

REPO = Path(__file__).resolve().parents[3]
THREE = REPO / "tests" / "e2e" / "configs" / "three_short.yaml"

pytestmark = pytest.mark.timeout(120)


def _tick(scenario, cfg):
    setup = tick_setup(scenario.params, scenario, cfg)
    snap = SwarmSnapshot(t_s=1.0, neighbour_ids=np.array([7]), neighbour_pos_ned_m=np.array([[1.0, 0.5, -5.0]]),
                         neighbour_vel_ned_mps=np.zeros((1, 3)), threats=Spheres(),
                         threat_vel_ned_mps=np.zeros((0, 3)))
    return compute(np.array([3]), np.array([[0.0, 0.0, -5.0]]), np.array([[0.5, 0.0, 0.0]]),
                   np.array([[6.0, 0.0, -5.0]]), setup, snap), setup


def test_components_are_the_ticks_own_parts(scenario_factory):
    from apf_guidance.node.config import GuidanceSection

    sc = scenario_factory()
    cfg = GuidanceSection.model_validate({"setpoint": "accel"})
    res, _ = _tick(sc, cfg)
    c = components_mps2(res, 0, sc.params.mass_kg)
    f = res.field
    m = sc.params.mass_kg
    assert np.allclose(c[0], f.attraction[0] / m) and c[0][0] > 0          # towards the goal (north)
    assert np.allclose(c[1], (f.repulsion_obstacles[0] + f.repulsion_threats[0] + f.interaction[0]) / m)
    assert np.linalg.norm(c[1]) > 0                                           # the neighbour 1.1 m away
    # attraction + repulsion + friction is the field's raw command: nothing computed twice or left out
    assert np.allclose(c[0] + c[1] + f.friction[0] / m, f.accel_raw_mps2[0])
    assert np.allclose(c[2], res.accel_ned_mps2[0] - f.accel_mps2[0])


class _Res:
    """A tick result of one row with given parts (the attributes components_mps2 reads)."""

    def __init__(self, att, acc=(0.0, 0.0, 0.0)):
        z = np.zeros((1, 3))
        self.field = type("F", (), {"attraction": np.array([att], float), "repulsion_obstacles": z,
                                    "repulsion_threats": z, "interaction": z, "accel_mps2": z})()
        self.accel_ned_mps2 = np.array([acc], float)


def test_rate_limited_in_autopilot_time_and_never_nonfinite():
    sent = []
    dv = DebugVectors(make_mav(3, 191), sent.extend, mass_kg=1.0, rate_hz=5.0, sysid=3)
    for k in range(500):                       # 10 s of ticks at T = 0.02 s
        dv.after_tick(10.0 + 0.02 * k, _Res([1.0, 2.0, 3.0]), 0)
    assert len(sent) == 3 * dv.sent and 49 <= dv.sent <= 50, dv.sent
    assert [m.name for m in sent[:3]] == [n.decode() for n in NAMES]
    assert (sent[0].x, sent[0].y, sent[0].z) == (1.0, 2.0, 3.0)
    assert sent[0].time_usec > 10_000_000
    # after a pause (no setpoints) the next tick sends at once, with no burst to catch up
    n = dv.sent
    dv.after_tick(100.0, _Res([1.0, 0.0, 0.0]), 0)
    dv.after_tick(100.02, _Res([1.0, 0.0, 0.0]), 0)
    assert dv.sent == n + 1
    dv.after_tick(101.0, _Res([np.nan, 0.0, 0.0]), 0)
    assert dv.sent == n + 1 and dv.skipped_nonfinite == 1
    with pytest.raises(ValueError):
        DebugVectors(make_mav(3, 191), sent.append, 1.0, rate_hz=0.0)


async def test_node_sends_them_with_its_setpoints_and_not_when_off(make_node):
    node, ap, link = make_node("px4", arm=True)
    await node.start()
    await ap.run_for(8.0)
    sp = link.sent_of("SET_POSITION_TARGET_LOCAL_NED")
    dv = link.sent_of("DEBUG_VECT")
    await node.close()
    assert sp and dv
    names = {m.name for m in dv}
    assert names == {"APF_ATT", "APF_REP", "APF_SAF"}
    # at most 5 Hz of autopilot time while the setpoints flowed (50 Hz)
    span_s = (sp[-1].time_boot_ms - sp[0].time_boot_ms) / 1000
    assert len(dv) / 3 <= 5.0 * span_s + 2
    off, ap2, link2 = make_node("px4", arm=True, debug_vect_hz=0.0)
    assert off.debug_vectors is None
    await off.start()
    await ap2.run_for(4.0)
    await off.close()
    assert link2.sent_of("SET_POSITION_TARGET_LOCAL_NED") and not link2.sent_of("DEBUG_VECT")


@pytest.mark.parametrize("flavor", ["px4", pytest.param("ardupilot", marks=pytest.mark.slow)])
def test_a_ground_station_sees_every_nodes_vectors_through_the_emulator(tmp_path, flavor):
    """Three nodes (one process, --arm) fly the emulator over real UDP; a ground station on the emulator's
    GCS port, sending its HEARTBEAT as any does, receives APF_ATT/APF_REP/APF_SAF from (S, 191) for S = 1..3:
    the emulator forwards them as that firmware would."""
    from pymavlink import mavutil

    from apf_guidance.scenario import load_scenario
    from sim_autopilot.config import build_config
    from sim_autopilot.emulator import Emulator, EmulatorThread
    from sim_autopilot.testing import free_base_port

    sc = load_scenario(THREE)
    base = free_base_port(8)
    emu = Emulator(build_config({}, {"base_port": base, "vehicle_port_base": 0, "speedup": 2.0, "flavor": flavor,
                                     "stats_interval_s": 0}), sc)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{base}", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    log = open(tmp_path / "node.log", "wb")  # noqa: SIM115
    with EmulatorThread(emu):
        node = subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1-3", "--base-port",
                                 str(base), "--config", str(THREE), "--arm", "--debug-vectors", "5"],
                                stdout=log, stderr=subprocess.STDOUT)
        try:
            seen: dict[int, dict[str, int]] = {s: {} for s in (1, 2, 3)}
            vehicles = [("127.0.0.1", v.endpoint.port) for v in emu.vehicles]
            hb = gcs.mav.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs.mav)
            t_end = time.monotonic() + 90
            next_hb = 0.0
            while time.monotonic() < t_end and not all(len(v) == 3 for v in seen.values()):
                if time.monotonic() >= next_hb:      # the GCS HEARTBEAT to each vehicle it heard
                    next_hb = time.monotonic() + 1.0
                    for addr in vehicles:
                        gcs.port.sendto(hb, addr)
                m = gcs.recv_match(blocking=True, timeout=0.2)
                if m is None:
                    continue
                if m.get_type() == "DEBUG_VECT" and m.get_srcComponent() == 191 and m.get_srcSystem() in seen:
                    d = seen[m.get_srcSystem()]
                    d[m.name] = d.get(m.name, 0) + 1
                    assert np.isfinite([m.x, m.y, m.z]).all()
        finally:
            node.terminate()
            try:
                node.wait(15)
            except subprocess.TimeoutExpired:
                node.kill()
            gcs.close()
            log.close()
    assert all(set(v) == {"APF_ATT", "APF_REP", "APF_SAF"} for v in seen.values()), \
        (seen, (tmp_path / "node.log").read_text()[-3000:])

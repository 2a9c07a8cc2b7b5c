"""ArduCopter on the firmware-faithful emulator (issue 7): stock streams (nothing until asked), the airframe's
jerk/lean response, GUID_TIMEOUT holding the last target. These three flights failed on the node before the
fix: with the firmware's streams it never moved (deadlock); with every stream on unasked (as SITL with
MAV1_POSITION set) it flew a +-12 m limit cycle at 10.5 m/s and, killed, left the vehicle accelerating on
for GUID_TIMEOUT. That is what SITL showed; they pass now."""

from __future__ import annotations

import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.scenario import load_scenario
from sim_autopilot.testing import free_base_port

from .conftest import skip_if_not_real_time

REPO = Path(__file__).resolve().parents[2]
CONFIGS = Path(__file__).resolve().parent / "configs"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
sys.path.insert(0, str(REPO / "tools"))


STREAMS = pytest.mark.parametrize("streams", ["firmware", "all"])   # all: as with MAV1_POSITION set on SITL


@STREAMS
def test_one_vehicle_arrives_and_holds_without_overshooting_v_max(tmp_path, streams):
    from step_response import load, step_metrics

    out = tmp_path / "run"
    base = free_base_port(4)
    r = subprocess.run([sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--scenario",
                        str(CONFIGS / "one_step.yaml"), "--flavor", "ardupilot", "--speedup", "2", "--base-port",
                        str(base), "--out", str(out), "--quiet", "--no-figures", "--timeout", "60", "--hold", "5",
                        f"--emulator-arg=--streams={streams}"],
                       capture_output=True, text=True, cwd=REPO, timeout=200)
    skip_if_not_real_time(r.returncode, r.stdout)
    assert r.returncode == 0 and "arrived 1/1" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    node_log = (out / "node_1.log").read_text() if (out / "node_1.log").exists() else r.stdout
    m = re.search(r"v_max ([0-9.]+) m/s; stops within", node_log)
    v_max = float(m.group(1)) if m else load_scenario(CONFIGS / "one_step.yaml").params.v_max_mps
    res = step_metrics(*load(out, 1), np.array([15.0, 0.0, -5.0]))
    assert res["moved"] and res["top_speed_mps"] <= 1.1 * v_max, res
    assert res["final_err_m"] < 0.3 and res["settle_0.3m_s"] < 30.0, res


@pytest.mark.parametrize("streams", ["firmware"])   # the stop is the autopilot's failsafe: the streams do not change it
def test_killed_node_leaves_the_vehicle_stopping_within_the_stated_bound(tmp_path, procs, gcs_factory, streams):
    base = free_base_port(4)
    cfg = CONFIGS / "one_step.yaml"
    g = gcs_factory(base)
    procs.start("emulator", ["-m", "sim_autopilot", "--scenario", str(cfg), "--flavor", "ardupilot",
                             "--base-port", str(base), "--vehicle-port-base", "0", "--speedup", "2", "--streams",
                             streams, "-v"])
    time.sleep(0.5)
    procs.start("node1", ["-m", "apf_guidance.node.cli", "--sysid", "1", "--base-port", str(base), "--config",
                          str(cfg), "--arm", "-v"])
    g.wait(lambda: 1 in g.pos and g.pos[1][0] > 4.0, 90, "vehicle 1 under way")
    stated = re.search(r"stops within ([0-9.]+) m", procs.log("node1"))
    at_kill = g.pos[1].copy()
    procs.stop("node1", signal.SIGKILL)
    g.poll(0.0)
    travel, t_end, t_wall = 0.0, g.t_s + 24.0, time.monotonic() + 120.0   # 24 s of autopilot time: timeout, brake, hold
    while g.t_s < t_end and time.monotonic() < t_wall:
        g.poll(0.1)
        travel = max(travel, float(np.linalg.norm(g.pos[1][:2] - at_kill[:2])))
    if stated is None:
        pytest.fail(f"the node stated no stopping bound; the vehicle travelled {travel:.1f} m after the kill")
    bound = float(stated.group(1))
    still = g.pos[1].copy()
    g.wait_sim(2.0, 30, "holding after the kill")
    assert np.linalg.norm(g.pos[1] - still) < 0.2, "still moving 24 s after the node died"
    assert travel <= bound, f"travelled {travel:.1f} m after the kill; the node stated {bound:.1f} m"
    assert "GUID_TIMEOUT" in procs.log("emulator")

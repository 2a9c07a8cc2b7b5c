"""A vehicle cut off from the neighbour relay for 5 s, on a lossy, jittery link: who holds, who flies on.

The emulator runs in this process (so the test can cut one sysid out of its neighbour relay: ``Router.muted``,
both ways, as a radio partition would) with 5 % loss and 50 +- 20 ms latency on every datagram; each vehicle
has its own guidance process over UDP on 127.0.0.1. Five vehicles abreast, 5 m apart, fly north; vehicle 1
(the west end) is cut off while they fly. Expected (docs/science.md, "Stale neighbours"): vehicle 1 (hears
nobody) and vehicle 2 (5 m from where 1 was last heard) brake and hold until the partition ends, vehicle 5
(20 m away: 1's reach ball cannot touch it in 5 s) flies on; nobody holds outside the partition; no collision;
everyone arrives.
"""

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
from sim_autopilot.config import build_config
from sim_autopilot.emulator import Emulator, EmulatorThread
from sim_autopilot.testing import free_base_port, ports_free

REPO = Path(__file__).resolve().parents[2]
CONFIG = Path(__file__).resolve().parent / "configs" / "stale_line.yaml"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]
CUT_S = 5.0
# below real time: on a loaded 2-core machine six processes keep up with it (ages, timeouts and the hold are
# all autopilot time, so they scale with it)
SPEEDUP = 0.5


def _base(n: int) -> int:
    for _ in range(100):
        base = free_base_port(n + 1)
        if base + 1000 + n < 65535 and ports_free(base + 1000, n + 1):
            return base
    raise RuntimeError("no free port layout")


def _wait(emu: Emulator, pred, timeout_s: float, what: str, sample=None) -> None:
    """Wait (wall) for ``pred()`` on the emulator's state after each batch of its physics steps."""
    t_end = time.monotonic() + timeout_s
    with emu.stepped:
        while not pred():
            if sample is not None:
                sample()
            if time.monotonic() > t_end:
                raise AssertionError(f"timed out waiting for {what}; t={emu.t_s:.1f} pos={emu.pos.round(1).tolist()}")
            emu.stepped.wait(0.5)


@pytest.mark.extended   # the namespaced partition flight (test_vehicle_network.py) checks the hold and rejoin in the default run
def test_a_cut_off_vehicle_and_its_near_neighbour_hold_the_far_ones_fly_on(tmp_path):
    sc = load_scenario(str(CONFIG))
    base = _base(max(sc.sysids))
    cfg = build_config(sc.emulator, {"base_port": base, "loss": 0.05, "latency_ms": 30.0, "jitter_ms": 40.0,
                                     "stats_interval_s": 0, "seed": 11, "speedup": SPEEDUP})
    emu = Emulator(cfg, sc)
    procs, logs = [], []
    with EmulatorThread(emu):
        try:
            for s in sc.sysids:
                f = open(tmp_path / f"node_{s}.log", "wb")  # noqa: SIM115
                logs.append(f)
                procs.append(subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", str(s),
                                               "--base-port", str(base), "--config", str(CONFIG), "--arm"],
                                              stdout=f, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True))
            slots = sc.formations["target"]
            idx = {s: k for k, s in enumerate(sc.sysids)}
            # fly until the line moves north at speed, well short of its slots: then cut vehicle 1 off
            _wait(emu, lambda: bool(np.all(emu.vel[:, 0] > 0.8) and np.all(emu.pos[:, 0] > 2.0)), 120.0,
                  "the formation flying north")
            assert np.all(emu.pos[:, 0] < 14.0), "cut off too late to matter"
            emu.router.muted.add(1)
            t_cut = emu.t_s
            speeds: list[tuple[float, np.ndarray]] = []

            def sample():
                speeds.append((emu.t_s, np.linalg.norm(emu.vel, axis=1)))

            _wait(emu, lambda: emu.t_s >= t_cut + CUT_S, 60.0, "the end of the partition", sample)
            emu.router.muted.discard(1)
            _wait(emu, lambda: bool(np.all(np.linalg.norm(emu.pos - slots, axis=1) < 0.5)), 120.0,
                  "every vehicle at its slot")
            truth = emu.truth.summary()
            realtime = emu.realtime.report(emu.t_s, emu.setpoint_age_hist)
        finally:
            for p in procs:
                p.send_signal(signal.SIGTERM)
            for p in procs:
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
                    p.wait(5)
            for f in logs:
                f.close()
    text = {s: (tmp_path / f"node_{s}.log").read_text(errors="replace") for s in sc.sysids}
    if not realtime["real_time"]:
        pytest.skip(f"not real time on this machine: {realtime['lag_over_bound_frac']:.1%} of the flight over "
                    f"the lag bound")
    assert truth.startswith("truth: 0 collisions"), truth

    def stat(s: int, key: str) -> float:
        lines = [ln for ln in text[s].splitlines() if f"node {s} stats " in ln]
        assert lines, text[s][-2000:]
        return float(re.search(rf"\b{key}=(\S+)", lines[-1]).group(1))

    # one hold each for the cut-off vehicle and its near neighbour (none before or after the partition),
    # lasting most of it; the far end never held
    for s in (1, 2):
        assert stat(s, "stale_holds") == 1, text[s][-3000:]
        assert 2.5 < stat(s, "hold_stale_s") < CUT_S + 0.5, text[s][-3000:]
    assert stat(5, "stale_holds") == 0, text[5][-3000:]
    assert "stale: neighbour(s) " in text[2] and re.search(r"sysid 2: stale: neighbour\(s\) 1 not heard", text[2])
    assert re.search(r"sysid 1: stale: neighbour\(s\) [0-9, ]*2", text[1]), text[1][-3000:]
    assert "sysid 2: resume: neighbours heard again" in text[2]
    # while held the vehicles stood still; the far end kept flying
    late = np.array([v for t, v in speeds if t > t_cut + CUT_S - 1.5])
    assert len(late), "no sample in the last 1.5 s of the partition"
    assert late[:, idx[1]].max() < 0.15 and late[:, idx[2]].max() < 0.15, late.max(axis=0)
    assert late[:, idx[5]].min() > 0.5, late.min(axis=0)

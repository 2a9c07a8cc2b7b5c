"""spawn_cluster's progress view as a ground station: what it asks of each vehicle on the GCS link."""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from apf_guidance.scenario_file import load_scenario  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
_spec = importlib.util.spec_from_file_location("spawn_cluster", REPO / "tools" / "spawn_cluster.py")
spawn_cluster = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(spawn_cluster)


def _asked(quiet: bool) -> list[tuple[int, int, float, float]]:
    sc = load_scenario(REPO / "tests" / "e2e" / "configs" / "three_short.yaml")
    sent: list[bytes] = []
    progress = spawn_cluster.Progress(sc, lambda data, addr: sent.append(data), quiet_streams=quiet)
    for sysid in (1, 2, 1):                 # vehicle 1's HEARTBEAT twice
        ap = mavlink.MAVLink(None, sysid, 1)
        progress.feed(ap.heartbeat_encode(2, 12, 1, 0, 3).pack(ap), ("127.0.0.1", 1000 + sysid))
    parser = mavlink.MAVLink(None, 255, 0)
    msgs = [m for b in sent for m in parser.parse_buffer(b) or []]
    return [(m.target_system, m.command, m.param1, m.param2) for m in msgs if m.get_type() == "COMMAND_LONG"]


def test_without_another_ground_station_attitude_is_turned_off_once_per_vehicle():
    asked = _asked(quiet=True)
    off = [a for a in asked if a[1] == 511 and a[2] == 30]
    assert sorted(off) == [(1, 511, 30.0, -1.0), (2, 511, 30.0, -1.0)]
    # and positions are asked for (5 Hz) from a vehicle not yet streaming them, as before
    assert (1, 511, 33.0, 200000.0) in asked


def test_with_a_ground_station_beside_it_the_streams_are_left_alone():
    asked = _asked(quiet=False)
    assert not [a for a in asked if a[2] == 30]

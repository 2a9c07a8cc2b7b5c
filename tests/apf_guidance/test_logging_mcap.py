"""Round trips through the MCAP run log, Foxglove schema sanity, and the multi-file merge."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from apf_guidance import logging_mcap as lm
from apf_guidance.rollout import rollout
from apf_guidance.scenario import load_scenario

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def short_rollout():
    sc = load_scenario(REPO / "configs" / "formation_change.yaml")
    return rollout(sc, steps=200)


def _messages(path: Path) -> list[tuple[str, str, str, dict, int]]:
    with open(path, "rb") as f:
        return [(c.topic, s.name, s.encoding, json.loads(m.data), m.log_time)
                for s, c, m in make_reader(f).iter_messages()]


def test_offline_round_trip_exact_at_full_precision(tmp_path, short_rollout):
    log = short_rollout
    path = tmp_path / "run.mcap"
    lm.write_rollout(path, log, {"variant": "improved"}, decimals=None)
    run = lm.read_run(path)
    assert run.sysids == log.scenario.sysids
    np.testing.assert_array_equal(run.t_s, log.t_s)
    for got, want in [(run.pos_ned_m, log.pos_ned_m), (run.vel_ned_mps, log.vel_ned_mps),
                      (run.goal_ned_m, log.goal_ned_m), (run.accel_ned_mps2, log.accel_ned_mps2),
                      (run.attraction, log.attraction), (run.repulsion, log.repulsion),
                      (run.interaction, log.interaction), (run.friction, log.friction),
                      (run.threats_ned_m, log.threats_ned_m)]:
        np.testing.assert_array_equal(got, want)
    assert run.threat_names == ("red", "magenta")
    np.testing.assert_array_equal(run.threat_radii_m, [0.5, 0.5])
    assert run.metadata["run.mcap"]["source"] == "offline"
    assert run.metadata["run.mcap"]["variant"] == "improved"
    assert run.scenario["name"] == "formation_change"
    obs = run.obstacles()
    np.testing.assert_array_equal(obs.spheres.centres_m, log.scenario.obstacles.spheres.centres_m)
    np.testing.assert_array_equal(obs.cylinders.tops_down_m, log.scenario.obstacles.cylinders.tops_down_m)
    assert run.events[0].kind == "formation" and run.events[0].t_s == 0.0


def test_default_rounding_is_within_half_a_micrometre(tmp_path, short_rollout):
    path = tmp_path / "run.mcap"
    lm.write_rollout(path, short_rollout)
    run = lm.read_run(path)
    assert np.abs(run.pos_ned_m - short_rollout.pos_ned_m).max() <= 5e-7 + 1e-12
    assert np.abs(run.friction - short_rollout.friction).max() <= 5e-7 + 1e-12


def test_channels_schemas_and_time_base(tmp_path, short_rollout):
    path = tmp_path / "run.mcap"
    lm.write_rollout(path, short_rollout)
    msgs = _messages(path)
    topics = {t for t, *_ in msgs}
    assert {"/scenario", "/scene/scenario", "/tf", "/cluster/state", "/scene/vehicles", "/threats",
            "/scene/threats", "/events", "/log", "/uav/1/state", "/uav/9/state"} <= topics
    assert all(enc == "jsonschema" for _t, _n, enc, _p, _lt in msgs)
    by_topic = {}
    for topic, schema, _enc, payload, log_time in msgs:
        by_topic.setdefault(topic, []).append((schema, payload, log_time))
    # log_time is scenario time in ns, equal to the payload's t_s.
    for _schema, payload, log_time in by_topic["/cluster/state"]:
        assert log_time == round(payload["t_s"] * 1e9)
    assert len(by_topic["/cluster/state"]) == 201
    # Per-vehicle copies and the scene are decimated to 10 Hz for a cluster source (0..4 s: 41 samples).
    assert len(by_topic["/uav/1/state"]) == 41
    assert len(by_topic["/scene/vehicles"]) == 41
    state = by_topic["/uav/1/state"][0][1]
    assert set(state) >= {"t_s", "sysid", "pos_ned_m", "vel_ned_mps", "goal_ned_m", "accel_ned_mps2",
                          "forces_ned_n"}
    assert set(state["forces_ned_n"]) == set(lm.FORCE_NAMES)
    # Foxglove well-known schemas by name, with the fields its 3D panel reads.
    assert by_topic["/scene/scenario"][0][0] == "foxglove.SceneUpdate"
    scene = by_topic["/scene/scenario"][0][1]
    obstacles = next(e for e in scene["entities"] if e["id"] == "obstacles")
    assert obstacles["frame_id"] == "ned" and len(obstacles["spheres"]) == 3 and len(obstacles["cylinders"]) == 1
    cyl = obstacles["cylinders"][0]
    assert cyl["size"]["z"] == pytest.approx(20.0)              # from down -20 to the ground at 0
    assert cyl["pose"]["position"]["z"] == pytest.approx(-10.0)  # centre, NED
    sph = obstacles["spheres"][0]
    assert sph["size"] == {"x": 2.0, "y": 2.0, "z": 2.0}
    assert set(sph["pose"]["orientation"]) == {"x", "y", "z", "w"}
    vehicles = by_topic["/scene/vehicles"][0][1]["entities"]
    assert [e["id"] for e in vehicles] == [f"uav/{i}" for i in range(1, 10)]
    assert by_topic["/tf"][0][0] == "foxglove.FrameTransforms"
    tf = by_topic["/tf"][0][1]["transforms"][0]
    assert (tf["parent_frame_id"], tf["child_frame_id"]) == ("world", "ned")
    assert by_topic["/log"][0][0] == "foxglove.Log"
    assert by_topic["/log"][0][1]["level"] == 2


def test_foxglove_schema_dicts_are_well_formed():
    scene = lm.FOXGLOVE_SCHEMAS["foxglove.SceneUpdate"]
    entity = scene["properties"]["entities"]["items"]["properties"]
    assert {"timestamp", "frame_id", "id", "lifetime", "frame_locked", "spheres", "cylinders", "cubes",
            "lines", "texts", "arrows"} <= set(entity)
    assert set(entity["spheres"]["items"]["properties"]) == {"pose", "size", "color"}
    tf = lm.FOXGLOVE_SCHEMAS["foxglove.FrameTransforms"]["properties"]["transforms"]["items"]["properties"]
    assert set(tf) == {"timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"}
    for schema in (*lm.FOXGLOVE_SCHEMAS.values(), *lm.APF_SCHEMAS.values()):
        json.dumps(schema)
        assert schema["type"] == "object"


def test_enu_to_ned_quaternion_maps_axes():
    x, y, z, w = lm.ENU_TO_NED_QUATERNION
    # Rotation matrix of the unit quaternion; its columns are the ned axes expressed in ENU world.
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    np.testing.assert_allclose(r @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # north -> ENU y
    np.testing.assert_allclose(r @ [0, 1, 0], [1, 0, 0], atol=1e-12)  # east -> ENU x
    np.testing.assert_allclose(r @ [0, 0, 1], [0, 0, -1], atol=1e-12)  # down -> -up


def test_node_log_single_vehicle_and_json_topics(tmp_path):
    path = tmp_path / "node3.mcap"
    with lm.RunLogWriter(path, "node:3", {"flavour": "px4"}) as w:
        for k in range(5):
            w.vehicle_states(0.1 * k, [3], np.array([[k, 0.0, -10.0]]), np.array([1.0, 0, 0]),
                             goal_ned_m=np.array([10.0, 0, -10]), accel_ned_mps2=np.array([0.5, 0, 0]))
            w.json("/loop", 0.1 * k, {"tick_ms": 1.5 + k})
        w.event(0.2, 3, "mode", "OFFBOARD")
    msgs = _messages(path)
    assert sum(t == "/uav/3/state" for t, *_ in msgs) == 5      # a node logs every tick
    assert not any(t == "/cluster/state" for t, *_ in msgs)
    run = lm.read_run(path)
    assert run.sysids == (3,)
    np.testing.assert_allclose(run.pos_ned_m[:, 0, 0], np.arange(5.0))
    assert run.forces == {}
    assert np.isnan(run.attraction).all()
    assert [p["tick_ms"] for _t, p in run.extra["/loop"]] == [1.5, 2.5, 3.5, 4.5, 5.5]
    assert run.events == (lm.Event(0.2, 3, "mode", "OFFBOARD", "node:3"),)


def test_rejects_bad_input(tmp_path):
    with pytest.raises(ValueError, match="source"):
        lm.RunLogWriter(tmp_path / "x.mcap", "robot")
    with lm.RunLogWriter(tmp_path / "y.mcap", "emulator") as w:
        with pytest.raises(ValueError, match=">= 0"):
            w.vehicle_states(-1.0, [1], np.zeros(3), np.zeros(3))
        with pytest.raises(ValueError, match="finite"):
            w.vehicle_states(0.0, [1], np.array([np.nan, 0, 0]), np.zeros(3))


def test_cluster_folder_merge(tmp_path):
    """Emulator ground truth at 50 Hz plus two node logs at 10 Hz, starting late, merged."""
    run_dir = tmp_path / "cluster"
    run_dir.mkdir()
    t_emu = np.arange(0, 101) * 0.02                                  # 0..2 s
    with lm.RunLogWriter(run_dir / "emulator.mcap", "emulator") as w:
        for t in t_emu:
            pos = np.array([[t, 0.0, -10.0], [0.0, 2 * t, -10.0]])
            w.vehicle_states(t, [1, 2], pos, np.array([[1.0, 0, 0], [0, 2.0, 0]]))
            w.threats(t, ["red"], np.array([[5.0, -t, -10.0]]), np.array([0.5]))
        w.event(1.0, 2, "collision", "test")
    for sid in (1, 2):
        with lm.RunLogWriter(run_dir / f"node{sid}.mcap", f"node:{sid}") as w:
            for t in np.arange(5, 21) * 0.1:                           # 0.5..2.0 s
                wrong = np.array([100.0, 100.0, 100.0])                 # node's own estimate: must lose
                w.vehicle_states(t, [sid], wrong, np.zeros(3), goal_ned_m=np.array([sid, t, -10.0]),
                                 accel_ned_mps2=np.array([t, 0, 0]), forces={"attraction": np.array([sid, 0, 0])})
            w.event(0.5, sid, "arming", "armed")
    run = lm.read_run(run_dir)
    assert set(run.sources) == {"emulator", "node:1", "node:2"}
    np.testing.assert_array_equal(run.t_s, t_emu)                     # emulator time base
    assert run.sysids == (1, 2)
    np.testing.assert_allclose(run.pos_ned_m[:, 0, 0], t_emu, atol=1e-9)   # ground truth wins
    np.testing.assert_allclose(run.pos_ned_m[:, 1, 1], 2 * t_emu, atol=1e-9)
    # Commands come from each node, held from its previous sample, NaN before its first.
    before = t_emu < 0.5 - 1e-9
    assert np.isnan(run.goal_ned_m[before]).all() and np.isnan(run.accel_ned_mps2[before]).all()
    i = int(np.searchsorted(t_emu, 1.04))                              # 1.04 s: hold of the 1.0 s sample
    assert run.accel_ned_mps2[i, 0, 0] == pytest.approx(1.0)
    assert run.goal_ned_m[i, 1, 0] == pytest.approx(2.0)
    np.testing.assert_allclose(run.attraction[~before, 1, 0], 2.0)
    np.testing.assert_allclose(run.threats_ned_m[:, 0, 1], -t_emu, atol=1e-9)
    assert [e.kind for e in run.events] == ["arming", "arming", "collision"]


def test_merge_without_emulator_uses_a_uniform_grid(tmp_path):
    paths = []
    for sid, (t0, t1) in {1: (0.0, 1.0), 2: (0.5, 2.0)}.items():
        p = tmp_path / f"n{sid}.mcap"
        with lm.RunLogWriter(p, f"node:{sid}") as w:
            for t in np.arange(round(t0 / 0.1), round(t1 / 0.1) + 1) * 0.1:
                w.vehicle_states(t, [sid], np.array([t, sid, -10.0]), np.zeros(3))
        paths.append(p)
    run = lm.read_run(paths)
    np.testing.assert_allclose(run.t_s, np.arange(21) * 0.1, atol=1e-9)
    assert np.isnan(run.pos_ned_m[run.t_s > 1.0 + 1e-9, 0]).all()   # node 1 stopped at 1 s
    np.testing.assert_allclose(run.pos_ned_m[run.t_s < 1.0 + 1e-9, 0, 0], run.t_s[run.t_s < 1.0 + 1e-9],
                               atol=1e-9)

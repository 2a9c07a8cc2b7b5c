"""Scenario configs (apf_guidance.scenario): every bad key gives a message naming the file, the key path
and what is wrong; the shipped formation_change.yaml loads to the expected scenario; threats follow Eq. 5."""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
import yaml

from apf_guidance import formations as fm
from apf_guidance.params import ApfParams
from apf_guidance.scenario import ScenarioError, Threat, load_scenario, parse_scenario

BASE: dict[str, Any] = {
    "name": "unit",
    "vehicles": [{"sysid": 1, "start_ned_m": [0.0, 0.0, -10.0]}, {"sysid": 2, "start_ned_m": [0.0, 4.0, -10.0]}],
    "formations": {
        "a": {"shape": "explicit", "slots_ned_m": [[10.0, 0.0, -10.0], [10.0, 4.0, -10.0]]},
        "b": {"shape": "line", "center_ned_m": [0.0, 0.0, -10.0], "spacing_m": 3.0},
    },
    "schedule": [{"formation": "a"}],
}


def _set(path: str, value: Any) -> Callable[[dict], None]:
    def mut(d: dict) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[int(k)] if isinstance(d, list) else d.setdefault(k, {})
        if isinstance(d, list):
            d[int(keys[-1])] = value
        else:
            d[keys[-1]] = value
    return mut


def _pop(path: str) -> Callable[[dict], None]:
    def mut(d: dict) -> None:
        keys = path.split(".")
        for k in keys[:-1]:
            d = d[int(k)] if isinstance(d, list) else d[k]
        d.pop(keys[-1])
    return mut


def _append(key: str, value: Any) -> Callable[[dict], None]:
    return lambda d: d.setdefault(key, []).append(value)


SPHERE = {"kind": "sphere", "center_ned_m": [5.0, 5.0, -10.0], "radius_m": 1.0}

# label: (mutation, key path expected in the message, fragment saying what is wrong)
BAD: dict[str, tuple[Callable[[dict], None], str, str]] = {
    "unknown_top_key": (_set("colour", "red"), "colour", "unknown key"),
    "unknown_nested_key": (_set("params.vmax", 3.0), "params.vmax", "unknown key"),
    "unknown_obstacle_key": (_append("obstacles", {**SPHERE, "radius": 2.0}), "obstacles.0.sphere.radius",
                             "unknown key"),
    "missing_name": (_pop("name"), "name", "required key is missing"),
    "missing_schedule": (_pop("schedule"), "schedule", "required key is missing"),
    "missing_vehicle_start": (_pop("vehicles.1.start_ned_m"), "vehicles.1.start_ned_m", "required key is missing"),
    "negative_v_max": (_set("params.v_max_mps", -1.0), "params.v_max_mps", "greater than 0"),
    "zero_dt": (_set("params.dt_s", 0.0), "params.dt_s", "greater than 0"),
    "negative_k_rep": (_set("params.k_rep", -5.0), "params.k_rep", "greater than or equal to 0"),
    "nan_param": (_set("params.k_att", math.nan), "params.k_att", "finite number"),
    "inf_param": (_set("params.rho0_m", math.inf), "params.rho0_m", "finite number"),
    "nan_in_vector": (_set("vehicles.0.start_ned_m", [0.0, math.nan, -10.0]), "vehicles.0.start_ned_m.1", "finite number"),
    "nan_duration": (_set("run.duration_s", math.nan), "run.duration_s", "finite number"),
    "wrong_type_number": (_set("params.v_max_mps", "fast"), "params.v_max_mps", "valid number"),
    "wrong_type_sysid": (_set("vehicles.0.sysid", "one"), "vehicles.0.sysid", "valid integer"),
    "wrong_type_section": (_set("params", 5), "params", "valid dictionary"),
    "wrong_type_variant": (_set("params.variant", "magic"), "params.variant", "'improved'"),
    "vector_too_short": (_set("vehicles.0.start_ned_m", [0.0, 1.0]), "vehicles.0.start_ned_m.2", "too few values"),
    "unknown_formation": (_append("schedule", {"formation": "zz", "at_s": 3.0}), "schedule[1].formation",
                          "unknown formation 'zz'"),
    "too_few_slots": (_set("formations.a.slots_ned_m", [[1.0, 2.0, 3.0]]), "formations.a", "1 slots for 2 vehicles"),
    "explicit_without_slots": (_set("formations.a", {"shape": "explicit"}), "formations.a", "slots_ned_m"),
    "shape_without_centre": (_set("formations.b", {"shape": "grid", "spacing_m": 2.0}), "formations.b",
                             "center_ned_m"),
    "circle_without_radius": (_set("formations.b", {"shape": "circle", "center_ned_m": [0, 0, -10]}),
                              "formations.b", "radius_m"),
    "duplicate_sysids": (_set("vehicles.1.sysid", 1), "vehicles", "unique"),
    "sysid_out_of_range": (_set("vehicles.1.sysid", 251), "vehicles.1.sysid", "less than or equal to 250"),
    "grid_sysids_beyond_250": (_set("vehicles", {"count": 10, "first_sysid": 245, "center_ned_m": [0, 0, -10],
                                                 "spacing_m": 3.0}), "vehicles", "at most 250"),
    "no_vehicles": (_set("vehicles", []), "vehicles", "at least one vehicle"),
    "cylinder_top_below_bottom": (_append("obstacles", {"kind": "cylinder", "center_ne_m": [1.0, 1.0],
                                                        "radius_m": 1.0, "top_down_m": 5.0}),
                                  "obstacles.0.cylinder", "top_down_m must be above bottom_down_m"),
    "cylinder_zero_height": (_append("obstacles", {"kind": "cylinder", "center_ne_m": [1.0, 1.0],
                                                   "radius_m": 1.0, "top_down_m": -3.0, "bottom_down_m": -3.0}),
                             "obstacles.0.cylinder", "top_down_m must be above bottom_down_m"),
    "unknown_obstacle_kind": (_append("obstacles", {"kind": "cube", "center_ned_m": [1, 1, 1]}), "obstacles.0",
                              "'cube'"),
    "negative_radius": (_append("obstacles", {**SPHERE, "radius_m": -1.0}), "obstacles.0.sphere.radius_m",
                        "greater than 0"),
    "geofence_inverted": (_set("geofence", {"min_ned_m": [0, 0, -30], "max_ned_m": [10, -1, 0]}), "geofence",
                          "min_ned_m must be below max_ned_m"),
    "geofence_missing_max": (_set("geofence", {"min_ned_m": [0, 0, -30]}), "geofence.max_ned_m",
                             "required key is missing"),
    "first_step_with_at_s": (_set("schedule.0.at_s", 4.0), "schedule", "first step is active from the start"),
    "first_step_after_arrival": (_set("schedule.0.after_arrival", True), "schedule",
                                 "first step is active from the start"),
    "step_with_both_triggers": (_append("schedule", {"formation": "b", "at_s": 3.0, "after_arrival": True}),
                                "schedule", "step 1 ('b') needs exactly one of at_s or after_arrival"),
    "step_with_neither_trigger": (_append("schedule", {"formation": "b"}), "schedule",
                                  "step 1 ('b') needs exactly one of at_s or after_arrival"),
    "empty_schedule": (_set("schedule", []), "schedule", "at least one step"),
    "negative_hold": (_append("schedule", {"formation": "b", "after_arrival": True, "hold_s": -1.0}),
                      "schedule.1.hold_s", "greater than or equal to 0"),
    "grid_count_zero": (_set("vehicles", {"count": 0, "center_ned_m": [0, 0, -10], "spacing_m": 3.0}),
                        "vehicles.count", "greater than or equal to 1"),
    "latitude_out_of_range": (_set("home.lat_deg", 91.0), "home.lat_deg", "less than or equal to 90"),
}


def _write(tmp_path, label: str, data: Any) -> str:
    path = tmp_path / f"{label}.yaml"
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return str(path)


def test_base_config_is_valid(tmp_path):
    sc = load_scenario(_write(tmp_path, "ok", BASE))
    assert sc.n == 2 and sc.sysids == (1, 2)


@pytest.mark.parametrize("label", list(BAD))
def test_bad_key_message_names_file_key_and_problem(label, tmp_path):
    mutate, key_path, what = BAD[label]
    data = copy.deepcopy(BASE)
    mutate(data)
    path = _write(tmp_path, label, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    first = msg.splitlines()[0]
    assert first.startswith(f"{path}: "), msg
    assert key_path in first, f"key path {key_path!r} not in {msg!r}"
    assert what in first, f"{what!r} not in {msg!r}"
    assert "Traceback" not in msg and "pydantic" not in msg.lower()
    assert "list[VehicleModel]" not in msg and "VehicleGridModel" not in msg, "union labels are not keys"


def test_several_errors_reported_together(tmp_path):
    data = copy.deepcopy(BASE)
    data["params"] = {"v_max_mps": -1.0, "a_max_mps2": "x"}
    data["colour"] = 1
    with pytest.raises(ScenarioError) as exc:
        load_scenario(_write(tmp_path, "many", data))
    msg = str(exc.value)
    for key in ("params.v_max_mps", "params.a_max_mps2", "colour"):
        assert key in msg


def test_broken_yaml_reports_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: x\nvehicles:\n  - sysid: 1\n    start_ned_m: [0, 0\nformations: {}\n", encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: not valid YAML") and re.search(r"line \d+", msg)
    path.write_text("name: x\nvehicles:\n\t- 1\n", encoding="utf-8")
    with pytest.raises(ScenarioError, match=r"not valid YAML at line 3"):
        load_scenario(path)


@pytest.mark.parametrize("text,kind", [("- a\n- b\n", "list"), ("just a string\n", "str"), ("", "NoneType"),
                                       ("42\n", "int")])
def test_not_a_mapping(text, kind, tmp_path):
    path = tmp_path / "notmap.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    msg = str(exc.value)
    assert msg.startswith(f"{path}: ") and "mapping" in msg and kind in msg


def test_unreadable_files(tmp_path):
    missing = tmp_path / "nope.yaml"
    with pytest.raises(ScenarioError, match=r"nope\.yaml: cannot read the scenario file \(No such file"):
        load_scenario(missing)
    with pytest.raises(ScenarioError, match="cannot read the scenario file"):
        load_scenario(tmp_path)  # a directory
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00name: \x80\x81")
    with pytest.raises(ScenarioError) as exc:
        load_scenario(binary)
    assert str(exc.value).startswith(f"{binary}: cannot read the scenario file")


def test_parse_scenario_names_its_source():
    with pytest.raises(ScenarioError, match=r"^live-config: name: required key is missing"):
        parse_scenario({k: v for k, v in BASE.items() if k != "name"}, "live-config")


# --------------------------------------------------------------------------------------- the good path


def test_formation_change_config(repo_root):
    path = repo_root / "configs" / "formation_change.yaml"
    sc = load_scenario(path)
    assert sc.name == "formation_change" and sc.source == str(path)
    assert sc.n == 9 and sc.sysids == tuple(range(1, 10))
    np.testing.assert_allclose(sc.starts_ned_m, fm.grid_slots(9, np.array([0.0, 0.0, -10.0]), 4.0))
    assert sc.duration_s == 60 and sc.arrival_tolerance_m == 0.3
    assert sc.params == ApfParams()

    rect, cross = sc.formations["rectangle"], sc.formations["cross"]
    assert rect.shape == cross.shape == (9, 3)
    np.testing.assert_allclose(rect, fm.grid_slots(9, np.array([36.0, 0.0, -10.0]), 4.0, 3))
    np.testing.assert_allclose(cross, fm.cross_slots(9, np.array([36.0, 0.0, -10.0]), 3.5))
    assert [s.formation for s in sc.schedule] == ["rectangle", "cross"]
    assert sc.schedule[0].at_s is None and not sc.schedule[0].after_arrival
    assert sc.schedule[1].after_arrival and sc.schedule[1].hold_s == 2 and sc.schedule[1].at_s is None
    np.testing.assert_allclose(sc.slots(0), rect)
    np.testing.assert_allclose(sc.slots(1), cross)

    obs = sc.obstacles
    assert len(obs) == 4 and len(obs.spheres) == 3 and len(obs.cylinders) == 1
    np.testing.assert_allclose(obs.spheres.centres_m, [[14, -4.5, -10], [18, 3.5, -10.5], [24, -1.0, -9.5]])
    np.testing.assert_allclose(obs.spheres.radii_m, [1.0, 1.2, 1.0])
    np.testing.assert_allclose(obs.cylinders.axes_ne_m, [[27, 6]])
    np.testing.assert_allclose(obs.cylinders.radii_m, [1.0])
    np.testing.assert_allclose(obs.cylinders.tops_down_m, [-20.0])
    np.testing.assert_allclose(obs.cylinders.bottoms_down_m, [0.0])

    assert [t.name for t in sc.threats] == ["red", "magenta"]
    np.testing.assert_allclose(sc.threats[0].start_ned_m, [10, 20, -10])
    np.testing.assert_allclose(sc.threats[0].velocity_ned_mps, [0.3, -1.5, 0])
    np.testing.assert_allclose(sc.threats[1].velocity_ned_mps, [-0.2, 1.2, 0])
    np.testing.assert_allclose([t.radius_m for t in sc.threats], 0.5)
    spheres = sc.threat_spheres(10.0)
    np.testing.assert_allclose(spheres.centres_m, [[13.0, 5.0, -10.0], [28.0, -8.0, -10.5]])

    assert sc.geofence is not None
    np.testing.assert_array_equal(sc.geofence.contains(np.array([[0, 0, -10], [60, 0, -10], [0, 0, 1]])),
                                  [True, False, False])
    # Every start and slot is inside the geofence.
    assert sc.geofence.contains(np.vstack([sc.starts_ned_m, rect, cross])).all()
    assert sc.index_of(5) == 4
    with pytest.raises(KeyError):
        sc.index_of(42)


def test_vehicle_grid_and_generated_shapes(tmp_path):
    data = copy.deepcopy(BASE)
    data["vehicles"] = {"count": 5, "first_sysid": 10, "center_ned_m": [0, 0, -10], "spacing_m": 3.0}
    data["formations"] = {"c": {"shape": "circle", "center_ned_m": [5, 5, -10], "radius_m": 4.0},
                          "l": {"shape": "line", "center_ned_m": [5, 5, -10], "spacing_m": 2.0, "axis": "north"},
                          "e": {"shape": "explicit", "slots_ned_m": [[float(k), 0.0, -5.0] for k in range(7)]}}
    data["schedule"] = [{"formation": "c"}, {"formation": "l", "at_s": 4.0}, {"formation": "e", "after_arrival": True}]
    sc = parse_scenario(data)
    assert sc.sysids == (10, 11, 12, 13, 14)
    np.testing.assert_allclose(sc.formations["c"], fm.circle_slots(5, np.array([5.0, 5.0, -10.0]), 4.0))
    np.testing.assert_allclose(sc.formations["l"], fm.line_slots(5, np.array([5.0, 5.0, -10.0]), 2.0, "north"))
    assert sc.formations["e"].shape == (5, 3)  # extra explicit slots are not used
    assert sc.schedule[1].at_s == 4.0 and sc.schedule[2].after_arrival


# ------------------------------------------------------------------------------------ threats (Eq. 5)


@pytest.mark.parametrize("dt", [0.02, 0.1])
def test_threat_state_matches_discrete_recursion(dt):
    th = Threat("t", np.array([10.0, 20.0, -10.0]), np.array([0.3, -1.5, 0.2]), np.array([0.05, 0.4, -0.1]), 0.5)
    x, v = th.start_ned_m.copy(), th.velocity_ned_mps.copy()
    for k in range(1001):
        pos, vel = th.state_at(k * dt, dt)
        np.testing.assert_allclose(pos, x, rtol=0, atol=1e-9 * (1 + np.abs(x).max()), err_msg=f"k={k}")
        np.testing.assert_allclose(vel, v, rtol=0, atol=1e-12 * (1 + k), err_msg=f"k={k}")
        x = x + v * dt            # Eq. 5: position first, with v(k)
        v = v + th.accel_ned_mps2 * dt
    pos0, vel0 = th.state_at(0.0, dt)
    np.testing.assert_array_equal(pos0, th.start_ned_m)
    np.testing.assert_array_equal(vel0, th.velocity_ned_mps)
    # One step: X(1) = X(0) + v(0) T exactly (no 1/2 a T^2 term in the discrete law).
    np.testing.assert_allclose(th.state_at(dt, dt)[0], th.start_ned_m + th.velocity_ned_mps * dt, atol=1e-12)


def test_threat_from_config_with_acceleration():
    data = copy.deepcopy(BASE)
    data["threats"] = [{"start_ned_m": [0, 0, -10], "velocity_ned_mps": [1, 0, 0], "accel_ned_mps2": [0, 2, 0]}]
    sc = parse_scenario(data)
    assert sc.threats[0].name == "threat1" and sc.threats[0].radius_m == 0.5
    dt = sc.params.dt_s
    np.testing.assert_allclose(sc.threat_spheres(50 * dt).centres_m[0], sc.threats[0].state_at(50 * dt, dt)[0])
    assert len(parse_scenario(BASE).threat_spheres(3.0)) == 0


def test_with_params():
    sc = parse_scenario(BASE)
    sc2 = sc.with_params(beta=0.2)
    assert sc2.params.beta == 0.2 and sc.params.beta == ApfParams().beta
    with pytest.raises(ValueError):
        sc.with_params(v_max_mps=-1.0)


# ------------------------------------------------------------------------- geometry checks (issue 12)

FENCE = {"min_ned_m": [-10, -10, -30], "max_ned_m": [20, 20, 0]}

# label: (mutation, key path, fragment of the problem, fragment of the fix)
BAD_GEOMETRY: dict[str, tuple[Callable[[dict], None], str, str, str]] = {
    "start_underground": (_set("vehicles.1.start_ned_m", [0.0, 4.0, 10.0]), "vehicles.1.start_ned_m",
                          "sysid 2 starts 10 m below the ground", "give a down <= 0"),
    "grid_underground": (_set("vehicles", {"count": 2, "center_ned_m": [0, 0, 3], "spacing_m": 4.0}),
                         "vehicles.center_ned_m", "3 m below the ground", "give a negative down"),
    "explicit_slot_underground": (_set("formations.a.slots_ned_m", [[10.0, 0.0, -10.0], [10.0, 4.0, 2.0]]),
                                  "formations.a.slots_ned_m.1", "2 m below the ground", "negative down"),
    "explicit_slot_outside_fence": (
        lambda d: (d.update(geofence=FENCE), _set("formations.a.slots_ned_m", [[10, 0, -10], [30, 4, -10]])(d)),
        "formations.a.slots_ned_m.1", "at [30, 4, -10] is outside the geofence", "widen the geofence"),
    "shape_slot_outside_fence": (
        lambda d: (d.update(geofence=FENCE), _set("formations.b", {"shape": "line", "center_ned_m": [0, 0, -10],
                                                                  "spacing_m": 25.0})(d)),
        "formations.b", "slot 0 (sysid 1) at [0, -12.5, -10] is outside the geofence", "move center_ned_m"),
    "slots_too_close": (_set("formations.a.slots_ned_m", [[10.0, 0.0, -10.0], [10.0, 0.2, -10.0]]), "formations.a",
                        "slots 0 and 1 (sysid 1, 2) are 0.2 m apart", "spread the slots"),
    "slot_inside_an_obstacle": (
        _set("obstacles", [{"kind": "sphere", "center_ned_m": [10.0, 4.0, -10.0], "radius_m": 1.0}]),
        "formations.a", "slot 1 (sysid 2) at [10, 4, -10] is 0 m from an obstacle's surface", "move the slot"),
}


@pytest.mark.parametrize("label", list(BAD_GEOMETRY))
def test_bad_geometry_is_rejected_at_load_naming_file_key_and_fix(label, tmp_path):
    mutate, key_path, what, fix = BAD_GEOMETRY[label]
    data = copy.deepcopy(BASE)
    mutate(data)
    path = _write(tmp_path, label, data)
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    first = str(exc.value).splitlines()[0]
    assert first.startswith(f"{path}: {key_path}: "), first
    assert what in first and fix in first, first
    # a mapping built in code (benchmarks in free space) is checked only on request
    parse_scenario(data)
    with pytest.raises(ScenarioError, match=re.escape(key_path)):
        parse_scenario(data, "x", check_geometry=True)


def test_on_the_ground_and_on_the_fence_is_fine(tmp_path):
    data = copy.deepcopy(BASE)
    data["vehicles"][0]["start_ned_m"] = [0.0, 0.0, 0.05]          # within the tolerance of the ground
    data["geofence"] = {"min_ned_m": [0, 0, -30], "max_ned_m": [10, 4, 0]}
    data["formations"]["b"]["spacing_m"] = 4.0                     # slots on the faces of the fence
    data["formations"]["b"]["center_ned_m"] = [10.0, 2.0, -10.0]
    load_scenario(_write(tmp_path, "edge", data))


def test_shipped_and_e2e_configs_load(repo_root):
    paths = sorted((repo_root / "configs").glob("*.yaml")) + sorted((repo_root / "tests/e2e/configs").glob("*.yaml"))
    assert len(paths) >= 10
    for path in paths:
        load_scenario(path)


# ------------------------------------------------------------------------------- one config source


def test_home_is_one_geo_origin():
    from apf_guidance.frames import DEFAULT_HOME, GeoOrigin

    assert parse_scenario(BASE).home == DEFAULT_HOME
    sc = parse_scenario({**BASE, "home": {"lat_deg": 10.5, "lon_deg": -20.25, "alt_msl_m": 100.0}})
    assert sc.home == GeoOrigin(10.5, -20.25, 100.0)
    assert (sc.home_lat_deg, sc.home_lon_deg, sc.home_alt_msl_m) == (10.5, -20.25, 100.0)


def test_unknown_key_names_the_closest_known_key():
    with pytest.raises(ScenarioError) as exc:
        parse_scenario({**BASE, "params": {"vmax_mps": 3.0}}, "x.yaml")
    assert str(exc.value).startswith("x.yaml: params.vmax_mps: unknown key; did you mean 'v_max_mps'?")
    data = copy.deepcopy(BASE)
    data["obstacles"] = [{**SPHERE, "radius": 2.0}]
    with pytest.raises(ScenarioError, match=r"obstacles.0.sphere.radius: unknown key; did you mean 'radius_m'"):
        parse_scenario(data, "x.yaml")


def test_a_shape_rejects_keys_it_does_not_use():
    data = copy.deepcopy(BASE)
    data["formations"]["b"]["radius_m"] = 3.0
    with pytest.raises(ScenarioError, match=re.escape("formations.b: shape 'line' does not use ['radius_m']")):
        parse_scenario(data, "x.yaml")
    data["formations"]["b"] = {"shape": "explicit", "slots_ned_m": [[0, 0, -10]] * 2, "spacing_m": 3.0}
    with pytest.raises(ScenarioError, match=re.escape("shape 'explicit' takes only 'slots_ned_m'")):
        parse_scenario(data, "x.yaml")


def test_the_pure_core_does_not_import_pydantic_or_yaml():
    import subprocess
    import sys

    code = ("import sys; import apf_guidance.rollout, apf_guidance.method, apf_guidance.metrics, "
            "apf_guidance.scenario, apf_guidance.safety, apf_guidance.formations; "
            "print(sorted(m for m in ('pydantic', 'yaml') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr

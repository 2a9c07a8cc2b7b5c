"""The safety layer's outputs are frozen: ``safe_accelerations`` on seeded inputs must reproduce the outputs
that main's code (commit f6b70bf, before the layer was made cheaper per call) gave for them.

The inputs: bench_field (d)'s generator (``tools/bench_field.cluster_inputs``, velocities x 0.5, the seven
obstacles and geofence of configs/hundred_uavs.yaml, two threats) for N = 1 (a node with 99 neighbours), 9,
100 (also as 100 rows against a list of 100 tracks) and 300 (the k-d tree path); a dense antipodal swap
(violated barriers, the enumeration, the infeasible fallback, jams, a coincident pair); a threat crossing a
formation (tubes, a UAV exactly on a threat's path, a slow threat); vehicles beside, above and inside the
scenario's cylinders and at a sphere's centre, and one far from everything; a node with bad neighbour and
threat tracks; 12 random scenes (no vehicle at all in one); the swap again with other gains (hard margin, no
veer, no stuck turn, 4 m/s^2). Inputs and outputs are stored together in ``data/safety_equivalence.npz``; the
scenario's obstacles and parameters are stored with them, so the file does not depend on the configs.

The file was written by this module's generator with main's code on the path, before the change:

    PYTHONPATH=<checkout of main> python tests/apf_guidance/test_safety_equivalence.py --write

Regenerate it only for an intended change of behaviour (and say so in the commit).
"""

from __future__ import annotations

import json
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from apf_guidance.obstacles import Cylinders, ObstacleSet, Spheres
from apf_guidance.params import ApfParams
from apf_guidance.safety import SafetyParams, safe_accelerations

DATA = Path(__file__).parent / "data" / "safety_equivalence.npz"
ROOT = Path(__file__).resolve().parents[2]
OUTPUTS = ("accel_mps2", "nominal_mps2", "modified", "active", "infeasible", "min_barrier_mps",
           "rejected_neighbours", "rejected_threats", "constraint_count", "barrier_owner", "barrier_g",
           "barrier_b", "barrier_h")
ARRAYS = ("pos", "vel", "nominal", "thr_centres", "thr_radii", "thr_vel", "fence_min", "fence_max", "others",
          "others_vel", "self_ids", "others_ids", "sph_centres", "sph_radii", "cyl_axes", "cyl_radii", "cyl_tops",
          "cyl_bottoms")


def _scenario_parts() -> tuple[dict, dict, ObstacleSet, tuple[np.ndarray, np.ndarray]]:
    if str(ROOT) not in sys.path:
        sys.path.append(str(ROOT))
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(ROOT / "configs" / "hundred_uavs.yaml")
    fence = (np.asarray(sc.geofence.min_ned_m, float), np.asarray(sc.geofence.max_ned_m, float))
    return asdict(sc.params), asdict(sc.safety), sc.obstacles, fence


def _nominal(pos, vel, goal, params: ApfParams, obstacles, threats, **kw) -> np.ndarray:
    from apf_guidance.field import accelerations

    return accelerations(pos, vel, goal, params, obstacles, threats, kw.get("others_m"), kw.get("self_ids"),
                         kw.get("others_ids")).accel_mps2


def make_cases() -> dict[str, dict]:
    """The seeded inputs, one dict of arrays (and params as JSON) per case."""
    if str(ROOT) not in sys.path:
        sys.path.append(str(ROOT))
    from tools.bench_field import cluster_inputs

    params_d, safety_d, obstacles, fence = _scenario_parts()
    params = ApfParams(**params_d)
    tv = np.array([[0.0, -2.0, 0.0], [1.0, 0.0, 0.0]])
    cases: dict[str, dict] = {}

    def add(name, pos, vel, nominal, thr=None, thr_vel=None, others=None, others_vel=None, self_ids=None,
            others_ids=None, p=params_d, s=safety_d, obst=obstacles, geofence=fence):
        c = {"pos": pos, "vel": vel, "nominal": nominal, "params": json.dumps(p), "safety": json.dumps(s)}
        if thr is not None:
            c["thr_centres"], c["thr_radii"] = thr.centres_m, thr.radii_m
        if thr_vel is not None:
            c["thr_vel"] = thr_vel
        if geofence is not None:
            c["fence_min"], c["fence_max"] = geofence
        for key, val in (("others", others), ("others_vel", others_vel), ("self_ids", self_ids),
                         ("others_ids", others_ids)):
            if val is not None:
                c[key] = val
        if obst is not None:
            c["sph_centres"], c["sph_radii"] = obst.spheres.centres_m, obst.spheres.radii_m
            c["cyl_axes"], c["cyl_radii"] = obst.cylinders.axes_ne_m, obst.cylinders.radii_m
            c["cyl_tops"], c["cyl_bottoms"] = obst.cylinders.tops_down_m, obst.cylinders.bottoms_down_m
        cases[name] = c

    # bench_field (d)'s inputs
    for n in (1, 9, 100, 300):
        pos, vel, goal, thr = cluster_inputs(100 if n == 1 else n)
        vel = 0.5 * vel
        if n == 1:
            kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": np.array([0]), "others_ids": np.arange(100)}
            nom = _nominal(pos[:1], vel[:1], goal[:1], params, obstacles, thr, **kw)
            add("bench_n1", pos[:1], vel[:1], nom, thr, tv, pos, vel, np.array([0]), np.arange(100))
            # the node next to a threat (one of those bench_n100 solves for)
            i = 57
            kw["self_ids"] = np.array([i])
            nom = _nominal(pos[i:i + 1], vel[i:i + 1], goal[i:i + 1], params, obstacles, thr, **kw)
            add("bench_n1_busy", pos[i:i + 1], vel[i:i + 1], nom, thr, tv, pos, vel, np.array([i]), np.arange(100))
        else:
            add(f"bench_n{n}", pos, vel, _nominal(pos, vel, goal, params, obstacles, thr), thr, tv)
        if n == 100:   # the many-node process's batch: every vehicle a row against the track list of all
            ids = np.arange(n)
            kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": ids, "others_ids": ids}
            add("bench_n100_tracks", pos, vel, _nominal(pos, vel, goal, params, obstacles, thr, **kw), thr, tv,
                pos, vel, ids, ids)

    # a dense antipodal swap, mid-crossing: 24 UAVs on a 3.5 m circle heading for the antipodes
    rng = np.random.default_rng(8)
    k = 24
    ang = 2 * np.pi * np.arange(k) / k
    ring = np.column_stack([3.5 * np.cos(ang), 3.5 * np.sin(ang), np.full(k, -10.0)])
    pos = ring + rng.normal(0, 0.02, (k, 3))
    pos[5] = pos[4]                                    # a coincident pair
    vel = -0.6 * ring / 3.5 * np.array([1, 1, 0]) + rng.normal(0, 0.05, (k, 3))
    nominal = -ring / 3.5 * 6.0 * np.array([1, 1, 0]) + rng.normal(0, 0.3, (k, 3))
    swap_p = dict(params_d, a_max_mps2=9.8, v_max_mps=2.0)
    add("swap_dense", pos, vel, nominal, p=swap_p, obst=None, geofence=None)
    pos2 = 0.45 * ring + rng.normal(0, 0.01, (k, 3))   # packed: everybody within a metre of somebody
    vel2 = rng.normal(0, 0.3, (k, 3))
    add("swap_packed", pos2, vel2, -nominal, p=swap_p, obst=None, geofence=None)
    for name, extra in (("swap_hard_margin", {"hard_margin_m": 0.2}),
                        ("swap_no_veer_no_stuck", {"veer_gain_mps2": 0.0, "stuck_turn_deg": 0.0}),
                        ("swap_no_rotation", {"rotation_gain_mps2": 0.0, "max_constraints": 4})):
        add(name, pos, vel, nominal, p=dict(swap_p, a_max_mps2=4.0), s=dict(safety_d, **extra), obst=None,
            geofence=None)

    # a threat crossing a 3x3 formation at 1.5 x v_max, aimed at the middle row (one UAV exactly on its
    # path), a slow threat, one near the geofence
    g = np.arange(3) * 3.0
    pos = np.array([[x, y, -10.0] for x in g for y in g])
    pos[4] += [0.0, 0.0, 0.0]
    vel = rng.normal(0, 0.2, (9, 3))
    thr = Spheres(np.array([[3.0, 6.5, -10.0], [0.5, 0.0, -9.0], [7.5, 1.0, -10.0]]), np.array([0.5, 0.5, 0.3]))
    thr_vel = np.array([[0.0, -3.0, 0.0], [0.1, 0.0, 0.0], [0.0, 1.0, 0.5]])
    add("threat_cross", pos, vel, rng.normal(0, 2.0, (9, 3)), thr, thr_vel, obst=None,
        geofence=(np.array([-5.0, -5.0, -30.0]), np.array([8.0, 20.0, 0.0])))
    add("threat_no_velocity", pos, vel, rng.normal(0, 2.0, (9, 3)), thr, None)

    # around the scenario's cylinders and a sphere: beside, above the top, inside one (the depth case)
    pos = np.array([[22.5, 13.9, -10.0], [24.6, 16.2, -12.0], [22.5, 16.2, -26.0], [22.9, 16.4, -8.0],
                    [23.5, -13.4, -20.0], [20.0, -7.6, -10.0], [20.0, -9.2, -10.0], [5.0, 0.0, -10.0]])
    vel = rng.normal(0, 0.8, (8, 3))
    add("obstacles_near", pos, vel, rng.normal(0, 3.0, (8, 3)))
    add("obstacles_far", pos[7:] + [0.0, 0.0, -60.0], vel[7:], rng.normal(0, 3.0, (1, 3)))

    # a node (N = 1) with bad tracks: a NaN neighbour, an absurdly fast one, its own track, bad threats
    pos, vel, goal, thr = cluster_inputs(30, seed=3)
    vel = 0.5 * vel
    others, others_vel = pos.copy(), vel.copy()
    others[7] = np.nan
    others_vel[8] = [500.0, 0.0, 0.0]
    others_vel[9] = np.nan
    others[10] = pos[0] + [0.9, 0.5, 0.0]
    thr = Spheres(np.vstack([thr.centres_m, [[np.nan, 0.0, 0.0]], pos[0:1] + 1.2, pos[0:1] - 1.0]),
                  np.array([0.5, 0.5, 0.5, 0.3, -1.0]))
    thr_vel = np.array([[0.0, -2.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, -1.5, 0.0], [0.0, 900.0, 0.0]])
    add("node_bad_tracks", pos[:1], vel[:1], rng.normal(0, 3.0, (1, 3)), thr, thr_vel, others, others_vel,
        np.array([0]), np.arange(30))
    add("node_no_neighbours", pos[:1], vel[:1], rng.normal(0, 3.0, (1, 3)), None, None,
        np.zeros((0, 3)), np.zeros((0, 3)))

    # random scenes: up to 30 vehicles, spheres, cylinders, threats, a geofence, other gains; some a node
    for k in range(12):
        n = int(rng.integers(0, 30)) if k else 0
        box = rng.uniform(2, 15)
        pos = rng.uniform(-box, box, (n, 3))
        pos[:, 2] = -10 + rng.uniform(-3, 3, n)
        vel = rng.normal(0, rng.uniform(0.1, 2), (n, 3))
        nom = rng.normal(0, rng.uniform(0.5, 8), (n, 3))
        ns, nc, nt = rng.integers(0, 4), rng.integers(0, 3), rng.integers(1, 3)
        obst = ObstacleSet(Spheres(rng.uniform(-box, box, (ns, 3)) * [1, 1, 0] + [0, 0, -10], rng.uniform(0.3, 2, ns)),
                           Cylinders(rng.uniform(-box, box, (nc, 2)), rng.uniform(0.3, 2, nc),
                                     rng.uniform(-20, -8, nc), np.zeros(nc)))
        thr = Spheres(rng.uniform(-box, box, (nt, 3)) * [1, 1, 0] + [0, 0, -10], rng.uniform(0.2, 1, nt))
        fence = (np.array([-box, -box, -15.0]) * rng.uniform(0.5, 1.2), np.array([box, box, 0.0]) * rng.uniform(0.5, 1.2))
        p = dict(params_d, a_max_mps2=float(rng.choice([4.0, 9.8])))
        s = dict(safety_d, hard_margin_m=float(rng.choice([0.0, 0.2])), veer_gain_mps2=float(rng.choice([0.0, 2.0])))
        if n > 1 and k % 3 == 0:      # the node path: the first vehicle against all (its own track included)
            add(f"random_{k}", pos[:1], vel[:1], nom[:1], thr, rng.normal(0, 2, (nt, 3)), pos, vel, np.array([0]),
                np.arange(n), p=p, s=s, obst=obst, geofence=fence)
        else:
            add(f"random_{k}", pos, vel, nom, thr, rng.normal(0, 2, (nt, 3)), p=p, s=s, obst=obst, geofence=fence)
    return cases


def run_case(c) -> dict[str, np.ndarray]:
    """``safe_accelerations`` on one stored case: its outputs as arrays."""
    get = lambda key: np.asarray(c[key]) if key in c else None  # noqa: E731
    params = ApfParams(**json.loads(str(c["params"])))
    safety = SafetyParams(**json.loads(str(c["safety"])))
    obstacles = None
    if get("sph_centres") is not None:
        obstacles = ObstacleSet(Spheres(get("sph_centres").reshape(-1, 3), get("sph_radii")),
                                Cylinders(get("cyl_axes").reshape(-1, 2), get("cyl_radii"), get("cyl_tops"),
                                          get("cyl_bottoms")))
    threats = Spheres(get("thr_centres"), get("thr_radii")) if get("thr_centres") is not None else None
    fence = (get("fence_min"), get("fence_max")) if get("fence_min") is not None else None
    out = safe_accelerations(get("pos"), get("vel"), get("nominal"), params, safety, obstacles, threats,
                             get("thr_vel"), fence, get("others"), get("others_vel"), get("self_ids"),
                             get("others_ids"))
    return {k: np.asarray(getattr(out, k)) for k in OUTPUTS}


def _load() -> dict[str, dict]:
    cases: dict[str, dict] = {}
    with np.load(DATA) as z:
        for key in z.files:
            name, part = key.split("__", 1)
            cases.setdefault(name, {})[part] = z[key]
    return cases


def _write() -> None:
    flat = {}
    for name, c in make_cases().items():
        out = run_case(c)
        for k, v in c.items():
            flat[f"{name}__{k}"] = np.asarray(v)
        for k, v in out.items():
            flat[f"{name}__out_{k}"] = v
    DATA.parent.mkdir(exist_ok=True)
    np.savez_compressed(DATA, **flat)
    print(f"wrote {DATA} ({DATA.stat().st_size} bytes, {len(flat)} arrays)")


CASES = _load() if DATA.exists() else {}


def test_frozen_file_covers_the_cases():
    """The stored inputs are the generator's (the file and this module agree), and every case exercises
    what it is there for."""
    assert DATA.exists(), f"{DATA} missing: regenerate with main's code (see the module docstring)"
    fresh = make_cases()
    assert sorted(fresh) == sorted(CASES)
    for name, c in fresh.items():
        for k in ARRAYS:
            if k in c:
                np.testing.assert_array_equal(np.asarray(c[k]), CASES[name][k], err_msg=f"{name} {k}")
    out = {name: {k[4:]: v for k, v in c.items() if k.startswith("out_")} for name, c in CASES.items()}
    assert out["bench_n100"]["active"].sum() > 0
    assert out["swap_packed"]["infeasible"].any() and out["swap_dense"]["active"].max() >= 2
    assert out["node_bad_tracks"]["rejected_neighbours"] > 0 and out["node_bad_tracks"]["rejected_threats"] > 0
    assert len(out["threat_cross"]["barrier_owner"]) > 0
    assert len(np.unique(out["obstacles_near"]["barrier_owner"])) >= 6


@pytest.mark.parametrize("name", sorted(CASES))
def test_outputs_equal_the_frozen_ones(name):
    c = CASES[name]
    got = run_case(c)
    for k in OUTPUTS:
        want = c[f"out_{k}"]
        assert got[k].shape == want.shape, f"{name} {k}: shape {got[k].shape} != {want.shape}"
        if want.dtype.kind == "f":
            np.testing.assert_allclose(got[k], want, rtol=1e-9, atol=1e-9, err_msg=f"{name} {k}")
        else:
            np.testing.assert_array_equal(got[k], want, err_msg=f"{name} {k}")


if __name__ == "__main__":
    if "--write" in sys.argv:
        _write()
    else:
        print(__doc__)

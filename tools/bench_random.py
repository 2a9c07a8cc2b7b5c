"""Randomised benchmark: traditional vs improved vs Gaussian APF on the same generated scenarios.

Every scenario is generated from ``numpy.random.default_rng([seed, index])`` as a YAML-shaped dict and
validated with ``apf_guidance.scenario.parse_scenario``, so any one can be rebuilt from (seed, index).
Four families, in rotation:

* ``cup``: a concave wall of 11-17 spheres (a spherical cap, concave side towards the UAV, gaps too
  narrow to pass) between one or two UAVs and their goal; the goal 1.5-8 m behind the cup. A true local
  minimum for any APF while the goal factor is ~1 at the cup.
* ``zone``: one UAV, a goal at clearance 0.3-1.8 m from a sphere (inside rho0), random approach direction.
* ``cluster``: 2-16 UAVs on a grid fly 25-40 m past 2-6 random spheres/cylinders, 0-2 crossing threats.
* ``cluster_zone``: as ``cluster``, plus spheres placed 0.5-1.8 m from some of the goals.

Per variant: success (everyone arrives, no collision), collisions, min UAV-UAV separation, min obstacle
and threat clearance, mean time a UAV spends with its nearest neighbour inside rho0.

    python tools/bench_random.py --seed 1 --count 200      # about three minutes on 2 cores
    python tools/bench_random.py --count 2000 --results runs/random_2000.jsonl   # resumable
    python tools/bench_random.py --scheduler tcp://HOST:8786 --count 2000        # on a Dask cluster
    python tools/bench_random.py --seed 1 --count 200 --goal-factor-on-threats   # the paper's reading
"""

from __future__ import annotations

import argparse
import math
import os
import sys

import numpy as np

from apf_guidance import sweep
from apf_guidance.rollout import rollout, summarize_rollout
from apf_guidance.scenario import parse_scenario

FAMILIES = ("cup", "zone", "cluster", "cluster_zone")
VARIANTS = ("traditional", "improved", "gaussian")
ALT_DOWN_M = -10.0


def _cup_spheres(rng: np.random.Generator, apex_n: float, lateral: np.ndarray) -> list[dict]:
    """Spheres on a cap of curvature radius Rc whose deepest point is at north ``apex_n``; opening south."""
    rc = rng.uniform(2.5, 3.5)
    r_s = rng.uniform(0.45, 0.6)
    focus = np.array([apex_n - rc, lateral[0], ALT_DOWN_M + lateral[1]])
    out = [{"kind": "sphere", "center_ned_m": (focus + [rc, 0, 0]).tolist(), "radius_m": r_s}]
    spacing = 2 * r_s + rng.uniform(0.1, 0.3)           # surface gaps 0.1-0.3 m: no UAV passes (needs 0.5)
    rings = 2 if rng.random() < 0.5 else 3
    for ring in range(1, rings + 1):
        theta = ring * spacing / rc
        count = max(3, int(math.ceil(2 * math.pi * rc * math.sin(theta) / spacing)))
        phase = rng.uniform(0, 2 * math.pi)
        for k in range(count):
            phi = phase + 2 * math.pi * k / count
            d = np.array([math.cos(theta), math.sin(theta) * math.cos(phi), math.sin(theta) * math.sin(phi)])
            out.append({"kind": "sphere", "center_ned_m": (focus + rc * d).tolist(), "radius_m": r_s})
    return out


def _unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.normal(size=3)
    v[2] *= 0.3                                         # mostly horizontal
    return v / np.linalg.norm(v)


def _cup(rng: np.random.Generator) -> dict:
    n = int(rng.integers(1, 3))
    apex = rng.uniform(12, 20)
    lateral = rng.uniform(-0.6, 0.6, size=2)
    goal_behind = rng.uniform(1.5, 8.0)
    starts = [[0.0, float(rng.uniform(-0.5, 0.5)) + 3.0 * k, ALT_DOWN_M] for k in range(n)]
    goals = [[apex + goal_behind, 3.0 * k, ALT_DOWN_M] for k in range(n)]
    return {"vehicles": [{"sysid": k + 1, "start_ned_m": s} for k, s in enumerate(starts)],
            "formations": {"goal": {"shape": "explicit", "slots_ned_m": goals}},
            "obstacles": _cup_spheres(rng, apex, lateral), "threats": [], "duration_s": 45.0}


def _zone_obstacle(rng: np.random.Generator, goal: np.ndarray) -> dict:
    r = rng.uniform(0.6, 1.5)
    clearance = rng.uniform(0.3, 1.8)
    centre = goal + _unit(rng) * (r + clearance)
    return {"kind": "sphere", "center_ned_m": centre.tolist(), "radius_m": float(r)}


def _zone(rng: np.random.Generator) -> dict:
    goal = np.array([0.0, 0.0, ALT_DOWN_M])
    obstacle = _zone_obstacle(rng, goal)
    start = goal + _unit(rng) * rng.uniform(12, 25)
    if np.linalg.norm(start - np.array(obstacle["center_ned_m"])) < obstacle["radius_m"] + 3.0:
        start = 2 * goal - start                        # never start inside or next to the obstacle
    return {"vehicles": [{"sysid": 1, "start_ned_m": start.tolist()}],
            "formations": {"goal": {"shape": "explicit", "slots_ned_m": [goal.tolist()]}},
            "obstacles": [obstacle], "threats": [], "duration_s": 40.0}


def _cluster(rng: np.random.Generator, with_zones: bool) -> dict:
    n = int(rng.integers(2, 17))
    cols = int(math.ceil(math.sqrt(n)))
    spacing = rng.uniform(3.0, 4.5)
    dist = rng.uniform(25, 40)
    k = np.arange(n)
    rows = math.ceil(n / cols)
    offs = np.column_stack([(k // cols - (rows - 1) / 2) * spacing, (k % cols - (cols - 1) / 2) * spacing,
                            np.zeros(n)])
    starts = offs + [0.0, 0.0, ALT_DOWN_M]
    goals = offs + [dist, 0.0, ALT_DOWN_M]
    half_w = (cols - 1) / 2 * spacing + 3
    obstacles = []
    for _ in range(int(rng.integers(2, 7))):
        for _attempt in range(20):                    # keep obstacles off starts and goals
            c = np.array([rng.uniform(0.3, 0.75) * dist, rng.uniform(-half_w, half_w),
                          ALT_DOWN_M + rng.uniform(-1, 1)])
            r = rng.uniform(0.5, 1.3)
            if min(np.min(np.linalg.norm(starts - c, axis=1)), np.min(np.linalg.norm(goals - c, axis=1))) > r + 2.5:
                break
        if rng.random() < 0.25:
            obstacles.append({"kind": "cylinder", "center_ne_m": c[:2].tolist(), "radius_m": float(r),
                              "top_down_m": -25.0})
        else:
            obstacles.append({"kind": "sphere", "center_ned_m": c.tolist(), "radius_m": float(r)})
    if with_zones:
        for i in rng.choice(n, size=max(1, n // 4), replace=False):
            for _attempt in range(20):
                ob = _zone_obstacle(rng, goals[i])
                c = np.array(ob["center_ned_m"])
                others = np.delete(goals, i, axis=0)
                if len(others) == 0 or np.min(np.linalg.norm(others - c, axis=1)) > ob["radius_m"] + 0.6:
                    obstacles.append(ob)
                    break
    threats = []
    for _ in range(int(rng.integers(0, 3))):
        t_cross = rng.uniform(5, 15)                  # when it crosses the block's centre line
        speed = rng.uniform(0.8, 2.0)
        side = rng.choice([-1.0, 1.0])
        north = min(2.0 * t_cross, dist) + rng.uniform(-3, 3)
        start = [north, side * speed * t_cross, ALT_DOWN_M + rng.uniform(-0.5, 0.5)]
        threats.append({"start_ned_m": start, "velocity_ned_mps": [0.0, -side * speed, 0.0],
                        "radius_m": float(rng.uniform(0.3, 0.7))})
    return {"vehicles": [{"sysid": j + 1, "start_ned_m": s.tolist()} for j, s in enumerate(starts)],
            "formations": {"goal": {"shape": "explicit", "slots_ned_m": goals.tolist()}},
            "obstacles": obstacles, "threats": threats, "duration_s": 50.0}


def scenario_dict(seed: int, index: int, variant: str, extra_params: dict | None = None) -> tuple[str, dict]:
    """The (family, YAML-shaped dict) of scenario ``index`` of ``seed`` for ``variant``; other params default
    unless ``extra_params`` overrides them."""
    rng = np.random.default_rng([seed, index])
    family = FAMILIES[index % len(FAMILIES)]
    body = {"cup": _cup, "zone": _zone}.get(family)
    d = body(rng) if body else _cluster(rng, family == "cluster_zone")
    return family, {
        "name": f"random_{seed}_{index}_{family}",
        "params": {"variant": variant, **(extra_params or {})},
        "run": {"duration_s": d.pop("duration_s"), "arrival_tolerance_m": 0.3},
        "schedule": [{"formation": "goal"}],
        **d,
    }


def make_jobs(seed: int, count: int, factor_on_threats: bool = False, duration_s: float | None = None,
              method: str = "paper") -> list[tuple]:
    """The benchmark's jobs, scenario-major: (seed, index, variant, goal_factor_on_threats, duration_s,
    method), ``duration_s`` None for each family's own horizon (shorter only in tests). The method is
    named: a scenario that omits it flies ``safe``, and this benchmark compares the paper's APF variants."""
    return [(seed, i, v, factor_on_threats, duration_s, method) for i in range(count) for v in VARIANTS]


def run_one(job: tuple) -> dict:
    """One (scenario, variant): roll it out, summarise it; pure, so any executor gives the same row."""
    seed, index, variant, factor_on_threats = job[:4]
    duration_s = job[4] if len(job) > 4 else None
    method = job[5] if len(job) > 5 else "paper"
    family, data = scenario_dict(seed, index, variant, {"goal_factor_on_threats": factor_on_threats,
                                                        "method": method})
    if duration_s is not None:
        data["run"]["duration_s"] = duration_s
    sc = parse_scenario(data, data["name"])
    s = summarize_rollout(rollout(sc))
    return {"seed": seed, "index": index, "family": family, "variant": variant, "n": sc.n, "ok": s.ok,
            "arrived": sum(v.arrival_time_s is not None for v in s.vehicles), "collisions": s.collisions,
            "min_uav_m": s.min_uav_distance_m,
            "min_obs_m": min(v.min_obstacle_clearance_m for v in s.vehicles),
            "min_thr_m": min(v.min_threat_clearance_m for v in s.vehicles),
            "in_rho0_s": float(np.mean([v.time_inside_rho0_s for v in s.vehicles]))}


def table(rows: list[dict]) -> str:
    def fmt(x: float) -> str:
        return "  inf" if not math.isfinite(x) else f"{x:5.2f}"

    out = [f"{'family':13s} {'variant':12s} {'runs':>5s} {'success':>8s} {'UAVs arrived':>13s} "
           f"{'collisions':>10s} {'min_uav_m':>9s} {'min_obs_m':>9s} {'min_thr_m':>9s} {'in_rho0_s':>9s}"]
    for fam in (*FAMILIES, "all"):
        for var in VARIANTS:
            rs = [r for r in rows if r["variant"] == var and (fam == "all" or r["family"] == fam)]
            if not rs:
                continue
            ok = sum(r["ok"] for r in rs)
            arr, tot = sum(r["arrived"] for r in rs), sum(r["n"] for r in rs)
            out.append(f"{fam:13s} {var:12s} {len(rs):5d} {100 * ok / len(rs):7.1f}% {arr:6d}/{tot:<6d} "
                       f"{sum(r['collisions'] for r in rs):10d} {fmt(min(r['min_uav_m'] for r in rs)):>9s} "
                       f"{fmt(min(r['min_obs_m'] for r in rs)):>9s} {fmt(min(r['min_thr_m'] for r in rs)):>9s} "
                       f"{np.mean([r['in_rho0_s'] for r in rs]):9.2f}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--count", type=int, default=200)
    ap.add_argument("--goal-factor-on-threats", action="store_true",
                    help="apply P (or G) to moving threats too (the paper's reading; default: full threat "
                         "repulsion, the project's default goal_factor_on_threats=false)")
    ap.add_argument("--method", choices=("paper", "safe"), default="paper",
                    help="paper: the APF variants alone, as the paper and the published table (default); safe: "
                         "each variant under the safety layer and geodesic attraction")
    ap.add_argument("--duration-s", type=float, help="cut every scenario's horizon to this (quick checks only: "
                                                    "the published numbers use each family's own)")
    ap.add_argument("--list-failures", action="store_true", help="print (index, family) of each improved failure")
    sweep.add_arguments(ap)
    args = ap.parse_args(argv)
    factor_on_threats = args.goal_factor_on_threats
    spec = sweep.spec_from_args(args)
    jobs = make_jobs(args.seed, args.count, factor_on_threats, args.duration_s, args.method)
    outcome = sweep.run_sweep(run_one, jobs, spec, args.results, desc="bench_random")
    rows = outcome.rows
    print(f"randomised benchmark: seed {args.seed}, {args.count} scenarios x {len(VARIANTS)} variants "
          f"(method {args.method}, default params, goal_factor_on_threats={factor_on_threats}); {sweep.describe(outcome, spec)}; "
          f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(table(rows))
    if args.list_failures:
        for r in rows:
            if r["variant"] == "improved" and not r["ok"]:
                print(f"  improved failed: index {r['index']} ({r['family']}): arrived {r['arrived']}/{r['n']}, "
                      f"collisions {r['collisions']}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Beta sweep: how the goal factor's parameter trades reaching a goal near an obstacle against safety.

Two measurements, printed as tables (docs/science.md quotes them):

1. *Goal inside an influence zone*: one UAV, one sphere (radius 1 m), the goal at clearance 0.5, 1.0 or
   1.5 m from the sphere's surface (all < rho0 = 2 m), approached from the front (goal between the UAV and
   the obstacle), the side (90 degrees) or from behind the obstacle (offset 0.5 m so the straight line is
   not an exact saddle). For the improved APF over log-spaced beta, the traditional APF, and the Gaussian
   factor over R: arrived?, final error, min clearance to the surface, arrival time.
2. *Safety in the paper's obstacle/threat scenarios* (configs/static_obstacles, moving_threats,
   formation_change, hundred_uavs) at each beta: a small beta weakens the repulsion within several metres
   of the goal, so check the min clearances and collisions there too.

    python tools/sweep_beta.py                  # both tables (about two minutes on 2 cores)
    python tools/sweep_beta.py --skip-scenarios # only the goal-in-zone table
    python tools/sweep_beta.py --gains          # instead: the K_u and K_fri sweep on the five scenarios
    python tools/sweep_beta.py --serial         # in this process; --scheduler tcp://HOST:8786 for a cluster
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apf_guidance import sweep
from apf_guidance.rollout import rollout, summarize_rollout
from apf_guidance.scenario import load_scenario, parse_scenario

ROOT = Path(__file__).resolve().parents[1]
BETAS = (0.001, 0.003, 0.01, 0.03, 0.05, 0.1, 0.3, 1.0, 3.0, 10.0, 50.0, 100.0)
GAUSS_R = (0.5, 1.0, 2.0, 3.0, 5.0)
CLEARANCES = (0.5, 1.0, 1.5)
APPROACHES = ("front", "side", "behind")
SAFETY_CONFIGS = ("static_obstacles", "moving_threats", "formation_change", "hundred_uavs")
OBSTACLE_RADIUS_M = 1.0
START_DISTANCE_M = 20.0


@dataclass(frozen=True)
class Case:
    clearance_m: float
    approach: str
    variant: str
    beta: float | None = None
    gaussian_radius_m: float | None = None

    @property
    def label(self) -> str:
        if self.variant == "improved":
            return f"improved beta={self.beta:g}"
        if self.variant == "gaussian":
            return f"gaussian R={self.gaussian_radius_m:g}"
        return "traditional"


def goal_in_zone_dict(clearance_m: float, approach: str, params: dict) -> dict:
    """A one-UAV scenario (as a YAML-shaped dict): goal at ``clearance_m`` from a sphere's surface.

    NED, z down, at 10 m altitude. The sphere sits at the origin's north; the goal is south of it.
    """
    centre = np.array([0.0, 0.0, -10.0])
    goal = centre + np.array([-(OBSTACLE_RADIUS_M + clearance_m), 0.0, 0.0])
    if approach == "front":        # goal between the UAV and the obstacle
        start = goal + np.array([-START_DISTANCE_M, 0.0, 0.0])
    elif approach == "side":       # from the east, perpendicular to the goal-obstacle axis
        start = goal + np.array([0.0, START_DISTANCE_M, 0.0])
    elif approach == "behind":     # the obstacle between the UAV and the goal, 0.5 m off the line
        start = centre + np.array([START_DISTANCE_M, 0.5, 0.0])
    else:
        raise ValueError(f"unknown approach {approach!r}")
    return {
        "name": f"goal_in_zone_{clearance_m:g}_{approach}",
        "params": params,
        "run": {"duration_s": 40.0, "arrival_tolerance_m": 0.3},
        "vehicles": [{"sysid": 1, "start_ned_m": start.tolist()}],
        "formations": {"goal": {"shape": "explicit", "slots_ned_m": [goal.tolist()]}},
        "schedule": [{"formation": "goal"}],
        "obstacles": [{"kind": "sphere", "center_ned_m": centre.tolist(), "radius_m": OBSTACLE_RADIUS_M}],
    }


def case_params(case: Case) -> dict:
    p: dict = {"variant": case.variant, "method": "paper"}   # the paper's field alone (a scenario that
    #                                                          omits the method flies safe)
    if case.beta is not None:
        p["beta"] = case.beta
    if case.gaussian_radius_m is not None:
        p["gaussian_radius_m"] = case.gaussian_radius_m
    return p


def run_case(case: Case) -> dict:
    """Roll the case out; the row of the goal-in-zone table."""
    sc = parse_scenario(goal_in_zone_dict(case.clearance_m, case.approach, case_params(case)), case.label)
    v = summarize_rollout(rollout(sc)).vehicles[0]
    return {"label": case.label, "clearance_m": case.clearance_m, "approach": case.approach,
            "arrived": v.arrival_time_s is not None, "final_error_m": v.final_error_m,
            "min_clearance_m": v.min_obstacle_clearance_m, "arrival_s": v.arrival_time_s,
            "collided": v.collided}


def all_cases() -> list[Case]:
    cases = []
    for g in CLEARANCES:
        for a in APPROACHES:
            cases.append(Case(g, a, "traditional"))
            cases += [Case(g, a, "improved", beta=b) for b in BETAS]
            cases += [Case(g, a, "gaussian", gaussian_radius_m=r) for r in GAUSS_R]
    return cases


def run_safety(job: tuple[str, str, float]) -> dict:
    """One paper scenario at one beta (or R): ok?, min clearances, min UAV-UAV distance, collisions."""
    name, variant, value = job
    sc = load_scenario(ROOT / "configs" / f"{name}.yaml")
    sc = sc.with_params(variant=variant, **({"beta": value} if variant == "improved" else
                                             {"gaussian_radius_m": value} if variant == "gaussian" else {}))
    s = summarize_rollout(rollout(sc))
    return {"config": name, "variant": variant, "value": value, "ok": s.ok,
            "arrived": sum(v.arrival_time_s is not None for v in s.vehicles), "n": len(s.vehicles),
            "min_obs_m": min(v.min_obstacle_clearance_m for v in s.vehicles),
            "min_thr_m": min(v.min_threat_clearance_m for v in s.vehicles),
            "min_uav_m": s.min_uav_distance_m, "collisions": s.collisions}


GAIN_CONFIGS = ("local_minimum", "static_obstacles", "moving_threats", "formation_change", "hundred_uavs")
K_U = (4.0, 10.0, 20.0, 40.0, 80.0, 160.0)
K_FRI_FACTORS = (0.5, 1.0, 2.0)   # times the critical damping 2 sqrt(K_att psi)


def run_gain(job: tuple[str, str, float]) -> dict:
    """One paper scenario with K_u or K_fri changed (everything else default)."""
    name, gain, value = job
    sc = load_scenario(ROOT / "configs" / f"{name}.yaml").with_params(**{gain: value})
    s = summarize_rollout(rollout(sc))
    arr = [v.arrival_time_s for v in s.vehicles if v.arrival_time_s is not None]
    return {"config": name, "gain": gain, "value": value, "ok": s.ok, "min_uav_m": s.min_uav_distance_m,
            "min_obs_m": min(v.min_obstacle_clearance_m for v in s.vehicles),
            "last_arrival_s": max(arr) if len(arr) == len(s.vehicles) else None, "collisions": s.collisions}


def gains_table(rows: list[dict]) -> str:
    out = ["K_u / K_fri sweep: per scenario 'ok min_uav_m min_obs_m last_arrival_s' (others at defaults)", "",
           f"{'setting':18s}" + "".join(f" | {c:>26s}" for c in GAIN_CONFIGS)]
    by = {(r["gain"], r["value"], r["config"]): r for r in rows}
    for gain, value in dict.fromkeys((r["gain"], r["value"]) for r in rows):
        cells = [f" | {'ok ' if r['ok'] else 'BAD'} {_f(r['min_uav_m'], '4.2f')} {_f(r['min_obs_m'], '4.2f')}"
                 f" {_f(r['last_arrival_s'], '5.1f')} c{r['collisions']}"
                 for r in (by[(gain, value, c)] for c in GAIN_CONFIGS)]
        out.append(f"{gain + '=' + format(value, '.3g'):18s}" + "".join(cells))
    return "\n".join(out)


def _f(x: float | None, fmt: str = "5.2f") -> str:
    if x is None:
        return "    -"
    return "  inf" if not math.isfinite(x) else format(x, fmt)


def zone_table(rows: list[dict]) -> str:
    """One line per variant setting, columns per (clearance, approach): 'Y/N err clr t'."""
    geoms = [(g, a) for g in CLEARANCES for a in APPROACHES]
    by = {(r["label"], r["clearance_m"], r["approach"]): r for r in rows}
    labels = list(dict.fromkeys(r["label"] for r in rows))
    out = ["Goal inside an influence zone: per geometry 'arrived final_err_m min_clear_m arrive_s'",
           "(goal clearance g to a 1 m sphere, rho0 = 2 m, arrival tolerance 0.3 m, 40 s run)", ""]
    head = f"{'setting':22s}" + "".join(f" | g={g:g} {a:6s}           " for g, a in geoms)
    out.append(head)
    for lab in labels:
        cells = []
        for g, a in geoms:
            r = by[(lab, g, a)]
            cells.append(f" | {'Y' if r['arrived'] else 'N'} {_f(r['final_error_m'])} {_f(r['min_clearance_m'])}"
                         f" {_f(r['arrival_s'], '5.1f')}{'!' if r['collided'] else ' '}")
        out.append(f"{lab:22s}" + "".join(cells))
    out.append("")
    out.append("summary per setting: arrived (of 9 geometries), worst min clearance (m), mean arrival time (s)")
    for lab in labels:
        rs = [by[(lab, g, a)] for g, a in geoms]
        arr = [r for r in rs if r["arrived"]]
        mean_t = sum(r["arrival_s"] for r in arr) / len(arr) if arr else None
        out.append(f"  {lab:22s} arrived {len(arr)}/9  worst clearance {_f(min(r['min_clearance_m'] for r in rs))}"
                   f"  mean arrival {_f(mean_t, '5.1f')}  collisions {sum(r['collided'] for r in rs)}")
    return "\n".join(out)


def safety_table(rows: list[dict]) -> str:
    out = ["Safety in the paper scenarios: ok (all arrive, no collision), min obstacle / threat clearance,",
           "min UAV-UAV distance (m); collision = centres < 0.5 m or surface < 0.25 m", "",
           f"{'setting':22s}" + "".join(f" | {c:>30s}" for c in SAFETY_CONFIGS)]
    settings = list(dict.fromkeys((r["variant"], r["value"]) for r in rows))
    by = {(r["variant"], r["value"], r["config"]): r for r in rows}
    for var, val in settings:
        lab = "traditional" if var == "traditional" else (f"improved beta={val:g}" if var == "improved"
                                                          else f"gaussian R={val:g}")
        cells = []
        for c in SAFETY_CONFIGS:
            r = by[(var, val, c)]
            cells.append(f" | {'ok ' if r['ok'] else 'BAD'} {r['arrived']:3d}/{r['n']:<3d} {_f(r['min_obs_m'], '4.2f')}"
                         f" {_f(r['min_thr_m'], '4.2f')} {_f(r['min_uav_m'], '4.2f')} c{r['collisions']}")
        out.append(f"{lab:22s}" + "".join(cells))
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--skip-scenarios", action="store_true", help="only the goal-in-zone table")
    ap.add_argument("--gains", action="store_true", help="only the K_u / K_fri sweep")
    sweep.add_arguments(ap)
    args = ap.parse_args(argv)
    spec = sweep.spec_from_args(args)
    # one results file holds all three sweeps: keys name the function as well as the job
    with sweep.Sweep(spec) as runner:
        if args.gains:
            crit = 2.0 * math.sqrt(10.0)
            jobs = [(c, "k_u", k) for k in K_U for c in GAIN_CONFIGS]
            jobs += [(c, "k_fri", f * crit) for f in K_FRI_FACTORS for c in GAIN_CONFIGS]
            out = runner.run(run_gain, jobs, args.results, desc="gains")
            print(f"gain sweep: {sweep.describe(out, spec)}")
            print(gains_table(out.rows))
            return 0
        out = runner.run(run_case, all_cases(), args.results, desc="goal in zone")
        print(f"goal-in-zone sweep: {sweep.describe(out, spec)}")
        print(zone_table(out.rows))
        if not args.skip_scenarios:
            jobs = [(c, "traditional", 0.0) for c in SAFETY_CONFIGS]
            jobs += [(c, "improved", b) for b in BETAS for c in SAFETY_CONFIGS]
            jobs += [(c, "gaussian", r) for r in GAUSS_R for c in SAFETY_CONFIGS]
            out = runner.run(run_safety, jobs, args.results, desc="paper scenarios")
            print()
            print(f"paper-scenario sweep: {sweep.describe(out, spec)}")
            print(safety_table(out.rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

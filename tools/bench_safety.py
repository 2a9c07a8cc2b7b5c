"""Safety benchmark: families x methods x airframe limits in one seeded run, one table.

Families (every scenario is a YAML-shaped dict validated by ``apf_guidance.scenario.parse_scenario``):

* ``swapN`` / ``swapN_jit``: N = 8, 16, 24, 49, 100 UAVs on a circle (neighbour spacing 2.5 m, radius at
  least 8 m) at 10 m altitude, each to the antipodal point; exactly coplanar, or with 1 cm jitter
  (seeded) on every start and goal coordinate.
* ``transpose``: 49 UAVs on a 7x7 grid (3 m) fly to the transposed grid 24 m north (UAV (r, c) takes slot
  (c, r)), a sphere of radius 2 m half-way.
* ``threatK_aimed`` / ``threatK_offset``: a 3x3 formation (3 m) hovers at its slots while a threat of
  radius 0.5 m crosses it from the east at K x v_max (K = 0.5, 1, 1.5, 2) along the middle row, aimed
  exactly at the UAV centres or 0.4 m off them. Reported besides: the time after the threat has passed
  (2 m beyond the last UAV) until every UAV is back within 0.3 m of its slot for good.
* ``cup``, ``zone``, ``cluster``, ``cluster_zone``: bench_random's generators (``--random-count`` each).

Methods: ``paper`` (improved APF as today), ``traditional`` (P = 1), ``safe`` (the new default: APF +
geodesic attraction + barrier layer), ``orca`` (pyrvo's ORCA as a velocity planner tracked by the same
double integrator with a_max; planar families only: swaps and transpose). Limits: the paper's (a_max 9.8
m/s^2) and a realistic airframe (``--real-a-max``, default 4 m/s^2), v_max 2 m/s in both.

Columns: runs, success (all arrived, no collision; threat families: also back in 10 s), collisions (pairs +
obstacle + threat), min UAV-UAV separation, min obstacle / threat clearance, last arrival / straight-line
time at v_max (worst run), layer infeasible steps. Runs on apf_guidance/sweep.py (the per-case function
is pure and picklable): a local Dask cluster by default, ``--serial``, or ``--scheduler tcp://HOST:8786``;
``--results FILE.jsonl`` keeps every row as it arrives and resumes an interrupted run.

    python tools/bench_safety.py                        # the full table (tens of minutes on 2 cores)
    python tools/bench_safety.py --quick                # small counts, for development
    python tools/bench_safety.py --results runs/safety.jsonl   # resumable: rerun the same line after a stop
    python tools/bench_safety.py --families swap16 threat1.5_aimed --methods safe paper
    python tools/bench_safety.py --step-timing          # field vs field + safety per tick, N = 1..1000
    python tools/bench_safety.py --solver-timing        # the layer's QP vs Clarabel and OSQP
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_random  # noqa: E402
from bench_random import scenario_dict as random_scenario_dict  # noqa: E402

from apf_guidance import sweep  # noqa: E402
from apf_guidance.limits import limit_acceleration  # noqa: E402
from apf_guidance.metrics import arrival_time  # noqa: E402
from apf_guidance.rollout import rollout, summarize_rollout  # noqa: E402
from apf_guidance.scenario import parse_scenario  # noqa: E402

ALT_DOWN_M = -10.0
SWAP_NS = (8, 16, 24, 49, 100)
THREAT_KS = (0.5, 1.0, 1.5, 2.0)
RANDOM_FAMILIES = ("cup", "zone", "cluster", "cluster_zone")
METHODS = ("paper", "traditional", "safe", "orca")
PLANAR = ("swap", "transpose")


def _vehicles(starts: np.ndarray) -> list[dict]:
    return [{"sysid": k + 1, "start_ned_m": [float(x) for x in s]} for k, s in enumerate(starts)]


def _swap(n: int, jitter_m: float, seed: int) -> dict:
    radius = max(8.0, 2.5 * n / (2 * math.pi))
    ang = 2 * math.pi * np.arange(n) / n
    ring = np.column_stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n, ALT_DOWN_M)])
    starts, goals = ring.copy(), -ring + [0, 0, 2 * ALT_DOWN_M]
    if jitter_m:
        rng = np.random.default_rng([seed, n])
        starts += rng.uniform(-jitter_m, jitter_m, starts.shape)
        goals += rng.uniform(-jitter_m, jitter_m, goals.shape)
    straight = 2 * radius
    return {"vehicles": _vehicles(starts), "formations": {"goal": {"shape": "explicit", "slots_ned_m": goals.tolist()}},
            "obstacles": [], "threats": [], "duration_s": 3.0 * straight / 2.0 + 20.0, "straight_m": straight}


def _transpose() -> dict:
    k = np.arange(49)
    r, c = k // 7, k % 7
    starts = np.column_stack([(r - 3) * 3.0, (c - 3) * 3.0, np.full(49, ALT_DOWN_M)])
    goals = np.column_stack([24.0 + (c - 3) * 3.0, (r - 3) * 3.0, np.full(49, ALT_DOWN_M)])
    straight = float(np.linalg.norm(goals - starts, axis=1).max())
    return {"vehicles": _vehicles(starts), "formations": {"goal": {"shape": "explicit", "slots_ned_m": goals.tolist()}},
            "obstacles": [{"kind": "sphere", "center_ned_m": [12.0, 0.0, ALT_DOWN_M], "radius_m": 2.0}],
            "threats": [], "duration_s": 90.0, "straight_m": straight}


def _threat(k: float, offset_m: float, v_max: float) -> dict:
    k_idx = np.arange(9)
    slots = np.column_stack([(k_idx // 3 - 1) * 3.0, (k_idx % 3 - 1) * 3.0, np.full(9, ALT_DOWN_M)])
    speed = k * v_max
    start_e = 25.0
    return {"vehicles": _vehicles(slots), "formations": {"goal": {"shape": "explicit", "slots_ned_m": slots.tolist()}},
            "obstacles": [],
            "threats": [{"name": "red", "start_ned_m": [offset_m, start_e, ALT_DOWN_M],
                         "velocity_ned_mps": [0.0, -speed, 0.0], "radius_m": 0.5}],
            "duration_s": (start_e + 3.0 + 2.0) / speed + 15.0, "straight_m": 0.0,
            "t_pass_s": (start_e + 3.0 + 2.0) / speed}


def case_dict(family: str, method: str, a_max: float, seed: int, index: int = 0) -> tuple[dict, dict]:
    """(scenario mapping, extras) of one case; the mapping is validated by parse_scenario."""
    v_max = 2.0
    if family.startswith("swap"):
        n = int(family[4:].split("_")[0])
        d = _swap(n, 0.01 if family.endswith("_jit") else 0.0, seed)
    elif family == "transpose":
        d = _transpose()
    elif family.startswith("threat"):
        k = float(family[6:].split("_")[0])
        d = _threat(k, 0.4 if family.endswith("_offset") else 0.0, v_max)
    else:
        variant = "traditional" if method == "traditional" else "improved"
        fam, data = random_scenario_dict(seed, index * len(RANDOM_FAMILIES) + RANDOM_FAMILIES.index(family), variant)
        assert fam == family
        data["params"] = {"variant": variant, "method": "safe" if method == "safe" else "paper",
                          "a_max_mps2": a_max, "v_max_mps": v_max}
        return data, {"straight_m": None}
    extras = {key: d.pop(key) for key in ("straight_m", "t_pass_s") if key in d}
    data = {"name": f"{family}_{method}", "run": {"duration_s": d.pop("duration_s"), "arrival_tolerance_m": 0.3},
            "params": {"variant": "traditional" if method == "traditional" else "improved",
                       "method": "safe" if method == "safe" else "paper", "a_max_mps2": a_max, "v_max_mps": v_max},
            "schedule": [{"formation": "goal"}], **d}
    return data, extras


def _orca_rollout(sc):
    """ORCA (pyrvo) as a velocity planner in the plane, tracked by the double integrator with a_max."""
    import pyrvo

    from apf_guidance.rollout import RolloutLog

    p = sc.params
    dt, n = p.dt_s, sc.n
    radius = 0.5 * p.body_size_m + 0.25
    sim = pyrvo.RVOSimulator(dt, 6.0, 10, 2.0, 2.0, radius, p.v_max_mps)
    pos = sc.starts_ned_m.copy()
    vel = np.zeros_like(pos)
    goal = sc.slots(0)
    for i in range(n):
        sim.add_agent((float(pos[i, 0]), float(pos[i, 1])))
    sp = sc.obstacles.spheres
    for c, r in zip(sp.centres_m, sp.radii_m, strict=True):
        ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)[::-1]   # counter-clockwise in (x, y)
        rr = r / math.cos(math.pi / 16)
        sim.add_obstacle([(float(c[0] + rr * math.cos(a)), float(c[1] + rr * math.sin(a)))
                          for a in ang[::-1]])
    if len(sp):
        sim.process_obstacles()
    k_total = int(round(sc.duration_s / dt))
    pos_log = np.zeros((k_total + 1, n, 3))
    vel_log = np.zeros_like(pos_log)
    acc_log = np.zeros_like(pos_log)
    for k in range(k_total + 1):
        e = goal - pos
        dist = np.linalg.norm(e[:, :2], axis=1)
        pref = e[:, :2] * (np.minimum(p.v_max_mps, dist) / np.maximum(dist, 1e-9))[:, None]
        for i in range(n):
            sim.set_agent_position(i, (float(pos[i, 0]), float(pos[i, 1])))
            sim.set_agent_velocity(i, (float(vel[i, 0]), float(vel[i, 1])))
            sim.set_agent_pref_velocity(i, (float(pref[i, 0]), float(pref[i, 1])))
        sim.do_step()
        v_new = np.array([[sim.get_agent_velocity(i).x, sim.get_agent_velocity(i).y, 0.0] for i in range(n)])
        v_new[:, 2] = (goal[:, 2] - pos[:, 2])  # altitude hold (planar families: zero)
        acc = limit_acceleration((v_new - vel) / dt, vel, dt, p.v_max_mps, p.a_max_mps2)
        pos_log[k], vel_log[k], acc_log[k] = pos, vel, acc
        if k == k_total:
            break
        pos = pos + vel * dt
        vel = vel + acc * dt
    z = np.zeros((k_total + 1, n, 3))
    return RolloutLog(sc, np.arange(k_total + 1) * dt, pos_log, vel_log, np.broadcast_to(goal, pos_log.shape).copy(),
                      acc_log, z, z, z, z, np.zeros((k_total + 1, 0, 3)), np.zeros(k_total + 1, dtype=np.int32))


def run_case(job: tuple) -> dict:
    """One case (pure, picklable): (family, method, a_max, seed, index[, safety overrides]) -> a result row."""
    family, method, a_max, seed, index = job[:5]
    data, extras = case_dict(family, method, a_max, seed, index)
    if len(job) > 5 and job[5]:
        data["safety"] = dict(job[5])
    sc = parse_scenario(data, data["name"])
    t0 = time.perf_counter()
    if method == "orca":
        log = _orca_rollout(sc)
    else:
        log = rollout(sc)
    wall = time.perf_counter() - t0
    s = summarize_rollout(log)
    arrivals = [v.arrival_time_s for v in s.vehicles]
    straight = extras.get("straight_m")
    if straight is None:    # random families: the longest start-goal distance
        straight = float(np.linalg.norm(sc.slots(0) - sc.starts_ned_m, axis=1).max())
    ratio = (max(arrivals) / (straight / sc.params.v_max_mps) if straight > 0 and None not in arrivals
             else (math.nan if None not in arrivals else math.inf))
    back_s = math.nan
    ok = s.ok
    if "t_pass_s" in extras:
        k0 = int(np.searchsorted(log.t_s, extras["t_pass_s"]))
        err = np.linalg.norm(log.pos_ned_m[k0:] - sc.slots(0)[None], axis=2).max(axis=1)
        t_back = arrival_time(log.t_s[k0:], err, 0.3)
        back_s = math.inf if t_back is None else t_back - extras["t_pass_s"]
        ok = s.collisions == 0 and back_s <= 10.0
        ratio = math.nan
    infeasible = int(log.safety_infeasible.sum()) if log.safety_infeasible is not None else 0
    return {"family": family, "method": method, "a_max": a_max, "seed": seed, "index": index, "n": sc.n, "ok": ok,
            "arrived": sum(a is not None for a in arrivals), "collisions": s.collisions,
            "uav_pairs": s.uav_collisions, "min_uav_m": s.min_uav_distance_m,
            "min_obs_m": min(v.min_obstacle_clearance_m for v in s.vehicles),
            "min_thr_m": min(v.min_threat_clearance_m for v in s.vehicles), "ratio": ratio, "back_s": back_s,
            "infeasible": infeasible, "wall_s": wall,
            "limits_ok": not (s.speed_limit_broken or s.accel_limit_broken)}


def solver_timing(count: int = 200, rows: int = 6, seed: int = 0) -> str:
    """Per-vehicle QP ``min |a - a_nom|^2, G a <= b, |a| <= a_max``: the layer's closed-form enumeration
    (vectorised over all problems, and one problem per call as a node would) against Clarabel (the ball as a
    second-order cone: the same problem) and OSQP (no cones: the ball replaced by the box |a_k| <= a_max)."""
    import scipy.sparse as sp_

    from apf_guidance.safety import solve_qp

    rng = np.random.default_rng(seed)
    a_max = 9.8
    g = rng.normal(size=(count, rows, 3))
    b = rng.normal(size=(count, rows)) * 2 + 1.0
    a_nom = rng.normal(size=(count, 3)) * 5
    lines = []
    t0 = time.perf_counter()
    a_enum, ok_enum = solve_qp(a_nom, g, b, a_max)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    for i in range(count):
        solve_qp(a_nom[i:i + 1], g[i:i + 1], b[i:i + 1], a_max)
    t_single = (time.perf_counter() - t0) / count
    lines.append(f"enumeration, all {count} in one call: {t_batch * 1e3:.2f} ms ({t_batch / count * 1e6:.1f} us/problem); "
                 f"one per call: {t_single * 1e6:.0f} us; feasible {int(ok_enum.sum())}/{count}")
    try:
        import clarabel

        diffs, t_tot, fails = [], 0.0, 0
        for i in range(count):
            p_mat = sp_.csc_matrix(2.0 * np.eye(3))
            q = -2.0 * a_nom[i]
            a_mat = sp_.csc_matrix(np.vstack([g[i], np.zeros((1, 3)), -np.eye(3)]))
            rhs = np.concatenate([b[i], [a_max], np.zeros(3)])
            cones = [clarabel.NonnegativeConeT(rows), clarabel.SecondOrderConeT(4)]
            settings = clarabel.DefaultSettings()
            settings.verbose = False
            t0 = time.perf_counter()
            sol = clarabel.DefaultSolver(p_mat, q, a_mat, rhs, cones, settings).solve()
            t_tot += time.perf_counter() - t0
            solved = str(sol.status) == "Solved"
            if solved != bool(ok_enum[i]):
                fails += 1
            if solved and ok_enum[i]:
                diffs.append(np.abs(np.array(sol.x) - a_enum[i]).max())
        lines.append(f"clarabel (exact ball as SOC), one per call: {t_tot / count * 1e6:.0f} us; feasibility "
                     f"disagreements {fails}; max |a - enumeration| {max(diffs, default=0):.1e}")
    except ImportError:
        lines.append("clarabel not installed")
    try:
        import osqp

        t_tot, fails = 0.0, 0
        for i in range(count):
            a_mat = sp_.csc_matrix(np.vstack([g[i], np.eye(3)]))
            lo = np.concatenate([np.full(rows, -np.inf), np.full(3, -a_max)])
            hi = np.concatenate([b[i], np.full(3, a_max)])
            solver = osqp.OSQP()
            t0 = time.perf_counter()
            solver.setup(sp_.csc_matrix(2.0 * np.eye(3)), -2.0 * a_nom[i], a_mat, lo, hi, verbose=False,
                         eps_abs=1e-8, eps_rel=1e-8)
            res = solver.solve()
            t_tot += time.perf_counter() - t0
            fails += res.info.status != "solved"
        lines.append(f"osqp (ball -> box, not the same problem), setup+solve per call: {t_tot / count * 1e6:.0f} us; "
                     f"not 'solved' {fails}/{count}")
    except ImportError:
        lines.append("osqp not installed")
    return "\n".join(lines)


def step_timing(sizes=(1, 9, 100, 1000), repeats: int = 30) -> str:
    """One tick of field.accelerations vs field + safety layer (method.command 'safe') on bench_field's
    inputs (jittered 3 m lattice, hundred_uavs.yaml's obstacles and geofence, two threats inside the
    cluster with velocities), medians of ``repeats``. N = 1: one vehicle with the other 99 of the
    100-lattice as neighbours (what a node computes)."""
    import statistics

    from bench_field import cluster_inputs

    from apf_guidance.field import accelerations
    from apf_guidance.method import command
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "configs" / "hundred_uavs.yaml")
    p = sc.params
    tv = np.array([[0.0, -2.0, 0.0], [1.0, 0.0, 0.0]])

    def med(fn):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts) * 1e3

    lines = [f"{'N':>6s} {'field_ms':>9s} {'field+safety_ms':>16s} {'solved':>6s} {'infeasible':>10s}"]
    for n in sizes:
        if n == 1:
            pos, vel, goal, thr = cluster_inputs(100)
            vel = 0.5 * vel
            args = (pos[:1], vel[:1], goal[:1])
            kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": [0], "others_ids": np.arange(100)}
        else:
            pos, vel, goal, thr = cluster_inputs(n)
            vel = 0.5 * vel
            args, kw = (pos, vel, goal), {}
        t_f = med(partial(accelerations, *args, p, sc.obstacles, thr, kw.get("others_m"), kw.get("self_ids"),
                          kw.get("others_ids")))
        t_s = med(partial(command, "safe", *args, p, sc.obstacles, thr, tv, sc.geofence, sc.safety, **kw))
        out = command("safe", *args, p, sc.obstacles, thr, tv, sc.geofence, sc.safety, **kw)
        label = "1 (+99)" if n == 1 else str(n)
        lines.append(f"{label:>7s} {t_f:9.3f} {t_s:16.3f} {int((out.safety.active > 0).sum()):6d} "
                     f"{out.safety.infeasible_count:10d}")
    return "\n".join(lines)


def families(args) -> list[str]:
    if args.families:
        return args.families
    out = [f"swap{n}" for n in SWAP_NS] + [f"swap{n}_jit" for n in SWAP_NS] + ["transpose"]
    out += [f"threat{k}_{kind}" for k in THREAT_KS for kind in ("aimed", "offset")]
    return out + list(RANDOM_FAMILIES)


def table(rows: list[dict]) -> str:
    def f(x: float, w: int = 6) -> str:
        if x is None or (isinstance(x, float) and math.isnan(x)):
            return "-".rjust(w)
        return "inf".rjust(w) if not math.isfinite(x) else f"{x:{w}.2f}"

    out = [f"{'family':16s} {'method':11s} {'a_max':>5s} {'runs':>4s} {'success':>7s} {'arrived':>9s} {'coll':>5s} "
           f"{'min_uav':>7s} {'min_obs':>7s} {'min_thr':>7s} {'t/t_line':>8s} {'back_s':>6s} {'infeas':>6s} {'lim':>3s}"]
    keys = []
    for r in rows:
        key = (r["family"], r["a_max"], r["method"])
        if key not in keys:
            keys.append(key)
    for fam, a_max, method in keys:
        rs = [r for r in rows if (r["family"], r["a_max"], r["method"]) == (fam, a_max, method)]
        ok = sum(r["ok"] for r in rs)
        ratios = [r["ratio"] for r in rs if not math.isnan(r["ratio"])]
        backs = [r["back_s"] for r in rs if not math.isnan(r["back_s"])]
        out.append(f"{fam:16s} {method:11s} {a_max:5.1f} {len(rs):4d} {100 * ok / len(rs):6.0f}% "
                   f"{sum(r['arrived'] for r in rs):4d}/{sum(r['n'] for r in rs):<4d} "
                   f"{sum(r['collisions'] for r in rs):5d} {f(min(r['min_uav_m'] for r in rs), 7)} "
                   f"{f(min(r['min_obs_m'] for r in rs), 7)} {f(min(r['min_thr_m'] for r in rs), 7)} "
                   f"{f(max(ratios) if ratios else math.nan, 8)} {f(max(backs) if backs else math.nan)} "
                   f"{sum(r['infeasible'] for r in rs):6d} {'ok' if all(r['limits_ok'] for r in rs) else 'NO':>3s}")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--random-count", type=int, default=25, help="scenarios per bench_random family")
    ap.add_argument("--families", nargs="+")
    ap.add_argument("--methods", nargs="+", default=list(METHODS), choices=METHODS)
    ap.add_argument("--real-a-max", type=float, default=4.0, help="the realistic airframe's a_max, m/s^2")
    ap.add_argument("--paper-limits-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="small: swaps up to 24, 4 random per family")
    ap.add_argument("--solver-timing", action="store_true", help="only compare the QP solvers and exit")
    ap.add_argument("--step-timing", action="store_true", help="only time field vs field + safety and exit")
    sweep.add_arguments(ap)
    args = ap.parse_args(argv)
    if args.solver_timing or args.step_timing:
        print(solver_timing() if args.solver_timing else step_timing())
        return 0
    fams = families(args)
    if args.quick and not args.families:
        fams = [f for f in fams if not f.startswith(("swap49", "swap100", "transpose"))]
        args.random_count = min(args.random_count, 4)
    limits = [9.8] if args.paper_limits_only else [9.8, args.real_a_max]
    try:
        import pyrvo  # noqa: F401
        have_orca = True
    except ImportError:
        have_orca = False
        print("pyrvo is not installed: the ORCA baseline is skipped (pip install pyrvo)")
    jobs = []
    for fam in fams:
        count = args.random_count if fam in RANDOM_FAMILIES else 1
        for method in args.methods:
            if method == "orca" and (not have_orca or not fam.startswith(PLANAR)):
                continue
            for a_max in limits:
                jobs += [(fam, method, a_max, args.seed, i) for i in range(count)]
    jobs.sort(key=lambda j: -(int(j[0][4:].split("_")[0]) if j[0].startswith("swap") else 10))  # big first
    spec = sweep.spec_from_args(args)
    # bench_random is imported from tools/, which a remote worker does not have: ship it by value
    outcome = sweep.run_sweep(run_case, jobs, spec, args.results, desc="bench_safety", by_value=[bench_random])
    rows = outcome.rows
    order = {f: k for k, f in enumerate(fams)}
    rows.sort(key=lambda r: (order[r["family"]], -r["a_max"], args.methods.index(r["method"]), r["index"]))
    print(f"safety benchmark: seed {args.seed}, {sweep.describe(outcome, spec)}; v_max 2 m/s; "
          f"a_max {limits} m/s^2")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Speed of the field core (prints numbers; nothing here is a timed test).

(a) configs/hundred_uavs.yaml, 1,500 steps (30 s of flight) offline, with and without recording;
(b) one ``field.accelerations`` call for N = 9, 100, 1,000, 10,000 UAVs (3 m lattice jittered by 0.3 m at
    10 m altitude, up to three layers, the seven obstacles of hundred_uavs.yaml and two threats inside the cluster);
(c) the slow per-pair reference (``apf_guidance.reference``) on the same inputs, side by side: the speed
    ratio and the max abs difference of the accelerations (raw and limited);
(d) the field beside field + safety layer (``method.command("safe")``: what ``method: safe`` costs per step)
    on the same inputs with velocities ~N(0, 0.5) m/s and the geofence of hundred_uavs.yaml, interleaved in
    one loop (in a new random order each repeat), CPU time (time.process_time); N = 1 is one node with the other 99 UAVs as its neighbours,
    "100 (+100)" the 100 UAVs as rows against a track list of all 100 (the many-node process's batch).
    ``--ref REV`` times another git revision's field + safety (its package exported to a temporary
    directory under another name) in the same loop: before/after medians and their ratio.

Medians of ``--repeats`` runs, wall clock (time.perf_counter) for (a)-(c), single process.

    python tools/bench_field.py                 # about a minute
    python tools/bench_field.py --only-safety   # (d) alone
    python tools/bench_field.py --only-safety --repeats 30 --ref main   # (d), this tree beside main
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from functools import partial
from pathlib import Path

import numpy as np

from apf_guidance.field import accelerations
from apf_guidance.obstacles import Spheres
from apf_guidance.reference import reference_accelerations
from apf_guidance.rollout import rollout
from apf_guidance.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[1]


def median_time(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def cluster_inputs(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, Spheres]:
    """N UAVs on a jittered 3 m lattice (square in NE, up to 3 layers), moving, goals 40 m north."""
    rng = np.random.default_rng([seed, n])
    layers = 1 if n < 100 else 3
    side = int(np.ceil(np.sqrt(n / layers)))
    k = np.arange(n)
    pos = np.column_stack([(k % side) * 3.0 - side * 1.5 + 20.0, (k // side % side) * 3.0 - side * 1.5,
                           -10.0 - 3.0 * (k // (side * side))]) + rng.normal(0, 0.3, (n, 3))
    vel = rng.normal(0, 1.0, (n, 3))
    goal = pos + np.array([40.0, 0.0, 0.0])
    # Two threats in the middle of lattice cells (between UAVs), inside everybody's rho0 around them.
    threats = Spheres(pos[rng.choice(n, 2, replace=n < 2)] + [1.5, 1.5, 0.0], [0.5, 0.5])
    return pos, vel, goal, threats


def _ref_command(rev: str, tmp: str):
    """``method.command`` of the package as it was at git revision ``rev`` (exported under another name, so
    both run in this process, interleaved)."""
    import importlib
    import io
    import subprocess
    import tarfile

    blob = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "apf_guidance"], check=True,
                          capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(blob)) as tar:
        tar.extractall(tmp, filter="data")
    Path(tmp, "apf_guidance").rename(Path(tmp, "apf_guidance_ref"))
    sys.path.insert(0, tmp)
    return importlib.import_module("apf_guidance_ref.method").command


def safety_line(n: int, sc, repeats: int, ref_command=None, tracks: bool = False) -> str:
    """(d): one step of the field and of field + safety layer, interleaved, CPU-time medians; with
    ``ref_command`` (another revision's ``method.command``) that one too, in the same loop. ``tracks``: the
    N vehicles as rows against a neighbour list of all N with their ids (the many-node process's batch)
    instead of as each other's neighbours (the roll-out)."""
    from apf_guidance.method import command

    p = sc.params
    tv = np.array([[0.0, -2.0, 0.0], [1.0, 0.0, 0.0]])
    pos, vel, goal, thr = cluster_inputs(100 if n == 1 else n)
    vel = 0.5 * vel
    kw: dict = {}
    if n == 1:
        kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": np.array([0]), "others_ids": np.arange(100)}
        pos, vel, goal = pos[:1], vel[:1], goal[:1]
    elif tracks:
        kw = {"others_m": pos, "others_vel_mps": vel, "self_ids": np.arange(n), "others_ids": np.arange(n)}
    field = partial(accelerations, pos, vel, goal, p, sc.obstacles, thr, kw.get("others_m"), kw.get("self_ids"),
                    kw.get("others_ids"))
    args = ("safe", pos, vel, goal, p, sc.obstacles, thr, tv, sc.geofence, sc.safety)
    safe = partial(command, *args, **kw)
    steps = [field, safe] + ([partial(ref_command, *args, **kw)] if ref_command is not None else [])
    for step in steps:
        step()                                                   # warm-up (caches, first-call costs)
    times: list[list[float]] = [[] for _ in steps]
    # A new order every repeat: in a fixed order the call after the other tree's (whose caches it finds
    # cold) was measured up to 13 % slower in an A/A run of one tree against itself, a bias in the ratio.
    order = np.random.default_rng(n).permuted(np.tile(np.arange(len(steps)), (repeats, 1)), axis=1)
    for row in order:
        for k in row:
            t0 = time.process_time()
            steps[k]()
            times[k].append(time.process_time() - t0)
    med = [statistics.median(t) * 1e3 for t in times]
    p99 = [float(np.percentile(t, 99)) * 1e3 for t in times]
    label = "1 (+99)" if n == 1 else f"{n} (+{n})" if tracks else str(n)
    line = f"{label:>10} {med[0]:9.3f} {med[1]:8.3f} {med[1] / med[0]:6.1f} {p99[1]:11.3f}"
    if ref_command is not None:
        line += f" {med[2]:9.3f} {p99[2]:10.3f} {med[1] / med[2]:9.2f}"
    return line


def safety_table(args, sc) -> None:
    """(d) for every ``--safety-sizes`` N, with ``--ref`` side by side."""
    import tempfile

    head = f"{'N':>10s} {'field_ms':>9s} {'safe_ms':>8s} {'ratio':>6s} {'safe_p99_ms':>11s}"
    with tempfile.TemporaryDirectory() as tmp:
        ref = None
        if args.ref:
            ref = _ref_command(args.ref, tmp)
            head += f" {'ref_safe':>9s} {'ref_p99':>10s} {'safe/ref':>9s}"
        print("(d) field vs field + safety layer per step, CPU ms (medians), interleaved"
              + (f"; ref = {args.ref} in the same loop" if ref else ""))
        print(head)
        for n in args.safety_sizes:
            reps = max(20, args.repeats * 10)
            print(safety_line(n, sc, reps if n < 1000 else max(20, reps // 10), ref), flush=True)
        if args.tracks_batch:
            print(safety_line(args.tracks_batch, sc, max(20, args.repeats * 10), ref, tracks=True), flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--sizes", type=int, nargs="+", default=[9, 100, 1000, 10000])
    ap.add_argument("--reference-max-n", type=int, default=1000, help="skip the slow reference above this N")
    ap.add_argument("--safety-sizes", type=int, nargs="+", default=[1, 9, 100, 1000],
                    help="(d): 1 = one node + 99 (N >= 1000: a tenth of the repeats)")
    ap.add_argument("--only-safety", action="store_true", help="run (d) alone")
    ap.add_argument("--tracks-batch", type=int, default=100, metavar="N",
                    help="(d): also N rows against a list of N tracks with ids, as the many-node process batches "
                         "them (0: not)")
    ap.add_argument("--ref", metavar="REV", help="(d): also time field + safety of git revision REV (e.g. main) "
                    "in the same loop, and print the ratio")
    args = ap.parse_args(argv)
    print(f"python {platform.python_version()}, numpy {np.__version__}, {os.cpu_count()} CPUs, "
          f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}; medians of {args.repeats}")

    sc = load_scenario(ROOT / "configs" / "hundred_uavs.yaml")
    if args.only_safety:
        safety_table(args, sc)
        return 0
    rollout(sc, steps=50, record=False)                                   # warm-up
    for record in (False, True):
        t = median_time(partial(rollout, sc, steps=1500, record=record), args.repeats)
        print(f"(a) hundred_uavs, 100 UAVs x 1500 steps, record={record}: {t:.3f} s wall "
              f"({t / 1500 * 1e3:.3f} ms/step)")

    safety_table(args, sc)

    print("(b,c) one field step (field.accelerations) vs the per-pair reference")
    print(f"{'N':>7s} {'field_ms':>9s} {'reference_ms':>13s} {'ratio':>7s} {'max|d raw|':>11s} {'max|d cmd|':>11s}"
          f" {'max|raw|':>9s} {'rel':>8s}")
    for n in args.sizes:
        pos, vel, goal, thr = cluster_inputs(n)
        step = partial(accelerations, pos, vel, goal, sc.params, sc.obstacles, thr)
        ref = partial(reference_accelerations, pos, vel, goal, sc.params, sc.obstacles, thr)
        step()
        reps = args.repeats * (20 if n <= 1000 else 3)
        t_field = median_time(step, reps)
        line = f"{n:7d} {t_field * 1e3:9.3f}"
        if n <= args.reference_max_n:
            ref_reps = max(1, args.repeats if n <= 100 else 1)
            t_ref = median_time(ref, ref_reps)
            raw, cmd = ref()
            out = step()
            line += (f" {t_ref * 1e3:13.2f} {t_ref / t_field:7.0f} {np.abs(out.accel_raw_mps2 - raw).max():11.2e}"
                     f" {np.abs(out.accel_mps2 - cmd).max():11.2e} {np.abs(raw).max():9.1f}"
                     f" {np.abs(out.accel_raw_mps2 - raw).max() / np.abs(raw).max():8.1e}")
        else:
            line += f" {'(skipped)':>13s}"
        print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())

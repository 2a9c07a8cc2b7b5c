#!/usr/bin/env python3
"""Cluster benchmarks over MAVLink (prints numbers; no pass/fail).

1. ``nine``: nine per-vehicle guidance processes plus the emulator, real time (speed-up 1), the
   formation-change scenario: achieved setpoint rate per vehicle while in control, the largest gap
   between setpoints (in periods T), CPU per vehicle (process CPU time / flight time).
2. ``hundred``: one hundred nodes in one process (``--single-process``), real time: achieved rate,
   p99 tick compute time.
3. ``compare``: the same scenario offline (rollout.py) and over MAVLink (the ``nine`` run), each vehicle
   aligned at its mission start: the maximum position deviation.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def spawn(out: Path, *args: str) -> str:
    cmd = [sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--out", str(out), "--quiet", "--no-figures", *args]
    p = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True)
    text = p.stdout + p.stderr
    print("\n".join(ln for ln in text.splitlines() if ln.startswith(("truth:", "arrived", "run folder"))))
    return text


def node_stats(out: Path) -> list[dict]:
    from apf_guidance.logging_mcap import read_run

    rows = []
    for f in sorted(out.glob("node_*.mcap"), key=lambda p: int(p.stem.split("_")[1])):
        run = read_run(f)
        timing = [x[1] for x in run.extra.get("/node/timing", [])]
        if not timing:
            continue
        # in-control period: from the mission start to the last timing record
        t0 = next((x["mission_t0_s"] for x in timing if x.get("mission_t0_s") is not None), timing[0]["t_s"])
        first = next(x for x in timing if x["t_s"] >= t0)
        last = timing[-1]
        dt = last["t_s"] - first["t_s"]
        rows.append({"sysid": int(f.stem.split("_")[1]), "rate_hz": (last["setpoints"] - first["setpoints"]) / dt if dt > 0 else 0,
                     "max_gap_s": last["max_gap_s"], "cpu_s": last["process_cpu_s"], "wall_s": dt,
                     "compute_p99_us": last.get("compute_p99_us", float("nan")),
                     "latency_p50_us": last.get("latency_p50_us", float("nan")),
                     "latency_p99_us": last.get("latency_p99_us", float("nan")),
                     "compute_p50_us": last.get("compute_p50_us", float("nan")),
                     "batch_rows": last.get("batch_rows", 0) / max(1, last.get("batches", 0)),
                     "t0": t0, "run": run})
    return rows


def bench_nine(out: Path, base: int) -> list[dict]:
    print("== nine per-vehicle processes + emulator, real time ==")
    spawn(out, "--n", "9", "--base-port", str(base))
    rows = node_stats(out)
    for r in rows:
        print(f"sysid {r['sysid']}: setpoint rate {r['rate_hz']:.1f} Hz, max gap {r['max_gap_s'] / 0.02:.1f} T, "
              f"CPU {100 * r['cpu_s'] / max(1e-9, r['run'].t_s[-1] - r['run'].t_s[0]):.1f} % of a core, "
              f"in-node latency p99 {r['latency_p99_us']:.0f} us")
    rates = [r["rate_hz"] for r in rows]
    print(f"rate min/median {min(rates):.1f}/{np.median(rates):.1f} Hz; max gap {max(r['max_gap_s'] for r in rows) / 0.02:.1f} T")
    print(setpoint_age(out))
    return rows


def setpoint_age(out: Path) -> str:
    """The emulator's last stats line's setpoint age (whole loop delay, socket queues included)."""
    log = out / "emulator.log"
    lines = [ln for ln in log.read_text().splitlines() if "setpoint_age_ms" in ln] if log.exists() else []
    if not lines:
        return "setpoint age: not reported"
    return "emulator: setpoint age (ms) " + lines[-1].split("setpoint_age_ms ")[1].split(" dropped")[0]


def bench_hundred(out: Path, base: int, scenario: str, speedup: float) -> None:
    print(f"== one hundred nodes in one process, speed-up {speedup:g} ({scenario}) ==")
    spawn(out, "--scenario", scenario, "--single-process", "--speedup", str(speedup), "--base-port", str(base),
          "--timeout", "90")
    rows = node_stats(out)
    if not rows:
        print("no node logs")
        return
    rates = np.array([r["rate_hz"] for r in rows])
    print(f"{len(rows)} nodes: setpoint rate min {rates.min():.1f}, median {np.median(rates):.1f} Hz (simulated time; "
          f"x{speedup:g} in wall time); max gap {max(r['max_gap_s'] for r in rows) / 0.02:.1f} T; "
          f"tick time (one batched field call + the sends) p50/p99 (median over nodes) "
          f"{np.median([r['compute_p50_us'] for r in rows]):.0f}/{np.median([r['compute_p99_us'] for r in rows]):.0f} us; "
          f"in-node latency p50/p99 {np.median([r['latency_p50_us'] for r in rows]):.0f}/"
          f"{np.median([r['latency_p99_us'] for r in rows]):.0f} us; mean batch {rows[0]['batch_rows']:.1f} vehicles; "
          f"process CPU {rows[0]['cpu_s']:.1f} s over {rows[0]['run'].t_s[-1] - rows[0]['run'].t_s[0]:.1f} s simulated")
    print(setpoint_age(out))


def compare(rows: list[dict], scenario: str) -> None:
    from apf_guidance.rollout import rollout
    from apf_guidance.scenario import load_scenario

    print("== offline vs MAVLink (same scenario, each vehicle aligned at its mission start) ==")
    sc = load_scenario(REPO / scenario)
    log = rollout(sc)
    worst = 0.0
    for r in rows:
        run = r["run"]
        i = sc.index_of(r["sysid"])
        t = run.t_s - r["t0"]
        keep = (t >= 0) & (t <= log.t_s[-1])
        p_live = run.pos_ned_m[keep, 0]
        p_off = np.stack([np.interp(t[keep], log.t_s, log.pos_ned_m[:, i, k]) for k in range(3)], axis=1)
        d = np.linalg.norm(p_live - p_off, axis=1)
        worst = max(worst, float(d.max()))
        print(f"sysid {r['sysid']}: max deviation {d.max():.3f} m, mean {d.mean():.3f} m")
    print(f"max deviation over all vehicles: {worst:.3f} m")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("which", nargs="*", default=["nine", "hundred", "compare"])
    ap.add_argument("--out", type=Path, default=REPO / "runs" / "bench")
    ap.add_argument("--hundred-scenario", default="configs/hundred_uavs.yaml")
    ap.add_argument("--hundred-speedup", type=float, default=1.0)
    args = ap.parse_args(argv)
    rows = []
    if "nine" in args.which or "compare" in args.which:
        rows = bench_nine(args.out / "nine", 27000)
    if "hundred" in args.which:
        bench_hundred(args.out / "hundred", 28000, args.hundred_scenario, args.hundred_speedup)
    if "compare" in args.which and rows:
        compare(rows, "configs/formation_change.yaml")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""The 100-vehicle real-time run as the vehicles see it (prints numbers; no pass/fail).

    python tools/bench_hundred.py                          # 100 vehicles, --single-process, real time
    python tools/bench_hundred.py --n 250                  # the moonshot: how far 250 get on the same cores
    python tools/bench_hundred.py --ref HEAD~4 --rounds 2  # the same run from a checkout of REF, alternating

Runs ``tools/spawn_cluster.py --single-process`` (scenario ``tests/e2e/configs/hundred_short.yaml``; for
another ``--n`` the same 3 m grid with N vehicles, written to a temporary file) and reports, from the
emulator's stats file and /proc:

* the setpoint age at the vehicle over the whole run, p50/p99 (simulated ms from the telemetry a setpoint
  was computed from to the physics step that applied it: the whole loop, socket queues included);
* the emulator's real-time verdict (lag max, share of the flying time beyond 2 T);
* CPU seconds per simulated second of the emulator, the node process and spawn_cluster itself, and the
  load average before and after (the machine may be shared: a run on a busy machine says so).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
HUNDRED = REPO / "tests" / "e2e" / "configs" / "hundred_short.yaml"
ROLES = {"emulator": "sim_autopilot", "nodes": "apf_guidance.node.cli"}


def scenario_for(n: int, out_dir: Path) -> Path:
    """hundred_short for 100; else the same climb and 6 m move north for an N-vehicle grid of 3 m."""
    if n == 100:
        return HUNDRED
    cols = math.ceil(math.sqrt(n))
    half = 1.5 * cols + 10
    text = f"""# {n} UAVs ({cols} columns, 3 m) climb to 4 m and move 6 m north (tools/bench_hundred.py)
name: grid_{n}
run: {{duration_s: 40, arrival_tolerance_m: 0.3}}
vehicles: {{count: {n}, first_sysid: 1, center_ned_m: [0, 0, -4], spacing_m: 3, columns: {cols}}}
formations:
  target: {{shape: grid, center_ned_m: [6, 0, -4], spacing_m: 3, columns: {cols}}}
schedule:
  - formation: target
geofence: {{min_ned_m: [{-half:.0f}, {-half:.0f}, -20], max_ned_m: [{half + 10:.0f}, {half:.0f}, 0]}}
guidance: {{start_timeout_s: 3, log_every: 5}}
"""
    path = out_dir / f"grid_{n}.yaml"
    path.write_text(text)
    return path


def _cpu_s(pid: int) -> float | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _children(pid: int) -> dict[str, int]:
    out = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            if ppid != pid:
                continue
            cmd = Path(f"/proc/{d}/cmdline").read_bytes().replace(b"\0", b" ").decode()
        except (OSError, ValueError):
            continue
        if "--help" in cmd:             # spawn_cluster asks the emulator's --help first
            continue
        for role, key in ROLES.items():
            if key in cmd:
                out[role] = int(d)
    return out


def run_once(tree: Path, n: int, scenario: Path, out: Path, speedup: float, timeout_s: float) -> dict:
    """One spawn_cluster run from ``tree``; its numbers."""
    from sim_autopilot.testing import free_base_port

    base = free_base_port(1001 + n)    # the nodes at B+S, the vehicles at B+1000+S
    cmd = [sys.executable, str(tree / "tools" / "spawn_cluster.py"), "--scenario", str(scenario), "--single-process",
           "--speedup", str(speedup), "--out", str(out), "--quiet", "--no-figures", "--gcs-out", "none",
           "--timeout", str(timeout_s), "--base-port", str(base)]
    env = {**os.environ, "PYTHONPATH": str(tree)}
    load0 = os.getloadavg()
    t0 = time.monotonic()
    proc = subprocess.Popen(cmd, cwd=tree, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    cpu: dict[str, float] = {}
    pids: dict[str, int] = {}
    while proc.poll() is None:
        pids.update({k: v for k, v in _children(proc.pid).items() if k not in pids})
        alive = "emulator" in pids and _cpu_s(pids["emulator"]) is not None
        for role, pid in (*pids.items(), ("spawn_cluster", proc.pid)):
            c = _cpu_s(pid)
            # the last value read before the process ended; spawn_cluster's only while the run flies (its
            # summary at the end reads every log and is not part of the real-time loop)
            if c is not None and (role != "spawn_cluster" or alive):
                cpu[role] = c
        time.sleep(0.5)
    text = proc.stdout.read()
    stats_path = out / "emulator_stats.json"
    stats = json.loads(stats_path.read_text()) if stats_path.exists() else {}
    sim_s = stats.get("t_sim_s") or float("nan")
    result = next((ln for ln in text.splitlines() if ln.startswith("arrived")), "no result line")
    return {"stats": stats, "cpu": cpu, "sim_s": sim_s, "wall_s": time.monotonic() - t0, "load0": load0,
            "load1": os.getloadavg(), "result": result, "rc": proc.returncode}


def report(label: str, r: dict) -> None:
    st = r["stats"]
    cpu = ", ".join(f"{k} {v / r['sim_s']:.2f}" for k, v in sorted(r["cpu"].items()))
    print(f"{label}: setpoint age at the vehicle p50 {st.get('setpoint_age_ms_p50')} ms, "
          f"p99 {st.get('setpoint_age_ms_p99')} ms (whole run); emulator "
          f"{'real time' if st.get('real_time') else 'NOT real time'}: lag max {st.get('lag_max_s', float('nan')):.3f} s, "
          f"beyond {st.get('lag_bound_s')} s for {100 * st.get('lag_over_bound_frac', float('nan')):.1f} % of the "
          f"flying time; {r['sim_s']:.1f} simulated s in {r['wall_s']:.1f} s wall")
    print(f"  CPU s per simulated s: {cpu}; load average before {r['load0'][0]:.1f}, after {r['load1'][0]:.1f} "
          f"(1 min); exit {r['rc']}: {r['result']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--scenario", type=Path, help="default: hundred_short (or its N-vehicle grid)")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--timeout", type=float, default=60.0, help="simulated s")
    ap.add_argument("--ref", help="also run a checkout of this git revision (a temporary worktree), alternating")
    ap.add_argument("--rounds", type=int, default=1)
    ap.add_argument("--out", type=Path, help="folder for the run folders (default: a temporary one)")
    args = ap.parse_args(argv)
    out = args.out or Path(tempfile.mkdtemp(prefix="bench_hundred_"))
    out.mkdir(parents=True, exist_ok=True)
    scenario = args.scenario or scenario_for(args.n, out)
    trees = [("this", REPO)]
    ref_tree = None
    if args.ref:
        ref_tree = Path(tempfile.mkdtemp(prefix="bench_hundred_ref_")) / "tree"
        subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(ref_tree), args.ref], check=True,
                       capture_output=True)
        trees = [("ref", ref_tree), ("this", REPO)]
    print(f"== {args.n} vehicles, --single-process, speed-up {args.speedup:g}, {scenario.name}; "
          f"{os.cpu_count()} CPUs ==")
    p99: dict[str, list[float]] = {name: [] for name, _ in trees}
    try:
        for k in range(args.rounds):
            for name, tree in trees if k % 2 == 0 else trees[::-1]:
                r = run_once(tree, args.n, scenario, out / f"{name}-{k + 1}", args.speedup, args.timeout)
                report(f"round {k + 1} {name}" + (f" ({args.ref})" if name == "ref" else ""), r)
                if r["stats"].get("setpoint_age_ms_p99") is not None:
                    p99[name].append(r["stats"]["setpoint_age_ms_p99"])
    finally:
        if ref_tree is not None:
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(ref_tree)],
                           capture_output=True)
    for name, v in p99.items():
        if v:
            print(f"median setpoint age p99 ({name}): {statistics.median(v):.0f} ms over {len(v)} run(s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

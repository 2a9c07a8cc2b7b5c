#!/usr/bin/env python3
"""Redraw a run's figures from its MCAP log(s): one offline ``run.mcap`` or a cluster run folder
(node logs plus the emulator's ground truth, merged by :func:`apf_guidance.logging_mcap.read_run`).

Exit status: 0 on success, 2 when the input is missing or not a readable run log.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from apf_guidance.version import VersionAction


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="Redraw the 3D trajectory, distance, speed and acceleration figures from a run log "
                                             "(a .mcap file, or a folder whose *.mcap files are merged).")
    ap.add_argument("--version", action=VersionAction)
    ap.add_argument("run", type=Path, help="RUN.mcap, or RUN_DIR holding one or more .mcap logs")
    ap.add_argument("--out", type=Path, default=None,
                    help="folder for the PNGs (default: the run folder, or the .mcap file's folder)")
    ap.add_argument("--dpi", type=int, default=110, help="PNG resolution (default 110)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    import numpy as np

    from apf_guidance.figures import save_run_figures
    from apf_guidance.logging_mcap import read_run
    from apf_guidance.params import ApfParams

    if not args.run.exists():
        print(f"plot_run.py: {args.run}: no such file or folder", file=sys.stderr)
        return 2
    try:
        run = read_run(args.run)
    except (FileNotFoundError, ValueError, KeyError, OSError) as err:
        print(f"plot_run.py: {args.run}: cannot read the run log ({err})", file=sys.stderr)
        return 2
    except Exception as err:  # the mcap library raises its own error types for damaged files
        print(f"plot_run.py: {args.run}: not a readable MCAP run log ({type(err).__name__}: {err})",
              file=sys.stderr)
        return 2
    if len(run.t_s) == 0:
        print(f"plot_run.py: {args.run}: the log holds no vehicle states", file=sys.stderr)
        return 2
    params = (run.scenario or {}).get("params", {})
    defaults = ApfParams()
    rho0 = float(params.get("rho0_m", defaults.rho0_m))
    body = float(params.get("body_size_m", defaults.body_size_m))
    v_max = float(params.get("v_max_mps", defaults.v_max_mps))
    a_max = float(params.get("a_max_mps2", defaults.a_max_mps2))
    name = (run.scenario or {}).get("name", args.run.stem)
    goals = None
    finite = np.flatnonzero(np.all(np.isfinite(run.goal_ned_m.reshape(len(run.t_s), -1)), axis=1))
    if len(finite):
        goals = run.goal_ned_m[finite[-1]]
    label = ", ".join(sorted(run.sources)) if len(run.sources) <= 3 else f"{len(run.sources)} logs"
    out = args.out or (args.run if args.run.is_dir() else args.run.parent)
    paths = save_run_figures(out, run.t_s, run.pos_ned_m, obstacles=run.obstacles(),
                             threats_ned_m=run.threats_ned_m, threat_radii_m=run.threat_radii_m, rho0_m=rho0,
                             body_size_m=body, sysids=run.sysids, goals_ned_m=goals,
                             name=f"{name} [{label}]", dpi=args.dpi, vel_ned_mps=run.vel_ned_mps,
                             v_max_mps=v_max, a_max_mps2=a_max)
    cut = sorted(name for name, complete in run.complete.items() if not complete)
    if cut:
        print(f"note: {', '.join(cut)} end(s) without the MCAP footer (writer killed?); read up to the last "
              "complete chunk", file=sys.stderr)
    print(f"{len(run.sources)} source(s), {len(run.sysids)} UAVs, {len(run.t_s)} samples; wrote:")
    for p in paths:
        print(f"  {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""Run a scenario offline (no MAVLink) and write its summary, MCAP run log and figures.

Exit status: 0 when every UAV arrived without a collision, 1 when one collided or did not arrive,
2 when the config (or an override) is unusable; the reason goes to stderr without a traceback.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

from apf_guidance.params import VARIANTS
from apf_guidance.version import VersionAction

if TYPE_CHECKING:   # numpy, scipy and the scenario loader are imported after parsing: --help stays fast
    from apf_guidance.scenario import Scenario

_PROGRESS_MIN_WORK = 200_000  # vehicle-steps above which a progress bar is shown


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(
        description="Simulate a scenario offline at its sample period T (params.dt_s, 0.02 s by default), "
                    "print the per-UAV summary table, and write the MCAP run log and PNG figures.",
        epilog="Exit status: 0 all arrived without collision; 1 a UAV collided or did not arrive; "
               "2 the config or an override is invalid.")
    ap.add_argument("--version", action=VersionAction)
    ap.add_argument("config", type=Path, help="scenario YAML file (e.g. configs/formation_change.yaml)")
    ap.add_argument("--variant", choices=VARIANTS, default=None,
                    help="repulsion variant: 'improved' (pseudo-exponential goal factor, the paper's method), "
                         "'traditional' (no goal factor) or 'gaussian' (Gaussian goal factor); "
                         "default: the config's params.variant")
    ap.add_argument("--beta", type=float, default=None,
                    help="pseudo-exponential factor beta of the improved variant (overrides params.beta)")
    ap.add_argument("--out", type=Path, default=None,
                    help="output folder for run.mcap, summary.txt and the figures "
                         "(default: runs/<scenario>-<variant>/ under the current directory)")
    ap.add_argument("--no-figures", action="store_true", help="do not draw the PNG figures (faster)")
    ap.add_argument("--serial", action="store_true",
                    help="draw the figures after the log, in this process (default, where the OS can fork: "
                         "in a child process, while this one computes the summary and writes the log)")
    return ap.parse_args(argv)


def _figures(out: Path, sc: Scenario, log) -> list[Path]:
    import numpy as np

    from apf_guidance.figures import save_run_figures

    p = sc.params
    radii = np.array([th.radius_m for th in sc.threats])
    return save_run_figures(out, log.t_s, log.pos_ned_m, obstacles=sc.obstacles, threats_ned_m=log.threats_ned_m,
                            threat_radii_m=radii, rho0_m=p.rho0_m, body_size_m=p.body_size_m, sysids=sc.sysids,
                            goals_ned_m=log.goal_ned_m[-1], name=f"{sc.name} ({p.variant})",
                            vel_ned_mps=log.vel_ned_mps, v_max_mps=p.v_max_mps,
                            a_max_mps2=p.a_max_mps2)


class _FigureJob:
    """The figures drawn in a forked child while the parent writes the log (2 cores: ~the figures'
    time saved); in this process when fork is unavailable or --serial."""

    def __init__(self, out: Path, sc: Scenario, log, parallel: bool) -> None:
        import multiprocessing as mp

        self._args = (out, sc, log)
        self._proc = None
        if parallel and "fork" in mp.get_all_start_methods():
            ctx = mp.get_context("fork")
            self._recv, send = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=self._child, args=(send, *self._args), daemon=True)
            self._proc.start()
            send.close()

    @staticmethod
    def _child(send, out: Path, sc: Scenario, log) -> None:
        try:
            send.send(("ok", [str(p) for p in _figures(out, sc, log)]))
        except BaseException as err:  # noqa: BLE001 - reported by the parent
            send.send(("error", f"{type(err).__name__}: {err}"))

    def result(self) -> list[Path]:
        if self._proc is None:
            return _figures(*self._args)
        try:
            status, value = self._recv.recv()
        except EOFError:
            status, value = "error", f"the figure process died (exit {self._proc.exitcode})"
        self._proc.join()
        if status != "ok":
            raise RuntimeError(f"drawing the figures failed: {value}")
        return [Path(p) for p in value]


def _configure(args: argparse.Namespace) -> Scenario:
    """The scenario with the command-line overrides applied; ScenarioError if unusable."""
    from apf_guidance.scenario import ScenarioError, load_scenario

    sc = load_scenario(args.config)
    changes: dict[str, object] = {}
    if args.variant is not None:
        changes["variant"] = args.variant
    if args.beta is not None:
        changes["beta"] = args.beta
    if changes:
        try:
            sc = sc.with_params(**changes)
        except ValueError as err:
            raise ScenarioError(f"{args.config}: command-line override: {err}") from None
    return sc


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from apf_guidance.scenario import ScenarioError

    try:
        sc = _configure(args)
    except ScenarioError as err:
        print(f"simulate.py: {err}", file=sys.stderr)
        return 2
    # Imported here so that --help and config errors stay fast.
    from tqdm import tqdm

    from apf_guidance.logging_mcap import write_rollout
    from apf_guidance.metrics import format_table
    from apf_guidance.rollout import rollout, summarize_rollout

    p = sc.params
    steps = int(round(sc.duration_s / p.dt_s))
    out = args.out or Path("runs") / f"{sc.name}-{p.variant}"
    out.mkdir(parents=True, exist_ok=True)
    # Short runs: no bar. Long runs: None lets tqdm show it on a terminal only.
    quiet = True if steps * sc.n < _PROGRESS_MIN_WORK else None
    print(f"{sc.name}: {sc.n} UAVs, {steps} steps of T = {p.dt_s:g} s, variant {p.variant}, beta {p.beta:g}")

    t0 = time.perf_counter()
    with tqdm(total=steps, desc="simulate", unit="step", disable=quiet, file=sys.stderr) as bar:
        log = rollout(sc, on_step=lambda _k: bar.update(1))
    t_sim = time.perf_counter() - t0
    figures = None if args.no_figures else _FigureJob(out, sc, log, parallel=not args.serial)

    t0 = time.perf_counter()
    summary = summarize_rollout(log)
    t_metrics = time.perf_counter() - t0
    print(format_table(summary))

    t0 = time.perf_counter()
    mcap_path = out / "run.mcap"
    with tqdm(total=len(log.t_s), desc="write log", unit="step", disable=quiet, file=sys.stderr) as bar:
        write_rollout(mcap_path, log, {"config": str(args.config), "variant": p.variant, "beta": p.beta},
                      on_step=lambda _k: bar.update(1))
    t_log = time.perf_counter() - t0
    (out / "summary.txt").write_text(format_table(summary) + "\n", encoding="utf-8")

    written = [mcap_path, out / "summary.txt"]
    t0 = time.perf_counter()
    if figures is not None:
        written += figures.result()
    t_fig = time.perf_counter() - t0
    fig_note = "" if figures is None else (f", figures {t_fig:.2f} s more" if figures._proc is not None
                                           else f", figures {t_fig:.2f} s")
    print(f"simulated in {t_sim:.2f} s, metrics {t_metrics:.2f} s, log written in {t_log:.2f} s{fig_note}; wrote:")
    for w in written:
        print(f"  {w}")
    return 0 if summary.ok else 1


if __name__ == "__main__":
    sys.exit(main())

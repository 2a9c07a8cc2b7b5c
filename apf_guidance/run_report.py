"""What a cluster run's summary says: the per-UAV table (or totals and the worst rows at large N), the
emulator's real-time verdict and the exit status. Pure: numbers and dicts in, text and a status out.

No stand-ins reach the reader: a distance that does not exist (no obstacle, no threat, a lone UAV) is
"none", a number that could not be measured is "n/a". A run whose emulator fell behind real time is
reported as such, not as a failure of the algorithm (issue 10).
"""

from __future__ import annotations

import math
import signal
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:   # types only: the summary's words import no numpy
    from .metrics import RunSummary, VehicleSummary

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_NOT_REAL_TIME = 0, 1, 2, 3
COMPACT_ABOVE_N = 20      # more vehicles than this: totals and the worst rows instead of one row each
WORST_ROWS = 5
STATS_KEYS = ("t_sim_s", "wall_s", "lag_max_s", "lag_bound_s", "lag_over_bound_frac", "setpoint_age_ms_p50",
              "setpoint_age_ms_p99", "setpoints_superseded", "setpoints_expired", "commands_deduplicated",
              "real_time")
HEAD = (" sysid  arrive_s  final_err_m  min_uav_m  min_obs_m  min_thr_m  max_v_mps  max_a_mps2  in_rho0_s  collided")


def fmt(x: float | None, width: int = 6, digits: int = 2) -> str:
    """A number for the table: '-' for None (not arrived), 'none' for inf (nothing to measure against),
    'n/a' for NaN (not measured)."""
    if x is None:
        return "-".rjust(width)
    if math.isnan(x):
        return "n/a".rjust(width)
    if math.isinf(x):
        return "none".rjust(width)
    return f"{x:{width}.{digits}f}"


def vehicle_row(v: VehicleSummary) -> str:
    return (f"{v.sysid:6d}    {fmt(v.arrival_time_s)}       {fmt(v.final_error_m)}     {fmt(v.min_uav_distance_m)}"
            f"     {fmt(v.min_obstacle_clearance_m)}     {fmt(v.min_threat_clearance_m)}     {fmt(v.max_speed_mps)}"
            f"      {fmt(v.max_accel_mps2)}     {fmt(v.time_inside_rho0_s)}  {'YES' if v.collided else 'no'}")


def worst_vehicles(s: RunSummary, k: int = WORST_ROWS) -> list[VehicleSummary]:
    """The ``k`` vehicles an operator should look at first: collided, then not arrived (largest final error),
    then the closest approaches to another UAV."""
    def badness(v: VehicleSummary) -> tuple:
        err = v.final_error_m if math.isfinite(v.final_error_m) else math.inf
        sep = v.min_uav_distance_m if math.isfinite(v.min_uav_distance_m) else math.inf
        return (not v.collided, v.arrival_time_s is not None, -err, sep)

    return sorted(s.vehicles, key=badness)[:k]


def _stats_row(name: str, xs: list[float]) -> str:
    finite = sorted(x for x in xs if math.isfinite(x))
    if not finite:
        return f"  {name:<22} none"
    med = finite[len(finite) // 2] if len(finite) % 2 else 0.5 * (finite[len(finite) // 2 - 1] + finite[len(finite) // 2])
    return f"  {name:<22} min {finite[0]:7.2f}   median {med:7.2f}   max {finite[-1]:7.2f}"


def vehicle_table(s: RunSummary) -> str:
    """One row per UAV up to COMPACT_ABOVE_N vehicles; above it, column statistics and the worst rows."""
    vs = s.vehicles
    if len(vs) <= COMPACT_ABOVE_N:
        return "\n".join([HEAD, *(vehicle_row(v) for v in vs)])
    arrivals = [v.arrival_time_s for v in vs if v.arrival_time_s is not None]
    lines = [f"{len(vs)} UAVs (per-UAV rows: the run folder's logs; the {WORST_ROWS} worst below):",
             _stats_row("arrive_s (arrived)", arrivals),
             _stats_row("final_err_m", [v.final_error_m for v in vs]),
             _stats_row("min_uav_m", [v.min_uav_distance_m for v in vs]),
             _stats_row("min_obs_m", [v.min_obstacle_clearance_m for v in vs]),
             _stats_row("min_thr_m", [v.min_threat_clearance_m for v in vs]),
             _stats_row("max_v_mps", [v.max_speed_mps for v in vs]),
             _stats_row("max_a_mps2", [v.max_accel_mps2 for v in vs]),
             _stats_row("in_rho0_s", [v.time_inside_rho0_s for v in vs]),
             HEAD, *(vehicle_row(v) for v in worst_vehicles(s))]
    return "\n".join(lines)


def totals_line(s: RunSummary) -> str:
    arrived = sum(v.arrival_time_s is not None for v in s.vehicles)
    sep = s.min_uav_distance_m
    sep_text = f"{sep:.2f} m" if math.isfinite(sep) else "none (one UAV)"
    return (f"arrived {arrived}/{len(s.vehicles)}; collisions: uav-uav {s.uav_collisions}, "
            f"obstacle {s.obstacle_collisions}, threat {s.threat_collisions} "
            f"(collision: centres < {s.body_size_m:g} m, surface < {s.body_size_m / 2:g} m); "
            f"min uav-uav {sep_text} (safety line rho0 {s.rho0_m:g} m); "
            f"speed limit {'BROKEN' if s.speed_limit_broken else 'kept'}, "
            f"accel limit {'BROKEN' if s.accel_limit_broken else 'kept'}")


@dataclass(frozen=True)
class RealTime:
    """The emulator's own account of its pace (its ``--stats-file``)."""

    known: bool                 # the emulator reported it
    real_time: bool             # True when unknown: nothing to blame
    line: str                   # the summary's lag line
    advice: str | None = None   # the not-real-time message, or None


def realtime_verdict(stats: object, speedup: float, why_none: str = "this emulator has no --stats-file") -> RealTime:
    """The lag line and verdict from the emulator's stats dict (``None``: not reported, because ``why_none``).
    Bad or missing values never crash the summary: they make the verdict unknown and say so."""
    if stats is None:
        return RealTime(False, True, f"emulator lag: not reported ({why_none})")
    if not isinstance(stats, dict):
        return RealTime(False, True, f"emulator lag: unreadable stats ({type(stats).__name__}, not an object)")
    missing = [k for k in STATS_KEYS if k not in stats]
    if missing:
        return RealTime(False, True, f"emulator lag: unreadable stats (missing {', '.join(missing)})")
    try:
        rt = stats["real_time"]
        if not isinstance(rt, bool):
            raise ValueError(f"real_time {rt!r} is not true/false")
        num = {k: float(stats[k]) for k in STATS_KEYS if k != "real_time"}
    except (TypeError, ValueError) as err:
        return RealTime(False, True, f"emulator lag: unreadable stats ({err})")
    line = (f"emulator lag: max {num['lag_max_s']:.2f} s behind real time (bound {num['lag_bound_s']:.2f} s, "
            f"over it {100 * num['lag_over_bound_frac']:.1f} % of {num['t_sim_s']:.0f} simulated s in "
            f"{num['wall_s']:.0f} s wall); setpoint age at the vehicle p50 {num['setpoint_age_ms_p50']:.0f} ms, "
            f"p99 {num['setpoint_age_ms_p99']:.0f} ms; setpoints superseded {num['setpoints_superseded']:.0f}, "
            f"expired {num['setpoints_expired']:.0f}; duplicate commands {num['commands_deduplicated']:.0f}")
    if rt:
        return RealTime(True, True, line)
    slower = f"{speedup / 2:g}" if speedup > 0 else "0.5"
    advice = (f"not real time: the emulator fell up to {num['lag_max_s']:.1f} s behind; rerun with --speedup "
              f"{slower} or fewer vehicles")
    return RealTime(True, False, line, advice)


STATUS_LINE_LAG_BOUND_S = 1.0   # without the stats file: behind by more than PX4's COM_OF_LOSS_T is not real time


def realtime_from_status_line(line: str | None, speedup: float) -> RealTime | None:
    """The verdict from the emulator's last periodic status line (``... setpoint_age_ms p50=5065 p99=9900
    max=9990 lag_max_ms=26595 ...``), for an emulator without ``--stats-file``; None if the line has no lag.
    Only the largest lag is known there, so the bound is coarse: STATUS_LINE_LAG_BOUND_S, the age at which
    a real autopilot's offboard failsafe would already have fired."""
    if not line:
        return None
    fields: dict[str, float] = {}
    key = ""
    for tok in line.split():
        if "=" not in tok:
            key = tok
            continue
        name, _, value = tok.partition("=")
        try:
            fields[f"{key}.{name}" if name in ("p50", "p99", "max") else name] = float(value)
        except ValueError:
            continue
    if "lag_max_ms" not in fields:
        return None
    lag = fields["lag_max_ms"] / 1000.0
    ages = ""
    if "setpoint_age_ms.p50" in fields and "setpoint_age_ms.p99" in fields:
        ages = (f"; setpoint age at the vehicle p50 {fields['setpoint_age_ms.p50']:.0f} ms, "
                f"p99 {fields['setpoint_age_ms.p99']:.0f} ms")
    text = (f"emulator lag: max {lag:.2f} s behind real time (from its status line: this emulator has no "
            f"--stats-file; bound {STATUS_LINE_LAG_BOUND_S:g} s){ages}")
    slower = f"{speedup / 2:g}" if speedup > 0 else "0.5"
    if lag > STATUS_LINE_LAG_BOUND_S:
        return RealTime(True, False, text, f"not real time: the emulator fell up to {lag:.1f} s behind; rerun "
                                           f"with --speedup {slower} or fewer vehicles")
    age_p50_s = fields.get("setpoint_age_ms.p50", 0.0) / 1000.0
    if age_p50_s > STATUS_LINE_LAG_BOUND_S:   # the emulator kept up, the nodes did not (queued telemetry)
        return RealTime(True, False, text, f"not real time: half the setpoints reached the vehicles more than "
                                           f"{age_p50_s:.1f} s late (the nodes fell behind); rerun with --speedup "
                                           f"{slower} or fewer vehicles")
    return RealTime(True, True, text)


NODE_STALE_FRACTION = 0.01   # a node that refused more than 1 % of its ticks as stale fell behind (issue 10)


def parse_node_stats(line: str) -> tuple[int, dict[str, float]] | None:
    """``node N stats key=value ...`` (the node's final line, apf_guidance/node/stats.py) as (sysid, numbers);
    None for any other or a malformed line."""
    head, sep, rest = line.partition(" stats ")
    parts = head.split()
    if not sep or len(parts) < 2 or parts[-2] != "node" or not parts[-1].isdigit():
        return None
    nums: dict[str, float] = {}
    for tok in rest.split():
        name, eq, value = tok.partition("=")
        if eq:
            try:
                nums[name] = float(value)
            except ValueError:
                continue
    return int(parts[-1]), nums


def nodes_verdict(node_stats: dict[int, dict[str, float]], speedup: float) -> RealTime:
    """The nodes' side of the real-time verdict, from each node's final stats numbers (sysid -> numbers).
    A node that refused more than NODE_STALE_FRACTION of its ticks because its newest own state was already
    older than its bound (3 T) did not keep up with its telemetry: the run tested the machine, not the
    algorithm. Nodes that left no stats line are named, not blamed."""
    if not node_stats:
        return RealTime(False, True, "nodes' pace: not reported (no node stats line in the logs)")
    behind: list[str] = []
    refused_total = ticks_total = 0.0
    for sysid in sorted(node_stats):
        st = node_stats[sysid]
        ticks, refused = st.get("ticks", 0.0), st.get("stale_refused", 0.0)
        refused_total += refused
        ticks_total += ticks
        if ticks > 0 and refused / ticks > NODE_STALE_FRACTION:
            behind.append(f"{sysid} ({100 * refused / ticks:.1f} %)")
    p99 = [st["latency_p99_us"] for st in node_stats.values() if "latency_p99_us" in st]
    lat = f", telemetry-to-setpoint p99 worst {max(p99) / 1000:.1f} ms" if p99 else ""
    line = (f"nodes' pace: {len(node_stats)} reported; {refused_total:.0f} of {ticks_total:.0f} ticks refused as "
            f"stale (state older than 3 T){lat}")
    if not behind:
        return RealTime(True, True, line)
    slower = f"{speedup / 2:g}" if speedup > 0 else "0.5"
    advice = (f"not real time: node(s) {', '.join(behind)} refused more than {100 * NODE_STALE_FRACTION:g} % of "
              f"their ticks as stale (they fell behind their telemetry); rerun with --speedup {slower} or fewer "
              f"vehicles")
    return RealTime(True, False, line, advice)


def combined(emulator: RealTime, nodes: RealTime) -> RealTime:
    """One verdict: not real time if either side fell behind; the emulator's advice first."""
    if emulator.real_time and nodes.real_time:
        return RealTime(emulator.known or nodes.known, True, emulator.line)
    first = emulator if not emulator.real_time else nodes
    return RealTime(True, False, emulator.line, first.advice)


def signal_exit_status(signum: int) -> int:
    """128 + the signal number, as a shell reports a process stopped by it (SIGINT 130, SIGTERM 143)."""
    return 128 + int(signum)


def verdict(summary_ok: bool | None, rt: RealTime, interrupted: int | None) -> tuple[str, int]:
    """The result word and the exit status. An interrupted run is "interrupted" whatever it had flown; a
    run that was not real time gets EXIT_NOT_REAL_TIME (its collisions or late arrivals are the pace's,
    not the algorithm's); else OK (0) or FAIL (1; also when the run could not be summarised)."""
    if interrupted is not None:
        return f"interrupted ({signal.Signals(interrupted).name})", signal_exit_status(interrupted)
    if not rt.real_time:
        return "NOT REAL TIME", EXIT_NOT_REAL_TIME
    if summary_ok:
        return "OK", EXIT_OK
    return "FAIL", EXIT_FAIL

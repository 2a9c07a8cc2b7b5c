"""The guidance node's tick closed through the emulator's airframe offline: no sockets, a simulated clock.

Why: over MAVLink the threat crossing (tests/e2e/configs/threat_cross.yaml, a threat at 1.5 x v_max aimed at
the UAV centres) hit once in five runs while the offline roll-out always passes. The offline roll-out flies
the safe acceleration on an ideal double integrator; a node sends a *velocity target* that ArduCopter follows
through its jerk-limited shaping, and it sees its neighbours and threats through 10 Hz GLOBAL_POSITION_INT and
5 Hz ADSB_VEHICLE. This harness closes exactly that loop, deterministic per seed, so the hit rate can be
measured over many seeds and phases:

* vehicles: ``sim_autopilot.swarm.Swarm`` with the flavour's airframe (ArduCopter: PSC_JERK_XY, WPNAV_ACCEL,
  ANGLE_MAX, ATC_INPUT_TC) at the emulator's 200 Hz, each flying the newest velocity target as ArduCopter's
  GUIDED does (``sim_autopilot.ardupilot``: velocity only, speed cap the vehicle's);
* telemetry: LOCAL_POSITION_NED every T per vehicle (its own phase, as the emulator spreads streams), the
  neighbours' GLOBAL_POSITION_INT at 10 Hz and the threats' ADSB_VEHICLE at 5 Hz (each with its phase), through
  the node's own decoding into its picture (``world.Traffic``: geodetic, cm/s and centidegree quantisation,
  receive-time stamps, extrapolation to the tick's time);
* the node: ``tick.compute`` with the node's ``TickSetup`` (``tick_setup`` with the flavour's stock limits,
  as the node derives them), its reference velocity (``velocity_reference``), the 3 T stale rule;
* delays: telemetry latency and the loop's setpoint delay (seeded jitter), and a fraction of own states
  that arrive stale (later than 3 T: the node sends nothing for them).

Frame: the swarm frame, local NED about the scenario home (z down); the vehicles share its origin.

    python tools/node_loop.py --seeds 50                           # threat_cross.yaml, the knife edge
    python tools/node_loop.py --seeds 50 --margin 0.5 0.8          # compare tracking margins side by side
    python tools/node_loop.py --scenario configs/x.yaml --duration 60 --seeds 5
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from functools import partial
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from apf_guidance.frames import GeoOrigin, ned_to_geodetic  # noqa: E402
from apf_guidance.node import flavours as node_flavours  # noqa: E402
from apf_guidance.node.autopilot_setup import decide_limits  # noqa: E402
from apf_guidance.node.config import load_guidance  # noqa: E402
from apf_guidance.node.tick import compute, hold_for_stale, node_navigation, tick_setup  # noqa: E402
from apf_guidance.node.world import SwarmFrame, Traffic  # noqa: E402
from apf_guidance.scenario import Scenario, load_scenario  # noqa: E402
from sim_autopilot import flavours as emu_flavours  # noqa: E402
from sim_autopilot.autopilot import Target  # noqa: E402
from sim_autopilot.swarm import Swarm  # noqa: E402
from sim_autopilot.threats import ThreatField  # noqa: E402

THREAT_CROSS = REPO / "tests" / "e2e" / "configs" / "threat_cross.yaml"
PHYSICS_HZ = 200.0


@dataclass(frozen=True)
class LoopKnobs:
    """The loop's timing and what varies per seed (seconds of autopilot time)."""

    flavor: str = "ardupilot"
    latency_s: float = 0.004          # telemetry: emulator -> node (mean; uniform jitter of the same size)
    loop_delay_s: float = 0.006       # own state -> setpoint applied by the autopilot (mean; jitter the same)
    stale_fraction: float = 0.01      # own states that arrive later than 3 T (no setpoint for them)
    threat_lead_s: float = 2.0        # the threat starts this far (in time) beyond the node's first sight of
                                      # it (randomised by +- 0.5 s per seed: its phase against the ticks)
    settle_sigma_m: float = 0.03      # hover error of each UAV at the start (a formation just arrived)
    tracking_margin_m: float | None = None   # override guidance.tracking_margin_m (None: the config's)
    guidance: tuple = ()              # other guidance overrides: ((key, value), ...)
    safety: tuple = ()                # overrides of the node's SafetyParams after tick_setup: ((key, value), ...)
    navigation: bool = True           # each node's geodesic field of its own goals (tick.node_navigation)


@dataclass
class LoopResult:
    seed: int
    min_threat_clearance_m: float     # UAV centre to the threat's surface (hit: below body/2)
    min_pair_m: float                 # UAV centres
    worst_sysid: int
    stale_states: int
    ticks: int
    infeasible: int
    final_err_m: float = math.nan     # largest distance of a UAV from its goal at the end
    min_obstacle_m: float = math.inf  # UAV centre to the nearest static obstacle surface


def _geodetic_ints(pos_ned_m: np.ndarray, home: GeoOrigin) -> tuple[int, int, int]:
    lat, lon, alt = ned_to_geodetic(np.asarray(pos_ned_m, float).reshape(1, 3), home)
    return int(round(float(lat[0]) * 1e7)), int(round(float(lon[0]) * 1e7)), int(round(float(alt[0]) * 1000.0))


def fly(seed: int, knobs: LoopKnobs = LoopKnobs(), scenario_path: Path | Scenario = THREAT_CROSS,
        duration_s: float | None = None) -> LoopResult:
    """One closed-loop flight of every vehicle of the scenario (a file or a parsed Scenario), hovering at its
    start, to its slot of the first schedule step, through the node's tick."""
    rng = np.random.default_rng(seed)
    sc = scenario_path if isinstance(scenario_path, Scenario) else load_scenario(scenario_path)
    gsec = dict(sc.guidance or {})
    if knobs.tracking_margin_m is not None:
        gsec["tracking_margin_m"] = knobs.tracking_margin_m
    gsec.update(dict(knobs.guidance))
    sc = dataclasses.replace(sc, guidance=gsec)
    cfg = load_guidance(sc)
    p0 = sc.params
    flav = next(f for f in node_flavours.REGISTRY.values() if f.name == knobs.flavor)
    fl = decide_limits(flav, {}, [], cfg, p0.a_max_mps2, p0.v_max_mps, p0.rho0_m, p0.body_size_m)
    params = p0.with_(a_max_mps2=fl.a_max_mps2, v_max_mps=fl.v_max_mps)
    setup = tick_setup(params, sc, cfg, fl.limits)
    if knobs.safety and setup.safety is not None:
        setup = dataclasses.replace(setup, safety=dataclasses.replace(setup.safety, **dict(knobs.safety)))
    home = GeoOrigin(sc.home_lat_deg, sc.home_lon_deg, sc.home_alt_msl_m)
    frame = SwarmFrame(home)
    traffic = Traffic(frame, cfg.neighbour_timeout_s, cfg.threat_timeout_s,
                      {th.name: th.radius_m for th in sc.threats}, cfg.threat_radius_m, frozenset(sc.sysids))

    dt = 1.0 / PHYSICS_HZ
    sysids = np.array(sc.sysids)
    n = len(sysids)
    starts = np.array(sc.starts_ned_m, float).reshape(n, 3)
    goals = np.array(sc.formations[sc.schedule[0].formation], float).reshape(n, 3)
    navs = [node_navigation(params, sc, i, starts[i]) if knobs.navigation else None for i in range(n)]
    ap_cls = emu_flavours.by_name(knobs.flavor)
    swarm = Swarm(starts, dt, p0.a_max_mps2, p0.v_max_mps, ap_cls.airframe)
    swarm.pos = starts + rng.normal(0.0, knobs.settle_sigma_m, starts.shape)
    for i in range(n):
        swarm.set_target(i, Target(vel_ned_mps=(0.0, 0.0, 0.0), speed_cap_mps=p0.v_max_mps, idle=False),
                         np.zeros(3), True)

    # the threat starts with its phase against the ticks randomised; time 0 = the flight's start
    threats = list(sc.threats)
    t_shift = 0.0
    if threats:
        th = threats[0]
        speed = float(np.linalg.norm(th.velocity_ned_mps))
        d0 = float(np.min(np.linalg.norm(starts - th.start_ned_m, axis=1)))
        # skip the part of its approach before the tube can see anyone: start ~threat_lead_s before that
        sight_m = 12.0
        t_shift = max(0.0, (d0 - sight_m) / max(speed, 1e-6) - knobs.threat_lead_s + rng.uniform(-0.5, 0.5))
    field = ThreatField(tuple(threats), p0.dt_s, home)
    if duration_s is None:
        duration_s = 15.0
        if threats:
            far = float(np.max(np.linalg.norm(starts - threats[0].start_ned_m, axis=1)))
            duration_s = (far + 3.0) / max(speed, 1e-6) - t_shift

    T = params.dt_s
    lpn_every = max(1, int(round(T / dt)))
    gpi_every = int(round(1.0 / (cfg.neighbour_rate_hz * dt)))
    adsb_every = int(round(1.0 / (5.0 * dt)))
    lpn_phase = rng.integers(0, lpn_every, n)
    gpi_phase = int(rng.integers(0, gpi_every))
    adsb_phase = int(rng.integers(0, adsb_every))

    ref = np.full((n, 3), np.nan)
    ref_t = np.zeros(n)
    holding = np.zeros(n, dtype=bool)   # the stale-neighbour hold of each node (tick.hold_for_stale)
    inbox: list[tuple[float, int, np.ndarray]] = []   # (apply at t, vehicle, velocity target)
    stale = ticks = infeasible = 0
    min_thr, min_pair, min_obs, worst = math.inf, math.inf, math.inf, -1
    steps = int(duration_s / dt)

    def stamp(t_send: float) -> float:
        return t_send + rng.uniform(0.0, 2.0 * knobs.latency_s) - knobs.latency_s

    radii = np.array([th.radius_m for th in threats]) if threats else np.zeros(0)
    for k in range(1, steps + 1):
        t = k * dt
        # setpoints that reached the autopilot by now (newest wins)
        if inbox:
            due = [x for x in inbox if x[0] <= t]
            if due:
                inbox = [x for x in inbox if x[0] > t]
                for _, i, v in sorted(due, key=lambda x: x[0]):
                    swarm.set_target(i, Target(vel_ned_mps=tuple(v), speed_cap_mps=p0.v_max_mps, idle=False),
                                     np.zeros(3), True)
        swarm.step()
        ts = t + t_shift
        # truth
        if threats:
            s = field.states(ts)
            d = np.linalg.norm(swarm.pos[:, None, :] - s.pos_ned_m[None], axis=2) - radii[None]
            j = int(np.argmin(d.min(axis=1)))
            if d[j].min() < min_thr:
                min_thr, worst = float(d[j].min()), int(sysids[j])
        dd = np.linalg.norm(swarm.pos[:, None] - swarm.pos[None], axis=2) + np.eye(n) * 1e9
        min_pair = min(min_pair, float(dd.min()))
        if len(sc.obstacles):
            min_obs = min(min_obs, float(sc.obstacles.clearance(swarm.pos)[0].min()))
        # telemetry into the node's picture, stamped at its arrival (the node's clock: the send time + jitter)
        if (k - gpi_phase) % gpi_every == 0:
            for i in range(n):
                lat, lon, alt = _geodetic_ints(swarm.pos[i], home)
                vx, vy, vz = (int(round(x * 100.0)) for x in swarm.vel[i])
                traffic.update_neighbour(int(sysids[i]), lat, lon, alt, vx, vy, vz, stamp(t))
        if threats and (k - adsb_phase) % adsb_every == 0:
            for a in field.adsb_args(ts):
                traffic.update_threat(a["ICAO_address"], a["callsign"].decode(), a["lat"], a["lon"], a["altitude"],
                                      a["heading"], a["hor_velocity"], a["ver_velocity"], a["flags"], stamp(t))
        traffic.prune(t)
        due_rows = np.flatnonzero((k - lpn_phase) % lpn_every == 0)
        # own states that arrived later than 3 T are refused (nothing sent); the rest tick in one batch, as
        # the nodes of one process whose telemetry arrived in one event-loop iteration do (tick.TickBatcher)
        rows = [int(i) for i in due_rows if rng.random() >= knobs.stale_fraction]
        stale += len(due_rows) - len(rows)
        if rows:
            snap = traffic.snapshot(t, cfg.extrapolate)
            pos_r, vel_r, ref_r, dt_r = swarm.pos[rows].copy(), swarm.vel[rows].copy(), ref[rows].copy(), t - ref_t[rows]
            res = compute(sysids[rows], pos_r, vel_r, goals[rows], setup, snap, ref_r, dt_r, [navs[i] for i in rows])
            res = hold_for_stale(res, sysids[rows], pos_r, vel_r, setup, snap, holding[rows], ref_r, dt_r)
            if res.stale_hold is not None:
                holding[rows] = res.stale_hold
            ticks += len(rows)
            if res.safety_infeasible is not None:
                infeasible += int(np.sum(res.safety_infeasible))
            for k_row, i in enumerate(rows):
                v = res.vel_target_ned_mps[k_row]
                ref[i], ref_t[i] = v, t
                delay = knobs.loop_delay_s + rng.uniform(-1.0, 1.0) * knobs.loop_delay_s
                inbox.append((t + delay, i, v.copy()))
    final = float(np.max(np.linalg.norm(swarm.pos - goals, axis=1)))
    return LoopResult(seed, min_thr, min_pair, worst, stale, ticks, infeasible, final, min_obs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", type=Path, default=THREAT_CROSS)
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--margin", type=float, nargs="*", default=[None], help="guidance.tracking_margin_m values")
    ap.add_argument("--latency", type=float, default=LoopKnobs.latency_s)
    ap.add_argument("--loop-delay", type=float, default=LoopKnobs.loop_delay_s)
    ap.add_argument("--stale", type=float, default=LoopKnobs.stale_fraction)
    ap.add_argument("--duration", type=float, default=None)
    ap.add_argument("--flavor", default="ardupilot")
    ap.add_argument("--processes", type=int, default=1, help="seeds in parallel (a process pool)")
    ap.add_argument("--set", nargs="*", default=[], help="guidance overrides key=value")
    ap.add_argument("--safety", nargs="*", default=[], help="overrides of the node's safety params key=value")
    a = ap.parse_args(argv)
    def pairs(items: list[str]) -> tuple:
        out = []
        for kv in items:
            key, val = kv.split("=", 1)
            out.append((key, float(val) if val[:1].isdigit() or val[:1] in "-." else val))
        return tuple(out)
    extra, safety = pairs(a.set), pairs(a.safety)
    print(f"{a.scenario.name}: {a.seeds} seeds from {a.first_seed}, latency {a.latency * 1e3:g} ms, loop delay "
          f"{a.loop_delay * 1e3:g} ms, stale {a.stale:.0%}, flavour {a.flavor}")
    for m in a.margin:
        knobs = LoopKnobs(flavor=a.flavor, latency_s=a.latency, loop_delay_s=a.loop_delay, stale_fraction=a.stale,
                          tracking_margin_m=m, guidance=extra, safety=safety)
        seeds = range(a.first_seed, a.first_seed + a.seeds)
        job = partial(fly, knobs=knobs, scenario_path=a.scenario, duration_s=a.duration)
        res = []
        pool = ProcessPoolExecutor(a.processes) if a.processes > 1 else None
        try:
            for r in (pool.map(job, seeds) if pool is not None else map(job, seeds)):
                res.append(r)
                print(f"  seed {r.seed}: threat clearance {r.min_threat_clearance_m:.2f} m (sysid {r.worst_sysid}), "
                      f"UAV-UAV {r.min_pair_m:.2f} m, obstacle {r.min_obstacle_m:.2f} m, farthest from its goal at the end "
                      f"{r.final_err_m:.2f} m, stale {r.stale_states}, infeasible {r.infeasible}", flush=True)
        finally:
            if pool is not None:
                pool.shutdown()
        thr = np.array([r.min_threat_clearance_m for r in res])
        pair = np.array([r.min_pair_m for r in res])
        final = np.array([r.final_err_m for r in res])
        line = f"margin {m if m is not None else 'config'}: "
        if np.isfinite(thr).any():
            worst = res[int(np.argmin(thr))]
            line += (f"threat clearance min {thr.min():.2f} m (seed {worst.seed}, sysid {worst.worst_sysid}), p5 "
                     f"{np.percentile(thr, 5):.2f}, median {np.median(thr):.2f}; hits (< 0.25 m) "
                     f"{int(np.sum(thr < 0.25))}/{len(res)}; below 0.3 m {int(np.sum(thr < 0.3))}; ")
        line += (f"min UAV-UAV {pair.min():.2f} m; farthest from its goal at the end {final.max():.2f} m; "
                 f"infeasible ticks {sum(r.infeasible for r in res)}")
        print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

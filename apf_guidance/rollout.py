"""The offline cluster simulation: paper Eq. 1 (vehicles) and Eq. 5 (threats), no MAVLink, no clock.

Each step calls the same field core as a guidance node, for all N vehicles at once, and advances the
double integrators ``X(k+1) = X(k) + v(k) T``, ``v(k+1) = v(k) + u(k) T``. Arrays are NED metres.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .method import METHODS, command
from .metrics import RunSummary, summarize
from .navigation import NavigationField
from .scenario import Scenario
from .schedule import next_step


@dataclass(frozen=True)
class RolloutLog:
    """Per-step record: ``t_s`` (K,), vehicle arrays (K,N,3) in NED, threat centres (K,M,3).

    Force components are the field's (before the mass and the limits); ``accel_mps2`` is the command
    after the limits (what the vehicle integrates). ``step_index`` (K,) is the active schedule step.
    """

    scenario: Scenario
    t_s: np.ndarray
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    goal_ned_m: np.ndarray
    accel_ned_mps2: np.ndarray
    attraction: np.ndarray
    repulsion: np.ndarray
    interaction: np.ndarray
    friction: np.ndarray
    threats_ned_m: np.ndarray
    step_index: np.ndarray
    # method "safe" only (None for "paper"): per step and vehicle, the safety layer changed the command,
    # found no feasible one (braked away), and the geodesic weight of the attraction (0: the paper's)
    safety_modified: np.ndarray | None = None
    safety_infeasible: np.ndarray | None = None
    geodesic_weight: np.ndarray | None = None


def rollout(scenario: Scenario, steps: int | None = None, record: bool = True,
            on_step: Callable[[int], None] | None = None) -> RolloutLog:
    """Simulate ``scenario`` for ``steps`` (default: its duration / T) and return the log.

    With ``record`` False only the final state is kept (for benchmarks and sweeps). ``params.method``
    selects the paper's APF or the APF + navigation + safety layer (``method.command``); the safe method gets
    the threats' velocities from their Eq. 5 model and the neighbours' from the roll-out state.
    """
    p = scenario.params
    dt = p.dt_s
    k_total = steps if steps is not None else int(round(scenario.duration_s / dt))
    n, m = scenario.n, len(scenario.threats)
    pos = scenario.starts_ned_m.astype(float).copy()
    vel = np.zeros_like(pos)
    step = 0
    goal = scenario.slots(step)
    arrived_since: float | None = None
    tol2 = scenario.arrival_tolerance_m**2

    rows = k_total + 1 if record else 1
    shape = (rows, n, 3)
    logs = {key: np.zeros(shape) for key in
            ("pos", "vel", "goal", "acc", "att", "rep", "int", "fri")}
    thr_log = np.zeros((rows, m, 3))
    step_log = np.zeros(rows, dtype=np.int32)
    spec = METHODS[p.method]
    safe = spec.safety_layer
    mod_log = np.zeros((rows, n), dtype=bool) if safe else None
    inf_log = np.zeros((rows, n), dtype=bool) if safe else None
    geo_log = np.zeros((rows, n)) if safe else None
    nav_cache: dict[int, NavigationField | None] = {}
    goal_index = np.arange(n)

    for k in range(k_total + 1):
        t = k * dt
        err = pos - goal
        if np.all(np.einsum("ij,ij->i", err, err) < tol2):
            arrived_since = t if arrived_since is None else arrived_since
        else:
            arrived_since = None
        new_step = next_step(scenario.schedule, step, t, None if arrived_since is None else t - arrived_since)
        if new_step != step:
            step, goal, arrived_since = new_step, scenario.slots(new_step), None
        threats = scenario.threat_spheres(t)
        if spec.navigation and step not in nav_cache:
            nav_cache[step] = navigation_for(scenario, step)
        res = command(p.method, pos, vel, goal, p, scenario.obstacles, threats,
                      scenario.threat_velocities(t), scenario.geofence, scenario.safety,
                      nav_cache.get(step), goal_index)
        out = res.field
        r = k if record else 0
        if record or k == k_total:
            logs["pos"][r], logs["vel"][r], logs["goal"][r], logs["acc"][r] = pos, vel, goal, res.accel_mps2
            logs["att"][r], logs["rep"][r] = out.attraction, out.repulsion
            logs["int"][r], logs["fri"][r] = out.interaction, out.friction
            thr_log[r] = threats.centres_m
            step_log[r] = step
            if safe:
                mod_log[r], inf_log[r] = res.safety.modified, res.safety.infeasible
                if res.geodesic_weight is not None:
                    geo_log[r] = res.geodesic_weight
        if k == k_total:
            break
        pos = pos + vel * dt                 # Eq. 1, position first (uses v(k))
        vel = vel + res.accel_mps2 * dt      # then velocity
        if on_step is not None:
            on_step(k)

    t_log = np.arange(rows) * dt if record else np.array([k_total * dt])
    return RolloutLog(scenario, t_log, logs["pos"], logs["vel"], logs["goal"], logs["acc"], logs["att"],
                      logs["rep"], logs["int"], logs["fri"], thr_log, step_log, mod_log, inf_log, geo_log)


def navigation_for(scenario: Scenario, step_index: int) -> NavigationField | None:
    """The geodesic field of schedule step ``step_index``'s goals (None without static obstacles, or when
    ``navigation.enabled`` is false). Built once per goal set by the roll-out."""
    if not scenario.navigation.enabled or not len(scenario.obstacles):
        return None
    points = np.vstack([scenario.starts_ned_m, *scenario.formations.values()])
    return NavigationField(scenario.obstacles, scenario.slots(step_index), points, scenario.navigation,
                           scenario.geofence)


def summarize_rollout(log: RolloutLog) -> RunSummary:
    """The run summary (metrics.summarize) of an offline roll-out."""
    sc, p = log.scenario, log.scenario.params
    radii = np.array([th.radius_m for th in sc.threats])
    return summarize(log.t_s, log.pos_ned_m, log.vel_ned_mps, log.accel_ned_mps2, log.goal_ned_m, sc.sysids,
                     sc.obstacles, log.threats_ned_m, radii, arrival_tolerance_m=sc.arrival_tolerance_m,
                     body_size_m=p.body_size_m, rho0_m=p.rho0_m, v_max_mps=p.v_max_mps, a_max_mps2=p.a_max_mps2)

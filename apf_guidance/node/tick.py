"""The guidance tick of B vehicles at once, and the batcher that gathers the nodes due together.

:func:`compute` is pure: rows (own positions, velocities, goals; swarm frame NED, z down) and one snapshot
of the swarm -> field accelerations after the geofence rule and, for velocity setpoints, the velocity
targets (the field's velocity F/K_fri through the stopping-distance barrier and the geofence rule).
:class:`TickBatcher` is the shell: the nodes whose newest own state is waiting register during one
event-loop iteration, and one ``call_soon`` callback at its end ticks them together (one vectorised field
call per shared picture; neighbours and threats at the batch's newest autopilot time). Every node then
sends only its own setpoint from its own newest telemetry; a node without new telemetry is not in a batch.
"""

from __future__ import annotations

import asyncio
import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from .. import method as methods
from ..field import FieldOutput
from ..navigation import GoalNavigation, NavigationField, RowNavigation
from ..neighbour_freshness import FreshnessParams, brake_accelerations, stale_hold
from ..obstacles import ObstacleSet
from ..params import ApfParams
from ..safety import SafetyParams, safe_accelerations
from ..scenario import Geofence
from ..velocity_barrier import BarrierParams, limit_velocities
from ..velocity_reference import reference_velocity
from . import controller
from .world import OwnState, SwarmSnapshot, Traffic

log = logging.getLogger("apf_guidance.node")


def barrier_params(a_mps2: float, response_s: float, body_m: float, v_max_mps: float) -> BarrierParams:
    """The barrier, with its range cut to where it can bind at all: beyond ``2 s(v_max) + c + margin``
    (s: the stopping distance) no neighbour limits a speed of at most v_max."""
    margin = 0.25
    reach = 2.0 * (v_max_mps * response_s + v_max_mps * v_max_mps / (2.0 * a_mps2)) + body_m + margin
    return BarrierParams(a_mps2, response_s, body_m, margin, reach + 0.5)


@dataclass(frozen=True)
class TickSetup:
    """What a tick needs besides the rows and the swarm: gains and limits, the static world, the setpoint."""

    params: ApfParams
    obstacles: ObstacleSet
    fence: Geofence | None
    geofence_margin_m: float
    setpoint: str                  # velocity | accel | velaccel
    velocity_barrier: bool
    barrier: BarrierParams
    velocity_response_s: float
    safety: SafetyParams | None = None   # method: safe: the barrier layer's margins (None: paper)
    reference_slack_mps: float = 0.5     # method: safe with velocity targets: the reference's anchor
    navigation: GoalNavigation | None = None   # method: safe: the geodesic attraction of this node's own goals
    stale: FreshnessParams | None = None  # the hold for stale formation neighbours (None: never holds)

    @property
    def safe(self) -> bool:
        return self.safety is not None


@dataclass(frozen=True)
class TickResult:
    """One tick of B rows: the field's components, the accelerations (B,3) after the geofence rule and
    whether it changed each row, the velocity targets (B,3) (None for acceleration setpoints) and whether
    the barrier cut each row's velocity."""

    field: FieldOutput
    accel_ned_mps2: np.ndarray
    geofence_active: np.ndarray
    vel_target_ned_mps: np.ndarray | None
    barrier_cut: np.ndarray
    safety_infeasible: np.ndarray | None = None   # method: safe: no acceleration met every barrier (braked)
    stale_hold: np.ndarray | None = None          # (B,) bool: braking to a stop for a stale neighbour
    stale_near: np.ndarray | None = None          # (B,S) bool: which of ``stale_ids`` hold each row
    stale_ids: np.ndarray | None = None           # (S,) the stale formation members of the snapshot


def compute(sysids: np.ndarray, pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, goal_ned_m: np.ndarray,
            setup: TickSetup, snap: SwarmSnapshot, ref_vel_ned_mps: np.ndarray | None = None,
            ref_dt_s: np.ndarray | None = None, navigation: list | None = None) -> TickResult:
    """The tick of B vehicles (rows) at one instant; ValueError on non-finite inputs (from the field).

    ``method: safe`` (``setup.safety``) runs the APF + barrier layer (``method.command``) on the neighbours'
    and threats' positions *and velocities* from MAVLink; with velocity targets its acceleration is
    integrated into each row's reference velocity (``ref_vel_ned_mps`` (B,3), NaN rows: none yet, and
    ``ref_dt_s`` (B,) since it was sent; ``velocity_reference``), which is then the state the layer keeps safe.
    ``navigation`` (B,) each row's GoalNavigation or None (default: ``setup.navigation`` for every row): the
    geodesic attraction around the static obstacles for a row whose goal is one of its field's goals."""
    if setup.safe:
        return _compute_safe(sysids, pos_ned_m, vel_ned_mps, goal_ned_m, setup, snap, ref_vel_ned_mps, ref_dt_s,
                             navigation)
    p = setup.params
    out, acc, clipped = controller.tick_rows(pos_ned_m, vel_ned_mps, goal_ned_m, p, setup.obstacles, snap.threats,
                                             snap.neighbour_pos_ned_m, setup.fence, setup.geofence_margin_m,
                                             sysids, snap.neighbour_ids)
    cuts = np.zeros(len(acc), dtype=bool)
    if setup.setpoint == "accel":
        return TickResult(out, acc, clipped, None, cuts)
    v = controller.field_velocities(out, p.k_fri) if p.k_fri > 0 else vel_ned_mps + acc * p.dt_s
    if setup.velocity_barrier:
        v, cuts = limit_velocities(pos_ned_m, v, snap.neighbour_pos_ned_m, setup.obstacles, p.v_max_mps,
                                   setup.barrier, sysids, snap.neighbour_ids)
    vel = controller.velocity_targets(pos_ned_m, v, p.v_max_mps, setup.fence, setup.geofence_margin_m, p.dt_s,
                                      p.a_max_mps2, setup.velocity_response_s)
    return TickResult(out, acc, clipped, vel, np.asarray(cuts, dtype=bool))


def _compute_safe(sysids, pos, vel_meas, goal, setup: TickSetup, snap: SwarmSnapshot, ref_vel, ref_dt,
                  navigation) -> TickResult:
    p = setup.params
    n = len(pos)
    navs = [setup.navigation] * n if navigation is None else list(navigation)
    nav = RowNavigation(navs, goal) if any(x is not None for x in navs) else None
    ref = np.full((n, 3), np.nan) if ref_vel is None else np.asarray(ref_vel, dtype=float).reshape(n, 3)
    dt = np.zeros(n) if ref_dt is None else np.clip(np.asarray(ref_dt, dtype=float).reshape(n), 0.0, 3.0 * p.dt_s)
    velocity = setup.setpoint != "accel"
    # the state the layer keeps safe: the reference the autopilot tracks (velocity targets), else the vehicle
    state = np.where(np.isfinite(ref).all(axis=1)[:, None], ref, vel_meas) if velocity else vel_meas
    cmd = methods.command(p.method, pos, state, goal, p, setup.obstacles, snap.threats, snap.threat_vel_ned_mps,
                          setup.fence, setup.safety, navigation=nav, goal_index=None if nav is None else np.arange(n),
                          others_m=snap.neighbour_pos_ned_m,
                          others_vel_mps=snap.neighbour_vel_ned_mps, self_ids=sysids, others_ids=snap.neighbour_ids)
    acc = cmd.accel_mps2
    cut = np.zeros(n, dtype=bool) if cmd.safety is None else np.asarray(cmd.safety.modified, dtype=bool)
    infeasible = None if cmd.safety is None else np.asarray(cmd.safety.infeasible, dtype=bool)
    fence = np.zeros(n, dtype=bool)
    if not velocity:
        return TickResult(cmd.field, acc, fence, None, cut, infeasible)
    # each row integrates over its own time since its previous reference
    v = reference_velocity(ref, vel_meas, acc, dt, p.v_max_mps, setup.reference_slack_mps)
    vel = controller.velocity_targets(pos, v, p.v_max_mps, setup.fence, setup.geofence_margin_m, p.dt_s,
                                      p.a_max_mps2, setup.velocity_response_s)
    return TickResult(cmd.field, acc, fence, vel, cut, infeasible)


def hold_for_stale(res: TickResult, sysids: np.ndarray, pos: np.ndarray, vel_meas: np.ndarray, setup: TickSetup,
                   snap: SwarmSnapshot, holding: np.ndarray, ref_vel: np.ndarray | None = None,
                   ref_dt: np.ndarray | None = None) -> TickResult:
    """``res`` with the rows that must hold for a stale formation neighbour (``neighbour_freshness``) braking
    to zero velocity at ``a_max`` instead of flying the field. ``holding`` (B,): each row held last tick.
    method: safe: the brake is the nominal the safety layer filters (fresh neighbours, threats, fence still
    shape it) and the reference velocity ramps down from it; otherwise the acceleration is the brake and the
    velocity target zero (the autopilot brakes within its own limit, which the node's a_max is inside)."""
    if setup.stale is None or not len(snap.stale_ids):
        return res
    p, n = setup.params, len(pos)
    velocity = res.vel_target_ned_mps is not None
    ref = np.full((n, 3), np.nan) if ref_vel is None else np.asarray(ref_vel, dtype=float).reshape(n, 3)
    has_ref = np.isfinite(ref).all(axis=1)
    state = np.where(has_ref[:, None], ref, vel_meas) if (setup.safe and velocity) else vel_meas
    speed = np.maximum(np.linalg.norm(vel_meas, axis=1), np.where(has_ref, np.linalg.norm(np.nan_to_num(ref), axis=1), 0.0))
    dec = stale_hold(sysids, pos, speed, holding, snap.stale_ids, snap.stale_pos_ned_m, snap.stale_age_s, setup.stale)
    res = dataclasses.replace(res, stale_hold=dec.hold, stale_near=dec.near, stale_ids=snap.stale_ids)
    rows = np.flatnonzero(dec.hold)
    if not len(rows):
        return res
    acc = res.accel_ned_mps2.copy()
    brake = brake_accelerations(state[rows], p.a_max_mps2, p.dt_s)
    if setup.safe:
        out = safe_accelerations(pos[rows], state[rows], brake, p, setup.safety, setup.obstacles, snap.threats,
                                 snap.threat_vel_ned_mps, setup.fence, snap.neighbour_pos_ned_m,
                                 snap.neighbour_vel_ned_mps, np.asarray(sysids)[rows], snap.neighbour_ids)
        brake = out.accel_mps2
    acc[rows] = brake
    vel = res.vel_target_ned_mps
    if velocity:
        vel = vel.copy()
        if setup.safe:
            dt = np.zeros(n) if ref_dt is None else np.clip(np.asarray(ref_dt, dtype=float).reshape(n), 0.0, 3.0 * p.dt_s)
            v = reference_velocity(ref[rows], vel_meas[rows], brake, dt[rows], p.v_max_mps, setup.reference_slack_mps)
            vel[rows] = controller.velocity_targets(pos[rows], v, p.v_max_mps, setup.fence, setup.geofence_margin_m,
                                                    p.dt_s, p.a_max_mps2, setup.velocity_response_s)
        else:
            vel[rows] = 0.0
    return dataclasses.replace(res, accel_ned_mps2=acc, vel_target_ned_mps=vel)


def node_goals(scenario: Any, index: int, takeoff_ned_m: np.ndarray) -> np.ndarray:
    """Every goal one node can fly to (G,3), local NED m: its slot ``index`` in every formation of the config
    (a formation command selects one of them) and its take-off point."""
    goals = [np.asarray(takeoff_ned_m, dtype=float).reshape(3)]
    goals += [np.asarray(slots, dtype=float)[index] for slots in scenario.formations.values()]
    return np.array(goals)


def goals_navigation(params: ApfParams, scenario: Any, goals_ned_m: np.ndarray) -> GoalNavigation | None:
    """The geodesic field of these goals (G,3), built now, on the box of the config's starts and formation
    slots, the obstacles and the goals. The goals of a node (``node_goals``) lie in that box but for the
    take-off altitude, which all nodes of a process share, so a goal's field is the same in a node's own set
    as in the union of its process's nodes (tested). None unless the method uses navigation, navigation is
    enabled and there are static obstacles. Cost: one fast-marching solve per distinct goal (0.1-0.15 s on
    the 250,000-cell grid of hundred_uavs.yaml, about 1 s for a cup's finer grid) and the grid's clearances
    once."""
    if not (methods.METHODS[params.method].navigation and scenario.navigation.enabled and len(scenario.obstacles)):
        return None
    goals = np.unique(np.round(np.asarray(goals_ned_m, dtype=float).reshape(-1, 3), 9), axis=0)
    points = np.vstack([scenario.starts_ned_m, *scenario.formations.values()])
    return GoalNavigation(NavigationField(scenario.obstacles, goals, points, scenario.navigation, scenario.geofence))


def node_navigation(params: ApfParams, scenario: Any, index: int, takeoff_ned_m: np.ndarray) -> GoalNavigation | None:
    """The geodesic field of one node's own goals (``node_goals``), built once at start-up, before the node
    arms: every goal a node flies to comes from its config, so nothing is built while it flies. A process
    that runs many nodes builds one field of all their goals instead (``goals_navigation``): the same
    values per goal, each goal solved once, and one vectorised lookup per tick for all of them."""
    return goals_navigation(params, scenario, node_goals(scenario, index, takeoff_ned_m))


def tick_setup(params: ApfParams, scenario: Any, cfg: Any, limits: Any = None,
               navigation: GoalNavigation | None = None) -> TickSetup:
    """A node's TickSetup from its (limited) params, the scenario, its ``guidance:`` section and the
    autopilot's limits (None: not read). ``method: safe`` gets the scenario's safety margins widened by
    ``guidance.tracking_margin_m`` where the autopilot follows velocity targets (it lags the reference): the
    margins and the hard distances inside them alike, so the lag eats into neither."""
    acc = params.a_max_mps2 if limits is None else min(params.a_max_mps2, limits.track_acc_mps2)
    safety = None
    if methods.METHODS[params.method].safety_layer:
        safety, m = scenario.safety, cfg.tracking_margin_m
        if cfg.setpoint != "accel" and m > 0:
            safety = dataclasses.replace(safety, pair_distance_m=safety.pair_distance_m + m,
                                         obstacle_margin_m=safety.obstacle_margin_m + m,
                                         threat_margin_m=safety.threat_margin_m + m,
                                         hard_margin_m=safety.hard_margin_m + m)
    return TickSetup(params, scenario.obstacles, scenario.geofence, cfg.geofence_margin_m, cfg.setpoint,
                     cfg.velocity_barrier, barrier_params(acc, cfg.velocity_response_s, params.body_size_m,
                                                          params.v_max_mps),
                     cfg.velocity_response_s, safety=safety, reference_slack_mps=cfg.reference_slack_mps,
                     navigation=navigation if safety is not None else None,
                     stale=stale_params(params, scenario, cfg, acc, safety))


def slots_inside_margin(scenario: Any, index: int, safety: SafetyParams | None) -> list[str]:
    """Why this node's slots (row ``index`` of each formation) cannot be reached: each slot closer to an
    obstacle's surface than ``safety.obstacle_margin_m`` (the margin the layer keeps, with the tracking
    margin already added for velocity targets) by more than the arrival tolerance. The vehicle stops at least
    that much short of such a slot and never arrives; the node says so at start-up instead of leaving a
    FAIL unexplained. Empty without the layer or obstacles."""
    if safety is None or not len(scenario.obstacles):
        return []
    names = list(scenario.formations)
    slots = np.array([np.asarray(scenario.formations[n], dtype=float)[index] for n in names])
    rho = scenario.obstacles.clearance(slots)[0].min(axis=1)
    m = safety.obstacle_margin_m
    widened = (" (or guidance.tracking_margin_m, added with velocity targets)"
               if m > scenario.safety.obstacle_margin_m else "")
    return [f"formation {name}: its slot ({', '.join(f'{v:.2f}' for v in slot)}) NED m is {r:.2f} m from an "
            f"obstacle's surface, inside the {m:.2f} m the safety layer keeps from it: the vehicle stops at least "
            f"{m - r:.2f} m short (arrival tolerance {scenario.arrival_tolerance_m:g} m) and will not arrive; move "
            f"the slot or lower safety.obstacle_margin_m{widened}"
            for name, slot, r in zip(names, slots, rho, strict=True) if m - r > scenario.arrival_tolerance_m]


def stale_params(params: ApfParams, scenario: Any, cfg: Any, acc_mps2: float,
                 safety: SafetyParams | None) -> FreshnessParams:
    """The hold test of this node: the config's top speed for the neighbours (a node only ever lowers its
    own), its own braking acceleration, its response (one tick, plus the autopilot's lag behind velocity
    targets) and the centre distance to keep (the safety layer's pair distance, else body + margins)."""
    velocity = cfg.setpoint != "accel"
    response = params.dt_s + (cfg.velocity_response_s if velocity else 0.0)
    clearance = (safety.pair_distance_m if safety is not None
                 else params.body_size_m + 0.25 + (cfg.tracking_margin_m if velocity else 0.0))
    return FreshnessParams(cfg.neighbour_timeout_s, max(scenario.params.v_max_mps, params.v_max_mps), acc_mps2,
                           response, clearance)


class NeighbourView:
    """Read-only mapping sysid -> swarm position of the fresh neighbours of one snapshot (what the mission
    reads), with :meth:`aligned` for all vehicles of the config at once."""

    __slots__ = ("ids", "pos", "_index", "_aligned")

    def __init__(self, snap: SwarmSnapshot) -> None:
        self.ids, self.pos = snap.neighbour_ids, snap.neighbour_pos_ned_m
        self._index: dict[int, int] | None = None
        self._aligned: tuple[Any, np.ndarray] | None = None

    def _rows(self) -> dict[int, int]:
        if self._index is None:
            self._index = {int(s): k for k, s in enumerate(self.ids.tolist())}
        return self._index

    def get(self, sysid: int, default: Any = None) -> Any:
        k = self._rows().get(sysid)
        return default if k is None else self.pos[k]

    def __contains__(self, sysid: object) -> bool:
        return sysid in self._rows()

    def __getitem__(self, sysid: int) -> np.ndarray:
        return self.pos[self._rows()[sysid]]

    def aligned(self, sysids: tuple[int, ...]) -> np.ndarray:
        """(N,3) positions of ``sysids`` in that order, NaN where a vehicle is not fresh (cached)."""
        if self._aligned is None or self._aligned[0] is not sysids:
            rows = self._rows()
            out = np.full((len(sysids), 3), np.nan)
            for k, s in enumerate(sysids):
                j = rows.get(s)
                if j is not None:
                    out[k] = self.pos[j]
            self._aligned = (sysids, out)
        return self._aligned[1]


class Tickable(Protocol):
    """What the batcher needs from a node (GuidanceNode; fakes in tests)."""

    sysid: int
    traffic: Traffic
    setup: TickSetup
    extrapolate: bool

    def tick_key(self) -> tuple: ...
    def claim_tick(self) -> tuple[OwnState, float] | None: ...     # newest own state and its arrival wall s
    def goal_for(self, st: OwnState, view: NeighbourView) -> np.ndarray: ...
    def send_setpoint(self, st: OwnState, acc: np.ndarray, vel: np.ndarray | None, wall_rx: float) -> bool: ...
    def after_tick(self, st: OwnState, goal: np.ndarray, res: TickResult, row: int, sent: bool,
                   compute_s: float) -> None: ...
    def count_drop(self, why: str) -> None: ...
    def reference(self, st: OwnState) -> tuple[np.ndarray, float]: ...  # method: safe: (last target, s since)


class TickBatcher:
    """Runs the ticks of a process's nodes at the end of the event-loop iteration in which their telemetry
    arrived, after the link drained its socket (newest wins). ``defer`` True (many nodes in one process): the
    nodes due in one iteration tick together; False: each node in its own field call.

    ``min_interval_s`` (many nodes): batches start at least this far apart (event-loop time); a node due
    sooner waits for the next batch, with the nodes that fall due meanwhile. The field and safety layer cost
    nearly the same for 25 rows as for 100 (numpy's per-call overhead), and an emulator or a swarm spreads
    its vehicles' telemetry over the period, so 100 nodes ticked in every iteration paid that fixed cost
    ~200 times a second. At T/2 a state waits at most T/2 more; it is still refused if it queued too long."""

    def __init__(self, defer: bool = False, min_interval_s: float = 0.0) -> None:
        self.defer = defer
        self.min_interval_s = float(min_interval_s)
        self._due: list[Tickable] = []
        self._queued: set[int] = set()
        self._last_run = -math.inf
        self.batches = 0
        self.rows = 0

    def submit(self, node: Tickable) -> None:
        """``node`` has a new own state; it is ticked once, at the end of this iteration or, with
        ``min_interval_s``, in the next batch (idempotent)."""
        if id(node) in self._queued:
            return
        if not self._due:
            loop = asyncio.get_running_loop()
            wait = self._last_run + self.min_interval_s - loop.time()
            if wait > 0:
                loop.call_later(wait, self._run)
            else:
                loop.call_soon(self._run)
        self._queued.add(id(node))
        self._due.append(node)

    def _run(self) -> None:
        if self.min_interval_s > 0:
            self._last_run = asyncio.get_running_loop().time()
        due, self._due = self._due, []
        self._queued.clear()
        groups: dict[tuple, list] = {}
        for n in due:   # one field call per shared picture and scenario
            claim = n.claim_tick()
            if claim is not None:
                key = n.tick_key() if self.defer else (id(n),)
                groups.setdefault(key, []).append((n, *claim))
        for group in groups.values():
            try:
                self._run_group(group)
            except Exception as err:   # never let one batch stop the loop; its nodes send nothing this tick
                log.error("batched tick failed: %r", err)
                for n, _, _ in group:
                    n.count_drop("error")

    def _run_group(self, group: list[tuple[Tickable, OwnState, float]]) -> None:
        t0 = time.perf_counter()
        node0 = group[0][0]
        # the neighbours and threats at the newest autopilot time of the batch (the vehicles of one
        # emulator or one swarm share it; a row whose LOCAL_POSITION_NED is older sees them as they are now)
        now = max(st.t_s for _, st, _ in group)
        snap = node0.traffic.snapshot(now, node0.extrapolate)
        view = NeighbourView(snap)
        goals = [n.goal_for(st, view) for n, st, _ in group]
        rows = list(range(len(group)))
        res = self._compute(group, rows, goals, node0.setup, snap)
        if res is None:          # a bad input row: tick the others one by one, drop the bad one
            for i in rows:
                res1 = self._compute(group, [i], goals, node0.setup, snap)
                if res1 is None:
                    group[i][0].count_drop("bad_tick_input")
                else:
                    self._apply(group, [i], goals, res1, t0)
            return
        self._apply(group, rows, goals, res, t0)

    @staticmethod
    def _compute(group: list, rows: list[int], goals: list, setup: TickSetup, snap: SwarmSnapshot) -> TickResult | None:
        if len(rows) == 1:       # one node per process: no stacking
            n, st, _ = group[rows[0]]
            ids, pos, vel = np.array([n.sysid]), st.pos_ned_m.reshape(1, 3), st.vel_ned_mps.reshape(1, 3)
            goal = np.asarray(goals[rows[0]], dtype=float).reshape(1, 3)
        else:
            ids = np.array([group[i][0].sysid for i in rows])
            pos = np.array([group[i][1].pos_ned_m for i in rows], dtype=float)
            vel = np.array([group[i][1].vel_ned_mps for i in rows], dtype=float)
            goal = np.array([goals[i] for i in rows], dtype=float)
        ref = dt = navs = None
        if setup.safe:
            refs = [group[i][0].reference(group[i][1]) for i in rows]
            ref = np.array([r for r, _ in refs], dtype=float).reshape(-1, 3)
            dt = np.array([d for _, d in refs], dtype=float)
            navs = [getattr(group[i][0].setup, "navigation", None) for i in rows]   # each row its own goals
        try:
            res = compute(ids, pos, vel, goal, setup, snap, ref, dt, navs)
            holding = np.array([getattr(group[i][0], "holding_stale", False) for i in rows], dtype=bool)
            return hold_for_stale(res, ids, pos, vel, setup, snap, holding, ref, dt)
        except ValueError:
            return None

    def _apply(self, group: list, rows: list[int], goals: list, res: TickResult, t0: float) -> None:
        vel = res.vel_target_ned_mps
        # every setpoint leaves before any bookkeeping or logging
        sent = [group[i][0].send_setpoint(group[i][1], res.accel_ned_mps2[k], None if vel is None else vel[k],
                                          group[i][2])
                for k, i in enumerate(rows)]
        dt = time.perf_counter() - t0
        self.batches += 1
        self.rows += len(rows)
        for k, i in enumerate(rows):
            n, st, _ = group[i]
            n.after_tick(st, goals[i], res, k, sent[k], dt)

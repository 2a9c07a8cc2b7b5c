"""The guidance node: wires link, protocol, world picture, mission, tick and vehicle manager (asyncio).

Hot path: the link drains every datagram readable on its socket and hands over each decoded message;
the protocol turns it into an event; an own LOCAL_POSITION_NED updates the own state in the swarm frame and
registers the node with the batcher. At the end of that event-loop iteration the node ticks once, from the
newest own state (older, superseded states are counted, never answered): mission goal -> field tick
(neighbours and threats of the shared picture) -> geofence -> one SET_POSITION_TARGET_LOCAL_NED (the field's
velocity through the stopping-distance barrier by default, or the acceleration: ``guidance.setpoint``;
MAV_FRAME_LOCAL_NED, yaw ignored) -> log. A state that queued for more than ``MAX_STATE_DELAY_T`` periods
T (the autopilot clock's estimate, ``world.AutopilotClock.delay_of``) gets no setpoint: counted, logged once
per episode. Ticks run only on new own telemetry, at most one per 0.75 T of autopilot time; there is no
timer that re-sends a setpoint, so if this process dies or stalls the autopilot's own failsafe fires.

Around it: the companion HEARTBEAT (1 Hz), a watchdog (telemetry stale after ``telemetry_timeout_s``
autopilot seconds: nothing but the heartbeat and the requests for the missing telemetry is sent until it
returns; stale neighbours and threats dropped), the vehicle manager's command sequence, the formation
command (``protocol``), and the statistics (``stats``; the last line is logged at close).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from ..frames import GeoOrigin
from ..navigation import GoalNavigation
from ..scenario import Scenario
from . import protocol as pr
from .autopilot_limits import AutopilotLimits
from .autopilot_setup import AutopilotRequests, decide_limits
from .commands import Commander
from .config import GuidanceSection, NodeSettings
from .debug_vectors import DebugVectors
from .flavours import REGISTRY
from .link import Link, mavlink
from .mission import Mission
from .node_log import NodeLog
from .protocol import MAV_CMD_USER_1, formation_crc
from .stats import TickStats
from .tick import (
    NeighbourView,
    TickBatcher,
    TickResult,
    node_goals,
    node_navigation,
    slots_inside_margin,
    tick_setup,
)
from .vehicle import VehicleManager, decode_heartbeat
from .world import OwnPicture, OwnState, SwarmFrame, SwarmRole, Traffic

SEVERITY = {"takeover": 4, "failsafe": 4, "stale": 4, "error": 3, "command": 5, "stop": 4}
STATUSTEXT_KINDS = frozenset({"takeover", "failsafe", "stale", "resume", "control", "command", "mission",
                              "formation", "takeoff", "error", "waiting", "stop"})
MAX_STATE_DELAY_T = 3.0   # own state that queued longer than this many periods T gets no setpoint

log = logging.getLogger("apf_guidance.node")


class GuidanceNode:
    """One vehicle's guidance. ``traffic`` may be shared by the nodes of one process: ``traffic_owner``
    nodes feed it with every neighbour and threat they hear; ``traffic_sources`` limits a non-owner to
    the neighbours of those sysids (``world.SwarmRole``). ``log_writer`` is a RunLogWriter or None.
    ``shared_navigation``: a geodesic field that holds this node's goals among others' (one per process);
    None: the node builds its own."""

    def __init__(self, settings: NodeSettings, scenario: Scenario, cfg: GuidanceSection, link: Link,
                 traffic: Traffic | None = None, traffic_owner: bool = True,
                 traffic_sources: frozenset[int] = frozenset(), log_writer: Any = None,
                 wall: Callable[[], float] = time.perf_counter, batcher: TickBatcher | None = None,
                 shared_navigation: GoalNavigation | None = None) -> None:
        self.settings, self.scenario, self.cfg, self.link = settings, scenario, cfg, link
        self.sysid = settings.sysid
        self.params = scenario.params
        self.wall = wall
        home = GeoOrigin(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_msl_m)
        frame = traffic.frame if traffic is not None else SwarmFrame(home)
        self.own = OwnPicture(frame)
        self.traffic = traffic or Traffic(frame, cfg.neighbour_timeout_s, cfg.threat_timeout_s,
                                          {th.name: th.radius_m for th in scenario.threats}, cfg.threat_radius_m,
                                          frozenset(scenario.sysids))
        self.role = SwarmRole(traffic_owner, traffic_sources)
        self.decoder = pr.Decoder(self.sysid, settings.compid, self.role.hears, frozenset(scenario.sysids))
        self.encoder = pr.Encoder(link.mav, self.sysid)
        self.mission = Mission(scenario, self.sysid, settings.takeoff_alt_m, cfg.start_tolerance_m,
                               cfg.start_timeout_s)
        self.takeoff_alt_m = float(-self.mission.takeoff_point[2])
        self.vehicle = VehicleManager(settings.arm, self.takeoff_alt_m, cfg.offboard_warmup_s,
                                      cfg.takeoff_reached_fraction, self.report)
        self.commander = Commander(self._send_command, self._wait_fresh, self.report, cfg.command_timeout_s,
                                   cfg.command_retries)
        self._went_stale = asyncio.Event()   # set by the watchdog when the own telemetry goes stale
        self.requests = AutopilotRequests(self.sysid, cfg, self.params.dt_s, self.commander, self.encoder,
                                          link.send, self.report, lambda: self.stale,
                                          lambda: self.own.origin is not None, self._went_stale)
        self.log_writer = log_writer
        self.log = NodeLog(log_writer, self.sysid, self.count_drop)
        self.stats = TickStats()
        self.dropped: dict[str, int] = {}
        self.events: list[tuple[float, str, str]] = []
        self.stale = True                # no telemetry yet counts as stale for commands
        self.refused: str | None = None  # why the node will not command this vehicle (its limits), or None
        self.limits: AutopilotLimits | None = None
        self.limits_known = not cfg.read_autopilot_limits   # no setpoint before the flight limits are set
        self.barrier_cuts = 0            # ticks whose velocity target the stopping-distance barrier cut
        self.extrapolate = cfg.extrapolate
        self.holding_stale = False       # braking/holding for a stale formation neighbour (tick.hold_for_stale)
        self._hold_since: float | None = None
        self._hold_last_t = 0.0
        # method: safe: the geodesic field of this node's own goals, built here, before anything flies (or the
        # field a many-node process built for all its nodes' goals)
        if shared_navigation is None:
            self.navigation = node_navigation(self.params, scenario, self.mission.index, self.mission.takeoff_point)
        else:
            own = node_goals(scenario, self.mission.index, self.mission.takeoff_point)
            if (shared_navigation.index_of(own) < 0).any():
                raise ValueError(f"sysid {self.sysid}: the shared navigation field lacks some of its goals")
            self.navigation = shared_navigation
        self.setup = tick_setup(self.params, self.scenario, self.cfg, self.limits, self.navigation)
        for text in slots_inside_margin(scenario, self.mission.index, self.setup.safety):
            log.warning("sysid %d: %s", self.sysid, text)
            self.report("geometry", text)
        self._handlers: dict[type, Callable[[Any, float, Any], None]] = {
            pr.OwnPosition: self._on_own_position, pr.NeighbourPosition: self._on_neighbour,
            pr.ThreatReport: self._on_threat, pr.AutopilotHeartbeat: self._on_heartbeat,
            pr.PeerStep: self._on_peer_step, pr.Origin: self._on_origin, pr.Ack: self._on_ack,
            pr.FormationCommand: self._on_formation, pr.ParamValue: self._on_param,
            pr.Dropped: lambda ev, wall, addr: self.count_drop(ev.reason)}
        self._pending: tuple[OwnState, float, float] | None = None   # newest unticked state, arrival wall, delay
        self._ref_vel: np.ndarray | None = None   # method: safe: the velocity target last sent ...
        self._ref_t = 0.0                          # ... and its autopilot time
        self._refusing = False           # an episode of too-old own state is under way (logged once)
        self._max_delay_s = MAX_STATE_DELAY_T * self.params.dt_s
        self._was_fresh = False
        self._last_tick_t: float | None = None
        self._last_sp_t: float | None = None
        self._stream_since: float | None = None
        self._resumed = False
        self._gap_since_hb = True        # the setpoint stream had a gap since the last vehicle HEARTBEAT
        self._max_gap_s = 0.0            # the longest silence of the setpoint stream since that HEARTBEAT
        self._tasks: list[asyncio.Task] = []
        self._closed = False
        self._braked = False
        self._tick_threshold_s = 0.75 * self.params.dt_s
        self.batcher = batcher or TickBatcher(defer=False)
        # state logged every log_every-th tick, and the periodic work (heartbeat, 1 Hz statistics) offset by
        # a fraction of a period: the phases differ by sysid, so the nodes of one process spread their work
        self._log_count = self.sysid % cfg.log_every
        self._phase = (self.sysid % 50) / 50.0
        # the command's attraction/repulsion/safety parts for the ground station (DEBUG_VECT), None: off
        self.debug_vectors = (DebugVectors(link.mav, link.send_many, self.params.mass_kg, settings.debug_vect_hz,
                                           self.sysid) if settings.debug_vect_hz > 0 else None)

    # ------------------------------------------------------------------------------------- reporting
    def now_s(self) -> float | None:
        return self.own.clock.now(self.wall())

    def report(self, kind: str, text: str) -> None:
        """An event: the node's log, the MCAP /events channel and (for the important ones) STATUSTEXT."""
        now = self.now_s() or 0.0
        self.events.append((now, kind, text))
        log.info("sysid %d: %s: %s", self.sysid, kind, text)
        self.log.event(now, kind, text)
        if self.settings.statustext and kind in STATUSTEXT_KINDS:
            severity = SEVERITY.get(kind, 6)
            if self.stale and self.own.state is not None and severity > 4:
                return   # while stale only the heartbeat (and warnings) leave
            try:
                self.link.send(self.encoder.statustext(severity, f"APF{self.sysid} {text}"))
            except Exception:
                self.count_drop("send_error")

    def count_drop(self, why: str) -> None:
        self.dropped[why] = self.dropped.get(why, 0) + 1

    # ------------------------------------------------------------------------------------- receive
    def on_message(self, msg: Any, wall: float, addr: Any = None) -> None:
        """Every decoded message; never raises (bad input is dropped and counted)."""
        try:
            ev = self.decoder.decode(msg)
            if ev is not None:
                self._handlers[type(ev)](ev, wall, addr)
        except Exception as err:   # e.g. a field of the wrong type in a hand-made message
            self.count_drop("error")
            log.debug("sysid %d: dropped %s: %r", self.sysid, msg.get_type(), err)

    def _on_own_position(self, ev: pr.OwnPosition, wall: float, addr: Any) -> None:
        st = self.own.update(ev.time_boot_ms, ev.x_m, ev.y_m, ev.z_m, ev.vx_mps, ev.vy_mps, ev.vz_mps, wall)
        if self.own.clock.wall_s == wall and self.stale:      # accepted into the clock: telemetry is alive
            self.stale = False
            if self._was_fresh:
                self.report("resume", "telemetry back: commanding again")
            self._was_fresh = True
        if st is None:
            self.count_drop("no_origin" if self.own.origin is None else "bad_local_position")
            return
        last = self._last_tick_t
        if last is not None and st.t_s - last < self._tick_threshold_s:
            return                       # at most one tick per period
        if self._pending is not None:
            self.stats.superseded += 1   # a newer state arrived before the tick: the older is not answered
        clock = self.own.clock     # an unsettled clock's delay is not evidence (newest-wins still holds)
        self._pending = (st, wall, clock.delay_s if clock.settled else 0.0)
        self.batcher.submit(self)

    def _on_neighbour(self, ev: pr.NeighbourPosition, wall: float, addr: Any) -> None:
        now = self.own.clock.now(wall)
        if now is None:
            self.count_drop("neighbour_before_own_time")
        elif not self.traffic.update_neighbour(ev.sysid, ev.lat_e7, ev.lon_e7, ev.alt_mm, ev.vx_cms, ev.vy_cms,
                                               ev.vz_cms, now):
            self.count_drop("bad_neighbour")

    def _on_threat(self, ev: pr.ThreatReport, wall: float, addr: Any) -> None:
        now = self.own.clock.now(wall)
        if now is None:
            self.count_drop("threat_before_own_time")
        elif not self.traffic.update_threat(ev.icao, ev.callsign, ev.lat_e7, ev.lon_e7, ev.alt_mm, ev.heading_cdeg,
                                            ev.hor_vel_cms, ev.ver_vel_cms, ev.flags, now):
            self.count_drop("bad_threat")

    def _on_heartbeat(self, ev: pr.AutopilotHeartbeat, wall: float, addr: Any) -> None:
        st = decode_heartbeat(ev.autopilot, ev.base_mode, ev.custom_mode, ev.system_status, self.settings.flavor)
        if st is None:
            self.count_drop("unknown_autopilot")
            return
        # a mode change is the autopilot's own failsafe (the node may take the vehicle back) only if the
        # node's silence since the last heartbeat was long enough to trigger one on this firmware; any other
        # mode change is a pilot's or a ground station's, and is never fought
        self.vehicle.on_status(st, not self._failsafe_possible(st))
        self._gap_since_hb = False
        self._max_gap_s = 0.0

    def _failsafe_possible(self, st: Any) -> bool:
        """Whether the setpoint stream was silent, since the previous heartbeat, for at least the autopilot's
        setpoint timeout, on a firmware whose timeout leaves OFFBOARD/GUIDED (PX4's COM_OF_LOSS_T)."""
        if not st.flavor.leaves_mode_on_timeout:
            return False
        now = self.now_s()
        if self._last_sp_t is None or now is None:
            return True           # never streamed (or no clock yet): the node cannot have been overruled
        silence = max(self._max_gap_s, now - self._last_sp_t)
        return silence >= (self.limits.timeout_s if self.limits is not None else 0.0)

    def _on_peer_step(self, ev: pr.PeerStep, wall: float, addr: Any) -> None:
        if self.mission.follow(ev.step, ev.sysid):
            self._flush_mission_events()

    def _on_origin(self, ev: pr.Origin, wall: float, addr: Any) -> None:
        prev = self.own.origin
        if self.own.set_origin(ev.lat_e7, ev.lon_e7, ev.alt_mm) and prev != self.own.origin:
            o = self.own.origin
            self.report("origin", f"EKF origin {o.lat_deg:.7f} {o.lon_deg:.7f} {o.alt_m:.2f} m")

    def _on_ack(self, ev: pr.Ack, wall: float, addr: Any) -> None:
        self.commander.on_ack(ev.command, ev.result)

    def _on_param(self, ev: pr.ParamValue, wall: float, addr: Any) -> None:
        self.requests.on_param(ev.name, ev.value)

    def _on_formation(self, ev: pr.FormationCommand, wall: float, addr: Any) -> None:
        ok = self.mission.command_by_index(ev.param1, ev.param2, formation_crc)
        if ok:
            self._flush_mission_events()
        else:
            self.report("formation", f"formation command rejected (index {ev.param1:g})")
        ack = self.encoder.ack(MAV_CMD_USER_1, ok, ev.src_system, ev.src_component)
        self.link.send_to(ack, addr) if addr is not None else self.link.send(ack)

    # ------------------------------------------------------------------------------------- the tick
    def commanding(self) -> bool:
        """A setpoint left from fresh telemetry within the telemetry timeout."""
        now = self.now_s()
        return (not self.stale and self._last_sp_t is not None and now is not None
                and now - self._last_sp_t <= self.cfg.telemetry_timeout_s)

    def tick_key(self) -> tuple:
        """Nodes with equal keys tick in one field call (same picture, scenario, config and limits)."""
        return (id(self.traffic), id(self.scenario), id(self.cfg), self.params)

    def claim_tick(self) -> tuple[OwnState, float] | None:
        """The newest own state to tick now and its arrival wall time; None (counted) if it queued too long."""
        if self._pending is None:
            return None
        st, wall_rx, delay = self._pending      # the tick runs in the iteration that drained the socket
        self._pending = None
        if delay > self._max_delay_s:
            self.stats.stale_refused += 1
            if not self._refusing:
                self._refusing = True
                text = (f"own state {1e3 * delay:.0f} ms old on arrival (> {MAX_STATE_DELAY_T:g} T): "
                        f"no setpoint until it is fresh")
                log.warning("sysid %d: %s", self.sysid, text)
                self.report("stale", text)
            return None
        self._refusing = False
        self._last_tick_t = st.t_s
        return st, wall_rx

    def goal_for(self, st: OwnState, view: NeighbourView) -> np.ndarray:
        """The tick's first step: mission phase and schedule at the tick's instant -> this vehicle's goal."""
        vs = self.vehicle.status
        if not self._resumed and vs is not None:
            self._resumed = True
            if vs.armed and -st.local_ned_m[2] > 1.0:
                self.mission.resume(st.t_s, view)
        goal = self.mission.update(st.t_s, st.pos_ned_m, view)
        if self.mission.events:
            self._flush_mission_events()
        return goal

    def _may_send_setpoints(self) -> bool:
        """The autopilot's limits are known and allow flying, and the vehicle manager allows setpoints now."""
        return self.limits_known and self.refused is None and self.vehicle.setpoints_allowed()

    def send_setpoint(self, st: OwnState, acc: np.ndarray, vel: np.ndarray | None, wall_rx: float) -> bool:
        """The setpoint of this tick, if the vehicle manager allows one now; True if it left."""
        if not self._may_send_setpoints():
            return False
        self.link.send(self.encoder.setpoint(st.t_s, self.cfg.setpoint, vel, acc))
        self.stats.latency_s.append(self.wall() - wall_rx)
        return True

    def reference(self, st: OwnState) -> tuple[np.ndarray, float]:
        """method: safe: the velocity target last sent and the autopilot seconds since (NaN: none, so the
        reference starts from the vehicle's own velocity)."""
        if self._ref_vel is None:
            return np.full(3, np.nan), 0.0
        return self._ref_vel, st.t_s - self._ref_t

    def after_tick(self, st: OwnState, goal: np.ndarray, res: TickResult, row: int, sent: bool,
                   compute_s: float) -> None:
        """Bookkeeping after the setpoint left: stream continuity, statistics, the (decimated) state log."""
        now = st.t_s
        if res.barrier_cut[row]:
            self.barrier_cuts += 1
        if res.safety_infeasible is not None and res.safety_infeasible[row]:
            self.stats.safety_infeasible += 1
        self._track_stale_hold(now, res, row)
        # the reference of method: safe lives only while the stream does
        vt = res.vel_target_ned_mps
        self._ref_vel, self._ref_t = (vt[row].copy(), now) if (sent and vt is not None) else (None, now)
        if sent:
            self.stats.setpoints += 1
            last = self._last_sp_t
            if last is None or now - last > 3.0 * self.params.dt_s:
                self._stream_since = now
                if last is None or now - last > self.cfg.telemetry_timeout_s:
                    self._gap_since_hb = True
            else:
                self.stats.max_gap_s = max(self.stats.max_gap_s, now - last)
            if last is not None:
                self._max_gap_s = max(self._max_gap_s, now - last)
            self._last_sp_t = now
            if self.debug_vectors is not None:
                self.debug_vectors.after_tick(now, res, row)
        else:
            self._stream_since = None
        self.stats.ticks += 1
        self.stats.compute_s.append(compute_s)
        if self.log_writer is not None:
            self._log_count += 1
            if self._log_count >= self.cfg.log_every:
                self._log_count = 0
                self.log.tick(st, goal, res, row, sent)

    def _track_stale_hold(self, now: float, res: TickResult, row: int) -> None:
        """The hold for stale neighbours: counted (stats) and one log line where it starts and ends."""
        ids = res.stale_ids
        self.stats.neighbours_stale = 0 if ids is None or not ids.size else int(np.count_nonzero(ids != self.sysid))
        hold = res.stale_hold is not None and bool(res.stale_hold[row])
        if self.holding_stale:
            self.stats.hold_stale_s += max(0.0, now - self._hold_last_t)
        self._hold_last_t = now
        if hold and not self.holding_stale:
            near = ids[res.stale_near[row]]
            self.stats.stale_holds += 1
            self._hold_since = now
            self.report("stale", f"neighbour(s) {', '.join(str(int(s)) for s in near)} not heard for "
                                 f">{self.cfg.neighbour_timeout_s:g} s and within reach: braking to hold")
        elif self.holding_stale and not hold:
            held = now - (self._hold_since if self._hold_since is not None else now)
            self.report("resume", f"neighbours heard again (or out of reach) after {held:.1f} s: flying on")
        self.holding_stale = hold

    def _flush_mission_events(self) -> None:
        events, self.mission.events = self.mission.events, []
        for text in events:
            self.report("mission" if "mission" in text or "resumed" in text else "formation", text)

    # ------------------------------------------------------------------------------------- commands
    def _send_command(self, command_id: int, confirmation: int, p: tuple[float, ...]) -> None:
        self.link.send(self.encoder.command(command_id, confirmation, p))

    async def _wait_fresh(self) -> None:
        while self.stale:
            await asyncio.sleep(0.02)

    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float | None = None) -> bool:
        t_end = None if timeout_s is None else time.monotonic() + timeout_s
        while not predicate():
            if t_end is not None and time.monotonic() > t_end:
                return False
            await asyncio.sleep(0.02)
        return True

    async def command(self, name: str, command_id: int, *params: float) -> int | None:
        return await self.commander.command(name, command_id, *params)

    def streaming_s(self) -> float:
        now = self.now_s()
        if self._stream_since is None or now is None or self._last_sp_t is None:
            return 0.0
        if now - self._last_sp_t > 3.0 * self.params.dt_s + 0.1:
            return 0.0
        return now - self._stream_since

    def altitude_m(self) -> float | None:
        st = self.own.state
        return None if st is None else float(-st.local_ned_m[2])

    def fresh(self) -> bool:
        return not self.stale

    # ------------------------------------------------------------------------------------- tasks
    async def _heartbeat_loop(self) -> None:
        await asyncio.sleep(self.cfg.heartbeat_period_s * self._phase)
        while True:
            self.link.send(self.encoder.heartbeat(self.vehicle.in_control, self.mission.step))
            await asyncio.sleep(self.cfg.heartbeat_period_s)

    async def _watchdog(self) -> None:
        period = min(0.05, self.cfg.telemetry_timeout_s / 5)
        # phased: all at once, 100 summaries stalled the event loop ~0.1 s every second
        next_stats = time.monotonic() + 1.0 + self._phase
        while True:
            await asyncio.sleep(period)
            wall = self.wall()
            if not self.stale and self.own.age_s(wall) > self.cfg.telemetry_timeout_s:
                self.stale = True
                self._went_stale.set()
                self._gap_since_hb = True
                self.report("stale", f"telemetry stale >{self.cfg.telemetry_timeout_s:g}s: not commanding")
            now = self.own.clock.now(wall)
            if now is not None and self.role.owner:
                for kind, tr in self.traffic.prune(now):
                    self.report("drop", f"{kind} {tr.name or tr.key} lost (no update for {now - tr.t_s:.1f} s)")
            if time.monotonic() >= next_stats:
                next_stats += 1.0
                self.log.stats(now, self)

    async def _setup(self) -> None:
        """First ask for what the node needs (never held behind staleness); then read the autopilot's limits
        and fly inside them."""
        await self.wait_for(lambda: self.vehicle.status is not None)
        self._tasks.append(asyncio.create_task(self.requests.keep_streams()))
        if not self.cfg.read_autopilot_limits:
            return
        flavour = self.vehicle.flavor or REGISTRY[mavlink.MAV_AUTOPILOT_PX4]
        values, missing = await self.requests.read_limits(flavour)
        p = self.scenario.params
        fl = decide_limits(flavour, values, missing, self.cfg, p.a_max_mps2, p.v_max_mps, p.rho0_m, p.body_size_m)
        self.limits = fl.limits
        if (fl.a_max_mps2, fl.v_max_mps) != (p.a_max_mps2, p.v_max_mps):
            self.params = p.with_(a_max_mps2=fl.a_max_mps2, v_max_mps=fl.v_max_mps)
        self.setup = tick_setup(self.params, self.scenario, self.cfg, self.limits, self.navigation)
        log.warning("sysid %d: %s", self.sysid, fl.text)
        self.report("limits", fl.text)
        self.limits_known = True
        if fl.refused is not None:
            self.refused = fl.refused
            log.error("sysid %d: %s", self.sysid, self.refused)
            self.report("error", self.refused)

    async def _run_vehicle(self) -> None:
        await self._setup()
        if self.refused is None:
            await self.vehicle.run(self)

    async def start(self) -> None:
        await self.link.start(self.on_message)
        self._tasks = [asyncio.create_task(c) for c in (self._heartbeat_loop(), self._watchdog(), self._run_vehicle())]

    async def run(self) -> None:
        """Start and run until cancelled."""
        await self.start()
        try:
            await asyncio.gather(*self._tasks)
        finally:
            await self.close()

    def brake_to_hover(self) -> bool:
        """A clean stop (SIGTERM, SIGINT, ``--duration``) while this node commands the vehicle: one velocity
        setpoint of zero (NED), so the autopilot brakes at its own limits at once instead of flying the last
        target until its setpoint-loss failsafe (COM_OF_LOSS_T, GUID_TIMEOUT) fires, which then holds it
        there. Only from fresh telemetry, only in control (never after a pilot took over, never during
        ArduCopter's own take-off climb); True if it left. Once per node."""
        if self._braked:
            return False
        self._braked = True
        st = self.own.state
        if st is None or not self.commanding() or not self.vehicle.in_control or not self._may_send_setpoints():
            return False
        try:
            self.link.send(self.encoder.setpoint(st.t_s, "velocity", (0.0, 0.0, 0.0), None))
        except Exception:
            self.count_drop("send_error")
            return False
        self.report("stop", "guidance stopping: braking to a hover (the autopilot's setpoint-loss failsafe follows)")
        return True

    async def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.brake_to_hover()
        pending = set(self._tasks)
        while pending:
            # cancelled again until done: Python 3.11's asyncio.wait_for can drop a cancel that arrives as
            # the awaited future completes (a COMMAND_ACK at the stop), and the close then hung for ever
            for t in pending:
                t.cancel()
            _, pending = await asyncio.wait(pending, timeout=0.5)
        for t in self._tasks:       # their exceptions retrieved, as gather(return_exceptions=True) did
            if not t.cancelled():
                t.exception()
        self.log.stats(self.now_s(), self)
        rejected = getattr(self.link, "signing_rejected", lambda: None)()
        extra = None if rejected is None else {"signing_rejected": rejected}
        log.warning(self.stats.line(self.sysid, extra))      # the run's final numbers, one parseable line
        self.link.close()


__all__ = ["MAV_CMD_USER_1", "GuidanceNode", "TickBatcher", "formation_crc", "mavlink"]

"""The emulator engine: N vehicles in one process, each a flavour state machine over the shared physics,
with its own UDP socket, streams and services, stepped at a fixed rate in (scaled) real time.

Frames: the physics and ground truth use the *shared* frame, local NED (z down) about the scenario home.
Each vehicle reports and takes LOCAL_POSITION_NED / SET_POSITION_TARGET_LOCAL_NED in its own EKF frame,
whose origin GPS_GLOBAL_ORIGIN reports (``origins: shared``: the home; ``per-vehicle``: the vehicle's
launch point). The two differ by a constant offset (parallel axes; see apf_guidance/frames.py).

Endpoint contract (see docs/emulator.md): vehicle S owns one UDP socket on 127.0.0.1 and sends all its
traffic from it to 127.0.0.1:(base_port + S) (its guidance node) and to 127.0.0.1:gcs_port (default
base_port, the ground station); it obeys what comes back from those two addresses on that socket.

Rooms: swarm.py (physics state and step), telemetry.py (what is sent), streams.py (when), intake.py
(what is received, once per step, newest setpoint wins), commands.py / services.py / setpoints.py (the
handlers), routing.py (peers, addressing, relay), flavours.py (PX4, ArduPilot), realtime.py (lag and the
stats file). This module keeps the vehicles, the step with its periodic work, and the run loop.
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import sys
import threading
import time
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from apf_guidance.frames import GeoOrigin, ned_to_geodetic
from apf_guidance.obstacles import ObstacleSet, Spheres
from apf_guidance.scenario import Scenario

from . import flavours, streams, telemetry
from .autopilot import FAILED, SEV_WARNING, Autopilot, VehicleView
from .config import EmulatorConfig
from .intake import Intake
from .network import (
    HOST,
    Decoder,
    DelayLine,
    LinkFaults,
    VehicleEndpoint,
    load_signing_key,
    new_encoder,
    open_endpoint,
)
from .realtime import DEFAULT_LAG_BOUND_S, RealTime, percentiles_ms, write_json_atomic
from .routing import PEER_GCS, PEER_GUIDANCE, Router
from .streams import Streams
from .swarm import Swarm
from .threats import ThreatField
from .truth import TruthMonitor

log = logging.getLogger("sim_autopilot")

HEARTBEAT = telemetry.M.MAVLINK_MSG_ID_HEARTBEAT
FLAVOR_TICK_HZ = 50.0
MAX_BATCH_STEPS = 20  # physics steps run back to back before the loop yields (each step reads the sockets)
STATS_FILE_WALL_S = 1.0  # the stats file is rewritten at least this often (wall seconds)


@dataclass
class Vehicle:
    """Everything the engine keeps per vehicle (index ``i`` into the physics arrays)."""

    i: int
    sysid: int
    ap: Autopilot
    offset_ned_m: np.ndarray  # EKF origin in the shared frame
    origin: GeoOrigin  # EKF origin, geodetic
    enc: list  # encoders per peer (guidance, gcs)
    enc_relay: object
    decoder: Decoder
    peers: list  # addresses per peer
    streams: list  # per peer: {msgid: interval_steps}
    gen: list  # per peer: {msgid: generation}
    stats: Counter = field(default_factory=Counter)
    endpoint: VehicleEndpoint | None = None
    applied_target: object = None
    last_setpoint: dict | None = None
    last_warn_s: float = -math.inf
    rx_dropped: int = 0
    seen: dict = field(default_factory=dict)  # duplicate filter: raw packet -> emulator time (routing.py)


class Emulator:
    """N vehicles in one process. ``await run()`` (real time) or ``open()`` + ``step(n)`` (driven by a test);
    ``stop()`` from the loop; ``EmulatorThread`` for tests."""

    def __init__(self, cfg: EmulatorConfig, scenario: Scenario | None = None, n: int | None = None) -> None:
        self.cfg = cfg
        self.scenario = scenario
        if scenario is not None:
            sysids = list(scenario.sysids)
            starts = np.array(scenario.starts_ned_m, dtype=float).reshape(-1, 3)
            self.home = GeoOrigin(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_msl_m)
            params = scenario.params
            obstacles, geofence = scenario.obstacles, scenario.geofence
            threats, body_m, dt_threat = scenario.threats, params.body_size_m, params.dt_s
            a_max, v_max = params.a_max_mps2, params.v_max_mps
            lag_bound_s = 2.0 * params.dt_s  # 2 guidance periods
        else:
            from apf_guidance.formations import grid_slots
            from apf_guidance.params import ApfParams
            from apf_guidance.scenario import HomeModel

            n = n or 1
            sysids = list(range(1, n + 1))
            starts = grid_slots(n, np.zeros(3), cfg.grid_spacing_m, None)
            h = HomeModel()
            self.home = GeoOrigin(h.lat_deg, h.lon_deg, h.alt_msl_m)
            p = ApfParams()
            obstacles, geofence, threats, body_m, dt_threat = ObstacleSet(), None, (), p.body_size_m, p.dt_s
            a_max, v_max = p.a_max_mps2, p.v_max_mps
            lag_bound_s = DEFAULT_LAG_BOUND_S
        if max(sysids) + cfg.base_port > 65535:
            raise ValueError("base_port + largest sysid exceeds 65535")
        self.flavour = flavours.by_name(cfg.flavor)
        self.a_max = cfg.a_max_mps2 or a_max
        self.v_max = cfg.v_max_mps or v_max
        self.n = len(sysids)
        self.dt_s = 1.0 / cfg.physics_rate_hz
        self.rng = np.random.default_rng(cfg.seed)
        self.pyrng = random.Random(cfg.seed)
        self.swarm = Swarm(starts, self.dt_s, self.a_max, self.v_max,
                           self.flavour.airframe if cfg.response == "airframe" else None,
                           cfg.wind_accel_ned_mps2, cfg.gust_sigma_mps2, self.rng)
        self.key = load_signing_key(cfg.signing_key_file) if cfg.signing_key_file else None
        self.threats = ThreatField(tuple(threats), dt_threat, self.home)
        self.truth = TruthMonitor(tuple(sysids), body_m, obstacles, geofence)
        self.events: list[tuple[float, int, str, str]] = []
        # simulated time from a setpoint's time_boot_ms to its arrival, whole run, 1 ms bins (setpoints.py)
        self.setpoint_age_hist = np.zeros(10001, dtype=np.int64)
        self.realtime = RealTime(lag_bound_s=lag_bound_s)
        self.stats_file: str | None = None
        self.steps = 0
        self.t_s = 0.0
        self._stop = False
        self._geo_step = -1
        self._geo = None
        self._home_geo: dict = {}    # vehicle index -> (home key, its geodetic position): telemetry.home_position
        self.ready = threading.Event()
        self.stepped = threading.Condition()  # notified after every batch of physics steps (testing.py)
        self.loop: asyncio.AbstractEventLoop | None = None
        self.writer = None
        self.stats = Counter()
        self.router = Router(self)
        self.intake = Intake(self)
        self.streams = Streams(self)
        self.delay = DelayLine()
        self.by_sysid: dict[int, Vehicle] = {}
        self.vehicles: list[Vehicle] = []
        gcs = (HOST, cfg.gcs)
        for i, s in enumerate(sysids):
            home = self.pos[i].copy()
            offset = home.copy() if cfg.origins == "per-vehicle" else np.zeros(3)
            lat, lon, alt = ned_to_geodetic(offset, self.home)
            ap = self.flavour(s, a_max_mps2=self.a_max, v_max_mps=self.v_max, home_alt_msl_m=float(alt),
                              failsafe_action=cfg.failsafe_action)
            ap.home_ned_m = home - offset
            v = Vehicle(i, s, ap, offset, GeoOrigin(float(lat), float(lon), float(alt)),
                        [new_encoder(s, 1, self.key, 0), new_encoder(s, 1, self.key, 1)], new_encoder(s, 1, self.key, 2),
                        None, [(HOST, cfg.base_port + s), gcs], [{}, {}], [{}, {}])
            v.decoder = Decoder(v.stats, self.key)
            self.vehicles.append(v)
            self.by_sysid[s] = v
        # every vehicle's EKF origin in the shared frame, stacked for the telemetry built for all at once
        self.offsets_ned_m = np.array([v.offset_ned_m for v in self.vehicles], dtype=float).reshape(-1, 3)

    # ================================================================== state (the physics arrays)
    @property
    def pos(self) -> np.ndarray:
        return self.swarm.pos

    @property
    def vel(self) -> np.ndarray:
        return self.swarm.vel

    @property
    def acc(self) -> np.ndarray:
        return self.swarm.acc

    @property
    def yaw(self) -> np.ndarray:
        return self.swarm.yaw

    @property
    def time_boot_ms(self) -> int:
        return int(round(self.t_s * 1000)) & 0xFFFFFFFF

    def view(self, v: Vehicle) -> VehicleView:
        i = v.i
        return VehicleView(self.pos[i] - v.offset_ned_m, self.vel[i].copy(), float(self.yaw[i]), self.swarm.on_ground(i))

    def sync(self, v: Vehicle) -> None:
        """Apply the autopilot's current target to the physics, and flush its outbox."""
        ap = v.ap
        if ap.target is not v.applied_target:
            self.swarm.set_target(v.i, ap.target, v.offset_ned_m, ap.armed)
            v.applied_target = ap.target
        self.swarm.set_yaw(v.i, getattr(ap, "yaw_target_rad", math.nan))
        if ap.outbox:
            items, ap.outbox = ap.outbox, []
            for item in items:
                if item[0] == "text":
                    self.router.statustext(v, item[1], item[2])
                else:
                    self.event(v.sysid, item[1], item[2])

    def event(self, sysid: int, kind: str, text: str) -> None:
        self.events.append((self.t_s, sysid, kind, text))
        log.info("t=%.2f sysid %d %s: %s", self.t_s, sysid, kind, text)
        if self.writer is not None:
            self.writer.event(self.t_s, sysid, kind, text)

    def count(self, v: Vehicle, key: str) -> None:
        """Count dropped input; tell the vehicle's links at most every 5 s."""
        v.stats[key] += 1
        self.stats[key] += 1
        if self.t_s - v.last_warn_s >= 5.0:
            v.last_warn_s = self.t_s
            self.router.statustext(v, SEV_WARNING, f"sim: dropped {key} (total {v.stats[key]})")

    def steps_of(self, rate_hz: float) -> int:
        return streams.steps_of(rate_hz, self.dt_s)

    # ================================================================== stepping
    def open(self) -> None:
        """Bind the sockets, start the streams, say hello (a heartbeat on both links right away)."""
        faults = LinkFaults(self.cfg.loss, self.cfg.latency_ms / 1000.0, self.cfg.jitter_ms / 1000.0)
        for v in self.vehicles:
            v.endpoint = open_endpoint(v.i, self.cfg.vehicle_port(v.sysid), faults, self.pyrng, self.delay,
                                       lambda: self.t_s, self.intake.on_late)
            self.intake.register(v)
        self.streams.start()
        for v in self.vehicles:  # MAVLink 2 from the first packet: a heartbeat right away
            self.router.send_message(v, PEER_GUIDANCE, HEARTBEAT)
            self.router.send_message(v, PEER_GCS, HEARTBEAT)
            v.ap.tick(0.0, self.view(v))
            self.sync(v)

    def close(self) -> None:
        for v in self.vehicles:
            if v.endpoint is not None:
                v.endpoint.close()
        self.intake.close()

    def step(self, n_steps: int = 1, process: bool = True) -> None:
        """Run ``n_steps`` physics steps. Each first reads every socket and acts on what arrived (newest
        setpoint wins), then integrates, ticks the autopilots and sends what is due. ``process=False``
        reads and stamps the input but holds it back (tests of the staleness rule)."""
        tick_every = self.steps_of(FLAVOR_TICK_HZ)
        relay_every = self.steps_of(self.cfg.relay_rate_hz)
        threat_every = self.steps_of(self.cfg.threat_rate_hz) if len(self.threats) else 0
        truth_every = self.steps_of(self.cfg.truth_rate_hz)
        stats_every = self.steps_of(1.0 / self.cfg.stats_interval_s) if self.cfg.stats_interval_s > 0 else 0
        for _ in range(n_steps):
            self.delay.release(self.t_s)
            self.intake.pump(process)
            self.swarm.step()
            self.steps += 1
            self.t_s = k_t = self.steps * self.dt_s
            k = self.steps
            if k % tick_every == 0:
                for v in self.vehicles:
                    v.ap.tick(k_t, self.view(v))
                    self.sync(v)
            self.streams.send_due(k)
            if relay_every and k % relay_every == 0 and self.n > 1:
                self.router.relay()
            if threat_every and k % threat_every == 0:
                self.router.publish_threats()
            if k % truth_every == 0:
                self._truth()
            if stats_every and k % stats_every == 0:
                print(self.stats_line(), file=sys.stderr, flush=True)
                self.write_stats_file()
        with self.stepped:
            self.stepped.notify_all()

    advance = step

    def _truth(self) -> None:
        ts = self.threats.states(self.t_s)
        spheres = Spheres(ts.pos_ned_m, ts.radii_m) if len(ts.names) else None
        for inc in self.truth.check(self.t_s, self.pos, spheres):
            self.event(inc.sysid, inc.kind, inc.text())
        if self.writer is not None:
            sysids = [v.sysid for v in self.vehicles]
            self.writer.vehicle_states(self.t_s, sysids, self.pos, self.vel, accel_ned_mps2=self.acc)
            if len(ts.names):
                self.writer.threats(self.t_s, list(ts.names), ts.pos_ned_m, ts.radii_m)
            sps = {str(v.sysid): v.last_setpoint for v in self.vehicles if v.last_setpoint is not None}
            if sps:
                self.writer.json("/emulator/setpoints", self.t_s, sps)
                for v in self.vehicles:
                    v.last_setpoint = None

    # ================================================================== reporting
    def stats_line(self) -> str:
        total = Counter()
        for v in self.vehicles:
            total.update({k: c for k, c in v.stats.items() if not k.startswith(("rx_", "ignored_"))})
        rx = sum(c for v in self.vehicles for k, c in v.stats.items() if k.startswith("rx_"))
        tx = sum(v.endpoint.tx_packets for v in self.vehicles if v.endpoint is not None)
        drops = ", ".join(f"{k} {c}" for k, c in sorted(total.items())) or "none"
        age = ""
        pct = percentiles_ms(self.setpoint_age_hist)
        if pct is not None:
            age = (f" setpoint_age_ms p50={pct[0]:.0f} p99={pct[1]:.0f}"
                   f" max={int(np.flatnonzero(self.setpoint_age_hist)[-1])}")
        lag = f" lag_max_ms={self.realtime.lag_max_s * 1000.0 / self.cfg.speedup:.0f}"
        return (f"sim_autopilot t={self.t_s:.1f}s vehicles={self.n} rx_msgs={rx} tx_datagrams={tx}{age}{lag}"
                f" dropped: {drops}")

    def stats_report(self) -> dict:
        """The stats file's object (realtime.py), for spawn_cluster and other tools."""
        return self.realtime.report(self.t_s, self.setpoint_age_hist)

    def write_stats_file(self) -> None:
        if self.stats_file:
            try:
                write_json_atomic(self.stats_file, self.stats_report())
            except OSError as err:
                log.warning("cannot write %s: %s", self.stats_file, err)

    # ================================================================== running
    def stop(self) -> None:
        self._stop = True

    async def run(self, duration_s: float | None = None) -> None:
        """Serve until ``stop()`` or ``duration_s`` of simulated time, in real time x speedup.

        Behind schedule, it catches up in batches of at most MAX_BATCH_STEPS steps and yields to the event
        loop between them; every step reads the sockets, so no step runs on input older than one step."""
        self.loop = asyncio.get_running_loop()
        self.open()
        self.ready.set()
        t0 = time.perf_counter()
        k = self.cfg.speedup
        end_steps = None if duration_s is None else int(round(duration_s / self.dt_s))
        last_file = 0.0
        try:
            while not self._stop:
                now = time.perf_counter()
                due = int((now - t0) * k / self.dt_s) - self.steps
                self.realtime.sample(now - t0, max(0, due) * self.dt_s, not self.swarm.targets.idle.all())
                if end_steps is not None:
                    if self.steps >= end_steps:
                        break
                    due = min(due, end_steps - self.steps)
                if due > 0:
                    self.step(min(due, MAX_BATCH_STEPS))
                if self.stats_file and now - t0 - last_file >= STATS_FILE_WALL_S:
                    last_file = now - t0
                    self.write_stats_file()
                if due > MAX_BATCH_STEPS:
                    await asyncio.sleep(0)  # still behind: let the loop breathe, then go on
                    continue
                next_t = t0 + (self.steps + 1) * self.dt_s / k
                await asyncio.sleep(max(0.0, min(0.01, next_t - time.perf_counter())))
        finally:
            self.realtime.sample(time.perf_counter() - t0, 0.0, not self.swarm.targets.idle.all())
            self.close()
            self.write_stats_file()

    def ports(self) -> dict[int, int]:
        """sysid -> the local UDP port each vehicle's socket is bound to."""
        return {v.sysid: v.endpoint.port for v in self.vehicles if v.endpoint is not None and not v.endpoint.closed}


class EmulatorThread:
    """Run an :class:`Emulator` on its own event loop in a background thread (tests, tools)."""

    def __init__(self, emu: Emulator, duration_s: float | None = None) -> None:
        self.emu = emu
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._main, args=(duration_s,), daemon=True)

    def _main(self, duration_s) -> None:
        try:
            asyncio.run(self.emu.run(duration_s))
        except BaseException as err:  # noqa: BLE001
            self.error = err
            self.emu.ready.set()
        finally:
            with self.emu.stepped:
                self.emu.stepped.notify_all()

    def __enter__(self) -> Emulator:
        self.thread.start()
        if not self.emu.ready.wait(10.0) or self.error:
            raise RuntimeError(f"emulator did not start: {self.error!r}")
        return self.emu

    def __exit__(self, *exc) -> None:
        loop = self.emu.loop
        if loop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(self.emu.stop)
        self.thread.join(10.0)


__all__ = ["Emulator", "EmulatorThread", "FAILED"]

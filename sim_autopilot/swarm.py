"""The physics state of every vehicle at once and its fixed-rate step (numpy over all vehicles, no I/O).

Frame: the shared frame, local NED (z down) about the scenario home. The step is the autopilot's input
shaping (airframe.py, with ``response: airframe``), the controller (physics.command_accel), the airframe's
response, the disturbances, and the exact double-integrator update (physics.step).
"""

from __future__ import annotations

import math

import numpy as np

from . import airframe as airframe_mod
from . import physics
from .airframe import Airframe
from .autopilot import Target


class Swarm:
    """Arrays of N vehicles (rows) and the targets their autopilots fly."""

    def __init__(self, starts_ned_m: np.ndarray, dt_s: float, a_max_mps2: float, v_max_mps: float,
                 airframe: Airframe | None, wind_accel_ned_mps2=(0.0, 0.0, 0.0), gust_sigma_mps2: float = 0.0,
                 rng: np.random.Generator | None = None) -> None:
        n = len(starts_ned_m)
        self.n = n
        self.dt_s = dt_s
        self.v_max = v_max_mps
        self.pos = np.array(starts_ned_m, dtype=float).reshape(n, 3).copy()
        self.pos[:, 2] = 0.0  # landed on the ground below the configured start
        self.vel = np.zeros((n, 3))
        self.acc = np.zeros((n, 3))
        self.yaw = np.zeros(n)
        self.a_max_arr = np.full(n, a_max_mps2)
        self.airframe = airframe
        # the hard speed cap of the physics: v_max for the ideal integrator; a real airframe has only its own
        self.v_max_arr = np.full(n, v_max_mps if airframe is None else max(v_max_mps, airframe.speed_max_mps))
        self.thrust = np.zeros((n, 3))  # the acceleration the airframe applies now (airframe response)
        self.ff = np.zeros((n, 3))      # the shaped acceleration target of the setpoints (airframe response)
        self.v_des = np.zeros((n, 3))   # ArduCopter's shaped velocity target and its acceleration
        self.a_des = np.zeros((n, 3))
        self.shaping = np.zeros(n, dtype=bool)
        self.targets = physics.empty_targets(n, v_max_mps)
        self.wind = np.asarray(wind_accel_ned_mps2, float)
        self.gust_sigma = gust_sigma_mps2
        self.rng = rng if rng is not None else np.random.default_rng(0)

    def set_target(self, i: int, tg: Target, offset_ned_m: np.ndarray, armed: bool) -> None:
        """Vehicle ``i`` flies ``tg`` (given in its EKF frame, whose origin is ``offset_ned_m``)."""
        t = self.targets
        t.pos_ned_m[i] = np.asarray(tg.pos_ned_m) + offset_ned_m
        t.vel_ned_mps[i] = tg.vel_ned_mps
        t.acc_ned_mps2[i] = tg.acc_ned_mps2
        t.speed_cap_mps[i] = min(tg.speed_cap_mps, self.v_max)
        t.idle[i] = tg.idle or not armed

    def set_yaw(self, i: int, yaw_rad: float) -> None:
        if math.isfinite(yaw_rad):
            self.yaw[i] = math.remainder(yaw_rad, 2 * math.pi)

    def on_ground(self, i: int) -> bool:
        return bool(self.pos[i, 2] >= -0.01)

    def step(self) -> None:
        """One physics step of ``dt_s`` for every vehicle."""
        t = self.targets
        af = self.airframe
        if af is not None:   # the autopilot's input shaping (sim_autopilot/airframe.py)
            vel_t, acc_t, self.ff, self.v_des, self.a_des, self.shaping = airframe_mod.shape_targets(
                t.pos_ned_m, t.vel_ned_mps, t.acc_ned_mps2, self.vel, self.thrust, self.ff, self.v_des, self.a_des,
                self.shaping, self.dt_s, af)
            t = physics.Targets(t.pos_ned_m, vel_t, acc_t, t.speed_cap_mps, t.idle)
        acc = physics.command_accel(self.pos, self.vel, t, self.a_max_arr)
        if af is not None:
            acc = self.thrust = airframe_mod.respond(self.thrust, acc, self.dt_s, af)
        if self.wind.any() or self.gust_sigma > 0:
            dist = self.wind + self.gust_sigma * self.rng.standard_normal((self.n, 3))
            acc = acc + np.where((self.pos[:, 2] < 0)[:, None], dist, 0.0)
        self.pos, self.vel, self.acc = physics.step(self.pos, self.vel, acc, self.dt_s, self.v_max_arr, self.targets.idle)
        if af is not None:   # motors off, or resting on the ground: no thrust carried over
            rest = self.targets.idle | ((self.pos[:, 2] >= 0.0) & (self.vel[:, 2] >= 0.0) & (self.thrust[:, 2] >= 0.0))
            self.thrust[rest] = 0.0
            self.ff[rest] = 0.0

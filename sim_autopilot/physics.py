"""N double integrators at once (vectorised numpy, pure functions, no clock, no I/O).

Frame: local NED in metres, z down, about the emulator's shared origin (the scenario home). The ground is
the plane z = 0: nothing sinks below it, and a vehicle resting on it does not slide.

Targets use NaN for "not commanded", per axis, exactly as PX4 turns ignored SET_POSITION_TARGET fields
into NaN: an axis with a position target is flown by a P position loop feeding a P velocity loop, an axis
with a velocity target by the velocity loop, an axis with only an acceleration target takes it as is (plus
feed-forward when pos/vel are also given), and an axis with nothing brakes to zero velocity.

Within one step the commanded acceleration is constant, so the update
``p += v dt + a dt^2 / 2, v += a dt`` is the exact solution of the double integrator (no integration error
with a constant acceleration setpoint).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Gains:
    """Internal position/velocity controller: v_des = kp (p* - p) + v*, a = kv (v_des - v) + a*."""

    kp_pos_per_s: float = 1.0
    kv_vel_per_s: float = 4.0  # = 4 kp: critically damped cascade


@dataclass(frozen=True)
class Targets:
    """Per-vehicle targets (N,3) NED, NaN where not commanded; ``speed_cap_mps`` (N,) caps v_des."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    acc_ned_mps2: np.ndarray
    speed_cap_mps: np.ndarray
    idle: np.ndarray  # (N,) bool: motors off (disarmed): no thrust at all


def empty_targets(n: int, speed_cap_mps: float | np.ndarray) -> Targets:
    """Targets meaning 'motors off' for n vehicles."""
    nan = np.full((n, 3), np.nan)
    return Targets(nan.copy(), nan.copy(), nan.copy(), np.broadcast_to(np.asarray(speed_cap_mps, float), (n,)).copy(),
                   np.ones(n, dtype=bool))


def _clip_norm(v: np.ndarray, limit: np.ndarray) -> np.ndarray:
    norm = np.linalg.norm(v, axis=1)
    scale = np.where(norm > limit, limit / np.maximum(norm, 1e-12), 1.0)
    return v * scale[:, None]


def command_accel(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, t: Targets, a_max_mps2: np.ndarray,
                  gains: Gains = Gains()) -> np.ndarray:
    """Commanded acceleration (N,3), saturated to ``a_max_mps2`` (N,) in norm; zero for idle vehicles."""
    has_pos = ~np.isnan(t.pos_ned_m)
    has_vel = ~np.isnan(t.vel_ned_mps)
    has_acc = ~np.isnan(t.acc_ned_mps2)
    v_ff = np.where(has_vel, t.vel_ned_mps, 0.0)
    v_des = np.where(has_pos, gains.kp_pos_per_s * (np.where(has_pos, t.pos_ned_m, 0.0) - pos_ned_m) + v_ff, v_ff)
    v_des = _clip_norm(v_des, t.speed_cap_mps)
    a_ff = np.where(has_acc, t.acc_ned_mps2, 0.0)
    loop = has_pos | has_vel | ~has_acc  # only-acceleration axes skip the velocity loop
    acc = np.where(loop, gains.kv_vel_per_s * (v_des - vel_ned_mps) + a_ff, a_ff)
    acc = _clip_norm(acc, a_max_mps2)
    acc[t.idle] = 0.0
    return acc


def step(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, acc_ned_mps2: np.ndarray, dt_s: float,
         v_max_mps: np.ndarray, idle: np.ndarray, gravity_mps2: float = 9.80665) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One exact step of constant acceleration; returns new (pos, vel, applied acc).

    ``acc_ned_mps2`` is the thrust-side acceleration (already saturated); idle vehicles in the air fall with
    gravity. The speed is capped at ``v_max_mps``; the ground (z = 0) stops descent and sliding.
    """
    acc = acc_ned_mps2.copy()
    airborne = pos_ned_m[:, 2] < 0.0
    falling = idle & airborne
    acc[falling] = (0.0, 0.0, gravity_mps2)
    vel = vel_ned_mps + acc * dt_s
    pos = pos_ned_m + vel_ned_mps * dt_s + 0.5 * acc * dt_s * dt_s
    speed = np.linalg.norm(vel, axis=1)
    over = (speed > v_max_mps) & ~falling
    if np.any(over):
        capped = vel[over] * (v_max_mps[over] / speed[over])[:, None]
        pos[over] = pos_ned_m[over] + 0.5 * (vel_ned_mps[over] + capped) * dt_s
        vel[over] = capped
        acc[over] = (capped - vel_ned_mps[over]) / dt_s
    ground = pos[:, 2] >= 0.0
    if np.any(ground):
        # Resting on the ground: no sinking, and no sliding unless the vehicle is lifting off.
        pos[ground, 2] = 0.0
        rest = ground & (vel[:, 2] >= 0.0)
        pos[rest, :2] = pos_ned_m[rest, :2]
        vel[rest] = 0.0
        acc[rest] = 0.0
    return pos, vel, acc

"""What a node does with a formation neighbour it has not heard from lately: fresh, stale, hold. Pure numpy.

A neighbour is **fresh** while the age of its last GLOBAL_POSITION_INT (own-autopilot seconds since it
arrived) is at most ``timeout_s``; the safety layer then sees it moved on by its reported velocity for
that age (never more than ``timeout_s``), where it is now rather than where it was.

A **stale** formation neighbour may be anywhere within its *reach ball*: its last reported position,
radius ``v_max * age`` (it flew at most at the formation's top speed since). A vehicle must be stopped
before any such ball can touch it, so it **holds** (brakes to zero velocity at ``a_max``) when

    |p - c| <= v_max (age + t_stop(s)) + d_stop(s) + clearance

with ``s`` its own speed, ``t_stop = response + s / a_max`` and ``d_stop = s response + s^2 / (2 a_max)``:
while it brakes the ball keeps growing. A holding vehicle keeps holding while the same test holds at
``s = v_max`` (the worst case): since the ball grows at v_max and the vehicle moves at most at v_max, a
neighbour that started a hold keeps it up until it is fresh again, and a hold never flickers on and off
while the vehicle slows down. A far stale neighbour does not stop anyone: the vehicles that hold are those
within ``v_max (age + t_stop) + d_stop + clearance`` of where it was last heard. The ball is not capped:
with a partition anywhere in the mesh, the cut-off vehicle's friends may fly on, so nothing bounds where
it is but its speed (docs/science.md, "Stale neighbours").

Frames: positions NED metres (z down), velocities NED m/s, ages and times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FreshnessParams:
    """The freshness window and what the hold test needs (units in the names)."""

    timeout_s: float       # fresh while the last report is at most this old
    v_max_mps: float       # the fastest any formation member flies (the config's v_max)
    a_max_mps2: float      # this vehicle's braking acceleration
    response_s: float      # this vehicle's delay before its braking acts (tick period + autopilot lag)
    clearance_m: float     # centre distance that must remain to a neighbour (pair distance + margins)

    def __post_init__(self) -> None:
        for name in ("timeout_s", "v_max_mps", "a_max_mps2"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"FreshnessParams.{name} must be finite and > 0, got {v!r}")
        for name in ("response_s", "clearance_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"FreshnessParams.{name} must be finite and >= 0, got {v!r}")


def is_fresh(age_s: np.ndarray, timeout_s: float) -> np.ndarray:
    """(K,) bool: the reports are at most ``timeout_s`` old (NaN: never heard, not fresh)."""
    with np.errstate(invalid="ignore"):
        return np.asarray(age_s, dtype=float) <= timeout_s


def extrapolated(pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray, age_s: np.ndarray, timeout_s: float) -> np.ndarray:
    """(K,3) positions moved on by velocity x age, the age clipped to [0, timeout_s]."""
    dt = np.clip(np.asarray(age_s, dtype=float), 0.0, timeout_s)
    return np.asarray(pos_ned_m, dtype=float).reshape(-1, 3) + np.asarray(vel_ned_mps, dtype=float).reshape(-1, 3) * dt[:, None]


def reach_m(age_s: np.ndarray, v_max_mps: float) -> np.ndarray:
    """(K,) radius of the reach ball of reports ``age_s`` old."""
    return v_max_mps * np.maximum(np.asarray(age_s, dtype=float), 0.0)


def stopping(speed_mps: np.ndarray, p: FreshnessParams) -> tuple[np.ndarray, np.ndarray]:
    """(time s, distance m) for a vehicle at ``speed_mps`` to stand still: react, then brake at a_max."""
    s = np.asarray(speed_mps, dtype=float)
    return p.response_s + s / p.a_max_mps2, s * p.response_s + s * s / (2.0 * p.a_max_mps2)


@dataclass(frozen=True)
class StaleHold:
    """The hold decision of B vehicles against S stale neighbours."""

    hold: np.ndarray    # (B,) bool: brake to zero and hold
    near: np.ndarray    # (B,S) bool: which stale neighbours' reach balls hold each row


def stale_hold(own_ids: np.ndarray, own_pos_ned_m: np.ndarray, own_speed_mps: np.ndarray, holding: np.ndarray,
               stale_ids: np.ndarray, stale_pos_ned_m: np.ndarray, stale_age_s: np.ndarray,
               p: FreshnessParams) -> StaleHold:
    """Which of B vehicles must hold for S stale neighbours (last reported positions, ages).

    ``holding`` (B,) bool: the row held at its previous tick (it keeps holding while the worst-case test,
    own speed v_max, still finds a stale ball in reach). A row never holds for its own sysid's track."""
    pos = np.asarray(own_pos_ned_m, dtype=float).reshape(-1, 3)
    b = len(pos)
    centres = np.asarray(stale_pos_ned_m, dtype=float).reshape(-1, 3)
    if not len(centres) or not b:
        return StaleHold(np.zeros(b, dtype=bool), np.zeros((b, len(centres)), dtype=bool))
    age = np.asarray(stale_age_s, dtype=float).reshape(-1)
    speed = np.minimum(np.asarray(own_speed_mps, dtype=float).reshape(b), p.v_max_mps)
    diff = pos[:, None, :] - centres[None, :, :]
    dist = np.sqrt(np.einsum("bsk,bsk->bs", diff, diff))
    t_stop, d_stop = stopping(speed, p)
    trigger = dist <= reach_m(age[None, :] + t_stop[:, None], p.v_max_mps) + d_stop[:, None] + p.clearance_m
    t_worst, d_worst = stopping(np.array(p.v_max_mps), p)
    keep = dist <= reach_m(age + t_worst, p.v_max_mps)[None, :] + d_worst + p.clearance_m
    near = trigger | (np.asarray(holding, dtype=bool).reshape(b, 1) & keep)
    near &= np.asarray(own_ids).reshape(b, 1) != np.asarray(stale_ids).reshape(1, -1)
    return StaleHold(near.any(axis=1), near)


def brake_accelerations(vel_ned_mps: np.ndarray, a_max_mps2: float, dt_s: float) -> np.ndarray:
    """(B,3) the acceleration that brings ``vel_ned_mps`` to zero, at most ``a_max`` (zero within one tick)."""
    v = np.asarray(vel_ned_mps, dtype=float).reshape(-1, 3)
    a = -v / dt_s
    norm = np.linalg.norm(a, axis=1, keepdims=True)
    return a * np.minimum(1.0, a_max_mps2 / np.maximum(norm, 1e-300))

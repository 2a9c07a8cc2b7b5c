"""The velocity target of ``method: safe`` for a velocity-following autopilot: the safe acceleration
integrated into a reference velocity (pure numpy, NED m/s, z down).

Why: the safety layer (``safety.safe_accelerations``) keeps its barriers for a double integrator whose
acceleration is bounded by a_max. ArduCopter GUIDED and PX4 OFFBOARD follow *velocity* targets well (an
acceleration stream limit-cycles on real firmware: docs/cluster.md), so the node makes the target itself
that double integrator:

    v_ref(t + dt) = v_ref(t) + a_safe(t) dt,    |a_safe| <= a_max,  |v_ref| <= v_max

The target then changes no faster than a_max (the autopilot can follow it), and the barriers hold for the
reference the vehicle tracks; the tracking error is what the barriers' margins are for. The reference is
anchored to the vehicle: it stays within ``slack_mps`` of the measured velocity, so a vehicle that lags (wind,
a saturated controller, a pilot's nudge) is never commanded ever further from what it really does.
"""

from __future__ import annotations

import numpy as np


def reference_velocity(v_ref_mps: np.ndarray | None, v_meas_mps: np.ndarray, a_cmd_mps2: np.ndarray,
                       dt_s: float | np.ndarray, v_max_mps: float, slack_mps: float) -> np.ndarray:
    """The next reference velocities (B,3) of B vehicles.

    ``v_ref_mps`` (B,3) the previous references (None, or NaN rows: start from the measured velocity),
    ``v_meas_mps`` (B,3) the measured velocities, ``a_cmd_mps2`` (B,3) the safe accelerations, ``dt_s`` (scalar
    or (B,)) the time since the previous reference (clipped to >= 0)."""
    v_meas = np.asarray(v_meas_mps, dtype=float).reshape(-1, 3)
    prev = v_meas.copy() if v_ref_mps is None else np.array(v_ref_mps, dtype=float).reshape(-1, 3)
    fresh = ~np.isfinite(prev).all(axis=1)
    prev[fresh] = v_meas[fresh]
    dt = np.maximum(np.broadcast_to(np.asarray(dt_s, dtype=float), (len(v_meas),)), 0.0)
    v = prev + np.asarray(a_cmd_mps2, dtype=float).reshape(-1, 3) * dt[:, None]
    off = v - v_meas
    gap = np.linalg.norm(off, axis=1)
    far = gap > slack_mps
    v[far] = v_meas[far] + off[far] * (slack_mps / gap[far])[:, None]
    speed = np.linalg.norm(v, axis=1)
    fast = speed > v_max_mps
    v[fast] *= (v_max_mps / speed[fast])[:, None]
    return v

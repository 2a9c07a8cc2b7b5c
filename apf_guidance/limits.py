"""Acceleration saturation (paper Eq. 18) and the velocity-keeping rule (Eq. 19 for acceleration setpoints).

The paper clamps the velocity directly. A guidance node that sends acceleration setpoints cannot, so it
picks the acceleration that keeps the *next* velocity ``v + a T`` inside the ``v_max`` ball: clamp the
next velocity, derive the acceleration, then scale that to ``a_max``. If ``|v| <= v_max`` the result
stays feasible after the scaling (the segment from v to a point inside the ball is inside the ball).
"""

from __future__ import annotations

import numpy as np

from .vector_norm import norm as row_norm


def clip_norm(vec: np.ndarray, max_norm: float) -> np.ndarray:
    """Scale each row of ``vec`` (N,3) down to at most ``max_norm``; direction kept."""
    norm = row_norm(vec)[..., None]
    scale = np.minimum(1.0, max_norm / np.maximum(norm, 1e-300))
    return vec * scale


def limit_acceleration(accel_mps2: np.ndarray, vel_mps: np.ndarray, dt_s: float,
                       v_max_mps: float, a_max_mps2: float) -> np.ndarray:
    """Acceleration (N,3) with ``|a| <= a_max`` whose next velocity obeys ``|v + a dt| <= v_max``."""
    v_next = clip_norm(vel_mps + accel_mps2 * dt_s, v_max_mps)
    return clip_norm((v_next - vel_mps) / dt_s, a_max_mps2)

"""Moving threats: spheres on the discrete double-integrator law of paper Eq. 5 (local NED, z down)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Threat:
    """A moving threat from ``start_ned_m`` with constant acceleration (Eq. 5); NED metres, m/s, m/s^2."""

    name: str
    start_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    accel_ned_mps2: np.ndarray
    radius_m: float

    def state_at(self, t_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t: the Eq. 5 recursion in closed form, exact at t = k T."""
        pos = self.start_ned_m + self.velocity_ned_mps * t_s + 0.5 * self.accel_ned_mps2 * t_s * (t_s - dt_s)
        return pos, self.velocity_ned_mps + self.accel_ned_mps2 * t_s

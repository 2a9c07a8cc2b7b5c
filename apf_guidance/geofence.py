"""The geofence: the paper's rectangular task area with altitude limits, as a box in local NED (z down)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Geofence:
    """Corners of the box, NED metres: ``min_ned_m < max_ned_m`` on every axis (z down: the ceiling is
    ``min_ned_m[2]``, the floor ``max_ned_m[2]``)."""

    min_ned_m: np.ndarray
    max_ned_m: np.ndarray

    def contains(self, pos_ned_m: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the box (faces included)."""
        p = np.asarray(pos_ned_m).reshape(-1, 3)
        return np.all((p >= self.min_ned_m) & (p <= self.max_ned_m), axis=1)

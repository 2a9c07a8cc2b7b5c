"""Formation slot generators: named shapes to (N,3) target positions in local NED (z down).

Vehicle k of the scenario (in file order) takes slot k of every formation.
"""

from __future__ import annotations

import math

import numpy as np


def grid_slots(n: int, center_ned_m: np.ndarray, spacing_m: float, columns: int | None = None) -> np.ndarray:
    """Rows along north, columns along east, centred on ``center_ned_m``, at its depth."""
    cols = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    k = np.arange(n)
    north = (k // cols - (rows - 1) / 2.0) * spacing_m
    east = (k % cols - (cols - 1) / 2.0) * spacing_m
    return np.column_stack([north, east, np.zeros(n)]) + center_ned_m


def line_slots(n: int, center_ned_m: np.ndarray, spacing_m: float, axis: str = "east") -> np.ndarray:
    """A straight line through the centre, along north or east."""
    offsets = (np.arange(n) - (n - 1) / 2.0) * spacing_m
    out = np.zeros((n, 3))
    out[:, 0 if axis == "north" else 1] = offsets
    return out + center_ned_m


def cross_slots(n: int, center_ned_m: np.ndarray, spacing_m: float) -> np.ndarray:
    """A plus sign: the centre, then the four arms (N, E, S, W) filled outwards in turn."""
    arms = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    slots = [np.zeros(3)]
    for k in range(n - 1):
        slots.append(arms[k % 4] * spacing_m * (k // 4 + 1))
    return np.array(slots[:n]) + center_ned_m


def circle_slots(n: int, center_ned_m: np.ndarray, radius_m: float) -> np.ndarray:
    """Evenly on a horizontal circle, the first slot due north."""
    ang = 2.0 * math.pi * np.arange(n) / max(n, 1)
    return np.column_stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros(n)]) + center_ned_m

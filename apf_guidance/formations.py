"""Formation slot generators: named shapes to (N,3) target positions in local NED (z down).

Vehicle k of the scenario (in file order) takes slot k of every formation. :data:`SHAPES` is the one
registry of generated shapes: the config schema takes each shape's keys, their types, limits and which are
required from its generator's signature (``generator(n, center_ned_m, **keys)``), so a new shape is one
function and one registry entry here, plus its test (tests/apf_guidance/test_formations.py).
"""

from __future__ import annotations

import inspect
import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, Literal, get_type_hints

import numpy as np

from .bounds import Bounds, Positive

Columns = Annotated[int, Bounds(ge=1)]
Axis = Literal["north", "east"]


def grid_slots(n: int, center_ned_m: np.ndarray, spacing_m: Positive, columns: Columns | None = None) -> np.ndarray:
    """Rows along north, columns along east, centred on ``center_ned_m``, at its depth."""
    cols = columns or math.ceil(math.sqrt(n))
    rows = math.ceil(n / cols)
    k = np.arange(n)
    north = (k // cols - (rows - 1) / 2.0) * spacing_m
    east = (k % cols - (cols - 1) / 2.0) * spacing_m
    return np.column_stack([north, east, np.zeros(n)]) + center_ned_m


def line_slots(n: int, center_ned_m: np.ndarray, spacing_m: Positive, axis: Axis = "east") -> np.ndarray:
    """A straight line through the centre, along north or east."""
    offsets = (np.arange(n) - (n - 1) / 2.0) * spacing_m
    out = np.zeros((n, 3))
    out[:, 0 if axis == "north" else 1] = offsets
    return out + center_ned_m


def cross_slots(n: int, center_ned_m: np.ndarray, spacing_m: Positive) -> np.ndarray:
    """A plus sign: the centre, then the four arms (N, E, S, W) filled outwards in turn."""
    arms = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
    slots = [np.zeros(3)]
    for k in range(n - 1):
        slots.append(arms[k % 4] * spacing_m * (k // 4 + 1))
    return np.array(slots[:n]) + center_ned_m


def circle_slots(n: int, center_ned_m: np.ndarray, radius_m: Positive) -> np.ndarray:
    """Evenly on a horizontal circle, the first slot due north."""
    ang = 2.0 * math.pi * np.arange(n) / max(n, 1)
    return np.column_stack([radius_m * np.cos(ang), radius_m * np.sin(ang), np.zeros(n)]) + center_ned_m


# The registry: shape name in a config -> slot generator. ``explicit`` (a list of slots) is not a generator.
SHAPES: dict[str, Callable[..., np.ndarray]] = {
    "grid": grid_slots,
    "rectangle": grid_slots,
    "line": line_slots,
    "cross": cross_slots,
    "circle": circle_slots,
}


@dataclass(frozen=True)
class ShapeKey:
    """A config key of a generated shape: its annotation (with limits) and whether it must be given."""

    name: str
    annotation: Any
    required: bool
    default: Any = None


def shape_keys(shape: str) -> tuple[ShapeKey, ...]:
    """The keys of registered ``shape`` besides ``center_ned_m``, from its generator's signature."""
    return generator_keys(SHAPES[shape])


@cache
def generator_keys(fn: Callable[..., np.ndarray]) -> tuple[ShapeKey, ...]:
    """The keys of a slot generator ``fn(n, center_ned_m, **keys)``: its parameters after the first two."""
    hints = get_type_hints(fn, include_extras=True)
    out = []
    for name, prm in list(inspect.signature(fn).parameters.items())[2:]:   # after (n, center_ned_m)
        required = prm.default is inspect.Parameter.empty
        out.append(ShapeKey(name, hints[name], required, None if required else prm.default))
    return tuple(out)


def shape_slots(shape: str, n: int, center_ned_m: np.ndarray, keys: dict[str, Any]) -> np.ndarray:
    """The (n,3) slots of a registered shape; ``keys`` holds its keys (absent or None: the default)."""
    given = {k.name: keys[k.name] for k in shape_keys(shape) if keys.get(k.name) is not None}
    return SHAPES[shape](n, np.asarray(center_ned_m, dtype=float), **given)

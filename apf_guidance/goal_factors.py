"""The APF variants (``params.variant``): the factor multiplying the repulsive potential, and its gradient.

One registry, :data:`GOAL_FACTORS`: the config schema, ``ApfParams`` validation, ``tools/simulate.py
--variant`` and the field all read it, so a new variant is one function here plus its test (the gradient
test in tests/apf_guidance/test_field.py runs over every registered variant).

Each factor is ``f(error_m (N,3), params) -> (factor (N,), grad (N,3))`` w.r.t. X, written without
1/rho_g so that it is exact at the goal. Frame: any Cartesian frame in metres (the project: NED).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from .params import ApfParams

GoalFactor = Callable[[np.ndarray, "ApfParams"], tuple[np.ndarray, np.ndarray]]


def improved(error_m: np.ndarray, params: ApfParams) -> tuple[np.ndarray, np.ndarray]:
    """The paper's pseudo-exponential factor ``P = 1 - 1/(1 + beta rho_g^2)`` (Eq. 11),
    ``grad P = 2 beta e / (1 + beta rho_g^2)^2``."""
    r2 = np.einsum("ij,ij->i", error_m, error_m)
    q = 1.0 + params.beta * r2
    return 1.0 - 1.0 / q, (2.0 * params.beta / (q * q))[:, None] * error_m


def gaussian(error_m: np.ndarray, params: ApfParams) -> tuple[np.ndarray, np.ndarray]:
    """The Gaussian comparison ``G = 1 - exp(-rho_g^2/R^2)`` (Eq. 10, the paper's refs. [36, 37]),
    ``grad G = 2 e / R^2 exp(-rho_g^2/R^2)``."""
    r2 = np.einsum("ij,ij->i", error_m, error_m)
    inv_r2 = 1.0 / params.gaussian_radius_m**2
    g = np.exp(-r2 * inv_r2)
    return 1.0 - g, (2.0 * inv_r2 * g)[:, None] * error_m


def traditional(error_m: np.ndarray, params: ApfParams) -> tuple[np.ndarray, np.ndarray]:
    """The traditional APF: no factor (1, 0), Eq. 8."""
    return np.ones(len(error_m)), np.zeros_like(error_m)


GOAL_FACTORS: dict[str, GoalFactor] = {"improved": improved, "traditional": traditional, "gaussian": gaussian}


def variant_names() -> tuple[str, ...]:
    """The registered variants, in registry order."""
    return tuple(GOAL_FACTORS)

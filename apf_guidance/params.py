"""Gains and limits of the improved APF (paper Table 1 plus the project's documented choices).

Units are in the names. The core is frame-agnostic (any right-handed Cartesian frame in metres);
the project uses local NED (z down) everywhere a vector crosses a boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Annotated

from .bounds import NonNegative, OneOf, Positive, check_fields
from .goal_factors import variant_names

# The variants are the goal-factor registry's (apf_guidance.goal_factors); the methods are the method
# registry's (apf_guidance.method, looked up when needed: it imports the field, which imports this module).
Variant = str
VARIANTS: tuple[str, ...] = variant_names()
Method = str


def method_names() -> tuple[str, ...]:
    """The registered guidance methods (apf_guidance.method.METHODS)."""
    from .method import METHODS

    return tuple(METHODS)


def __getattr__(name: str) -> tuple[str, ...]:
    if name == "METHODS":  # kept for old imports; the registry is apf_guidance.method.METHODS
        return method_names()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def critical_friction(k_att: float, mass_kg: float) -> float:
    """K_fri = 2 sqrt(K_att psi): critical damping of the attraction (Eq. 15 with Eq. 7, 17)."""
    return 2.0 * math.sqrt(k_att * mass_kg)


@dataclass(frozen=True)
class ApfParams:
    """Everything the field core needs; immutable so a tick can never change it.

    Defaults are the paper's Table 1 where it gives a value. ``beta`` is NOT the paper's 50: the beta
    sweep (README, ``tools/sweep_beta.py``) shows that 50 leaves a goal inside an obstacle's influence
    zone unreachable, and picks the default from measurement. ``k_u``, ``k_fri`` and ``mass_kg`` are not
    given by the paper; see the README for how they were chosen.

    The annotations are the only declaration of each limit: the ``params:`` section of a scenario file is
    generated from them (``scenario_schema``), and ``__post_init__`` checks them (``bounds.check_fields``).
    """

    dt_s: Positive = 0.02                 # sample period T (Eq. 1)
    rho0_m: Positive = 2.0                # influence distance / safety distance rho0 (Eq. 4, 21)
    v_max_mps: Positive = 2.0             # |v| <= v_max (Eq. 19)
    a_max_mps2: Positive = 9.8            # |u| <= a_max (Eq. 18)
    k_att: NonNegative = 10.0             # attraction gain K_att (Eq. 3)
    k_rep: NonNegative = 120.0            # repulsion gain K_rep (Eq. 4)
    beta: NonNegative = 0.1               # pseudo-exponential factor (Eq. 11): tools/sweep_beta.py, docs/science.md
    gaussian_radius_m: Positive = 3.0     # R of the Gaussian comparison factor (Eq. 10)
    k_u: NonNegative = 40.0               # inter-UAV gain K_u (Eq. 6): saturates a_max below d = 1.6 m
    # friction K_fri (Eq. 15). None (the default): critical damping 2 sqrt(K_att psi) of the *given* k_att and
    # mass_kg (critical_friction), so overriding k_att keeps the damping; a number overrides it.
    k_fri: NonNegative | None = None
    mass_kg: Positive = 1.0               # psi (Eq. 17)
    interaction_range_m: Positive | None = None  # None: rho0 (purely repulsive, continuous at the cut-off)
    variant: Annotated[str, OneOf(variant_names)] = "improved"
    # Apply P (or G) to moving threats as to static obstacles? Off: near its goal P ~ 0, so a UAV waiting
    # at its slot would not evade a threat passing through it (2 collisions in 200 random scenarios).
    goal_factor_on_threats: bool = False
    body_size_m: Positive = 0.5           # c: collision when two centres are closer than this
    min_clearance_m: Positive = 1e-3      # clearance floor inside an obstacle (keeps the field finite)
    # The dataclass default is the paper's (ApfParams() is the paper's method, what field.py computes); a
    # scenario that omits params.method gets "safe" (scenario_schema.DEFAULT_METHOD, docs/science.md "Safety
    # beyond the paper"), and the five paper configs select "paper" explicitly.
    method: Annotated[str, OneOf(method_names)] = "paper"

    def __post_init__(self) -> None:
        derived = self.k_fri is None
        if derived:
            k_att, mass = self.k_att, self.mass_kg
            if isinstance(k_att, (int, float)) and isinstance(mass, (int, float)) and k_att >= 0 and mass > 0:
                object.__setattr__(self, "k_fri", critical_friction(k_att, mass))
        # not a field: the value (k_fri) is what compares, prints and goes into logs
        object.__setattr__(self, "_k_fri_derived", derived)
        check_fields(self)

    @property
    def k_fri_derived(self) -> bool:
        """k_fri was derived from k_att and mass_kg (not given); ``with_`` derives it again."""
        return self._k_fri_derived

    @property
    def interaction_range(self) -> float:
        """Range within which UAV pairs interact (Eq. 6), metres."""
        return self.rho0_m if self.interaction_range_m is None else self.interaction_range_m

    def with_(self, **changes: object) -> ApfParams:
        """A copy with some fields changed (validated again). A derived k_fri is derived again from the new
        k_att and mass_kg unless ``k_fri`` is among the changes."""
        if self.k_fri_derived and "k_fri" not in changes:
            changes["k_fri"] = None
        return replace(self, **changes)


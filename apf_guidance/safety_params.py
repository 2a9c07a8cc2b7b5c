"""Margins and gains of the barrier safety layer (``safety``), and what the layer reports per vehicle.

Units in the names; NED metres, seconds. The limits are declared once in the annotations (``bounds``): the
``safety:`` section of a scenario file is generated from them.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated

import numpy as np

from .bounds import Bounds, Fraction, NonNegative, Positive, check_fields


@dataclass(frozen=True)
class SafetyParams:
    """Margins and gains of the safety layer (units in the names; NED metres, seconds)."""

    pair_distance_m: Positive = 1.0         # D between UAV centres (collision: < body size 0.5 m)
    obstacle_margin_m: Positive = 0.5       # D between a UAV centre and an obstacle surface (collision: < c/2)
    threat_margin_m: Positive = 0.6         # D between a UAV centre and a threat surface
    geofence_margin_m: Positive = 0.5       # D to each face of the geofence box, inside
    braking_fraction: Fraction = 0.8        # a_brake = fraction * a_max assumed by each barrier
    kappa_per_s: Positive = 4.0             # class-K gain: dh/dt >= -kappa h
    neighbour_share: Fraction = 0.5         # part of a pair's bound each UAV takes (reciprocal: 1/2)
    extra_range_m: Positive = 1.5           # barriers considered within D + braking distance + this
    threat_horizon_s: Positive = 3.0        # tube ahead of a threat: the distance it covers in this time
    threat_min_speed_mps: NonNegative = 0.2  # slower threats are spheres
    rotation_gain_mps2: NonNegative = 1.5   # deadlock breaking: right-hand veer per neighbour
    rotation_range_m: Positive = 3.0        # ... applied within this distance
    veer_gain_mps2: NonNegative = 2.0       # predictive right-hand veer on collision courses (closest approach)
    veer_horizon_s: NonNegative = 4.0       # ... for a closest approach within this time
    # a crowded vehicle pushed but not progressing turns its nominal right by up to this
    stuck_turn_deg: Annotated[float, Bounds(ge=0, le=180)] = 90.0
    stuck_speed_mps: Positive = 1.0         # ... progress along the nominal below this (weight 1 at none)
    max_constraints: Annotated[int, Bounds(ge=1, le=16)] = 10  # most binding barriers per vehicle for the solver
    absurd_speed_mps: Positive = 50.0       # neighbour/threat velocities above this are rejected
    # added to the hard distances inside the margins (pairs, obstacles, threats) as well as to the margins:
    # a guidance node whose autopilot lags its velocity target sets it to its tracking margin, so the lag
    # cannot eat into the hard distance either (0: the offline double integrator, which does not lag)
    hard_margin_m: NonNegative = 0.0

    def __post_init__(self) -> None:
        check_fields(self)


@dataclass(frozen=True)
class SafetyOutput:
    """The filtered command and what the layer did, per vehicle (N rows)."""

    accel_mps2: np.ndarray          # (N,3) what the vehicle is sent: |a| <= a_max, |v + aT| <= v_max
    nominal_mps2: np.ndarray        # (N,3) the nominal after deadlock breaking and threat shaping
    modified: np.ndarray            # (N,) bool: the filter changed the (shaped) nominal
    active: np.ndarray              # (N,) int: barriers violated by the nominal (solved for)
    infeasible: np.ndarray          # (N,) bool: no acceleration met every barrier: braked away at a_max
    min_barrier_mps: np.ndarray     # (N,) smallest h over the vehicle's barriers (inf if none)
    rejected_neighbours: int = 0    # neighbours dropped (position) or made static (velocity)
    rejected_threats: int = 0
    constraint_count: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=int))  # (N,) rows built
    # every barrier row built, for diagnostics and tests: owner (C,), G (C,3), b (C,), h (C,): G a <= b
    barrier_owner: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.intp))
    barrier_g: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    barrier_b: np.ndarray = field(default_factory=lambda: np.zeros(0))
    barrier_h: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def infeasible_count(self) -> int:
        return int(np.sum(self.infeasible))


"""The selectable guidance methods (``params.method``), one call per tick for N vehicles: a registry.

* ``paper``: the improved APF exactly as the paper (and ``field.accelerations``) computes it.
* ``safe``: the same APF as the nominal, with the attraction following the geodesic of the static obstacles
  where a navigation field is given (``navigation.NavigationField``), then filtered by the barrier layer
  (``safety.safe_accelerations``): the acceleration nearest to the nominal that keeps every pair, obstacle,
  threat and geofence face safe.

Pure: arrays in, arrays out (NED metres, m/s, m/s^2). The offline roll-out calls :func:`command`; a
guidance node would call it with N = 1 and its neighbour list (see ``safety.safe_accelerations``).
A new method is one function and one :data:`METHODS` entry here, plus its test (tests/apf_guidance/test_method.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .field import FieldOutput, accelerations
from .limits import limit_acceleration
from .navigation import NavigationField
from .obstacles import ObstacleSet, Spheres
from .params import ApfParams
from .safety import SafetyOutput, SafetyParams, safe_accelerations


@dataclass(frozen=True)
class CommandOutput:
    """The field's components, the command sent (N,3) and, for ``safe``, what the layer did."""

    field: FieldOutput
    accel_mps2: np.ndarray
    nominal_mps2: np.ndarray          # the APF command the layer started from (paper: = accel_mps2)
    safety: SafetyOutput | None = None
    geodesic_weight: np.ndarray | None = None


def paper(out: FieldOutput, pos_m: np.ndarray, vel_mps: np.ndarray, params: ApfParams,
          **_: object) -> CommandOutput:
    """The improved APF exactly as the paper (and ``field.accelerations``) computes it."""
    return CommandOutput(out, out.accel_mps2, out.accel_mps2)


def safe(out: FieldOutput, pos_m: np.ndarray, vel_mps: np.ndarray, params: ApfParams, *,
         obstacles: ObstacleSet | None = None, threats: Spheres | None = None,
         threat_vel_mps: np.ndarray | None = None, geofence=None, safety: SafetyParams | None = None,
         navigation: NavigationField | None = None, goal_index: np.ndarray | None = None,
         others_m: np.ndarray | None = None, others_vel_mps: np.ndarray | None = None,
         self_ids: np.ndarray | None = None, others_ids: np.ndarray | None = None) -> CommandOutput:
    """The APF with the geodesic attraction where a navigation field is given, filtered by the barrier
    layer (``safety.safe_accelerations``)."""
    pos = np.asarray(pos_m, dtype=float).reshape(-1, 3)
    vel = np.asarray(vel_mps, dtype=float).reshape(-1, 3)
    nominal = out.accel_mps2
    weight = None
    if navigation is not None and goal_index is not None:
        f_att, weight = navigation.attraction(pos, goal_index, params.k_att)
        if np.any(weight > 0):
            raw = out.accel_raw_mps2 + (f_att - out.attraction) / params.mass_kg
            nominal = limit_acceleration(raw, vel, params.dt_s, params.v_max_mps, params.a_max_mps2)
    s = safe_accelerations(pos, vel, nominal, params, safety, obstacles, threats, threat_vel_mps, geofence,
                           others_m, others_vel_mps, self_ids, others_ids)
    return CommandOutput(out, s.accel_mps2, nominal, s, weight)


@dataclass(frozen=True)
class Method:
    """A registered method: ``run(field output, pos, vel, params, **inputs) -> CommandOutput`` and what the
    roll-out must prepare for it."""

    run: Callable[..., CommandOutput]
    navigation: bool = False      # uses the geodesic field of the static obstacles (built once per goal set)
    safety_layer: bool = False    # returns a SafetyOutput (the roll-out logs what the layer did)


# The registry. ``params.method`` (validation and the config schema), the roll-out and the tools read it.
METHODS: dict[str, Method] = {"paper": Method(paper), "safe": Method(safe, navigation=True, safety_layer=True)}


def command(method: str, pos_m: np.ndarray, vel_mps: np.ndarray, goal_m: np.ndarray, params: ApfParams,
            obstacles: ObstacleSet | None = None, threats: Spheres | None = None,
            threat_vel_mps: np.ndarray | None = None, geofence=None, safety: SafetyParams | None = None,
            navigation: NavigationField | None = None, goal_index: np.ndarray | None = None,
            others_m: np.ndarray | None = None, others_vel_mps: np.ndarray | None = None,
            self_ids: np.ndarray | None = None, others_ids: np.ndarray | None = None) -> CommandOutput:
    """Commanded accelerations of N vehicles by the registered ``method``. ``navigation`` with ``goal_index``
    (N,) (row of each vehicle's goal in the field's goal set) turns on the geodesic attraction (``safe``)."""
    spec = METHODS.get(method)
    if spec is None:
        raise ValueError(f"method must be one of {tuple(METHODS)}, got {method!r}")
    out = accelerations(pos_m, vel_mps, goal_m, params, obstacles, threats, others_m, self_ids, others_ids)
    return spec.run(out, pos_m, vel_mps, params, obstacles=obstacles, threats=threats,
                    threat_vel_mps=threat_vel_mps, geofence=geofence, safety=safety, navigation=navigation, goal_index=goal_index, others_m=others_m,
               others_vel_mps=others_vel_mps, self_ids=self_ids, others_ids=others_ids)

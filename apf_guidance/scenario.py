"""The typed scenario: what one config file describes, validated, as the offline simulator, the emulator and
the guidance nodes use it.

All positions are local NED in metres about ``home`` (z down: an altitude of 10 m is ``down = -10``). This
module is pure (numpy, no pydantic): the YAML schema is ``scenario_schema``, reading and validating a file is
``scenario_file``; :func:`load_scenario` and :func:`parse_scenario` here are their entry points, and every
error they raise is a :class:`ScenarioError` naming the file, the key path and the fix, e.g.::

    configs/x.yaml: params.v_max_mps: Input should be greater than 0 (got -1)

The ``emulator`` and ``guidance`` sections belong to those programs; they are kept as mappings here and
validated by ``sim_autopilot`` and ``apf_guidance.node`` at their own load.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from .frames import DEFAULT_HOME, GeoOrigin
from .geofence import Geofence
from .navigation import NavigationParams
from .obstacles import ObstacleSet, Spheres
from .params import ApfParams
from .safety_params import SafetyParams
from .schedule import ScheduleStep
from .threats import Threat

__all__ = ["Geofence", "Scenario", "ScenarioError", "Threat", "load_scenario", "parse_scenario"]


class ScenarioError(ValueError):
    """A config that cannot be used; the message names the file, the key and the fix."""


@dataclass(frozen=True)
class Scenario:
    """A validated scenario. Arrays are (N,3) NED metres; vehicle k takes slot k of every formation."""

    name: str
    description: str
    params: ApfParams
    duration_s: float
    arrival_tolerance_m: float
    sysids: tuple[int, ...]
    starts_ned_m: np.ndarray
    formations: dict[str, np.ndarray]
    schedule: tuple[ScheduleStep, ...]
    obstacles: ObstacleSet
    threats: tuple[Threat, ...]
    geofence: Geofence | None
    home: GeoOrigin = DEFAULT_HOME   # WGS-84 origin of the swarm's local NED frame (EKF origin)
    emulator: dict[str, Any] = field(default_factory=dict)
    guidance: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    safety: SafetyParams = field(default_factory=SafetyParams)
    navigation: NavigationParams = field(default_factory=NavigationParams)

    @property
    def n(self) -> int:
        return len(self.sysids)

    # The home as three floats, for code written before ``home`` was a GeoOrigin; use ``home``.
    @property
    def home_lat_deg(self) -> float:
        return self.home.lat_deg

    @property
    def home_lon_deg(self) -> float:
        return self.home.lon_deg

    @property
    def home_alt_msl_m(self) -> float:
        return self.home.alt_m

    def slots(self, step_index: int) -> np.ndarray:
        """Goals (N,3) of schedule step ``step_index``."""
        return self.formations[self.schedule[step_index].formation]

    def threat_spheres(self, t_s: float) -> Spheres:
        """The threats at time ``t_s`` as spheres, for the field."""
        if not self.threats:
            return Spheres()
        pos = np.array([th.state_at(t_s, self.params.dt_s)[0] for th in self.threats])
        return Spheres(pos, np.array([th.radius_m for th in self.threats]))

    def threat_velocities(self, t_s: float) -> np.ndarray:
        """The threats' velocities (M,3) NED m/s at time ``t_s`` (Eq. 5)."""
        if not self.threats:
            return np.zeros((0, 3))
        return np.array([th.state_at(t_s, self.params.dt_s)[1] for th in self.threats])

    def index_of(self, sysid: int) -> int:
        """Row of vehicle ``sysid``; KeyError with the known sysids otherwise."""
        try:
            return self.sysids.index(sysid)
        except ValueError:
            raise KeyError(f"sysid {sysid} is not in scenario {self.name!r} (sysids {self.sysids[0]}..)") from None

    def with_params(self, **changes: object) -> Scenario:
        """A copy with some ``ApfParams`` fields changed (validated again; ``ApfParams.with_``)."""
        return replace(self, params=self.params.with_(**changes))


def parse_scenario(data: Any, source: str = "<memory>", *, check_geometry: bool = False) -> Scenario:
    """Validate a mapping (as read from YAML) into a :class:`Scenario`; ScenarioError otherwise.
    ``check_geometry``: also the geometry checks a file gets (``scenario_file``)."""
    from .scenario_file import parse_scenario as parse

    return parse(data, source, check_geometry=check_geometry)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file, its geometry included (no start or slot below the ground, no
    slot outside the geofence); ScenarioError naming file, key and fix on any problem."""
    from .scenario_file import load_scenario as load

    return load(path)


_SCHEMA_NAMES = {"ParamsModel", "SafetyModel", "NavigationModel", "RunModel", "VehicleModel", "VehicleGridModel",
                 "FormationModel", "ScheduleModel", "SphereModel", "CylinderModel", "ThreatModel", "GeofenceModel",
                 "HomeModel", "ScenarioModel", "DEFAULT_METHOD"}


def __getattr__(name: str) -> Any:
    """The pydantic schema's names, for code that imported them from here (import ``scenario_schema``)."""
    if name in _SCHEMA_NAMES:
        from . import scenario_schema

        return getattr(scenario_schema, name)
    if name == "from_model":
        from .scenario_file import from_model

        return from_model
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

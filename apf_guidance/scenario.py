"""Scenario configs: the YAML schema, validated once at load, and the typed scenario it yields.

One file drives the offline simulator, the emulator and the guidance nodes. All positions are local NED
in metres (z down: an altitude of 10 m is ``down = -10``). Validation uses pydantic; every error names the
file, the key path and what is wrong, e.g.::

    configs/x.yaml: params.v_max_mps: Input should be greater than 0 (got -1)

The ``emulator`` and ``guidance`` sections belong to those programs; they are kept as mappings here and
validated by ``sim_autopilot`` and ``apf_guidance.node`` at their own load.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from . import formations as fm
from .navigation import NavigationParams
from .obstacles import Cylinders, ObstacleSet, Spheres
from .params import METHODS, VARIANTS, ApfParams
from .safety import SafetyParams
from .schedule import ScheduleStep


class ScenarioError(ValueError):
    """A config that cannot be used; the message names the file, the key and the fix."""


Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Vec2 = tuple[Finite, Finite]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


_DEFAULTS = ApfParams()
# The method of a scenario that does not name one: the safest measured (docs/science.md, "Safety beyond
# the paper"). ApfParams() itself stays the paper's method.
DEFAULT_METHOD = "safe"


class ParamsModel(_Model):
    """Overrides of :class:`ApfParams`; omitted keys take the documented defaults."""

    dt_s: Positive = _DEFAULTS.dt_s
    rho0_m: Positive = _DEFAULTS.rho0_m
    v_max_mps: Positive = _DEFAULTS.v_max_mps
    a_max_mps2: Positive = _DEFAULTS.a_max_mps2
    k_att: NonNegative = _DEFAULTS.k_att
    k_rep: NonNegative = _DEFAULTS.k_rep
    beta: NonNegative = _DEFAULTS.beta
    gaussian_radius_m: Positive = _DEFAULTS.gaussian_radius_m
    k_u: NonNegative = _DEFAULTS.k_u
    k_fri: NonNegative = _DEFAULTS.k_fri
    mass_kg: Positive = _DEFAULTS.mass_kg
    interaction_range_m: Positive | None = _DEFAULTS.interaction_range_m
    variant: Literal[VARIANTS] = _DEFAULTS.variant  # type: ignore[valid-type]
    goal_factor_on_threats: bool = _DEFAULTS.goal_factor_on_threats
    body_size_m: Positive = _DEFAULTS.body_size_m
    min_clearance_m: Positive = _DEFAULTS.min_clearance_m
    method: Literal[METHODS] = DEFAULT_METHOD  # type: ignore[valid-type]


_SAFETY = SafetyParams()
_NAV = NavigationParams()


class SafetyModel(_Model):
    """Overrides of :class:`safety.SafetyParams` (used by ``params.method: safe``)."""

    pair_distance_m: Positive = _SAFETY.pair_distance_m
    obstacle_margin_m: Positive = _SAFETY.obstacle_margin_m
    threat_margin_m: Positive = _SAFETY.threat_margin_m
    geofence_margin_m: Positive = _SAFETY.geofence_margin_m
    braking_fraction: Annotated[float, Field(gt=0, le=1)] = _SAFETY.braking_fraction
    kappa_per_s: Positive = _SAFETY.kappa_per_s
    neighbour_share: Annotated[float, Field(gt=0, le=1)] = _SAFETY.neighbour_share
    extra_range_m: Positive = _SAFETY.extra_range_m
    threat_horizon_s: Positive = _SAFETY.threat_horizon_s
    threat_min_speed_mps: NonNegative = _SAFETY.threat_min_speed_mps
    rotation_gain_mps2: NonNegative = _SAFETY.rotation_gain_mps2
    rotation_range_m: Positive = _SAFETY.rotation_range_m
    veer_gain_mps2: NonNegative = _SAFETY.veer_gain_mps2
    veer_horizon_s: NonNegative = _SAFETY.veer_horizon_s
    stuck_turn_deg: Annotated[float, Field(ge=0, le=180)] = _SAFETY.stuck_turn_deg
    stuck_speed_mps: Positive = _SAFETY.stuck_speed_mps
    max_constraints: Annotated[int, Field(ge=1, le=16)] = _SAFETY.max_constraints
    absurd_speed_mps: Positive = _SAFETY.absurd_speed_mps


class NavigationModel(_Model):
    """Overrides of :class:`navigation.NavigationParams` (the geodesic attraction of ``method: safe``)."""

    enabled: bool = _NAV.enabled
    cell_m: Positive = _NAV.cell_m
    max_cells: Annotated[int, Field(ge=1000)] = _NAV.max_cells
    clearance_m: Positive = _NAV.clearance_m
    margin_m: Positive = _NAV.margin_m
    blend_m: Positive = _NAV.blend_m


class RunModel(_Model):
    duration_s: Positive = 60.0
    arrival_tolerance_m: Positive = 0.3


class VehicleModel(_Model):
    sysid: Annotated[int, Field(ge=1, le=250)]
    start_ned_m: Vec3


class VehicleGridModel(_Model):
    """``count`` vehicles on a grid (rows along north, columns along east), sysids from ``first_sysid``."""

    count: Annotated[int, Field(ge=1, le=250)]
    first_sysid: Annotated[int, Field(ge=1, le=250)] = 1
    center_ned_m: Vec3
    spacing_m: Positive
    columns: Annotated[int, Field(ge=1)] | None = None


class FormationModel(_Model):
    """A named set of slots: an explicit list, or a generated shape around ``center_ned_m``."""

    shape: Literal["explicit", "grid", "rectangle", "line", "cross", "circle"]
    slots_ned_m: list[Vec3] | None = None
    center_ned_m: Vec3 | None = None
    spacing_m: Positive | None = None
    columns: Annotated[int, Field(ge=1)] | None = None
    axis: Literal["north", "east"] = "east"
    radius_m: Positive | None = None

    @model_validator(mode="after")
    def _shape_keys(self) -> FormationModel:
        if self.shape == "explicit":
            if not self.slots_ned_m:
                raise ValueError("shape 'explicit' needs 'slots_ned_m': a list of [north, east, down]")
            return self
        if self.center_ned_m is None:
            raise ValueError(f"shape {self.shape!r} needs 'center_ned_m': [north, east, down]")
        if self.shape == "circle" and self.radius_m is None:
            raise ValueError("shape 'circle' needs 'radius_m'")
        if self.shape != "circle" and self.spacing_m is None:
            raise ValueError(f"shape {self.shape!r} needs 'spacing_m'")
        return self


class ScheduleModel(_Model):
    formation: str
    at_s: NonNegative | None = None
    after_arrival: bool = False
    hold_s: NonNegative = 0.0


class SphereModel(_Model):
    kind: Literal["sphere"] = "sphere"
    center_ned_m: Vec3
    radius_m: Positive


class CylinderModel(_Model):
    """A vertical solid cylinder (a building): from ``bottom_down_m`` (0: the ground) up to ``top_down_m``."""

    kind: Literal["cylinder"]
    center_ne_m: Vec2
    radius_m: Positive
    top_down_m: Finite
    bottom_down_m: Finite = 0.0

    @model_validator(mode="after")
    def _order(self) -> CylinderModel:
        if self.top_down_m >= self.bottom_down_m:
            raise ValueError("top_down_m must be above bottom_down_m (more negative: NED, z down)")
        return self


class ThreatModel(_Model):
    """A moving threat (paper Eq. 5): a sphere on a double-integrator path from ``start_ned_m``."""

    name: str | None = None
    start_ned_m: Vec3
    velocity_ned_mps: Vec3
    accel_ned_mps2: Vec3 = (0.0, 0.0, 0.0)
    radius_m: Positive = 0.5


class GeofenceModel(_Model):
    """The rectangular task area with altitude limits, as a NED box."""

    min_ned_m: Vec3
    max_ned_m: Vec3

    @model_validator(mode="after")
    def _order(self) -> GeofenceModel:
        if any(lo >= hi for lo, hi in zip(self.min_ned_m, self.max_ned_m, strict=True)):
            raise ValueError("every component of min_ned_m must be below max_ned_m")
        return self


class HomeModel(_Model):
    """Geodetic home / EKF origin of the local frame (WGS-84)."""

    lat_deg: Annotated[float, Field(ge=-90, le=90)] = 47.397742
    lon_deg: Annotated[float, Field(ge=-180, le=180)] = 8.545594
    alt_msl_m: Finite = 488.0


class ScenarioModel(_Model):
    name: str
    description: str = ""
    params: ParamsModel = ParamsModel()
    run: RunModel = RunModel()
    vehicles: list[VehicleModel] | VehicleGridModel
    formations: dict[str, FormationModel]
    schedule: list[ScheduleModel]
    obstacles: list[Annotated[SphereModel | CylinderModel, Field(discriminator="kind")]] = []
    threats: list[ThreatModel] = []
    geofence: GeofenceModel | None = None
    safety: SafetyModel = SafetyModel()
    navigation: NavigationModel = NavigationModel()
    home: HomeModel = HomeModel()
    emulator: dict[str, Any] = {}
    guidance: dict[str, Any] = {}

    @field_validator("schedule")
    @classmethod
    def _schedule_non_empty(cls, v: list[ScheduleModel]) -> list[ScheduleModel]:
        if not v:
            raise ValueError("needs at least one step, e.g. [{formation: NAME}]")
        if v[0].at_s not in (None, 0.0) or v[0].after_arrival:
            raise ValueError("the first step is active from the start: give it neither at_s nor after_arrival")
        for k, step in enumerate(v[1:], start=1):
            if (step.at_s is None) == (not step.after_arrival):
                raise ValueError(f"step {k} ({step.formation!r}) needs exactly one of at_s or after_arrival: true")
        return v

    @model_validator(mode="after")
    def _cross_checks(self) -> ScenarioModel:
        sysids = _vehicle_list(self.vehicles)[0]
        if not sysids:
            raise ValueError("vehicles: needs at least one vehicle")
        if len(set(sysids)) != len(sysids):
            raise ValueError("vehicles: sysids must be unique")
        if max(sysids) > 250:
            raise ValueError("vehicles: sysids must be at most 250 (grid first_sysid + count - 1)")
        for k, step in enumerate(self.schedule):
            if step.formation not in self.formations:
                raise ValueError(f"schedule[{k}].formation: unknown formation {step.formation!r}; "
                                 f"defined are {sorted(self.formations)}")
        for name, f in self.formations.items():
            if f.shape == "explicit" and len(f.slots_ned_m or []) < len(sysids):
                raise ValueError(f"formations.{name}: {len(f.slots_ned_m or [])} slots for {len(sysids)} vehicles")
        return self


def _vehicle_list(v: list[VehicleModel] | VehicleGridModel) -> tuple[list[int], np.ndarray]:
    if isinstance(v, VehicleGridModel):
        starts = fm.grid_slots(v.count, np.array(v.center_ned_m), v.spacing_m, v.columns)
        return list(range(v.first_sysid, v.first_sysid + v.count)), starts
    return [x.sysid for x in v], np.array([x.start_ned_m for x in v], dtype=float).reshape(-1, 3)


# --------------------------------------------------------------------------------------- typed scenario


@dataclass(frozen=True)
class Threat:
    """A moving threat on the discrete double-integrator law of paper Eq. 5 (NED, z down)."""

    name: str
    start_ned_m: np.ndarray
    velocity_ned_mps: np.ndarray
    accel_ned_mps2: np.ndarray
    radius_m: float

    def state_at(self, t_s: float, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity at time t: the Eq. 5 recursion in closed form, exact at t = k T."""
        pos = self.start_ned_m + self.velocity_ned_mps * t_s + 0.5 * self.accel_ned_mps2 * t_s * (t_s - dt_s)
        return pos, self.velocity_ned_mps + self.accel_ned_mps2 * t_s


@dataclass(frozen=True)
class Geofence:
    min_ned_m: np.ndarray
    max_ned_m: np.ndarray

    def contains(self, pos_ned_m: np.ndarray) -> np.ndarray:
        """(N,) bool: inside the box."""
        p = np.asarray(pos_ned_m).reshape(-1, 3)
        return np.all((p >= self.min_ned_m) & (p <= self.max_ned_m), axis=1)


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
    home_lat_deg: float
    home_lon_deg: float
    home_alt_msl_m: float
    emulator: dict[str, Any] = field(default_factory=dict)
    guidance: dict[str, Any] = field(default_factory=dict)
    source: str = "<memory>"
    safety: SafetyParams = field(default_factory=SafetyParams)
    navigation: NavigationParams = field(default_factory=NavigationParams)

    @property
    def n(self) -> int:
        return len(self.sysids)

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
        from dataclasses import replace

        return replace(self, params=self.params.with_(**changes))


def _formation_slots(f: FormationModel, n: int) -> np.ndarray:
    if f.shape == "explicit":
        return np.array(f.slots_ned_m[:n], dtype=float)
    c = np.array(f.center_ned_m, dtype=float)
    if f.shape in ("grid", "rectangle"):
        return fm.grid_slots(n, c, f.spacing_m, f.columns)
    if f.shape == "line":
        return fm.line_slots(n, c, f.spacing_m, f.axis)
    if f.shape == "cross":
        return fm.cross_slots(n, c, f.spacing_m)
    return fm.circle_slots(n, c, f.radius_m)


def from_model(m: ScenarioModel, source: str = "<memory>") -> Scenario:
    """The typed scenario of a validated model."""
    sysids, starts = _vehicle_list(m.vehicles)
    n = len(sysids)
    spheres = [o for o in m.obstacles if o.kind == "sphere"]
    cyls = [o for o in m.obstacles if o.kind == "cylinder"]
    obstacles = ObstacleSet(
        Spheres(np.array([o.center_ned_m for o in spheres], dtype=float).reshape(-1, 3),
                np.array([o.radius_m for o in spheres], dtype=float)),
        Cylinders(np.array([o.center_ne_m for o in cyls], dtype=float).reshape(-1, 2),
                  np.array([o.radius_m for o in cyls]), np.array([o.top_down_m for o in cyls]),
                  np.array([o.bottom_down_m for o in cyls])),
    )
    threats = tuple(
        Threat(t.name or f"threat{k + 1}", np.array(t.start_ned_m, float), np.array(t.velocity_ned_mps, float),
               np.array(t.accel_ned_mps2, float), t.radius_m)
        for k, t in enumerate(m.threats))
    params = ApfParams(**{f.name: getattr(m.params, f.name) for f in fields(ApfParams) if f.init})
    return Scenario(
        name=m.name, description=m.description, params=params, duration_s=m.run.duration_s,
        arrival_tolerance_m=m.run.arrival_tolerance_m, sysids=tuple(sysids), starts_ned_m=starts,
        formations={k: _formation_slots(f, n) for k, f in m.formations.items()},
        schedule=tuple(ScheduleStep(s.formation, s.at_s if k else None, s.after_arrival, s.hold_s)
                       for k, s in enumerate(m.schedule)),
        obstacles=obstacles, threats=threats,
        geofence=Geofence(np.array(m.geofence.min_ned_m), np.array(m.geofence.max_ned_m)) if m.geofence else None,
        home_lat_deg=m.home.lat_deg, home_lon_deg=m.home.lon_deg, home_alt_msl_m=m.home.alt_msl_m,
        emulator=dict(m.emulator), guidance=dict(m.guidance), source=source,
        safety=SafetyParams(**m.safety.model_dump()), navigation=NavigationParams(**m.navigation.model_dump()),
    )


# ``vehicles`` is a union (a list or a grid mapping): pydantic reports every branch under a label that is
# not a key. Keep only the branch of the input's type and drop the label, so the path is the file's own.
_VEHICLE_BRANCHES = {"list[VehicleModel]": list, "VehicleGridModel": dict}


def _format_errors(source: str, err: ValidationError, data: Any = None) -> str:
    lines = []
    vehicles = data.get("vehicles") if isinstance(data, dict) else None
    for e in err.errors():
        parts = list(e["loc"])
        if len(parts) >= 2 and parts[0] == "vehicles" and parts[1] in _VEHICLE_BRANCHES:
            if isinstance(vehicles, list | dict) and not isinstance(vehicles, _VEHICLE_BRANCHES[parts[1]]):
                continue
            del parts[1]
        msg = e["msg"].removeprefix("Value error, ")
        if not parts:  # a cross-check: its message starts with the key path itself
            lines.append(f"{source}: {msg}")
            continue
        loc = ".".join(str(p) for p in parts)
        if e["type"] == "extra_forbidden":
            msg = "unknown key (check its spelling against the README's config reference)"
        elif e["type"] == "missing" and parts and isinstance(parts[-1], int):
            msg = f"too few values: item {parts[-1]} is missing (e.g. [north, east, down])"
        elif e["type"] == "missing":
            msg = "required key is missing"
        got = e.get("input")
        got_s = "" if e["type"] in ("missing", "extra_forbidden") or isinstance(got, dict | list) else f" (got {got!r})"
        lines.append(f"{source}: {loc}: {msg}{got_s}")
    return "\n".join(lines)


def parse_scenario(data: Any, source: str = "<memory>") -> Scenario:
    """Validate a mapping (as read from YAML) into a :class:`Scenario`; ScenarioError otherwise."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the file must hold a mapping of keys (name, vehicles, ...), "
                            f"got {type(data).__name__}")
    try:
        model = ScenarioModel.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(_format_errors(source, err, data)) from None
    try:
        return from_model(model, source)
    except ValueError as err:  # e.g. ApfParams rejecting a combination
        raise ScenarioError(f"{source}: {err}") from None


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario YAML file; ScenarioError naming file, key and fix on any problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ScenarioError(f"{path}: cannot read the scenario file ({err.strerror})") from None
    except UnicodeDecodeError as err:
        raise ScenarioError(f"{path}: cannot read the scenario file (not UTF-8 text: {err.reason} "
                            f"at byte {err.start})") from None
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        raise ScenarioError(f"{path}: not valid YAML{where}: {getattr(err, 'problem', err)}") from None
    return parse_scenario(data, str(path))

"""The YAML schema of a scenario file (pydantic), validated once at load by ``scenario_file``.

Nothing here declares a gain twice: ``params``, ``safety`` and ``navigation`` are generated from
``ApfParams``, ``SafetyParams`` and ``NavigationParams`` (``config_model.model_of``), a formation's keys from
the shape registry ``formations.SHAPES``, and ``params.variant`` / ``params.method`` from the variant and
method registries. Unknown keys are errors everywhere. Positions are local NED metres (z down).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, create_model, field_validator, model_validator

from . import formations as fm
from .config_model import from_annotation, model_of
from .frames import DEFAULT_HOME
from .navigation import NavigationParams
from .params import ApfParams
from .safety_params import SafetyParams

Finite = Annotated[float, Field(allow_inf_nan=False)]
Positive = Annotated[float, Field(gt=0, allow_inf_nan=False)]
NonNegative = Annotated[float, Field(ge=0, allow_inf_nan=False)]
Vec3 = tuple[Finite, Finite, Finite]
Vec2 = tuple[Finite, Finite]

# The method of a scenario that does not name one: the safest measured (docs/science.md, "Safety beyond
# the paper"). ApfParams() itself stays the paper's method.
DEFAULT_METHOD = "safe"


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


ParamsModel = model_of(ApfParams, "ParamsModel", {"method": DEFAULT_METHOD},
                       "Overrides of ApfParams; omitted keys take the documented defaults (method: safe).")
SafetyModel = model_of(SafetyParams, "SafetyModel", doc="Overrides of SafetyParams (used by params.method: safe).")
NavigationModel = model_of(NavigationParams, "NavigationModel",
                           doc="Overrides of NavigationParams (the geodesic attraction of method: safe).")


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


# ------------------------------------------------------------------------------------------- formations


def _shape_key_types() -> dict[str, Any]:
    """Every key of every registered shape with its pydantic type; one type per key name."""
    core: dict[str, Any] = {}
    for shape in fm.SHAPES:
        for key in fm.shape_keys(shape):
            if core.setdefault(key.name, key.annotation) != key.annotation:
                raise TypeError(f"formations.SHAPES: key {key.name!r} of shape {shape!r} has another type "
                                "than the same key of an earlier shape; give it one type or another name")
    return {name: from_annotation(tp) for name, tp in core.items()}


class _FormationBase(_Model):
    """A named set of slots: an explicit list, or a registered shape around ``center_ned_m``."""

    @model_validator(mode="after")
    def _shape_keys(self) -> Any:
        given = {k for k in type(self).model_fields if k != "shape" and getattr(self, k) is not None}
        if self.shape == "explicit":
            if not self.slots_ned_m:
                raise ValueError("shape 'explicit' needs 'slots_ned_m': a list of [north, east, down]")
            extra = given - {"slots_ned_m"}
            if extra:
                raise ValueError(f"shape 'explicit' takes only 'slots_ned_m'; remove {sorted(extra)}")
            return self
        keys = fm.shape_keys(self.shape)
        if self.center_ned_m is None:
            raise ValueError(f"shape {self.shape!r} needs 'center_ned_m': [north, east, down]")
        for key in keys:
            if key.required and key.name not in given:
                raise ValueError(f"shape {self.shape!r} needs {key.name!r}")
        known = {"center_ned_m"} | {k.name for k in keys}
        extra = given - known
        if extra:
            raise ValueError(f"shape {self.shape!r} does not use {sorted(extra)}; remove them (its keys: "
                             f"{', '.join(['center_ned_m'] + [k.name for k in keys])})")
        return self

    def slots(self, n: int) -> np.ndarray:
        """The (n,3) slots, NED metres (an explicit list is cut to n)."""
        if self.shape == "explicit":
            return np.array(self.slots_ned_m[:n], dtype=float)
        return fm.shape_slots(self.shape, n, np.array(self.center_ned_m, dtype=float), self.model_dump())


def formation_model() -> type[BaseModel]:
    """The model of one ``formations`` entry for the shapes registered now: ``shape``, ``slots_ned_m``,
    ``center_ned_m`` and every key of every shape (checked per shape by ``_FormationBase``)."""
    return create_model(
        "FormationModel", __base__=_FormationBase,
        shape=(Literal[("explicit", *fm.SHAPES)], ...),
        slots_ned_m=(list[Vec3] | None, None),
        center_ned_m=(Vec3 | None, None),
        **{name: (tp | None, None) for name, tp in _shape_key_types().items()},
    )


FormationModel = formation_model()


class ScheduleModel(_Model):
    formation: str
    at_s: NonNegative | None = None
    after_arrival: bool = False
    hold_s: NonNegative = 0.0


# ---------------------------------------------------------------------------- obstacles, threats, fence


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
    """Geodetic home / EKF origin of the local frame (WGS-84); defaults: ``frames.DEFAULT_HOME``."""

    lat_deg: Annotated[float, Field(ge=-90, le=90)] = DEFAULT_HOME.lat_deg
    lon_deg: Annotated[float, Field(ge=-180, le=180)] = DEFAULT_HOME.lon_deg
    alt_msl_m: Finite = DEFAULT_HOME.alt_m


# ----------------------------------------------------------------------------------------- the file


class ScenarioModel(_Model):
    name: str
    description: str = ""
    params: ParamsModel = ParamsModel()  # type: ignore[valid-type]
    run: RunModel = RunModel()
    vehicles: list[VehicleModel] | VehicleGridModel
    formations: dict[str, FormationModel]  # type: ignore[valid-type]
    schedule: list[ScheduleModel]
    obstacles: list[Annotated[SphereModel | CylinderModel, Field(discriminator="kind")]] = []
    threats: list[ThreatModel] = []
    geofence: GeofenceModel | None = None
    safety: SafetyModel = SafetyModel()  # type: ignore[valid-type]
    navigation: NavigationModel = NavigationModel()  # type: ignore[valid-type]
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
        sysids = vehicle_list(self.vehicles)[0]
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


# ``vehicles`` is a union (a list or a grid mapping): pydantic labels each branch in the error path; the
# formatter keeps only the branch of the input's type and drops the label (config_errors.format_errors).
VEHICLE_BRANCHES = {"list[VehicleModel]": list, "VehicleGridModel": dict}


def vehicle_list(v: list[VehicleModel] | VehicleGridModel) -> tuple[list[int], np.ndarray]:
    """Sysids and starts (N,3) NED metres of the ``vehicles`` section, in file order."""
    if isinstance(v, VehicleGridModel):
        starts = fm.grid_slots(v.count, np.array(v.center_ned_m), v.spacing_m, v.columns)
        return list(range(v.first_sysid, v.first_sysid + v.count)), starts
    return [x.sysid for x in v], np.array([x.start_ned_m for x in v], dtype=float).reshape(-1, 3)

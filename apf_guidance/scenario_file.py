"""Reading a scenario file: YAML, the schema (``scenario_schema``), then the geometry checks, into the typed
``scenario.Scenario``. Every problem is a ``ScenarioError`` with one line per problem naming the file, the
key path and the fix (``config_errors.format_errors`` for the schema's).

Geometry checks (issue 12: such configs used to load and then fail with "arrived 0/9" and no reason): no
start or slot below the ground (NED down > ``GROUND_TOLERANCE_M``: the ground is down = 0 at ``home``), and
no slot outside the geofence. They apply to files (:func:`load_scenario`) and on request to mappings
(``parse_scenario(..., check_geometry=True)``); the benchmark generators build synthetic scenes in free
space (no ground, some starts below down = 0) and tests build deliberately bad goals, so a mapping is not
checked by default.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml
from pydantic import ValidationError

from .config_errors import format_errors
from .config_model import section_of
from .frames import GeoOrigin
from .geofence import Geofence
from .navigation import NavigationParams
from .obstacles import Cylinders, ObstacleSet, Spheres
from .params import ApfParams
from .safety_params import SafetyParams
from .scenario import Scenario, ScenarioError
from .scenario_schema import VEHICLE_BRANCHES, ScenarioModel, VehicleGridModel, vehicle_list
from .schedule import ScheduleStep
from .threats import Threat

# A start or slot deeper than this below the ground (NED down > 0 about home) is rejected.
GROUND_TOLERANCE_M = 0.1


def from_model(m: ScenarioModel, source: str = "<memory>") -> Scenario:
    """The typed scenario of a validated model."""
    sysids, starts = vehicle_list(m.vehicles)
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
    return Scenario(
        name=m.name, description=m.description, params=section_of(m.params, ApfParams), duration_s=m.run.duration_s,
        arrival_tolerance_m=m.run.arrival_tolerance_m, sysids=tuple(sysids), starts_ned_m=starts,
        formations={k: f.slots(n) for k, f in m.formations.items()},
        schedule=tuple(ScheduleStep(s.formation, s.at_s if k else None, s.after_arrival, s.hold_s)
                       for k, s in enumerate(m.schedule)),
        obstacles=obstacles, threats=threats,
        geofence=Geofence(np.array(m.geofence.min_ned_m), np.array(m.geofence.max_ned_m)) if m.geofence else None,
        home=GeoOrigin(m.home.lat_deg, m.home.lon_deg, m.home.alt_msl_m),
        emulator=dict(m.emulator), guidance=dict(m.guidance), source=source,
        safety=section_of(m.safety, SafetyParams), navigation=section_of(m.navigation, NavigationParams),
    )


def _fmt(p: np.ndarray) -> str:
    return "[" + ", ".join(f"{x:g}" for x in p) + "]"


def _close_pairs(p: np.ndarray, limit_m: float) -> list[tuple[int, int]]:
    """Index pairs (j < k) of rows of ``p`` closer than ``limit_m`` (at most 5: one line each is enough)."""
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=2)
    j, k = np.nonzero(np.triu(d < limit_m, 1))
    return list(zip(j.tolist(), k.tolist(), strict=True))[:5]


def _dist(p: np.ndarray, j: int, k: int) -> str:
    return f"{float(np.linalg.norm(p[j] - p[k])):.2g}"


def geometry_problems(m: ScenarioModel, sc: Scenario) -> list[str]:
    """``key.path: problem; fix`` for every start or slot below the ground, every slot outside the fence, two
    slots closer than the body size and every slot inside (or touching) an obstacle."""
    out = []
    grid = isinstance(m.vehicles, VehicleGridModel)
    deep = np.flatnonzero(sc.starts_ned_m[:, 2] > GROUND_TOLERANCE_M)
    if grid and len(deep):
        out.append(f"vehicles.center_ned_m: the grid starts {sc.starts_ned_m[deep[0], 2]:g} m below the ground "
                   "(NED: down is positive below home; an altitude of 10 m is down = -10); give a negative down")
    for k in ([] if grid else deep):
        out.append(f"vehicles.{k}.start_ned_m: sysid {sc.sysids[k]} starts {sc.starts_ned_m[k, 2]:g} m below the "
                   "ground (NED: down is positive below home; an altitude of 10 m is down = -10); give a down <= 0")
    # (starts closer than the body size are allowed: the emulator's collision detection is tested from one)
    body = sc.params.body_size_m
    fence = sc.geofence
    for name, slots in sc.formations.items():
        for j, k in _close_pairs(slots, body):
            out.append(f"formations.{name}: slots {j} and {k} (sysid {sc.sysids[j]}, {sc.sysids[k]}) are "
                       f"{_dist(slots, j, k)} m apart, closer than the body size {body:g} m; spread the slots")
        if len(sc.obstacles):
            rho, _ = sc.obstacles.clearance(slots)
            for k in np.flatnonzero(rho.min(axis=1) < 0.5 * body):
                out.append(f"formations.{name}: slot {k} (sysid {sc.sysids[k]}) at {_fmt(slots[k])} is "
                           f"{max(rho[k].min(), 0.0):g} m from an obstacle's surface (inside or touching it; a UAV "
                           f"needs {0.5 * body:g} m); move the slot or the obstacle")
        f = m.formations[name]
        explicit = f.shape == "explicit"
        for k in np.flatnonzero(slots[:, 2] > GROUND_TOLERANCE_M):
            key = f"formations.{name}.slots_ned_m.{k}" if explicit else f"formations.{name}.center_ned_m"
            out.append(f"{key}: slot {k} (sysid {sc.sysids[k]}) is {slots[k, 2]:g} m below the ground (NED: "
                       "down is positive below home); give a negative down")
            if not explicit:
                break
        if fence is None:
            continue
        for k in np.flatnonzero(~fence.contains(slots)):
            key = f"formations.{name}.slots_ned_m.{k}" if explicit else f"formations.{name}"
            fix = ("move the slot inside" if explicit else
                   "move center_ned_m or shrink the shape (spacing_m / radius_m) so that every slot is inside")
            out.append(f"{key}: slot {k} (sysid {sc.sysids[k]}) at {_fmt(slots[k])} is outside the geofence "
                       f"(min_ned_m {_fmt(fence.min_ned_m)}, max_ned_m {_fmt(fence.max_ned_m)}); {fix}, or widen "
                       "the geofence")
    return out


def parse_scenario(data: Any, source: str = "<memory>", *, check_geometry: bool = False) -> Scenario:
    """Validate a mapping (as read from YAML) into a :class:`Scenario`; ScenarioError otherwise.
    ``check_geometry``: also reject starts/slots below the ground and slots outside the geofence."""
    if not isinstance(data, dict):
        raise ScenarioError(f"{source}: the file must hold a mapping of keys (name, vehicles, ...), "
                            f"got {type(data).__name__}")
    try:
        model = ScenarioModel.model_validate(data)
    except ValidationError as err:
        raise ScenarioError(format_errors(err, source, model=ScenarioModel, data=data,
                                          union_labels=VEHICLE_BRANCHES)) from None
    try:
        sc = from_model(model, source)
    except ValueError as err:  # e.g. ApfParams rejecting a combination
        raise ScenarioError(f"{source}: {err}") from None
    problems = geometry_problems(model, sc) if check_geometry else []
    if problems:
        raise ScenarioError("\n".join(f"{source}: {p}" for p in problems))
    return sc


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
    return parse_scenario(data, str(path), check_geometry=True)

"""The one MCAP log schema family: offline runs, emulator ground truth and live guidance nodes.

Every program writes the same channels with JSON messages described by JSON schemas, so one reader,
one set of plots and Foxglove work on all of them.

Time base: an MCAP message's ``log_time`` (and ``publish_time``) is the *scenario time* in integer
nanoseconds since the scenario's t = 0 (not wall-clock time; negative times are rejected). The same
time is repeated as ``t_s`` (float seconds) in every apf.* payload; the reader uses ``t_s``.

Frames: every apf.* payload is local NED in metres, z down (fields end in ``_ned_m``, ``_ned_mps`` ...).
The Foxglove scene messages (``foxglove.*`` schemas) are drawn in a frame called ``ned`` with the same
NED numbers, and ``/tf`` carries a transform from the right-handed ENU frame ``world`` (x east, y north,
z up) to ``ned`` (a 180-degree rotation about the north-east bisector), so Foxglove's 3D panel shows
altitude up when its display frame is ``world``.

Channels (see docs/offline.md for every field):

- ``/scenario`` (apf.Scenario), ``/scene/scenario`` (foxglove.SceneUpdate), ``/tf`` (foxglove.FrameTransforms):
  static, written once by :meth:`RunLogWriter.scenario` at t = 0.
- ``/cluster/state`` (apf.ClusterState): all N vehicles of one :meth:`RunLogWriter.vehicle_states`
  call in one message; written by multi-vehicle sources at every call.
- ``/uav/<sysid>/state`` (apf.VehicleState): one vehicle; every call for single-vehicle sources (a
  node), decimated to ``vehicle_period_s`` for cluster sources (they are copies for Foxglove plots).
- ``/scene/vehicles`` (foxglove.SceneUpdate), decimated to ``scene_period_s``.
- ``/threats`` (apf.Threats) every call, ``/scene/threats`` (foxglove.SceneUpdate) decimated.
- ``/events`` (apf.Event) and ``/log`` (foxglove.Log): mode changes, arming, collisions, warnings.
- any other topic through :meth:`RunLogWriter.json` (loop timing, link statistics, ...).
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from .obstacles import Cylinders, ObstacleSet, Spheres

SCHEMA_VERSION = "1"
METADATA_NAME = "apf_run"
NED_FRAME = "ned"
WORLD_FRAME = "world"
FORCE_NAMES = ("attraction", "repulsion", "interaction", "friction")
_SQRT_HALF = math.sqrt(0.5)
# Rotation of the NED axes in ENU (x, y, z, w): 180 degrees about (1, 1, 0)/sqrt(2).
ENU_TO_NED_QUATERNION = (_SQRT_HALF, _SQRT_HALF, 0.0, 0.0)

try:  # chunk compression needs the optional zstandard package; without it files are written plain
    import zstandard  # noqa: F401

    _COMPRESSION = CompressionType.ZSTD
except ImportError:  # pragma: no cover - depends on the environment
    _COMPRESSION = CompressionType.NONE


# ------------------------------------------------------------------------------------ JSON schemas
# Written by hand from Foxglove's message definitions (the names make Foxglove recognise them).

def _num() -> dict:
    return {"type": "number"}


def _obj(props: Mapping[str, dict], title: str | None = None, required: Iterable[str] = ()) -> dict:
    out: dict[str, Any] = {"type": "object", "properties": dict(props)}
    if title:
        out["title"] = title
    if required:
        out["required"] = list(required)
    return out


def _arr(items: dict) -> dict:
    return {"type": "array", "items": items}


def _time() -> dict:
    return _obj({"sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0}})


_VEC3 = _obj({"x": _num(), "y": _num(), "z": _num()})
_QUAT = _obj({"x": _num(), "y": _num(), "z": _num(), "w": _num()})
_POSE = _obj({"position": _VEC3, "orientation": _QUAT})
_COLOR = _obj({"r": _num(), "g": _num(), "b": _num(), "a": _num()})
_SPHERE = _obj({"pose": _POSE, "size": _VEC3, "color": _COLOR})
_CUBE = _SPHERE
_CYLINDER = _obj({"pose": _POSE, "size": _VEC3, "bottom_scale": _num(), "top_scale": _num(), "color": _COLOR})
_LINE = _obj({"type": {"type": "integer", "description": "0 LINE_STRIP, 1 LINE_LOOP, 2 LINE_LIST"},
              "pose": _POSE, "thickness": _num(), "scale_invariant": {"type": "boolean"},
              "points": _arr(_VEC3), "color": _COLOR, "colors": _arr(_COLOR),
              "indices": _arr({"type": "integer"})})
_TEXT = _obj({"pose": _POSE, "billboard": {"type": "boolean"}, "font_size": _num(),
              "scale_invariant": {"type": "boolean"}, "color": _COLOR, "text": {"type": "string"}})
_ARROW = _obj({"pose": _POSE, "shaft_length": _num(), "shaft_diameter": _num(), "head_length": _num(),
               "head_diameter": _num(), "color": _COLOR})
_ENTITY = _obj({
    "timestamp": _time(), "frame_id": {"type": "string"}, "id": {"type": "string"}, "lifetime": _time(),
    "frame_locked": {"type": "boolean"},
    "metadata": _arr(_obj({"key": {"type": "string"}, "value": {"type": "string"}})),
    "arrows": _arr(_ARROW), "cubes": _arr(_CUBE), "spheres": _arr(_SPHERE), "cylinders": _arr(_CYLINDER),
    "lines": _arr(_LINE), "triangles": _arr({"type": "object"}), "texts": _arr(_TEXT),
    "models": _arr({"type": "object"}),
})

FOXGLOVE_SCHEMAS: dict[str, dict] = {
    "foxglove.SceneUpdate": _obj({
        "deletions": _arr(_obj({"timestamp": _time(), "type": {"type": "integer"}, "id": {"type": "string"}})),
        "entities": _arr(_ENTITY)}, "foxglove.SceneUpdate"),
    "foxglove.FrameTransforms": _obj({"transforms": _arr(_obj({
        "timestamp": _time(), "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
        "translation": _VEC3, "rotation": _QUAT}))}, "foxglove.FrameTransforms"),
    "foxglove.Log": _obj({
        "timestamp": _time(), "level": {"type": "integer", "description": "1 DEBUG 2 INFO 3 WARNING 4 ERROR 5 FATAL"},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer", "minimum": 0}}, "foxglove.Log"),
}

_V3 = {"type": "array", "items": _num(), "minItems": 3, "maxItems": 3}
_V3S = _arr(_V3)
_FORCES = {"type": "object", "additionalProperties": _V3,
           "description": "field force components (N, before the mass and the limits), NED"}
_FORCES_N = {"type": "object", "additionalProperties": _V3S}

APF_SCHEMAS: dict[str, dict] = {
    "apf.VehicleState": _obj({
        "t_s": _num(), "sysid": {"type": "integer"}, "pos_ned_m": _V3, "vel_ned_mps": _V3,
        "goal_ned_m": _V3, "accel_ned_mps2": {**_V3, "description": "commanded acceleration after limits"},
        "forces_ned_n": _FORCES}, "apf.VehicleState", ("t_s", "sysid", "pos_ned_m", "vel_ned_mps")),
    "apf.ClusterState": _obj({
        "t_s": _num(), "sysids": _arr({"type": "integer"}), "pos_ned_m": _V3S, "vel_ned_mps": _V3S,
        "goal_ned_m": _V3S, "accel_ned_mps2": _V3S, "forces_ned_n": _FORCES_N},
        "apf.ClusterState", ("t_s", "sysids", "pos_ned_m", "vel_ned_mps")),
    "apf.Threats": _obj({"t_s": _num(), "names": _arr({"type": "string"}), "pos_ned_m": _V3S,
                         "radii_m": _arr(_num())}, "apf.Threats", ("t_s", "names", "pos_ned_m", "radii_m")),
    "apf.Event": _obj({"t_s": _num(), "sysid": {"type": ["integer", "null"]}, "kind": {"type": "string"},
                       "text": {"type": "string"}}, "apf.Event", ("t_s", "kind", "text")),
    "apf.Scenario": _obj({
        "name": {"type": "string"}, "description": {"type": "string"}, "source": {"type": "string"},
        "params": {"type": "object"}, "duration_s": _num(), "arrival_tolerance_m": _num(),
        "sysids": _arr({"type": "integer"}), "starts_ned_m": _V3S,
        "formations": {"type": "object", "additionalProperties": _V3S},
        "schedule": _arr({"type": "object"}),
        "obstacles": _obj({
            "spheres": _obj({"centres_ned_m": _V3S, "radii_m": _arr(_num())}),
            "cylinders": _obj({"axes_ne_m": _arr(_arr(_num())), "radii_m": _arr(_num()),
                               "tops_down_m": _arr(_num()), "bottoms_down_m": _arr(_num())})}),
        "threats": _arr({"type": "object"}),
        "geofence": {"type": ["object", "null"]},
        "home": {"type": "object"}}, "apf.Scenario"),
}

_LOG_LEVEL = {"collision": 4, "error": 4, "fatal": 5, "warning": 3, "debug": 1}


# --------------------------------------------------------------------------------- Foxglove helpers

def _stamp(t_s: float) -> dict:
    ns = _to_ns(t_s)
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def _to_ns(t_s: float) -> int:
    if not math.isfinite(t_s) or t_s < 0:
        raise ValueError(f"log time must be scenario time >= 0 s, got {t_s!r}")
    return int(round(t_s * 1e9))


def _pose(p: Iterable[float]) -> dict:
    x, y, z = (float(v) for v in p)
    return {"position": {"x": x, "y": y, "z": z}, "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0}}


def _color(r: float, g: float, b: float, a: float = 1.0) -> dict:
    return {"r": r, "g": g, "b": b, "a": a}


def _size(x: float, y: float, z: float) -> dict:
    return {"x": float(x), "y": float(y), "z": float(z)}


def _entity(t_s: float, eid: str, **prims: list) -> dict:
    return {"timestamp": _stamp(t_s), "frame_id": NED_FRAME, "id": eid, "lifetime": {"sec": 0, "nsec": 0},
            "frame_locked": True, "metadata": [], **prims}


def world_to_ned_transform(t_s: float = 0.0) -> dict:
    """The foxglove.FrameTransforms payload placing ``ned`` in the ENU ``world`` frame."""
    x, y, z, w = ENU_TO_NED_QUATERNION
    return {"transforms": [{"timestamp": _stamp(t_s), "parent_frame_id": WORLD_FRAME,
                            "child_frame_id": NED_FRAME, "translation": {"x": 0.0, "y": 0.0, "z": 0.0},
                            "rotation": {"x": x, "y": y, "z": z, "w": w}}]}


def scenario_scene(scenario: Any, t_s: float = 0.0) -> dict:
    """foxglove.SceneUpdate of the static world: obstacle spheres, cylinders, geofence box, formation slots."""
    obs = scenario.obstacles
    grey = _color(0.55, 0.55, 0.6, 0.8)
    spheres = [{"pose": _pose(c), "size": _size(2 * r, 2 * r, 2 * r), "color": grey}
               for c, r in zip(obs.spheres.centres_m, obs.spheres.radii_m, strict=True)]
    cyls = obs.cylinders
    cylinders = []
    for ne, r, top, bottom in zip(cyls.axes_ne_m, cyls.radii_m, cyls.tops_down_m, cyls.bottoms_down_m, strict=True):
        # Foxglove's cylinder axis is the local z axis: in the ned frame that is "down", height bottom - top.
        cylinders.append({"pose": _pose((ne[0], ne[1], 0.5 * (top + bottom))),
                          "size": _size(2 * r, 2 * r, bottom - top), "bottom_scale": 1.0, "top_scale": 1.0,
                          "color": grey})
    entities = [_entity(t_s, "obstacles", spheres=spheres, cylinders=cylinders)]
    if scenario.geofence is not None:
        lo, hi = scenario.geofence.min_ned_m, scenario.geofence.max_ned_m
        corners = [np.where([i & 1, i & 2, i & 4], hi, lo) for i in range(8)]
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        pts = [{"x": float(c[0]), "y": float(c[1]), "z": float(c[2])} for e in edges for c in (corners[e[0]], corners[e[1]])]
        entities.append(_entity(t_s, "geofence", lines=[{
            "type": 2, "pose": _pose((0, 0, 0)), "thickness": 2.0, "scale_invariant": True, "points": pts,
            "color": _color(1.0, 0.6, 0.0, 0.8), "colors": [], "indices": []}]))
    for name, slots in scenario.formations.items():
        entities.append(_entity(t_s, f"formation/{name}", cubes=[
            {"pose": _pose(s), "size": _size(0.2, 0.2, 0.2), "color": _color(0.2, 0.8, 0.2, 0.5)} for s in slots]))
    return {"deletions": [], "entities": entities}


def _vehicle_scene(t_s: float, sysids: list[int], pos: np.ndarray, goal: np.ndarray | None,
                   accel: np.ndarray | None, diameter_m: float) -> dict:
    blue = _color(0.1, 0.45, 1.0, 1.0)
    white = _color(1.0, 1.0, 1.0, 1.0)
    ents = []
    for i, sid in enumerate(sysids):
        p = pos[i]
        prims: dict[str, list] = {
            "spheres": [{"pose": _pose(p), "size": _size(diameter_m, diameter_m, diameter_m), "color": blue}],
            "texts": [{"pose": _pose((p[0], p[1], p[2] - diameter_m)), "billboard": True, "font_size": 12.0,
                       "scale_invariant": True, "color": white, "text": str(sid)}]}
        if goal is not None:
            prims["cubes"] = [{"pose": _pose(goal[i]), "size": _size(0.15, 0.15, 0.15),
                               "color": _color(0.2, 0.9, 0.2, 0.7)}]
        if accel is not None:
            a = accel[i]
            a_norm = float(np.linalg.norm(a))
            if a_norm > 1e-9:
                # Arrow along +x of its pose: the quaternion turning +x onto u is (x cross u, 1 + x.u).
                u = a / a_norm
                qx, qy, qz, qw = 0.0, -u[2], u[1], 1.0 + u[0]
                qn = math.sqrt(qx * qx + qy * qy + qz * qz + qw * qw)
                q = (0.0, 0.0, 1.0, 0.0) if qn < 1e-9 else (qx / qn, qy / qn, qz / qn, qw / qn)
                pose = {"position": {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])},
                        "orientation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])}}
                length = 0.1 * a_norm
                prims["arrows"] = [{"pose": pose, "shaft_length": length, "shaft_diameter": 0.05,
                                    "head_length": 0.15, "head_diameter": 0.12, "color": _color(1.0, 0.3, 0.3)}]
        ents.append(_entity(t_s, f"uav/{sid}", **prims))
    return {"deletions": [], "entities": ents}


def _threat_scene(t_s: float, names: list[str], pos: np.ndarray, radii: np.ndarray) -> dict:
    red = _color(0.95, 0.15, 0.15, 0.8)
    ents = [_entity(t_s, f"threat/{n}", spheres=[{"pose": _pose(p), "size": _size(2 * r, 2 * r, 2 * r), "color": red}],
                    texts=[{"pose": _pose((p[0], p[1], p[2] - r - 0.3)), "billboard": True, "font_size": 12.0,
                            "scale_invariant": True, "color": red, "text": n}])
            for n, p, r in zip(names, pos, radii, strict=True)]
    return {"deletions": [], "entities": ents}


def scenario_payload(scenario: Any) -> dict:
    """The apf.Scenario message: everything static about a run, NED metres."""
    obs = scenario.obstacles
    return {
        "name": scenario.name, "description": scenario.description, "source": str(scenario.source),
        "params": asdict(scenario.params), "duration_s": scenario.duration_s,
        "arrival_tolerance_m": scenario.arrival_tolerance_m, "sysids": list(scenario.sysids),
        "starts_ned_m": np.asarray(scenario.starts_ned_m, float).tolist(),
        "formations": {k: np.asarray(v, float).tolist() for k, v in scenario.formations.items()},
        "schedule": [asdict(s) for s in scenario.schedule],
        "obstacles": {
            "spheres": {"centres_ned_m": obs.spheres.centres_m.tolist(), "radii_m": obs.spheres.radii_m.tolist()},
            "cylinders": {"axes_ne_m": obs.cylinders.axes_ne_m.tolist(), "radii_m": obs.cylinders.radii_m.tolist(),
                          "tops_down_m": obs.cylinders.tops_down_m.tolist(),
                          "bottoms_down_m": obs.cylinders.bottoms_down_m.tolist()}},
        "threats": [{"name": th.name, "start_ned_m": th.start_ned_m.tolist(),
                     "velocity_ned_mps": th.velocity_ned_mps.tolist(), "accel_ned_mps2": th.accel_ned_mps2.tolist(),
                     "radius_m": th.radius_m} for th in scenario.threats],
        "geofence": None if scenario.geofence is None else {
            "min_ned_m": scenario.geofence.min_ned_m.tolist(), "max_ned_m": scenario.geofence.max_ned_m.tolist()},
        "home": {"lat_deg": scenario.home_lat_deg, "lon_deg": scenario.home_lon_deg,
                 "alt_msl_m": scenario.home_alt_msl_m},
    }


def obstacles_from_payload(payload: Mapping[str, Any] | None) -> ObstacleSet:
    """The ObstacleSet (NED) of an apf.Scenario payload; empty when there is none."""
    if not payload:
        return ObstacleSet(Spheres(), Cylinders())
    s, c = payload["obstacles"]["spheres"], payload["obstacles"]["cylinders"]
    return ObstacleSet(Spheres(np.array(s["centres_ned_m"], float), np.array(s["radii_m"], float)),
                       Cylinders(np.array(c["axes_ne_m"], float), np.array(c["radii_m"], float),
                                 np.array(c["tops_down_m"], float), np.array(c["bottoms_down_m"], float)))


# ------------------------------------------------------------------------------------------- writer

def _rows(arr: np.ndarray | None, n: int, name: str, decimals: int | None) -> list | None:
    if arr is None:
        return None
    a = np.asarray(arr, dtype=float).reshape(n, 3) if n else np.zeros((0, 3))
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite")
    if decimals is not None:
        a = np.round(a, decimals) + 0.0  # + 0.0 turns -0.0 into 0.0 (shorter JSON)
    return a.tolist()


class RunLogWriter:
    """Writes one run log (one source) as MCAP with JSON messages.

    ``source`` is ``"offline"``, ``"emulator"`` or ``"node:<sysid>"``; it goes into the MCAP metadata
    record ``apf_run`` together with ``metadata`` (values stringified), the schema version and the
    time base. ``decimals`` rounds every logged number (None: full float precision, exact round trip;
    the default 6 keeps micrometres and halves the file). ``scene_period_s`` and ``vehicle_period_s``
    decimate the Foxglove scene and, for cluster sources, the per-vehicle copies (scenario seconds).
    ``cluster``: write ``/cluster/state`` (None: yes when the first ``vehicle_states`` call has N > 1).
    """

    def __init__(self, path: str | Path, source: str, metadata: Mapping[str, Any] | None = None, *,
                 decimals: int | None = 6, scene_period_s: float = 0.1, vehicle_period_s: float = 0.1,
                 cluster: bool | None = None, vehicle_diameter_m: float = 0.5) -> None:
        if not (source in ("offline", "emulator") or (source.startswith("node:") and source[5:].isdigit())):
            raise ValueError(f"source must be 'offline', 'emulator' or 'node:<sysid>', got {source!r}")
        self.path = Path(path)
        self.source = source
        self.decimals = decimals
        self.scene_period_s = scene_period_s
        self.vehicle_period_s = vehicle_period_s
        self.vehicle_diameter_m = vehicle_diameter_m
        self._cluster = cluster
        self._file = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, compression=_COMPRESSION, chunk_size=4 * 1024 * 1024)
        self._writer.start(profile="", library="apf-guidance")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._last: dict[str, float] = {}
        self._closed = False
        meta = {"source": source, "schema_version": SCHEMA_VERSION,
                "time_base": "log_time = scenario time in ns since t=0; payload t_s in seconds",
                "frame": "local NED metres, z down; Foxglove frame 'ned' under ENU 'world'"}
        meta.update({str(k): v if isinstance(v, str) else json.dumps(v, default=str) for k, v in (metadata or {}).items()})
        self._writer.add_metadata(METADATA_NAME, meta)

    # -- context manager
    def __enter__(self) -> RunLogWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Finish the MCAP (summary, indexes) and close the file; idempotent."""
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._file.close()

    # -- low level
    def _channel(self, topic: str, schema_name: str, schema: dict | None = None) -> int:
        cid = self._channels.get(topic)
        if cid is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                body = schema or FOXGLOVE_SCHEMAS.get(schema_name) or APF_SCHEMAS[schema_name]
                sid = self._writer.register_schema(schema_name, "jsonschema", json.dumps(body).encode())
                self._schemas[schema_name] = sid
            cid = self._writer.register_channel(topic, "json", sid, {"frame": NED_FRAME, "source": self.source})
            self._channels[topic] = cid
        return cid

    def _write(self, topic: str, schema_name: str, t_s: float, payload: Mapping[str, Any] | str,
               schema: dict | None = None) -> None:
        if self._closed:
            raise ValueError(f"{self.path}: log is closed")
        cid = self._channel(topic, schema_name, schema)
        data = payload if isinstance(payload, str) else json.dumps(payload, separators=(",", ":"))
        ns = _to_ns(t_s)
        self._writer.add_message(cid, ns, data.encode(), ns)

    def _due(self, key: str, t_s: float, period_s: float) -> bool:
        last = self._last.get(key)
        if last is None or t_s - last >= period_s - 1e-9 or t_s < last:
            self._last[key] = t_s
            return True
        return False

    # -- public API
    def scenario(self, scenario: Any, t_s: float = 0.0) -> None:
        """Static description: apf.Scenario on /scenario, its Foxglove scene on /scene/scenario, and /tf."""
        self.vehicle_diameter_m = float(scenario.params.body_size_m)
        self._write("/tf", "foxglove.FrameTransforms", t_s, world_to_ned_transform(t_s))
        self._write("/scenario", "apf.Scenario", t_s, scenario_payload(scenario))
        self._write("/scene/scenario", "foxglove.SceneUpdate", t_s, scenario_scene(scenario, t_s))

    def vehicle_states(self, t_s: float, sysids: Iterable[int], pos_ned_m: np.ndarray, vel_ned_mps: np.ndarray,
                       goal_ned_m: np.ndarray | None = None, accel_ned_mps2: np.ndarray | None = None,
                       forces: Mapping[str, np.ndarray] | None = None) -> None:
        """States of N >= 1 vehicles at scenario time ``t_s``: arrays (N,3) NED (or (3,) for N = 1).

        ``forces`` maps a component name (attraction, repulsion, interaction, friction, ...) to (N,3)
        field forces in newtons, NED. ``accel_ned_mps2`` is the commanded acceleration after the limits.
        """
        ids = [int(s) for s in (sysids if isinstance(sysids, Iterable) else [sysids])]
        n = len(ids)
        if n == 0:
            raise ValueError("vehicle_states needs at least one vehicle")
        pos, vel, goal, acc, frc = self._state_rows(n, pos_ned_m, vel_ned_mps, goal_ned_m, accel_ned_mps2,
                                                    forces or {})
        if self._cluster is None:
            self._cluster = n > 1
        t = float(t_s)
        if self._cluster:
            msg: dict[str, Any] = {"t_s": t, "sysids": ids, "pos_ned_m": pos, "vel_ned_mps": vel}
            if goal is not None:
                msg["goal_ned_m"] = goal
            if acc is not None:
                msg["accel_ned_mps2"] = acc
            if frc:
                msg["forces_ned_n"] = frc
            self._write("/cluster/state", "apf.ClusterState", t, msg)
        if not self._cluster or self._due("/uav/*/state", t, self.vehicle_period_s):
            for i, sid in enumerate(ids):
                one: dict[str, Any] = {"t_s": t, "sysid": sid, "pos_ned_m": pos[i], "vel_ned_mps": vel[i]}
                if goal is not None:
                    one["goal_ned_m"] = goal[i]
                if acc is not None:
                    one["accel_ned_mps2"] = acc[i]
                if frc:
                    one["forces_ned_n"] = {k: v[i] for k, v in frc.items()}
                self._write(f"/uav/{sid}/state", "apf.VehicleState", t, one)
        if self._due("/scene/vehicles", t, self.scene_period_s):
            self._write("/scene/vehicles", "foxglove.SceneUpdate", t, _vehicle_scene(
                t, ids, np.asarray(pos, float),
                None if goal is None else np.asarray(goal, float),
                None if acc is None else np.asarray(acc, float), self.vehicle_diameter_m))

    def _state_rows(self, n: int, pos: Any, vel: Any, goal: Any, acc: Any, forces: Mapping[str, Any]) -> tuple:
        """The arrays of :meth:`vehicle_states` as rounded nested lists, checked and rounded in one pass
        (on a non-finite value, per array, so that the error names it)."""
        named = [("pos_ned_m", pos), ("vel_ned_mps", vel), ("goal_ned_m", goal), ("accel_ned_mps2", acc),
                 *((f"forces[{k}]", v) for k, v in forces.items())]
        present = [(name, a) for name, a in named if a is not None]
        try:
            stack = np.concatenate([np.asarray(a, dtype=float).reshape(n, 3) for _, a in present])
        except ValueError:
            stack = None
        if stack is None or not np.isfinite(stack).all():
            rows = {name: _rows(a, n, name, self.decimals) for name, a in present}   # raises, naming the array
        else:
            if self.decimals is not None:
                stack = np.round(stack, self.decimals) + 0.0
            flat = stack.tolist()
            rows = {name: flat[k * n:(k + 1) * n] for k, (name, _) in enumerate(present)}
        frc = {k: rows[f"forces[{k}]"] for k in forces}
        return (rows.get("pos_ned_m"), rows.get("vel_ned_mps"), rows.get("goal_ned_m"), rows.get("accel_ned_mps2"),
                frc)

    def threats(self, t_s: float, names: Iterable[str], pos_ned_m: np.ndarray, radii_m: np.ndarray) -> None:
        """Moving threats at ``t_s``: centres (M,3) NED and radii (M,); scene decimated."""
        nm = [str(x) for x in names]
        m = len(nm)
        pos = _rows(pos_ned_m, m, "threat pos_ned_m", self.decimals)
        radii = np.asarray(radii_m, float).reshape(m).tolist()
        t = float(t_s)
        self._write("/threats", "apf.Threats", t, {"t_s": t, "names": nm, "pos_ned_m": pos, "radii_m": radii})
        if self._due("/scene/threats", t, self.scene_period_s):
            self._write("/scene/threats", "foxglove.SceneUpdate", t,
                        _threat_scene(t, nm, np.asarray(pos, float).reshape(m, 3), np.asarray(radii)))

    def event(self, t_s: float, sysid: int | None, kind: str, text: str) -> None:
        """A discrete event (mode change, arming, collision, warning) on /events and Foxglove's /log."""
        t = float(t_s)
        self._write("/events", "apf.Event", t, {"t_s": t, "sysid": None if sysid is None else int(sysid),
                                                 "kind": str(kind), "text": str(text)})
        self._write("/log", "foxglove.Log", t, {
            "timestamp": _stamp(t), "level": _LOG_LEVEL.get(kind, 2), "message": f"{kind}: {text}",
            "name": self.source if sysid is None else f"uav/{sysid}", "file": "", "line": 0})

    def json(self, topic: str, t_s: float, payload: Mapping[str, Any], schema: dict | None = None) -> None:
        """Any other JSON message (loop timing, link statistics, ...); schema defaults to an open object.

        The schema's ``title`` (default ``apf<topic with dots>``) names it; the first call fixes it.
        """
        if not topic.startswith("/"):
            raise ValueError(f"topic must start with '/', got {topic!r}")
        body = schema or {"type": "object"}
        name = body.get("title") or "apf" + topic.replace("/", ".")
        self._write(topic, name, t_s, dict(payload), body)


# ------------------------------------------------------------------------------------------- reader

@dataclass(frozen=True)
class Event:
    t_s: float
    sysid: int | None
    kind: str
    text: str
    source: str


@dataclass(frozen=True)
class SourceData:
    """One source's vehicle states on its own time base: ``t_s`` (K,), arrays (K,N,3) NED, NaN where
    a vehicle has no sample (or the field was not logged); ``forces`` maps component -> (K,N,3)."""

    source: str
    t_s: np.ndarray
    sysids: tuple[int, ...]
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    goal_ned_m: np.ndarray
    accel_ned_mps2: np.ndarray
    forces: dict[str, np.ndarray]
    threat_t_s: np.ndarray
    threat_names: tuple[str, ...]
    threats_ned_m: np.ndarray
    threat_radii_m: np.ndarray


@dataclass(frozen=True)
class RunData:
    """A run read back: merged arrays on a common time base plus each source as logged.

    Arrays are NED metres (K,N,3) in the order of ``sysids``; NaN where no source had data.
    """

    t_s: np.ndarray
    sysids: tuple[int, ...]
    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    goal_ned_m: np.ndarray
    accel_ned_mps2: np.ndarray
    forces: dict[str, np.ndarray]
    threat_names: tuple[str, ...]
    threats_ned_m: np.ndarray
    threat_radii_m: np.ndarray
    events: tuple[Event, ...]
    sources: dict[str, SourceData]
    scenario: dict | None
    metadata: dict[str, dict[str, str]]
    extra: dict[str, list[tuple[float, dict]]] = field(default_factory=dict)

    def _force(self, name: str) -> np.ndarray:
        return self.forces.get(name, np.full_like(self.pos_ned_m, np.nan))

    @property
    def attraction(self) -> np.ndarray:
        return self._force("attraction")

    @property
    def repulsion(self) -> np.ndarray:
        return self._force("repulsion")

    @property
    def interaction(self) -> np.ndarray:
        return self._force("interaction")

    @property
    def friction(self) -> np.ndarray:
        return self._force("friction")

    def obstacles(self) -> ObstacleSet:
        """The static obstacles of the logged scenario (empty if no /scenario was logged)."""
        return obstacles_from_payload(self.scenario)


_STATE_KEYS = ("pos_ned_m", "vel_ned_mps", "goal_ned_m", "accel_ned_mps2")


def _read_file(path: Path) -> dict[str, Any]:
    """Raw decoded content of one log file."""
    cluster: list[dict] = []
    single: list[dict] = []
    threats: list[dict] = []
    events: list[dict] = []
    extra: dict[str, list[tuple[float, dict]]] = defaultdict(list)
    scenario = None
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        loads = json.loads
        summary = reader.get_summary()
        topics = {c.topic for c in summary.channels.values()} if summary else None
        if topics is not None and "/cluster/state" in topics:
            # Per-vehicle messages of a cluster source are decimated copies: do not decode them.
            topics = {t for t in topics if not (t.startswith("/uav/") or t.startswith("/scene/"))}
        for _schema, channel, message in reader.iter_messages(topics=topics, log_time_order=False):
            topic = channel.topic
            if topic == "/cluster/state":
                cluster.append(loads(message.data))
            elif topic.startswith("/uav/") and topic.endswith("/state"):
                single.append(loads(message.data))
            elif topic == "/threats":
                threats.append(loads(message.data))
            elif topic == "/events":
                events.append(loads(message.data))
            elif topic == "/scenario":
                scenario = loads(message.data)
            elif topic.startswith("/scene/") or topic in ("/tf", "/log"):
                continue
            else:
                extra[topic].append((message.log_time * 1e-9, loads(message.data)))
    source = meta.get(METADATA_NAME, {}).get("source", path.stem)
    return {"source": source, "meta": meta, "cluster": cluster, "single": single, "threats": threats,
            "events": events, "scenario": scenario, "extra": dict(extra)}


def _source_data(raw: dict[str, Any]) -> SourceData:
    """Arrays of one source. Cluster messages win; per-vehicle messages are used when there are none."""
    samples: list[tuple[float, int, dict]] = []  # (t, sysid, one-vehicle dict)
    force_names: set[str] = set()
    if raw["cluster"]:
        for msg in raw["cluster"]:
            for name in msg.get("forces_ned_n", {}):
                force_names.add(name)
        times = np.array([m["t_s"] for m in raw["cluster"]], float)
        t_s, first = np.unique(times, return_index=True)
        sysids = tuple(sorted({s for m in raw["cluster"] for s in m["sysids"]}))
        col = {s: i for i, s in enumerate(sysids)}
        k, n = len(t_s), len(sysids)
        arrays = {key: np.full((k, n, 3), np.nan) for key in _STATE_KEYS}
        forces = {name: np.full((k, n, 3), np.nan) for name in sorted(force_names)}
        row_of = np.searchsorted(t_s, times)
        same_layout = all(tuple(m["sysids"]) == sysids for m in raw["cluster"]) and len(times) == k
        if same_layout:  # the common case: stack whole messages at once
            for key in _STATE_KEYS:
                if all(key in m for m in raw["cluster"]):
                    arrays[key] = np.array([m[key] for m in raw["cluster"]], float).reshape(k, n, 3)[np.argsort(row_of)]
            for name in forces:
                if all(name in m.get("forces_ned_n", {}) for m in raw["cluster"]):
                    forces[name] = np.array([m["forces_ned_n"][name] for m in raw["cluster"]],
                                            float).reshape(k, n, 3)[np.argsort(row_of)]
        else:
            for r, msg in zip(row_of, raw["cluster"], strict=True):
                cols = [col[s] for s in msg["sysids"]]
                for key in _STATE_KEYS:
                    if key in msg:
                        arrays[key][r, cols] = msg[key]
                for name, v in msg.get("forces_ned_n", {}).items():
                    forces[name][r, cols] = v
    else:
        for msg in raw["single"]:
            samples.append((msg["t_s"], msg["sysid"], msg))
            force_names.update(msg.get("forces_ned_n", {}))
        t_s = np.unique(np.array([s[0] for s in samples], float))
        sysids = tuple(sorted({s[1] for s in samples}))
        col = {s: i for i, s in enumerate(sysids)}
        k, n = len(t_s), len(sysids)
        arrays = {key: np.full((k, n, 3), np.nan) for key in _STATE_KEYS}
        forces = {name: np.full((k, n, 3), np.nan) for name in sorted(force_names)}
        rows = np.searchsorted(t_s, np.array([s[0] for s in samples], float))
        for r, (_t, sid, msg) in zip(rows, samples, strict=True):
            c = col[sid]
            for key in _STATE_KEYS:
                if key in msg:
                    arrays[key][r, c] = msg[key]
            for name, v in msg.get("forces_ned_n", {}).items():
                forces[name][r, c] = v
    th = sorted(raw["threats"], key=lambda x: x["t_s"])
    names = tuple(th[0]["names"]) if th else ()
    m = len(names)
    if th and all(tuple(x["names"]) == names for x in th):
        thr_t = np.array([x["t_s"] for x in th], float)
        thr_pos = np.array([x["pos_ned_m"] for x in th], float).reshape(len(th), m, 3)
        thr_r = np.array(th[-1]["radii_m"], float)
    else:
        thr_t, thr_pos, thr_r = np.zeros(0), np.zeros((0, m, 3)), np.zeros(m)
    return SourceData(raw["source"], t_s, sysids, arrays["pos_ned_m"], arrays["vel_ned_mps"], arrays["goal_ned_m"],
                      arrays["accel_ned_mps2"], forces, thr_t, names, thr_pos, thr_r)


def _resample(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray, linear: bool) -> np.ndarray:
    """(K_src,...) samples onto ``t_dst``: linear or previous-sample hold, NaN outside [t0, t_end]."""
    out = np.full((len(t_dst),) + values.shape[1:], np.nan)
    if len(t_src) == 0:
        return out
    if len(t_src) == len(t_dst) and np.array_equal(t_src, t_dst):
        return values.copy()
    inside = (t_dst >= t_src[0] - 1e-9) & (t_dst <= t_src[-1] + 1e-9)
    td = t_dst[inside]
    if linear and len(t_src) > 1:
        idx = np.clip(np.searchsorted(t_src, td, side="right") - 1, 0, len(t_src) - 2)
        w = ((td - t_src[idx]) / (t_src[idx + 1] - t_src[idx])).clip(0.0, 1.0)
        w = w.reshape((-1,) + (1,) * (values.ndim - 1))
        out[inside] = values[idx] * (1 - w) + values[idx + 1] * w
    else:
        idx = np.clip(np.searchsorted(t_src, td + 1e-9, side="right") - 1, 0, len(t_src) - 1)
        out[inside] = values[idx]
    return out


def _common_time_base(sources: list[SourceData]) -> np.ndarray:
    with_t = [s for s in sources if len(s.t_s)]
    if not with_t:
        return np.zeros(0)
    for s in with_t:
        if s.source == "emulator":
            return s.t_s
    if len(with_t) == 1:
        return with_t[0].t_s
    periods = [np.median(np.diff(s.t_s)) for s in with_t if len(s.t_s) > 1]
    dt = float(min(periods)) if periods else 1.0
    t0, t1 = min(s.t_s[0] for s in with_t), max(s.t_s[-1] for s in with_t)
    return t0 + dt * np.arange(int(math.floor((t1 - t0) / dt + 1e-6)) + 1)


def _merge(sources: list[SourceData]) -> tuple[np.ndarray, tuple[int, ...], dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Merge sources on the common time base; for each vehicle and field take the preferred source.

    Preference: position and velocity from ``emulator`` (ground truth), then ``node:<sysid>``, then
    ``offline``, then any; goal, acceleration and forces from ``node:<sysid>`` (what the guidance
    commanded), then ``offline``, then ``emulator``. Positions and velocities are interpolated
    linearly; goals, accelerations and forces are held from the previous sample (they are commands).
    """
    t = _common_time_base(sources)
    sysids = tuple(sorted({s for src in sources for s in src.sysids}))
    k, n = len(t), len(sysids)
    fields = {key: np.full((k, n, 3), np.nan) for key in _STATE_KEYS}
    force_names = sorted({f for src in sources for f in src.forces})
    forces = {f: np.full((k, n, 3), np.nan) for f in force_names}

    def rank(src: SourceData, sid: int, truth: bool) -> int:
        own = src.source == f"node:{sid}"
        order = (["emulator", "own", "offline"] if truth else ["own", "offline", "emulator"])
        key = "own" if own else src.source
        return order.index(key) if key in order else len(order)

    cache: dict[tuple[str, str, bool], np.ndarray] = {}

    def resampled(src: SourceData, name: str, arr: np.ndarray, linear: bool) -> np.ndarray:
        ck = (src.source, name, linear)
        if ck not in cache:
            cache[ck] = _resample(src.t_s, arr, t, linear)
        return cache[ck]

    for j, sid in enumerate(sysids):
        holders = [s for s in sources if sid in s.sysids]
        for key in _STATE_KEYS:
            truth = key in ("pos_ned_m", "vel_ned_mps")
            for src in sorted(holders, key=lambda s, truth=truth: rank(s, sid, truth)):
                c = src.sysids.index(sid)
                col = getattr(src, key)[:, c]
                if np.all(np.isnan(col)):
                    continue
                fields[key][:, j] = resampled(src, key, getattr(src, key), truth)[:, c]
                break
        for fname in force_names:
            for src in sorted(holders, key=lambda s: rank(s, sid, False)):
                if fname in src.forces and not np.all(np.isnan(src.forces[fname][:, src.sysids.index(sid)])):
                    forces[fname][:, j] = resampled(src, "force:" + fname, src.forces[fname], False)[
                        :, src.sysids.index(sid)]
                    break
    return t, sysids, fields, forces


def read_run(paths: str | Path | Iterable[str | Path]) -> RunData:
    """Read one log, several logs, or a run folder (every ``*.mcap`` in it) into :class:`RunData`.

    With several sources the merged arrays are on a common time base: the emulator's sample times if
    an ``emulator`` log is present, else the only source's, else a uniform grid at the shortest median
    sample period from the earliest to the latest sample (see :func:`_merge` for which source wins).
    Threats come from the emulator, else the first source that logged them, resampled linearly.
    """
    if isinstance(paths, str | Path):
        p = Path(paths)
        files = sorted(p.glob("*.mcap")) if p.is_dir() else [p]
    else:
        files = [Path(x) for x in paths]
    if not files:
        raise FileNotFoundError(f"no .mcap files in {paths}")
    raws = [_read_file(f) for f in files]
    sources = [_source_data(r) for r in raws]
    by_name: dict[str, SourceData] = {}
    for s, f in zip(sources, files, strict=True):
        key = s.source if s.source not in by_name else f"{s.source}@{f.name}"
        by_name[key] = s
    t, sysids, fields, forces = _merge(sources)
    thr_src = sorted([s for s in sources if len(s.threat_t_s)], key=lambda s: s.source != "emulator")
    if thr_src:
        ts = thr_src[0]
        threats = _resample(ts.threat_t_s, ts.threats_ned_m, t, True)
        names, radii = ts.threat_names, ts.threat_radii_m
    else:
        threats, names, radii = np.zeros((len(t), 0, 3)), (), np.zeros(0)
    events = sorted((Event(e["t_s"], e.get("sysid"), e["kind"], e["text"], r["source"])
                     for r in raws for e in r["events"]), key=lambda e: e.t_s)
    scenario = next((r["scenario"] for r in sorted(raws, key=lambda r: r["source"] != "emulator")
                     if r["scenario"] is not None), None)
    extra: dict[str, list[tuple[float, dict]]] = defaultdict(list)
    meta: dict[str, dict[str, str]] = {}
    for r, f in zip(raws, files, strict=True):
        meta[f.name] = r["meta"].get(METADATA_NAME, {})
        for topic, items in r["extra"].items():
            extra[topic].extend(items)
    for items in extra.values():
        items.sort(key=lambda x: x[0])
    return RunData(t, sysids, fields["pos_ned_m"], fields["vel_ned_mps"], fields["goal_ned_m"],
                   fields["accel_ned_mps2"], forces, names, threats, radii, tuple(events), by_name, scenario,
                   meta, dict(extra))


def write_rollout(path: str | Path, log: Any, metadata: Mapping[str, Any] | None = None,
                  on_step: Any = None, **writer_options: Any) -> None:
    """Write an offline :class:`~apf_guidance.rollout.RolloutLog` as an ``offline`` run log."""
    sc = log.scenario
    names = [th.name for th in sc.threats]
    radii = np.array([th.radius_m for th in sc.threats])
    with RunLogWriter(path, "offline", metadata, **writer_options) as w:
        w.scenario(sc)
        prev_step = None
        for k, t in enumerate(log.t_s):
            forces = {"attraction": log.attraction[k], "repulsion": log.repulsion[k],
                      "interaction": log.interaction[k], "friction": log.friction[k]}
            w.vehicle_states(float(t), sc.sysids, log.pos_ned_m[k], log.vel_ned_mps[k], log.goal_ned_m[k],
                             log.accel_ned_mps2[k], forces)
            if names:
                w.threats(float(t), names, log.threats_ned_m[k], radii)
            step = int(log.step_index[k])
            if step != prev_step:
                w.event(float(t), None, "formation", f"schedule step {step}: {sc.schedule[step].formation}")
                prev_step = step
            if on_step is not None:
                on_step(k)

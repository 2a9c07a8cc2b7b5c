"""A :class:`~apf_guidance.live.picture.LiveFrame` as Foxglove messages (encoded protobuf bytes); pure.

The run logs' scene code (:mod:`apf_guidance.logging_mcap.scene`) draws what the logs and the live view
share: the obstacles and the geofence, the vehicles (body sphere and sysid label, entity ``uav/<sysid>``),
the threats (``threat/<name>``) and ``/tf``. This module adds what only the live view has: trails,
the slots of the formation the nodes fly now, the per-vehicle field arrows, deletions for what went
stale, and STATUSTEXT as ``foxglove.Log``.

Frame: every primitive is in the frame ``ned`` (the same NED numbers, metres, z down); ``/tf``
(:func:`apf_guidance.logging_mcap.scene.world_to_ned`) places ``ned`` in the right-handed ENU frame
``world`` (x east, y north, z up), so the 3D panel with display frame ``world`` shows altitude up.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneEntityDeletion,
    SceneEntityDeletionType,
    SceneUpdate,
    TextPrimitive,
    Vector3,
)

from ..logging_mcap import scene as log_scene
from ..scenario import Scenario
from .picture import LiveFrame

NED_FRAME = log_scene.NED_FRAME
ARROW_COLOURS = {"attraction": (0.2, 0.9, 0.3, 1.0), "repulsion": (1.0, 0.25, 0.2, 1.0),
                 "safety": (1.0, 0.85, 0.1, 1.0)}
_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_ORIGIN = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=_IDENTITY)
_TRAIL = Color(r=0.35, g=0.65, b=1.0, a=0.7)
_SLOT = Color(r=0.95, g=0.95, b=0.2, a=0.6)
_LABEL = Color(r=0.95, g=0.95, b=0.2, a=1.0)
_SLOT_SIZE = Vector3(x=0.3, y=0.3, z=0.3)
# MAV_SEVERITY (0 emergency .. 7 debug) -> foxglove.Log level
SEVERITY_LEVEL = (LogLevel.Fatal, LogLevel.Fatal, LogLevel.Fatal, LogLevel.Error, LogLevel.Warning,
                  LogLevel.Info, LogLevel.Info, LogLevel.Debug)


def _ns(t_ns: int):
    return log_scene.stamp(t_ns)


def _entity(t_ns: int, eid: str, **prims: list) -> SceneEntity:
    return SceneEntity(timestamp=_ns(t_ns), frame_id=NED_FRAME, id=eid, frame_locked=True, **prims)


def static_scene(scenario: Scenario, t_ns: int) -> bytes:
    """Obstacles and geofence (the logs' ``scenario_scene`` without the formations: the live view draws
    only the formation flown now, :func:`formation_scene`)."""
    return log_scene.scenario_scene(dataclasses.replace(scenario, formations={}), t_ns).encode()


def vehicles_scene(frame: LiveFrame, t_ns: int, diameter_m: float) -> bytes:
    """``uav/<sysid>``: body sphere and label, as in the logs, plus deletions of the vehicles gone stale."""
    out = b""
    if frame.sysids:
        out = log_scene.vehicle_scene_bytes(t_ns, list(frame.sysids), frame.pos_ned_m, None, None, diameter_m)
    if frame.gone_vehicles:
        out += deletions(t_ns, [f"uav/{s}" for s in frame.gone_vehicles])
    return out


def deletions(t_ns: int, ids: list[str]) -> bytes:
    """A SceneUpdate deleting these entity ids (protobuf concatenation merges it with the entities)."""
    return SceneUpdate(deletions=[SceneEntityDeletion(timestamp=_ns(t_ns), type=SceneEntityDeletionType.MatchingId,
                                                      id=i) for i in ids]).encode()


def trails_scene(frame: LiveFrame, t_ns: int) -> bytes:
    """``trail/<sysid>``: the vehicle's recent path as a line strip."""
    ents = [_entity(t_ns, f"trail/{s}", lines=[LinePrimitive(
        type=LinePrimitiveLineType.LineStrip, pose=_ORIGIN, thickness=1.5, scale_invariant=True,
        points=[Point3(x=a, y=b, z=c) for a, b, c in tr.tolist()], color=_TRAIL)])
        for s, tr in zip(frame.sysids, frame.trails, strict=True) if len(tr) >= 2]
    out = SceneUpdate(entities=ents).encode()
    if frame.gone_vehicles:
        out += deletions(t_ns, [f"trail/{s}" for s in frame.gone_vehicles])
    return out


def formation_scene(frame: LiveFrame, t_ns: int) -> bytes:
    """``formation``: the slots of the formation flown now and a label naming it (and the step)."""
    slots = frame.slots_ned_m
    top = slots[np.argmin(slots[:, 2])] if len(slots) else np.zeros(3)
    step = "no node heard: first step" if frame.step is None else f"step {frame.step}"
    label = TextPrimitive(pose=Pose(position=Vector3(x=float(top[0]), y=float(top[1]), z=float(top[2]) - 1.0),
                                    orientation=_IDENTITY), billboard=True, font_size=14.0,
                          scale_invariant=True, color=_LABEL, text=f"formation {frame.formation} ({step})")
    cubes = [CubePrimitive(pose=Pose(position=Vector3(x=a, y=b, z=c), orientation=_IDENTITY), size=_SLOT_SIZE,
                           color=_SLOT) for a, b, c in slots.tolist()]
    return SceneUpdate(entities=[_entity(t_ns, "formation", cubes=cubes, texts=[label])]).encode()


def arrows_scene(frame: LiveFrame, t_ns: int, scale_m_per_mps2: float) -> bytes:
    """``forces/<sysid>``: one arrow per field component the node reported (attraction green, repulsion
    red, safety yellow), from the vehicle, ``scale_m_per_mps2`` metres per m/s^2. Every vehicle gets an
    entity (an empty one clears arrows that went stale)."""
    per: dict[int, list[ArrowPrimitive]] = {s: [] for s in frame.sysids}
    for kind, (ids, pos, vec) in frame.arrows.items():
        q, norm = log_scene.arrow_quaternions(vec)
        r, g, b, a = ARROW_COLOURS[kind]
        colour = Color(r=r, g=g, b=b, a=a)
        for s, p, qq, n in zip(ids, pos.tolist(), q.tolist(), norm.tolist(), strict=True):
            if n <= 1e-9:
                continue
            length = scale_m_per_mps2 * n
            head = min(0.2, 0.4 * length)
            per[s].append(ArrowPrimitive(
                pose=Pose(position=Vector3(x=p[0], y=p[1], z=p[2]),
                          orientation=Quaternion(x=qq[0], y=qq[1], z=qq[2], w=qq[3])),
                shaft_length=max(length - head, 0.0), shaft_diameter=0.05, head_length=head, head_diameter=0.12,
                color=colour))
    out = SceneUpdate(entities=[_entity(t_ns, f"forces/{s}", arrows=arr) for s, arr in per.items()]).encode()
    if frame.gone_vehicles:
        out += deletions(t_ns, [f"forces/{s}" for s in frame.gone_vehicles])
    return out


def threats_scene(frame: LiveFrame, t_ns: int) -> bytes:
    """``threat/<name>``: sphere of the threat's radius and its name, as in the logs; deletions of the gone."""
    out = b""
    if frame.threat_names:
        out = log_scene.threat_scene(t_ns, list(frame.threat_names), frame.threat_pos_ned_m,
                                     frame.threat_radii_m).encode()
    if frame.gone_threats:
        out += deletions(t_ns, [f"threat/{n}" for n in frame.gone_threats])
    return out


def status_log(t_ns: int, sysid: int, compid: int, severity: int, text: str) -> bytes:
    """STATUSTEXT as foxglove.Log, named ``<sysid>/<compid>`` (1: the autopilot, 191: its guidance node)."""
    level = SEVERITY_LEVEL[severity] if 0 <= severity < len(SEVERITY_LEVEL) else LogLevel.Info
    return Log(timestamp=_ns(t_ns), level=level, message=text, name=f"{sysid}/{compid}").encode()


def tf(t_ns: int) -> bytes:
    return log_scene.world_to_ned(t_ns).encode()

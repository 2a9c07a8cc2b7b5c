"""Foxglove well-known messages (protobuf, built by foxglove-sdk): the 3D scene, /tf and /log.

All scene primitives are in the frame ``ned`` with the same NED numbers as the apf.* payloads; ``/tf``
places ``ned`` in the right-handed ENU frame ``world`` (x east, y north, z up) by a 180-degree rotation
about the north-east bisector, so Foxglove's 3D panel shows altitude up when its display frame is
``world``. Timestamps are log times (wall-clock anchored, integer ns since the Unix epoch).
"""

from __future__ import annotations

import functools
import math
import struct
from typing import Any

import numpy as np
from foxglove.messages import (
    ArrowPrimitive,
    Color,
    CubePrimitive,
    CylinderPrimitive,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    Log,
    LogLevel,
    Point3,
    Pose,
    Quaternion,
    SceneEntity,
    SceneUpdate,
    SpherePrimitive,
    TextPrimitive,
    Timestamp,
    Vector3,
)

from . import protobuf as pb

NED_FRAME = "ned"
WORLD_FRAME = "world"
_SQRT_HALF = math.sqrt(0.5)
# Rotation of the NED axes in ENU (x, y, z, w): 180 degrees about (1, 1, 0)/sqrt(2).
ENU_TO_NED_QUATERNION = (_SQRT_HALF, _SQRT_HALF, 0.0, 0.0)
LOG_LEVEL = {"collision": LogLevel.Error, "error": LogLevel.Error, "fatal": LogLevel.Fatal,
             "warning": LogLevel.Warning, "debug": LogLevel.Debug}

_IDENTITY = Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
_RGBA = {"grey": (0.55, 0.55, 0.6, 0.8), "blue": (0.1, 0.45, 1.0, 1.0), "white": (1.0, 1.0, 1.0, 1.0),
         "goal": (0.2, 0.9, 0.2, 0.7), "slot": (0.2, 0.8, 0.2, 0.5), "arrow": (1.0, 0.3, 0.3, 1.0),
         "red": (0.95, 0.15, 0.15, 0.8), "fence": (1.0, 0.6, 0.0, 0.8)}
_GREY, _BLUE, _WHITE, _GOAL, _SLOT, _ARROW, _RED, _FENCE = (
    Color(r=r, g=g, b=b, a=a) for r, g, b, a in _RGBA.values())
# the schema names used by the writer -> foxglove-sdk message classes (each gives its protobuf schema)
FOXGLOVE_TYPES = {"foxglove.SceneUpdate": SceneUpdate, "foxglove.FrameTransforms": FrameTransforms,
                  "foxglove.Log": Log}
_GOAL_SIZE = Vector3(x=0.15, y=0.15, z=0.15)
_SLOT_SIZE = Vector3(x=0.2, y=0.2, z=0.2)


def stamp(log_time_ns: int) -> Timestamp:
    return Timestamp(log_time_ns // 1_000_000_000, log_time_ns % 1_000_000_000)


def _vec(p: Any) -> Vector3:
    return Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _pose(p: Any, q: Quaternion = _IDENTITY) -> Pose:
    return Pose(position=_vec(p), orientation=q)


def _entity(ts: Timestamp, eid: str, **prims: list) -> SceneEntity:
    return SceneEntity(timestamp=ts, frame_id=NED_FRAME, id=eid, frame_locked=True, **prims)


def world_to_ned(log_time_ns: int) -> FrameTransforms:
    """foxglove.FrameTransforms placing ``ned`` in the ENU ``world`` frame."""
    x, y, z, w = ENU_TO_NED_QUATERNION
    return FrameTransforms(transforms=[FrameTransform(
        timestamp=stamp(log_time_ns), parent_frame_id=WORLD_FRAME, child_frame_id=NED_FRAME,
        translation=Vector3(x=0.0, y=0.0, z=0.0), rotation=Quaternion(x=x, y=y, z=z, w=w))])


def scenario_scene(scenario: Any, log_time_ns: int) -> SceneUpdate:
    """The static world: obstacle spheres and cylinders, the geofence box, the formation slots."""
    ts = stamp(log_time_ns)
    obs = scenario.obstacles
    spheres = [SpherePrimitive(pose=_pose(c), size=Vector3(x=2 * r, y=2 * r, z=2 * r), color=_GREY)
               for c, r in zip(obs.spheres.centres_m, obs.spheres.radii_m, strict=True)]
    cyls = obs.cylinders
    cylinders = [
        # Foxglove's cylinder axis is the local z axis: in the ned frame that is "down", height bottom - top.
        CylinderPrimitive(pose=_pose((ne[0], ne[1], 0.5 * (top + bottom))),
                          size=Vector3(x=2 * r, y=2 * r, z=bottom - top), bottom_scale=1.0, top_scale=1.0,
                          color=_GREY)
        for ne, r, top, bottom in zip(cyls.axes_ne_m, cyls.radii_m, cyls.tops_down_m, cyls.bottoms_down_m,
                                      strict=True)]
    entities = [_entity(ts, "obstacles", spheres=spheres, cylinders=cylinders)]
    if scenario.geofence is not None:
        lo, hi = scenario.geofence.min_ned_m, scenario.geofence.max_ned_m
        corners = [np.where([i & 1, i & 2, i & 4], hi, lo) for i in range(8)]
        edges = [(a, b) for a in range(8) for b in range(a + 1, 8) if bin(a ^ b).count("1") == 1]
        pts = [Point3(x=float(c[0]), y=float(c[1]), z=float(c[2])) for e in edges for c in (corners[e[0]], corners[e[1]])]
        entities.append(_entity(ts, "geofence", lines=[LinePrimitive(
            type=LinePrimitiveLineType.LineList, pose=_pose((0, 0, 0)), thickness=2.0, scale_invariant=True,
            points=pts, color=_FENCE)]))
    for name, slots in scenario.formations.items():
        entities.append(_entity(ts, f"formation/{name}", cubes=[
            CubePrimitive(pose=_pose(s), size=_SLOT_SIZE, color=_SLOT) for s in slots]))
    return SceneUpdate(entities=entities)


def _arrow_quaternions(acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per row: the quaternion turning +x onto the acceleration's direction (x cross u, 1 + x.u),
    normalised, and the acceleration's norm."""
    norm = np.linalg.norm(acc, axis=1)
    u = acc / np.where(norm > 1e-9, norm, 1.0)[:, None]
    q = np.stack([np.zeros(len(u)), -u[:, 2], u[:, 1], 1.0 + u[:, 0]], axis=1)
    qn = np.linalg.norm(q, axis=1)
    flip = qn < 1e-9                                   # pointing along -x: 180 degrees about z
    q[flip] = (0.0, 0.0, 1.0, 0.0)
    q[~flip] /= qn[~flip, None]
    return q, norm


arrow_quaternions = _arrow_quaternions   # public: the live view's force arrows use it too


def vehicle_scene(log_time_ns: int, sysids: list[int], pos: np.ndarray, goal: np.ndarray | None,
                  accel: np.ndarray | None, diameter_m: float) -> SceneUpdate:
    """Entity ``uav/<sysid>`` per vehicle: body sphere (diameter c), sysid label, goal cube and
    acceleration arrow (0.1 m per m/s^2). The reference for :func:`vehicle_scene_bytes`."""
    ts = stamp(log_time_ns)
    size = Vector3(x=diameter_m, y=diameter_m, z=diameter_m)
    p_list = pos.tolist()
    g_list = None if goal is None else goal.tolist()
    if accel is not None:
        q, norm = _arrow_quaternions(np.asarray(accel, float))
        q_list, n_list = q.tolist(), norm.tolist()
    ents = []
    for i, sid in enumerate(sysids):
        n, e, d = p_list[i]
        prims: dict[str, list] = {
            "spheres": [SpherePrimitive(pose=Pose(position=Vector3(x=n, y=e, z=d), orientation=_IDENTITY),
                                        size=size, color=_BLUE)],
            "texts": [TextPrimitive(pose=Pose(position=Vector3(x=n, y=e, z=d - diameter_m), orientation=_IDENTITY),
                                    billboard=True, font_size=12.0, scale_invariant=True, color=_WHITE,
                                    text=str(sid))]}
        if g_list is not None:
            prims["cubes"] = [CubePrimitive(pose=_pose(g_list[i]), size=_GOAL_SIZE, color=_GOAL)]
        if accel is not None and n_list[i] > 1e-9:
            qx, qy, qz, qw = q_list[i]
            prims["arrows"] = [ArrowPrimitive(
                pose=Pose(position=Vector3(x=n, y=e, z=d), orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
                shaft_length=0.1 * n_list[i], shaft_diameter=0.05, head_length=0.15, head_diameter=0.12,
                color=_ARROW)]
        ents.append(_entity(ts, f"uav/{sid}", **prims))
    return SceneUpdate(entities=ents)


# ---- the same scene, encoded for all N vehicles at once
# foxglove.SceneUpdate on the wire (field numbers from the schema foxglove-sdk ships): entities = 2;
# SceneEntity: timestamp 1, frame_id 2, id 3, frame_locked 5, arrows 7, cubes 8, spheres 9, texts 13;
# primitives: pose 1 (Pose: position 1, orientation 2), size 2, color 3 (text: billboard 2, font_size 3,
# scale_invariant 4, color 5, text 6; arrow: shaft_length 2, shaft_diameter 3, head_length 4,
# head_diameter 5, color 6); Vector3 / Quaternion / Color: doubles 1.. . Every primitive but the
# label text has a fixed length, so the N primitives are the rows of one uint8 array.

def _key(number: int, wire: int) -> bytes:
    return pb.varint(number << 3 | wire)


def _b_msg(number: int, body: bytes) -> bytes:
    return _key(number, 2) + pb.varint(len(body)) + body


def _b_doubles(*values: float) -> bytes:
    return b"".join(_key(k, 1) + struct.pack("<d", v) for k, v in enumerate(values, 1) if v != 0.0)


class _Slot:
    """A double written per vehicle (8 bytes) at a place of the fixed layout."""

    def __init__(self, name: str) -> None:
        self.name = name


def _piece_len(p: bytes | _Slot) -> int:
    return 8 if isinstance(p, _Slot) else len(p)


def _c_msg(number: int, pieces: list) -> list:
    return [_key(number, 2) + pb.varint(sum(_piece_len(p) for p in pieces)), *pieces]


def _c_doubles(names: list[str], first: int = 1) -> list:
    """Per-vehicle doubles as the fields first, first+1, ... (written even when 0: fixed length)."""
    out: list = []
    for j, name in enumerate(names):
        out += [_key(first + j, 1), _Slot(name)]
    return out


class _Layout:
    """A fixed-length message per vehicle: the constant bytes as a template row, the per-vehicle doubles
    as the fields of a structured dtype over it."""

    def __init__(self, pieces: list) -> None:
        row, fields, at = bytearray(), {}, 0
        for p in pieces:
            if isinstance(p, _Slot):
                fields[p.name] = ("<f8", at)
                row += bytes(8)
            else:
                row += p
            at += _piece_len(p)
        self.width = len(row)
        self.template = np.frombuffer(bytes(row), np.uint8)
        self.dtype = np.dtype({"names": list(fields), "formats": [f for f, _ in fields.values()],
                               "offsets": [o for _, o in fields.values()], "itemsize": self.width})

    def rows(self, n: int, columns: dict[str, np.ndarray]) -> bytes:
        buf = np.tile(self.template, (n, 1))
        view = buf.view(self.dtype).reshape(n)
        for name, col in columns.items():
            view[name] = col
        return buf.tobytes()


_B_IDENTITY = _b_msg(2, _b_doubles(0.0, 0.0, 0.0, 1.0))
_ENTITY_KEY = _key(2, 2)                      # SceneUpdate.entities


def _b_color(name: str) -> bytes:
    return _b_doubles(*_RGBA[name])


def _c_pose(prefix: str) -> list:
    return _c_msg(1, _c_msg(1, _c_doubles([prefix + "x", prefix + "y", prefix + "z"])) + [_B_IDENTITY])


@functools.lru_cache(maxsize=64)
def _layouts(with_goal: bool, diameter_m: float) -> tuple[_Layout, _Layout, int]:
    """(sphere [+ goal cube] + the label's fixed part, the arrow, the label's fixed length)."""
    pieces = _c_msg(9, _c_pose("p") + [_b_msg(2, _b_doubles(diameter_m, diameter_m, diameter_m)),
                                     _b_msg(3, _b_color("blue"))])
    if with_goal:
        pieces += _c_msg(8, _c_pose("g") + [_b_msg(2, _b_doubles(0.15, 0.15, 0.15)), _b_msg(3, _b_color("goal"))])
    label = _c_pose("l") + [_key(2, 0) + b"\x01" + _key(3, 1) + struct.pack("<d", 12.0) + _key(4, 0) + b"\x01"
                          + _b_msg(5, _b_color("white"))]
    arrow = _c_msg(7, _c_msg(1, _c_msg(1, _c_doubles(["px", "py", "pz"]))
                             + _c_msg(2, _c_doubles(["qx", "qy", "qz", "qw"])))
                   + _c_doubles(["len"], first=2)
                   + [_b_doubles(0.0, 0.0, 0.05, 0.15, 0.12) + _b_msg(6, _b_color("arrow"))])
    return _Layout(pieces + label), _Layout(arrow), sum(_piece_len(p) for p in label)


@functools.lru_cache(maxsize=64)
def _labels(ids: tuple[int, ...], text_len: int) -> list[tuple[bytes, bytes, bytes]]:
    """Per vehicle: the entity id field, the label primitive's key and length, its text field."""
    out = []
    for s in ids:
        text = _b_msg(6, str(s).encode())
        out.append((_b_msg(3, f"uav/{s}".encode()), _key(13, 2) + pb.varint(text_len + len(text)), text))
    return out


def vehicle_scene_bytes(log_time_ns: int, sysids: list[int], pos: np.ndarray, goal: np.ndarray | None,
                        accel: np.ndarray | None, diameter_m: float) -> bytes:
    """The encoded :func:`vehicle_scene` (the same message, decoded; ~10x faster for 100 vehicles)."""
    n = len(sysids)
    pos = np.asarray(pos, float)
    sec, nsec = divmod(log_time_ns, 1_000_000_000)
    ts = _b_msg(1, _key(1, 0) + pb.varint(sec) + (_key(2, 0) + pb.varint(nsec) if nsec else b""))
    common = ts + _b_msg(2, NED_FRAME.encode()) + _key(5, 0) + b"\x01"
    fixed, arrow, text_len = _layouts(goal is not None, float(diameter_m))
    cols = {"px": pos[:, 0], "py": pos[:, 1], "pz": pos[:, 2], "lx": pos[:, 0], "ly": pos[:, 1],
            "lz": pos[:, 2] - diameter_m}
    if goal is not None:
        g = np.asarray(goal, float)
        cols.update(gx=g[:, 0], gy=g[:, 1], gz=g[:, 2])
    flat, width = fixed.rows(n, cols), fixed.width
    split = width - text_len
    present = None
    if accel is not None:
        q, norm = _arrow_quaternions(np.asarray(accel, float))
        present = (norm > 1e-9).tolist()
        arrows = arrow.rows(n, {"px": pos[:, 0], "py": pos[:, 1], "pz": pos[:, 2], "qx": q[:, 0], "qy": q[:, 1],
                                "qz": q[:, 2], "qw": q[:, 3], "len": 0.1 * norm})
    labels = _labels(tuple(sysids), text_len)
    base = len(common) + width
    out = []
    for i, (id_field, text_head, text_str) in enumerate(labels):
        row = flat[i * width:(i + 1) * width]
        if present is not None and present[i]:
            ln = base + len(id_field) + len(text_head) + len(text_str) + arrow.width
            out += [_ENTITY_KEY, pb.varint(ln), common, id_field, row[:split], text_head, row[split:], text_str,
                    arrows[i * arrow.width:(i + 1) * arrow.width]]
        else:
            ln = base + len(id_field) + len(text_head) + len(text_str)
            out += [_ENTITY_KEY, pb.varint(ln), common, id_field, row[:split], text_head, row[split:], text_str]
    return b"".join(out)


def threat_scene(log_time_ns: int, names: list[str], pos: np.ndarray, radii: np.ndarray) -> SceneUpdate:
    ts = stamp(log_time_ns)
    return SceneUpdate(entities=[
        _entity(ts, f"threat/{n}",
                spheres=[SpherePrimitive(pose=_pose(p), size=Vector3(x=2 * r, y=2 * r, z=2 * r), color=_RED)],
                texts=[TextPrimitive(pose=_pose((p[0], p[1], p[2] - r - 0.3)), billboard=True, font_size=12.0,
                                     scale_invariant=True, color=_RED, text=n)])
        for n, p, r in zip(names, pos.tolist(), radii.tolist(), strict=True)])


def log_message(log_time_ns: int, kind: str, text: str, name: str) -> Log:
    """The foxglove.Log twin of an event (collision/error: ERROR, warning: WARNING, else INFO)."""
    return Log(timestamp=stamp(log_time_ns), level=LOG_LEVEL.get(kind, LogLevel.Info),
               message=f"{kind}: {text}", name=name)

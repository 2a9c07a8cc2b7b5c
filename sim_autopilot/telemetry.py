"""What a vehicle sends: one builder per message id (``BUILDERS``), from the physics state and its autopilot.

Builders read the emulator's state (positions in the shared frame, NED z down) and return a pymavlink
message in the vehicle's own frame: LOCAL_POSITION_NED about its EKF origin, geodetic messages from the
shared frame through the scenario home. ``time_boot_ms`` is simulated time.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from apf_guidance.frames import ned_to_geodetic

from .network import ProtocolVersionMessage

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

G_MPS2 = 9.80665
# AUTOPILOT_VERSION capabilities both stacks set and the emulator implements (not claimed: FTP,
# SET_ATTITUDE_TARGET, SET_POSITION_TARGET_GLOBAL_INT, SET_ACTUATOR_TARGET, FLIGHT_TERMINATION, TERRAIN).
CAPABILITIES = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | M.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE | M.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY)
SENSORS = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL | M.MAV_SYS_STATUS_SENSOR_3D_MAG
           | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE | M.MAV_SYS_STATUS_SENSOR_GPS
           | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | M.MAV_SYS_STATUS_AHRS)


def _e7(deg: float) -> int:
    return int(round(float(deg) * 1e7))


class GeodeticProjector:
    """Local NED about ``home`` -> WGS-84 latitude, longitude (deg), altitude (m) for all vehicles at once:
    pymap3d's ned2geodetic (You 2000, no iteration) with the origin's terms computed once and without its
    per-call checks (100 vehicles: 169 -> 64 us, bench_hotpath.py codec); pymap3d where they matter (near
    the Earth's axis or centre). Agrees with pymap3d to < 1e-9 deg, 1e-6 m (test_wire_fast_path.py)."""

    def __init__(self, home) -> None:
        import pymap3d

        self.home = home
        self.ell = pymap3d.Ellipsoid.from_name("wgs84")
        self.a, self.b = self.ell.semimajor_axis, self.ell.semiminor_axis
        self.e = math.sqrt(self.a ** 2 - self.b ** 2)
        self.x0, self.y0, self.z0 = pymap3d.geodetic2ecef(home.lat_deg, home.lon_deg, home.alt_m, self.ell)
        lat0, lon0 = math.radians(home.lat_deg), math.radians(home.lon_deg)
        self.sl, self.cl, self.so, self.co = math.sin(lat0), math.cos(lat0), math.sin(lon0), math.cos(lon0)

    def __call__(self, ned_m: np.ndarray):
        n, e, up = ned_m[:, 0], ned_m[:, 1], -ned_m[:, 2]
        t = self.cl * up - self.sl * n
        x = self.x0 + (self.co * t - self.so * e)
        y = self.y0 + (self.so * t + self.co * e)
        z = self.z0 + (self.sl * up + self.cl * n)
        a, b, E = self.a, self.b, self.e
        r2 = x * x + y * y + z * z
        u = np.sqrt(0.5 * (r2 - E * E) + 0.5 * np.hypot(r2 - E * E, 2 * E * z))
        hxy = np.hypot(x, y)
        if u.min() < 1.0 or hxy.min() < 1.0:   # the centre or the axis: pymap3d's special cases
            return ned_to_geodetic(ned_m, self.home)
        hue = np.hypot(u, E)
        beta = np.arctan(hue / u * z / hxy)
        beta += (b * u - a * hue + E * E) * np.sin(beta) / (a * hue / np.cos(beta) - E * E * np.cos(beta))
        lat = np.degrees(np.arctan(a / b * np.tan(beta)))
        lon = np.degrees(np.arctan2(y, x))
        alt = np.hypot(z - b * np.sin(beta), hxy - a * np.cos(beta))
        inside = x * x / (a * a) + y * y / (a * a) + z * z / (b * b) < 1
        return lat, lon, np.where(inside, -alt, alt)


def geodetic(emu: Emulator):
    """(lat, lon, alt) arrays of every vehicle, with positioning noise; computed once per physics step."""
    if emu._geo_step != emu.steps:
        pos = emu.pos
        if emu.cfg.noise_sigma_m > 0:
            pos = pos + emu.cfg.noise_sigma_m * emu.rng.standard_normal(pos.shape)
        proj = getattr(emu, "_geo_projector", None)
        if proj is None or proj.home is not emu.home:
            proj = emu._geo_projector = GeodeticProjector(emu.home)
        emu._geo = proj(pos)
        emu._geo_step = emu.steps
    return emu._geo


def heartbeat(emu: Emulator, v: Vehicle):
    typ, autopilot, base, custom, status = v.ap.heartbeat()
    return M.MAVLink_heartbeat_message(typ, autopilot, base, custom, status, 3)


# The high-rate messages are built for every vehicle due in a step at once (numpy over the vehicles), as
# rows of field values in the message's wire order; the one-vehicle builders below are the same rows.
def local_position_ned_rows(emu: Emulator, idx: list[int]) -> list[list]:
    p = emu.pos[idx] - emu.offsets_ned_m[idx]
    if emu.cfg.noise_sigma_m > 0:
        p = p + emu.cfg.noise_sigma_m * emu.rng.standard_normal(p.shape)
    rows = np.concatenate([p, emu.vel[idx]], axis=1).tolist()
    t = emu.time_boot_ms
    return [[t, *r] for r in rows]


def _i16(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), -32768, 32767)


def global_position_int_rows(emu: Emulator, idx: list[int]) -> list[list]:
    lat, lon, alt = geodetic(emu)
    vehicles = emu.vehicles
    home_d = np.array([vehicles[i].ap.home_ned_m[2] for i in idx], dtype=float)
    rel_alt_m = -(emu.pos[idx, 2] - emu.offsets_ned_m[idx, 2] - home_d)
    cols = np.stack([np.rint(lat[idx] * 1e7), np.rint(lon[idx] * 1e7), np.rint(alt[idx] * 1000),
                     np.rint(rel_alt_m * 1000), *_i16(emu.vel[idx] * 100).T,
                     np.mod(np.rint(np.degrees(emu.yaw[idx]) * 100), 36000)], axis=1).astype(np.int64).tolist()
    t = emu.time_boot_ms
    return [[t, *r] for r in cols]


def attitude_rows(emu: Emulator, idx: list[int]) -> list[list]:
    """Roll and pitch of the thrust vector that produces the applied acceleration (no attitude dynamics)."""
    yaw = emu.yaw[idx]
    a = emu.acc[idx]
    c, s = np.cos(yaw), np.sin(yaw)
    fwd, right = c * a[:, 0] + s * a[:, 1], -s * a[:, 0] + c * a[:, 1]
    g = G_MPS2 - a[:, 2]
    rows = np.stack([np.arctan2(right, g), -np.arctan2(fwd, g), yaw], axis=1).tolist()
    t = emu.time_boot_ms
    return [[t, *r, 0.0, 0.0, 0.0] for r in rows]


# msgid -> (message class, rows builder); the classes' constructor order is their wire order
ROWS: dict[int, tuple[type, Callable]] = {
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: (M.MAVLink_local_position_ned_message, local_position_ned_rows),
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: (M.MAVLink_global_position_int_message, global_position_int_rows),
    M.MAVLINK_MSG_ID_ATTITUDE: (M.MAVLink_attitude_message, attitude_rows),
}
assert all(cls.fieldnames == cls.ordered_fieldnames and not any(cls.array_lengths) for cls, _ in ROWS.values())


def local_position_ned(emu: Emulator, v: Vehicle):
    return M.MAVLink_local_position_ned_message(*local_position_ned_rows(emu, [v.i])[0])


def global_position_int(emu: Emulator, v: Vehicle):
    return M.MAVLink_global_position_int_message(*global_position_int_rows(emu, [v.i])[0])


def attitude(emu: Emulator, v: Vehicle):
    return M.MAVLink_attitude_message(*attitude_rows(emu, [v.i])[0])


def sys_status(emu: Emulator, v: Vehicle):
    health = SENSORS
    if v.ap.prearm_ok(emu.t_s):  # PX4: health bit only (not present/enabled), as SYS_STATUS.hpp
        health |= M.MAV_SYS_STATUS_PREARM_CHECK
    return M.MAVLink_sys_status_message(SENSORS, SENSORS, health, 200, 12600, -1, 100, 0, 0, 0, 0, 0, 0)


def extended_sys_state(emu: Emulator, v: Vehicle):
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, v.ap.landed_state())


def home_position(emu: Emulator, v: Vehicle):
    h = v.ap.home_ned_m
    # the home's geodetic position, per vehicle until its home moves (at arming): pymap3d costs ~35 us a call
    key = (emu.home, *(float(x) for x in h + v.offset_ned_m))
    cache = emu._home_geo
    geo = cache.get(v.i)
    if geo is None or geo[0] != key:
        geo = cache[v.i] = (key, tuple(float(x) for x in ned_to_geodetic(np.asarray(key[1:]), emu.home)))
    lat, lon, alt = geo[1]
    if not v.ap.home_position_local:
        h = (0.0, 0.0, 0.0)
    return M.MAVLink_home_position_message(_e7(lat), _e7(lon), int(round(float(alt) * 1000)), h[0], h[1], h[2],
                                           [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, int(emu.t_s * 1e6))


def gps_global_origin(emu: Emulator, v: Vehicle):
    o = v.origin
    return M.MAVLink_gps_global_origin_message(_e7(o.lat_deg), _e7(o.lon_deg), int(round(o.alt_m * 1000)),
                                               int(emu.t_s * 1e6))


def gps_raw_int(emu: Emulator, v: Vehicle):
    lat, lon, alt = geodetic(emu)
    i = v.i
    return M.MAVLink_gps_raw_int_message(int(emu.t_s * 1e6), M.GPS_FIX_TYPE_3D_FIX, _e7(lat[i]), _e7(lon[i]),
                                         int(round(alt[i] * 1000)), 80, 120, int(np.hypot(*emu.vel[i, :2]) * 100),
                                         65535, 16)


def battery_status(emu: Emulator, v: Vehicle):
    return M.MAVLink_battery_status_message(0, M.MAV_BATTERY_FUNCTION_ALL, M.MAV_BATTERY_TYPE_LIPO, 2500,
                                            [4200, 4200, 4200] + [65535] * 7, -1, -1, -1, 100)


def autopilot_version(emu: Emulator, v: Vehicle):
    ap = v.ap
    return M.MAVLink_autopilot_version_message(CAPABILITIES | ap.param_encoding, ap.software_version, 0, 0, 0,
                                               [0] * 8, [0] * 8, [0] * 8, 0, 0, v.sysid, [0] * 18)


def protocol_version(emu: Emulator, v: Vehicle):
    return ProtocolVersionMessage(200, 100, 200) if v.ap.has_protocol_version else None


Builder = Callable[["Emulator", "Vehicle"], "M.MAVLink_message | None"]
# Messages that can be streamed (SET_MESSAGE_INTERVAL) and requested (REQUEST_MESSAGE), by id.
STREAMED: dict[int, Builder] = {
    M.MAVLINK_MSG_ID_HEARTBEAT: heartbeat,
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position_ned,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position_int,
    M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: gps_global_origin,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw_int,
    M.MAVLINK_MSG_ID_BATTERY_STATUS: battery_status,
}
STREAMABLE = tuple(STREAMED)
# ...and the ones that can only be requested.
BUILDERS: dict[int, Builder] = {**STREAMED, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: autopilot_version,
                                ProtocolVersionMessage.id: protocol_version}


def build(emu: Emulator, v: Vehicle, msgid: int):
    """The message ``msgid`` of vehicle ``v`` now, or None if the vehicle cannot send it."""
    builder = BUILDERS.get(msgid)
    return None if builder is None else builder(emu, v)

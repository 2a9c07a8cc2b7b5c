"""The small services a vehicle answers: parameters (PARAM protocol, REAL32), an always-empty mission /
fence / rally, ArduPilot's REQUEST_DATA_STREAM, GPS origin, TIMESYNC; and what it takes and ignores."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as M

from . import telemetry
from .autopilot import SEV_WARNING

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

READ_ONLY_PARAMS = ("MAV_SYS_ID", "SYSID")  # the vehicle's identity cannot be changed here


def _param_id(m) -> str:
    return m.param_id if isinstance(m.param_id, str) else m.param_id.decode("ascii", "replace")


def _param_value(emu: Emulator, v: Vehicle, name: str, extra, index: int | None = None) -> None:
    names = list(v.ap.params)
    emu.router.send_all(v, M.MAVLink_param_value_message(name.encode(), v.ap.params[name], M.MAV_PARAM_TYPE_REAL32,
                                                         len(names), names.index(name) if index is None else index),
                        extra)


def on_param_request_list(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    for k, name in enumerate(v.ap.params):
        _param_value(emu, v, name, extra, k)


def on_param_request_read(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    names = list(v.ap.params)
    pid = _param_id(m)
    if m.param_index >= 0:
        if m.param_index < len(names):
            _param_value(emu, v, names[m.param_index], extra)
    elif pid in v.ap.params:
        _param_value(emu, v, pid, extra)


def on_param_set(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    pid = _param_id(m)
    if pid not in v.ap.params:
        return
    if math.isfinite(m.param_value) and not pid.startswith(READ_ONLY_PARAMS):
        v.ap.set_param(pid, m.param_value)
        emu.event(v.sysid, "param", f"{pid} = {m.param_value:g}")
    _param_value(emu, v, pid, extra)


def _mission_ack(emu: Emulator, v: Vehicle, m, result: int, extra) -> None:
    emu.router.send_all(v, M.MAVLink_mission_ack_message(m.get_srcSystem(), m.get_srcComponent(), result,
                                                         getattr(m, "mission_type", 0)), extra)


def on_mission_request_list(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    emu.router.send_all(v, M.MAVLink_mission_count_message(m.get_srcSystem(), m.get_srcComponent(), 0,
                                                           getattr(m, "mission_type", 0)), extra)


def on_mission_count(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    _mission_ack(emu, v, m, M.MAV_MISSION_ACCEPTED if m.count == 0 else M.MAV_MISSION_UNSUPPORTED, extra)
    if m.count:
        emu.router.statustext(v, SEV_WARNING, "sim: missions are not supported")


def on_mission_clear_all(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    _mission_ack(emu, v, m, M.MAV_MISSION_ACCEPTED, extra)


def on_mission_request(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    _mission_ack(emu, v, m, M.MAV_MISSION_INVALID_SEQUENCE, extra)


def on_request_data_stream(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    streams = v.ap.data_streams
    if not streams:
        return
    ids = set().union(*streams.values()) if m.req_stream_id == M.MAV_DATA_STREAM_ALL else streams.get(m.req_stream_id, ())
    steps = emu.steps_of(m.req_message_rate) if m.start_stop else 0
    for msgid in ids:
        emu.streams.set_interval(v, peer, msgid, steps)


def on_set_gps_global_origin(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    # The origin is fixed (GPS vehicles have one already): report the one in use.
    emu.router.send_all(v, telemetry.gps_global_origin(emu, v), extra)


def on_timesync(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    if m.tc1 == 0:
        emu.router.send_all(v, M.MAVLink_timesync_message(int(emu.t_s * 1e9), m.ts1), extra)


def on_setup_signing(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    v.stats["setup_signing_ignored"] += 1


def on_heartbeat(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    pass


HANDLERS = {
    "HEARTBEAT": on_heartbeat,
    "PARAM_REQUEST_LIST": on_param_request_list,
    "PARAM_REQUEST_READ": on_param_request_read,
    "PARAM_SET": on_param_set,
    "MISSION_REQUEST_LIST": on_mission_request_list,
    "MISSION_COUNT": on_mission_count,
    "MISSION_CLEAR_ALL": on_mission_clear_all,
    "MISSION_REQUEST_INT": on_mission_request,
    "MISSION_REQUEST": on_mission_request,
    "REQUEST_DATA_STREAM": on_request_data_stream,
    "SET_GPS_GLOBAL_ORIGIN": on_set_gps_global_origin,
    "TIMESYNC": on_timesync,
    "SETUP_SIGNING": on_setup_signing,
}

"""The command service: COMMAND_LONG / COMMAND_INT and SET_MODE, each answered with one COMMAND_ACK.

The flavour's state machine decides the flight commands (arm, modes, takeoff, land, return); the engine
answers the protocol ones itself (message intervals, REQUEST_MESSAGE and its older forms) with the
flavour's results. Requested messages follow their ACK.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as M

from . import telemetry
from .autopilot import ACCEPTED, FAILED, UNSUPPORTED
from .network import ProtocolVersionMessage

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

LOGGED_COMMANDS = (M.MAV_CMD_COMPONENT_ARM_DISARM, M.MAV_CMD_DO_SET_MODE, M.MAV_CMD_NAV_TAKEOFF,
                   M.MAV_CMD_NAV_LAND, M.MAV_CMD_NAV_RETURN_TO_LAUNCH)


def on_command_long(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    run(emu, v, m, m.command, (m.param1, m.param2, m.param3, m.param4, m.param5, m.param6, m.param7), peer, extra)


def on_command_int(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    run(emu, v, m, m.command, (m.param1, m.param2, m.param3, m.param4, float(m.x), float(m.y), m.z), peer, extra)


def run(emu: Emulator, v: Vehicle, m, cmd: int, p: tuple, peer: int, extra) -> None:
    follow: list = []
    result = v.ap.command(cmd, p, emu.t_s, emu.view(v))
    if result is None:
        result = _engine_command(emu, v, cmd, p, peer, follow)
    emu.router.ack(v, m, cmd, result, extra)
    for msg in follow:  # requested messages follow their ACK
        emu.router.send_all(v, msg, extra)
    if cmd in LOGGED_COMMANDS:
        emu.event(v.sysid, "command", f"cmd {cmd} p1={p[0]:g} p2={p[1]:g} -> result {result} "
                  f"(mode {v.ap.mode_name()}, {'armed' if v.ap.armed else 'disarmed'})")


def on_set_mode(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    result = v.ap.set_mode_message(m.base_mode, m.custom_mode, emu.t_s, emu.view(v))
    emu.router.ack(v, m, v.ap.set_mode_ack_command, result, extra)
    emu.event(v.sysid, "command", f"SET_MODE base {m.base_mode} custom {m.custom_mode} -> result {result}")


def _engine_command(emu: Emulator, v: Vehicle, cmd: int, p: tuple, peer: int, follow: list) -> int:
    ap = v.ap
    msgid = int(round(p[0])) if math.isfinite(p[0]) else -1
    if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
        # Both stacks answer FAILED for a message they cannot stream (the flavour may refuse more).
        # No MESSAGE_INTERVAL is sent.
        us = p[1]
        if msgid not in telemetry.STREAMABLE or not math.isfinite(us) or ap.interval_refused(msgid, p[6]):
            return FAILED
        if us == 0:
            steps = emu.streams.default_steps(v, msgid, peer)
        elif us < 0:
            steps = 0
        else:
            steps = max(1, int(round(us * 1e-6 / emu.dt_s)))
        emu.streams.set_interval(v, peer, msgid, steps)
        return ACCEPTED
    if cmd == M.MAV_CMD_GET_MESSAGE_INTERVAL:
        # interval_us: 0 = not available, -1 = disabled
        if msgid not in telemetry.STREAMABLE:
            follow.append(M.MAVLink_message_interval_message(max(0, min(msgid, 65535)), 0))
            return ap.unknown_interval_result
        steps = v.streams[peer].get(msgid, 0)
        follow.append(M.MAVLink_message_interval_message(msgid, int(round(steps * emu.dt_s * 1e6)) if steps else -1))
        return ACCEPTED
    if cmd == M.MAV_CMD_REQUEST_MESSAGE:
        return _one_shot(emu, v, msgid, follow)
    if cmd == M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
        return _one_shot(emu, v, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION, follow)
    if cmd == M.MAV_CMD_REQUEST_PROTOCOL_VERSION and ap.has_protocol_version:
        return _one_shot(emu, v, ProtocolVersionMessage.id, follow)
    if cmd == M.MAV_CMD_GET_HOME_POSITION:
        return _one_shot(emu, v, M.MAVLINK_MSG_ID_HOME_POSITION, follow)
    return UNSUPPORTED


def _one_shot(emu: Emulator, v: Vehicle, msgid: int, follow: list) -> int:
    """REQUEST_MESSAGE: the message follows the ACK; ids it cannot send get the flavour's refusal."""
    msg = telemetry.build(emu, v, msgid)
    if msg is None:
        return v.ap.unknown_message_result
    follow.append(msg)
    return ACCEPTED


HANDLERS = {"COMMAND_LONG": on_command_long, "COMMAND_INT": on_command_int, "SET_MODE": on_set_mode}

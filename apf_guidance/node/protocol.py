"""The node's MAVLink protocol: messages in -> typed events, and the encoders of what the node sends.

Pure (no socket, no clock). :class:`Decoder` turns one pymavlink message into at most one event, deciding by
the message id and its source whom it concerns (the own autopilot: sysid S, component 1; another node of
the swarm; a ground station); a message that is not for this node is ``None`` and one that is wrong is a
:class:`Dropped` with the reason the node counts. Units are MAVLink's (degE7, mm, cm/s) until the world
picture converts them; positions and velocities are NED (z down).

Formation command (ground station -> node): COMMAND_LONG ``MAV_CMD_USER_1`` (31010) with param1 = index of
the formation in the config's ``formations`` mapping (file order), param2 = CRC-24 of its name
(:func:`formation_crc`, a check that both sides use the same config); target_system = the vehicle's sysid
or 0 for all, target_component = the node's component (191) or 0. Answered with COMMAND_ACK (ACCEPTED, or
DENIED for an unknown formation / CRC mismatch).
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from .link import AUTOPILOT_COMPID, NODE_MSG_IDS, mavlink

MAV_CMD_USER_1 = mavlink.MAV_CMD_USER_1

# type_mask bits (a set bit means: ignore), POSITION_TARGET_TYPEMASK
_IGNORE_POS = (mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_Y_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_Z_IGNORE)
_IGNORE_VEL = (mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_VY_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_VZ_IGNORE)
_IGNORE_ACC = (mavlink.POSITION_TARGET_TYPEMASK_AX_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_AY_IGNORE
               | mavlink.POSITION_TARGET_TYPEMASK_AZ_IGNORE)
_IGNORE_YAW = mavlink.POSITION_TARGET_TYPEMASK_YAW_IGNORE | mavlink.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
TYPE_MASK = {
    "accel": _IGNORE_POS | _IGNORE_VEL | _IGNORE_YAW,      # 3135: acceleration only
    "velocity": _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW,   # 3527: velocity only
    "velaccel": _IGNORE_POS | _IGNORE_YAW,                 # 3079: velocity with acceleration feed-forward
}

MSG_IDS = NODE_MSG_IDS   # the messages the node acts on (the link drops every other id before decoding)
SWARM_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE})


def formation_crc(name: str) -> int:
    """24-bit CRC of a formation name (exact in a float32 COMMAND_LONG parameter)."""
    return zlib.crc32(name.encode()) & 0xFFFFFF


def _text(x: Any) -> str:
    return (x if isinstance(x, str) else x.decode("ascii", "replace")).rstrip("\x00")


# ------------------------------------------------------------------------------------------ events
@dataclass(frozen=True, slots=True)
class OwnPosition:
    """LOCAL_POSITION_NED of the own autopilot: about its EKF origin, NED, m and m/s."""

    time_boot_ms: int
    x_m: float
    y_m: float
    z_m: float
    vx_mps: float
    vy_mps: float
    vz_mps: float


@dataclass(frozen=True, slots=True)
class NeighbourPosition:
    """GLOBAL_POSITION_INT of another vehicle: degE7, alt MSL mm, NED velocity cm/s."""

    sysid: int
    lat_e7: int
    lon_e7: int
    alt_mm: int
    vx_cms: int
    vy_cms: int
    vz_cms: int


@dataclass(frozen=True, slots=True)
class ThreatReport:
    """ADSB_VEHICLE: degE7, altitude mm, heading cdeg, speeds cm/s (vertical up-positive), flags."""

    icao: int
    callsign: str
    lat_e7: int
    lon_e7: int
    alt_mm: int
    heading_cdeg: int
    hor_vel_cms: int
    ver_vel_cms: int
    flags: int


@dataclass(frozen=True, slots=True)
class AutopilotHeartbeat:
    autopilot: int
    base_mode: int
    custom_mode: int
    system_status: int


@dataclass(frozen=True, slots=True)
class PeerStep:
    """HEARTBEAT of another guidance node of the swarm: its custom_mode is its schedule step."""

    sysid: int
    step: int


@dataclass(frozen=True, slots=True)
class Origin:
    """GPS_GLOBAL_ORIGIN of the own autopilot (its EKF origin): degE7, alt MSL mm."""

    lat_e7: int
    lon_e7: int
    alt_mm: int


@dataclass(frozen=True, slots=True)
class Ack:
    """COMMAND_ACK of the own autopilot addressed to this node (or to all)."""

    command: int
    result: int


@dataclass(frozen=True, slots=True)
class FormationCommand:
    param1: float
    param2: float
    src_system: int
    src_component: int


@dataclass(frozen=True, slots=True)
class ParamValue:
    name: str
    value: float


@dataclass(frozen=True, slots=True)
class Dropped:
    """A message for this node that cannot be used: counted under ``reason``."""

    reason: str


Event = (OwnPosition | NeighbourPosition | ThreatReport | AutopilotHeartbeat | PeerStep | Origin | Ack
         | FormationCommand | ParamValue | Dropped)


class Decoder:
    """Which messages concern the node with ``sysid``/``compid`` and what they say.

    ``hears_swarm(src)``: whether this node feeds the swarm picture with GLOBAL_POSITION_INT/ADSB_VEHICLE from
    source ``src`` (in the many-node process one node decodes the swarm traffic: :class:`swarm.SwarmPicture`);
    ``swarm_sysids``: the vehicles of the config (a HEARTBEAT of a guidance node among them is its step)."""

    __slots__ = ("sysid", "compid", "hears_swarm", "swarm_sysids", "_table")

    def __init__(self, sysid: int, compid: int, hears_swarm: Callable[[int], bool],
                 swarm_sysids: frozenset[int]) -> None:
        self.sysid, self.compid = sysid, compid
        self.hears_swarm = hears_swarm
        self.swarm_sysids = swarm_sysids
        m = mavlink
        self._table: dict[int, Callable[[Any, int], Event | None]] = {
            m.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._lpn, m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._gpi,
            m.MAVLINK_MSG_ID_ADSB_VEHICLE: self._adsb, m.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            m.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: self._origin, m.MAVLINK_MSG_ID_COMMAND_ACK: self._ack,
            m.MAVLINK_MSG_ID_COMMAND_LONG: self._command, m.MAVLINK_MSG_ID_PARAM_VALUE: self._param}

    def decode(self, msg: Any) -> Event | None:
        """The event of one message, None if it is not for this node; raises on a malformed field (the node
        counts that as an error)."""
        f = self._table.get(msg.get_msgId())
        return None if f is None else f(msg, msg.get_srcSystem())

    def _lpn(self, msg: Any, src: int) -> Event | None:
        if src != self.sysid:
            return Dropped("foreign_local_position")
        return OwnPosition(msg.time_boot_ms, msg.x, msg.y, msg.z, msg.vx, msg.vy, msg.vz)

    def _gpi(self, msg: Any, src: int) -> Event | None:
        if src == self.sysid or not self.hears_swarm(src):
            return None
        return NeighbourPosition(src, msg.lat, msg.lon, msg.alt, msg.vx, msg.vy, msg.vz)

    def _adsb(self, msg: Any, src: int) -> Event | None:
        if not self.hears_swarm(-1):
            return None
        return ThreatReport(msg.ICAO_address, _text(msg.callsign), msg.lat, msg.lon, msg.altitude, msg.heading,
                            msg.hor_velocity, msg.ver_velocity, msg.flags)

    def _heartbeat(self, msg: Any, src: int) -> Event | None:
        comp = msg.get_srcComponent()
        if (comp == self.compid and src != self.sysid and msg.type == mavlink.MAV_TYPE_ONBOARD_CONTROLLER
                and src in self.swarm_sysids):
            return PeerStep(src, int(msg.custom_mode))
        if src != self.sysid or comp != AUTOPILOT_COMPID:
            return None
        return AutopilotHeartbeat(msg.autopilot, msg.base_mode, msg.custom_mode, msg.system_status)

    def _origin(self, msg: Any, src: int) -> Event | None:
        return Origin(msg.latitude, msg.longitude, msg.altitude) if src == self.sysid else None

    def _ack(self, msg: Any, src: int) -> Event | None:
        # the autopilot sends its ACKs to every link: only one addressed to this node (or to all, as
        # autopilots that leave the MAVLink 2 extension fields at 0 do) answers our command
        if src != self.sysid:
            return None
        if msg.target_system in (0, self.sysid) and msg.target_component in (0, self.compid):
            return Ack(msg.command, msg.result)
        return Dropped("ack_for_other")

    def _command(self, msg: Any, src: int) -> Event | None:
        if msg.target_system not in (0, self.sysid) or msg.target_component not in (0, self.compid):
            return None
        if msg.command != MAV_CMD_USER_1:
            return None
        return FormationCommand(msg.param1, msg.param2, src, msg.get_srcComponent())

    def _param(self, msg: Any, src: int) -> Event | None:
        if src != self.sysid or msg.get_srcComponent() != AUTOPILOT_COMPID:
            return None
        return ParamValue(_text(msg.param_id), float(msg.param_value))


# ------------------------------------------------------------------------------------------ encoders
class Encoder:
    """The messages the node sends, from SI values (NED, z down; MAV_FRAME_LOCAL_NED, yaw ignored)."""

    __slots__ = ("mav", "sysid")

    def __init__(self, mav: Any, sysid: int) -> None:
        self.mav, self.sysid = mav, sysid

    def setpoint(self, t_s: float, mode: str, vel_ned_mps: Any, acc_ned_mps2: Any) -> Any:
        """SET_POSITION_TARGET_LOCAL_NED stamped with the telemetry's autopilot time: ``mode`` velocity,
        accel or velaccel (the fields the type_mask ignores are sent as 0)."""
        vel = (0.0, 0.0, 0.0) if mode == "accel" or vel_ned_mps is None else vel_ned_mps
        acc = (0.0, 0.0, 0.0) if mode == "velocity" else acc_ned_mps2
        return self.mav.set_position_target_local_ned_encode(
            round(t_s * 1000) & 0xFFFFFFFF, self.sysid, AUTOPILOT_COMPID, mavlink.MAV_FRAME_LOCAL_NED,
            TYPE_MASK[mode], 0.0, 0.0, 0.0, float(vel[0]), float(vel[1]), float(vel[2]),
            float(acc[0]), float(acc[1]), float(acc[2]), 0.0, 0.0)

    def command(self, command_id: int, confirmation: int, params: tuple[float, ...]) -> Any:
        return self.mav.command_long_encode(self.sysid, AUTOPILOT_COMPID, command_id, confirmation, *params)

    def heartbeat(self, active: bool, step: int) -> Any:
        """The companion's HEARTBEAT: MAV_TYPE_ONBOARD_CONTROLLER, no autopilot; custom_mode = schedule step."""
        status = mavlink.MAV_STATE_ACTIVE if active else mavlink.MAV_STATE_STANDBY
        return self.mav.heartbeat_encode(mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_AUTOPILOT_INVALID, 0,
                                         step, status)

    def statustext(self, severity: int, text: str) -> Any:
        return self.mav.statustext_encode(severity, text[:50].encode())

    def param_request(self, name: str) -> Any:
        return self.mav.param_request_read_encode(self.sysid, AUTOPILOT_COMPID, name.encode(), -1)

    def ack(self, command_id: int, accepted: bool, target_system: int, target_component: int) -> Any:
        result = mavlink.MAV_RESULT_ACCEPTED if accepted else mavlink.MAV_RESULT_DENIED
        return self.mav.command_ack_encode(command_id, result, 0, 0, target_system, target_component)


def stream_requests(dt_s: float, neighbour_rate_hz: float) -> dict[str, tuple[int, int]]:
    """The SET_MESSAGE_INTERVAL requests (message id, interval us) the node makes: LOCAL_POSITION_NED every T,
    the own GLOBAL_POSITION_INT at the neighbour rate (what the router forwards to the other vehicles)."""
    return {"LOCAL_POSITION_NED": (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, round(dt_s * 1e6)),
            "GLOBAL_POSITION_INT": (mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, round(1e6 / neighbour_rate_hz))}

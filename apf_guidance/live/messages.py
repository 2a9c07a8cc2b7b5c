"""The MAVLink the live view reads, and what it asks for: the contract with vehicles and guidance nodes.

Read (anything else is skipped before decoding):

- ``GLOBAL_POSITION_INT`` (#33) of every sysid: the vehicles (lat/lon degE7, alt MSL mm, cm/s NED).
- ``ADSB_VEHICLE`` (#246): threats, by ICAO address; the callsign names them (and finds their radius
  in the scenario's ``threats``); needs the VALID_COORDS and VALID_ALTITUDE flags.
- ``HEARTBEAT`` (#0): from component 1 of a vehicle (type not GCS, onboard controller, gimbal or ADS-B),
  a vehicle whose GLOBAL_POSITION_INT does not arrive is asked for it; from component 191 with type 18
  (MAV_TYPE_ONBOARD_CONTROLLER, a guidance node), ``custom_mode`` is the node's schedule step
  (apf_guidance/node/node.py sends it; nodes move forward to the largest step any of them reports).
- ``DEBUG_VECT`` (#250) named ``APF_ATT``, ``APF_REP``, ``APF_SAF`` from sysid S (any component): the
  attraction, repulsion and safety parts of node S's command, ``x, y, z`` = north, east, down in
  m/s^2 (swarm frame NED), ``time_usec`` free. Drawn as arrows from vehicle S while they keep arriving
  (forgotten after the picture's ``stale_s``). Other names are ignored; NaN or inf are dropped and counted.
- ``STATUSTEXT`` (#253): forwarded to Foxglove's log.

Asked (as a ground station does; ArduCopter streams nothing but HEARTBEAT until asked):
``COMMAND_LONG MAV_CMD_SET_MESSAGE_INTERVAL`` (511) for GLOBAL_POSITION_INT every ``GPI_INTERVAL_US``,
to a vehicle whose HEARTBEAT arrives but whose position has not for ``ASK_AFTER_S`` (counted from its
first HEARTBEAT, so a vehicle that streams unasked is not asked), at most once per ``ASK_EVERY_S``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from .picture import LivePicture

MSG_HEARTBEAT, MSG_GPI, MSG_ADSB, MSG_DEBUG_VECT, MSG_STATUSTEXT = 0, 33, 246, 250, 253
READ_IDS = frozenset({MSG_HEARTBEAT, MSG_GPI, MSG_ADSB, MSG_DEBUG_VECT, MSG_STATUSTEXT})
NODE_COMPID, NODE_TYPE = 191, 18
NOT_VEHICLE_TYPES = frozenset({6, 18, 26, 27})       # GCS, onboard controller, gimbal, ADS-B
MAV_CMD_SET_MESSAGE_INTERVAL = 511
GPI_INTERVAL_US = 200_000                             # 5 Hz, as spawn_cluster's progress view asks
ASK_AFTER_S, ASK_EVERY_S = 1.5, 1.0


@dataclass(frozen=True)
class Status:
    """A STATUSTEXT to forward."""

    sysid: int
    compid: int
    severity: int
    text: str


def _text(value: Any) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8", "replace")
    return str(value).split("\x00", 1)[0]


class Reader:
    """Applies decoded pymavlink messages to a :class:`LivePicture`; decides whom to ask for positions.

    :meth:`apply` returns a STATUSTEXT to forward, the sysid of a vehicle to ask for
    GLOBAL_POSITION_INT (an int), or None. Times are the caller's monotonic seconds."""

    def __init__(self, picture: LivePicture) -> None:
        self.picture = picture
        self._heard: dict[int, float] = {}     # sysid -> last GLOBAL_POSITION_INT, or its first HEARTBEAT
        self._asked: dict[int, float] = {}     # sysid -> last request
        self.asked_total = 0

    def apply(self, msg: Any, now_s: float) -> Status | int | None:
        mid = msg.get_msgId()
        src, comp = msg.get_srcSystem(), msg.get_srcComponent()
        pic = self.picture
        if mid == MSG_GPI:
            if pic.update_vehicle(src, msg.lat, msg.lon, msg.alt, msg.vx, msg.vy, msg.vz, now_s):
                self._heard[src] = now_s
        elif mid == MSG_ADSB:
            pic.update_threat(msg.ICAO_address, _text(msg.callsign), msg.lat, msg.lon, msg.altitude, msg.flags, now_s)
        elif mid == MSG_DEBUG_VECT:
            pic.update_arrow(src, _text(msg.name), msg.x, msg.y, msg.z, now_s)
        elif mid == MSG_HEARTBEAT:
            if comp == NODE_COMPID and msg.type == NODE_TYPE:
                pic.update_node_step(src, int(msg.custom_mode), now_s)
            elif comp == 1 and msg.type not in NOT_VEHICLE_TYPES:
                # a vehicle first heard now gets ASK_AFTER_S to stream unasked (PX4 does)
                if (now_s - self._heard.setdefault(src, now_s) > ASK_AFTER_S
                        and now_s - self._asked.get(src, -1e18) >= ASK_EVERY_S):
                    self._asked[src] = now_s
                    self.asked_total += 1
                    return src
        elif mid == MSG_STATUSTEXT:
            return Status(src, comp, int(msg.severity), _text(msg.text))
        return None

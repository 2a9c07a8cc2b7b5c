"""Where messages go: the two peers of each vehicle (its guidance node and the ground station), addressing
rules for what comes in, routing of ground-station messages to sibling vehicles, the firmware's forwarding
of the companion's messages to the ground station, duplicate copies, and the neighbour relay that stands
in for a MAVLink router.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from . import telemetry
from .autopilot import FAILED
from .network import pack, pack_row

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

PEER_GUIDANCE, PEER_GCS = 0, 1
COMMAND_IDS = (M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT)
# A copy of a packet (same bytes: same source, sequence number, command and confirmation) that reaches a
# vehicle again within this much emulator time is the router's duplicate, not a new command (see dedupe).
DUPLICATE_WINDOW_S = 1.0
_NOTHING: frozenset = frozenset()


class Router:
    """Sending for all vehicles of one emulator, and the addressing of what they receive."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.muted: set[int] = set()   # tests: sysids cut off from the relay both ways (a partition)
        self.gcs_seen: dict[int, set[tuple[int, int]]] = {}  # vehicle index -> (sysid, compid) heard on its GCS link
        self._to_gcs: dict[int, list[bytes]] = {}   # vehicle index -> companion frames to forward this step

    # ------------------------------------------------------------------ out
    def send(self, v: Vehicle, peer: int, msg) -> None:
        if v.endpoint is not None:
            v.endpoint.send(pack(v.enc[peer], msg), v.peers[peer])

    def send_message(self, v: Vehicle, peer: int, msgid: int) -> None:
        msg = telemetry.build(self.emu, v, msgid)
        if msg is not None:
            self.send(v, peer, msg)

    def send_all(self, v: Vehicle, msg, extra_addr: tuple | None = None) -> None:
        """To both peers (and to an accepted extra source address, with the guidance encoder). Replies go to
        both links, as PX4 sends its ACKs; ArduPilot answers only the requesting link (docs/emulator.md)."""
        for peer in (PEER_GUIDANCE, PEER_GCS):
            self.send(v, peer, msg)
        if extra_addr is not None and v.endpoint is not None:
            v.endpoint.send(pack(v.enc[PEER_GUIDANCE], msg), extra_addr)

    def statustext(self, v: Vehicle, severity: int, text: str) -> None:
        self.send_all(v, M.MAVLink_statustext_message(severity, text.encode("ascii", "replace")[:50]))

    def ack(self, v: Vehicle, m, command: int, result: int, extra) -> None:
        self.send_all(v, M.MAVLink_command_ack_message(command, result, 0, 0, m.get_srcSystem(), m.get_srcComponent()),
                      extra)

    def relay(self) -> None:
        """Each vehicle's GLOBAL_POSITION_INT on every other vehicle's guidance link (within radio range).

        This stands in for a MAVLink router, which forwards what each autopilot sends on its companion link:
        a vehicle whose guidance link does not stream GLOBAL_POSITION_INT (ArduCopter's stock rates, until
        its node asks) is heard by nobody."""
        emu = self.emu
        gpi = M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
        heard = [v.i for v in emu.vehicles if v.streams[PEER_GUIDANCE].get(gpi, 0) > 0 and v.sysid not in self.muted]
        packets: list[bytes | None] = [None] * emu.n
        cls, rows = telemetry.ROWS[gpi]
        for i, row in zip(heard, rows(emu, heard) if heard else (), strict=True):
            packets[i] = pack_row(emu.vehicles[i].enc_relay, cls, row)
        rng, listeners = emu.cfg.relay_range_m, emu.cfg.relay_listeners
        if rng is not None:
            d = np.linalg.norm(emu.pos[:, None, :] - emu.pos[None, :, :], axis=2)
            reach = d <= rng
        for v in emu.vehicles:
            if v.endpoint is None or v.sysid in self.muted or (listeners is not None and v.sysid not in listeners):
                continue
            addr = v.peers[PEER_GUIDANCE]
            if rng is None:
                mine = [p for j, p in enumerate(packets) if j != v.i and p is not None]
            else:
                mine = [packets[j] for j in np.nonzero(reach[v.i])[0] if j != v.i and packets[j] is not None]
            if not emu.cfg.relay_batch:
                for p in mine:
                    v.endpoint.send(p, addr)
                continue
            v.endpoint.send_frames(mine, addr)

    def publish_threats(self) -> None:
        emu = self.emu
        msgs = [M.MAVLink_adsb_vehicle_message(**a) for a in emu.threats.adsb_args(emu.t_s)]
        for v in emu.vehicles:
            for m in msgs:
                self.send_all(v, m)

    # ------------------------------------------------------------------ forwarding
    def observe(self, v: Vehicle, m, peer: int) -> None:
        """Every message ``v`` receives (not its own echo): what the GCS link carries is learnt (as PX4's
        component_was_seen and ArduPilot's routing table do); what the companion sends is passed on to the
        GCS link, byte for byte (its own source, sequence and signature), when the flavour's firmware would
        forward it (``Autopilot.forwards_to_gcs``: DEBUG_VECT, STATUSTEXT, NAMED_VALUE_*, its HEARTBEAT;
        never what is only for this autopilot, such as its setpoints)."""
        if peer == PEER_GCS:
            seen = self.gcs_seen.get(v.i)
            if seen is None:
                seen = self.gcs_seen[v.i] = set()
            seen.add((m.get_srcSystem(), m.get_srcComponent()))
            return
        if v.endpoint is None or not v.ap.forwards_to_gcs(m.get_msgId(), getattr(m, "target_system", -1),
                                                          getattr(m, "target_component", -1),
                                                          self.gcs_seen.get(v.i, _NOTHING)):
            return
        self._to_gcs.setdefault(v.i, []).append(bytes(m.get_msgbuf()))
        v.stats["forwarded_to_gcs"] += 1

    def flush_forwarded(self) -> None:
        """Send what ``observe`` queued in this step: per vehicle one datagram (split above 1,400 bytes) of
        the frames as they came, as the firmware's link loop sends what it gathered (the node's three
        DEBUG_VECT of a tick were three datagrams to the ground station, 1,500 a second at 100 vehicles)."""
        if not self._to_gcs:
            return
        pending, self._to_gcs = self._to_gcs, {}
        for i, frames in pending.items():
            v = self.emu.vehicles[i]
            if v.endpoint is not None:
                v.endpoint.send_frames(frames, v.peers[PEER_GCS])

    # ------------------------------------------------------------------ in
    def destination(self, v: Vehicle, m, peer: int) -> Vehicle | None:
        """The vehicle a message is for: ``v`` itself, a sibling (only from the GCS: routed as a router
        would), or None (another system: dropped)."""
        ts = getattr(m, "target_system", 0)
        if ts in (0, v.sysid):
            return v
        if peer == PEER_GCS:
            return self.emu.by_sysid.get(ts)
        return None

    def target_ok(self, v: Vehicle, m, peer: int, extra) -> bool:
        """Messages addressed to another system are routed (from the GCS) or dropped and counted.

        Commands follow the flavour's rules: PX4's evaluate_target_ok answers FAILED to a broadcast command
        (target_system 0) other than its ``broadcast_commands`` and to any command not addressed to
        (sysid, 1 or 0), and does not execute it; ArduPilot executes broadcast commands and ignores the
        others silently.
        """
        ap = v.ap
        ts = getattr(m, "target_system", 0)
        tc = getattr(m, "target_component", 0)
        is_cmd = m.get_msgId() in COMMAND_IDS
        if ts in (0, v.sysid):
            if tc not in (0, 1):
                v.stats["other_component"] += 1
                if is_cmd and ap.ack_misaddressed:
                    self.ack(v, m, m.command, FAILED, extra)
                return False
            if (ts == 0 and is_cmd and ap.broadcast_commands is not None
                    and m.command not in ap.broadcast_commands):
                v.stats["broadcast_command_refused"] += 1
                self.ack(v, m, m.command, FAILED, extra)
                return False
            return True
        other = self.emu.by_sysid.get(ts)
        if other is not None and peer == PEER_GCS:
            self.emu.intake.handle(other, m, PEER_GCS, None, routed=True)
            return False
        self.emu.count(v, "wrong_target")
        if is_cmd and ap.ack_misaddressed:
            self.ack(v, m, m.command, FAILED, extra)
        return False

    def duplicate(self, v: Vehicle, m, peer: int) -> bool:
        """Whether ``m`` is a copy of a packet ``v`` already acted on (and remember it if not).

        The key is the packet itself: source system and component, sequence number, message id and payload
        (for a command: the command, its parameters and its ``confirmation``). A ground station that listens
        with ``udpin`` answers every vehicle socket it heard, so one packet for vehicle S reaches S directly
        and again through each sibling's socket (routed here): byte-identical copies, acted on once and
        answered once. A retransmission is not a copy: the sender increments ``confirmation`` (and the
        sequence number), and PX4 and ArduPilot answer and execute every command they receive, so the
        emulator does too. Copies are looked for from the GCS (every message) and on any link for commands,
        within DUPLICATE_WINDOW_S of emulator time (far shorter than a sender's sequence wrap of 256 packets).
        """
        if peer != PEER_GCS and m.get_msgId() not in COMMAND_IDS:
            return False
        t_s = self.emu.t_s
        raw = bytes(m.get_msgbuf())
        seen = v.seen.get(raw)
        if seen is not None and t_s - seen < DUPLICATE_WINDOW_S:
            if m.get_msgId() in COMMAND_IDS or m.get_msgId() == M.MAVLINK_MSG_ID_SET_MODE:
                self.emu.realtime.commands_deduplicated += 1
            else:
                v.stats["duplicate_packet"] += 1
            return True
        if len(v.seen) > 256:
            v.seen = {k: s for k, s in v.seen.items() if t_s - s < DUPLICATE_WINDOW_S}
        v.seen[raw] = t_s
        return False

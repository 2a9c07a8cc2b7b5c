"""The streams of every link: which message each vehicle sends to which peer, how often (in physics steps),
and a heap that says what is due at each step. Rates change with SET_MESSAGE_INTERVAL and, on ArduPilot,
REQUEST_DATA_STREAM; a new rate supersedes the old one's heap entries by a generation number.

What one vehicle sends one peer in one step leaves as one datagram (MAVLink allows several frames in a
datagram; routers and ground stations parse them as a stream): a vehicle's streams are phased alike, so its
LOCAL_POSITION_NED, GLOBAL_POSITION_INT and 1 Hz messages share steps (hundred_short: 90 datagrams per
vehicle per simulated second with the relay, 123 with one datagram per message).
"""

from __future__ import annotations

import heapq
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as M

from . import telemetry
from .network import pack, pack_row
from .routing import PEER_GCS, PEER_GUIDANCE

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

# default rates (Hz) of the messages that are not configured: everything else is 1 Hz
FIXED_HZ = {M.MAVLINK_MSG_ID_HOME_POSITION: 0.5, M.MAVLINK_MSG_ID_BATTERY_STATUS: 0.5}


def steps_of(rate_hz: float, dt_s: float) -> int:
    """The interval in physics steps of a rate (0: off)."""
    return 0 if rate_hz <= 0 else max(1, int(round(1.0 / (rate_hz * dt_s))))


class Streams:
    """The stream schedule of one emulator (``v.streams[peer][msgid]`` holds each interval in steps)."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self._heap: list = []
        self._seq = 0

    def set_interval(self, v: Vehicle, peer: int, msgid: int, interval_steps: int) -> None:
        v.streams[peer][msgid] = interval_steps
        v.gen[peer][msgid] = g = v.gen[peer].get(msgid, 0) + 1
        if interval_steps > 0:
            # spread vehicles over the period so that not all send in the same step; a vehicle's own streams
            # share a phase (steps k = 7 i mod interval), so what it sends in a step goes in one datagram
            nxt = self.emu.steps + 1
            first = nxt + (v.i * 7 - nxt) % interval_steps
            self._seq += 1
            heapq.heappush(self._heap, (first, self._seq, v.i, peer, msgid, g))

    def default_steps(self, v: Vehicle, msgid: int, peer: int = PEER_GUIDANCE) -> int:
        """Default interval (physics steps) of a streamed message on a link. The guidance link streams
        at the configured rates (a companion link, like PX4's onboard mode); the GCS link at the rates of
        PX4's normal mode (LOCAL_POSITION_NED 1 Hz, GLOBAL_POSITION_INT 5 Hz, ATTITUDE 15 Hz by default),
        so a ground station is not flooded with the controller's 50 Hz stream. With ``streams: firmware``
        the flavour may have stock rates of its own (ArduCopter: nothing but the HEARTBEAT until asked)."""
        c, dt = self.emu.cfg, self.emu.dt_s
        if c.streams == "firmware":
            hz = v.ap.firmware_stream_hz(msgid)
            if hz is not None:
                return steps_of(hz, dt)
        lpn, gpi, att = ((c.gcs_lpn_rate_hz, c.gcs_gpi_rate_hz, c.gcs_attitude_rate_hz) if peer == PEER_GCS
                         else (c.lpn_rate_hz, c.gpi_rate_hz, c.attitude_rate_hz))
        hz = {M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: lpn, M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: gpi,
              M.MAVLINK_MSG_ID_ATTITUDE: att}.get(msgid, FIXED_HZ.get(msgid, 1.0))
        return steps_of(hz, dt)

    def start(self) -> None:
        """Every link at its default rates."""
        for v in self.emu.vehicles:
            for peer in (PEER_GUIDANCE, PEER_GCS):
                for msgid in telemetry.STREAMABLE:
                    self.set_interval(v, peer, msgid, self.default_steps(v, msgid, peer))

    def send_due(self, step: int) -> None:
        """Send everything due at physics step ``step``: one datagram per vehicle and peer. The high-rate
        messages (telemetry.ROWS) are built for all vehicles due at once; the frames keep the heap's order."""
        emu, heap = self.emu, self._heap
        due = []
        rows_of: dict[int, set[int]] = {}
        while heap and heap[0][0] <= step:
            _, _, i, peer, msgid, g = heapq.heappop(heap)
            v = emu.vehicles[i]
            if v.gen[peer].get(msgid) != g:
                continue
            if v.endpoint is not None:
                due.append((v, peer, msgid))
                if msgid in telemetry.ROWS:
                    rows_of.setdefault(msgid, set()).add(i)
            self._seq += 1
            heapq.heappush(heap, (step + v.streams[peer][msgid], self._seq, i, peer, msgid, g))
        rows: dict[tuple[int, int], list] = {}
        for msgid, vehicles in rows_of.items():
            idx = sorted(vehicles)
            for i, row in zip(idx, telemetry.ROWS[msgid][1](emu, idx), strict=True):
                rows[msgid, i] = row
        out: dict[tuple[int, int], list[bytes]] = {}
        for v, peer, msgid in due:
            row = rows.get((msgid, v.i))
            if row is not None:
                data = pack_row(v.enc[peer], telemetry.ROWS[msgid][0], row)
            else:
                msg = telemetry.build(emu, v, msgid)
                if msg is None:
                    continue
                data = pack(v.enc[peer], msg)
            out.setdefault((v.i, peer), []).append(data)
        for (i, peer), frames in out.items():
            v = emu.vehicles[i]
            v.endpoint.send_frames(frames, v.peers[peer])

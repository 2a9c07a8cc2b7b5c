"""The MAVLink transport: receive, decode, send (MAVLink 2, ardupilotmega dialect, a superset of common).

Two implementations behind one small interface, chosen by :func:`open_link` (tests inject fakes):

* :class:`UdpServerLink` -- a non-blocking UDP socket bound to ``host:port`` (``--udp PORT``), drained
  completely in one event-loop callback (so the node ticks once, from the newest telemetry). The
  vehicle sends to it from its own socket; replies go back to the address the *own autopilot*
  (sysid S, component 1) last sent from, so a ground station sending a command to the same port never
  steals the link. Replies to a command go to the address it came from.
* :class:`MavutilLink` -- any pymavlink connection string (serial with ``baud``, ``tcp:``, ``udpin:``,
  ``udpout:``); a reader thread hands messages to the event loop.

Malformed input (bad CRC, unknown id, truncated frames) becomes pymavlink's BAD_DATA and is counted.
On a link without a signing key, the unsigned MAVLink 2 frames of a datagram are decoded from the raw bytes
(``apf_guidance.mavlink_wire``: the same messages pymavlink gives); whatever else it holds goes to pymavlink.

Signing (``--signing-key``): :meth:`Link.enable_signing` gives the link a ``signing.LinkSigning``; then every
message it sends is signed, and every message it receives unsigned or wrongly signed (except the ids the
firmware also lets through unsigned) is refused by pymavlink, counted in ``rx_bad`` and in
``rx_signing_rejected``. Without it nothing changes.
"""

from __future__ import annotations

import asyncio
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .signing import CHECKED_IDS, LinkSigning

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from .. import mavlink_wire  # noqa: E402

OnMessage = Callable[[Any, float, Any], None]   # (message, wall_s at arrival, source address or None)
AUTOPILOT_COMPID = 1
MAX_DRAIN = 4096   # datagrams read in one go before the event loop gets a turn


@dataclass
class LinkStats:
    rx_datagrams: int = 0
    rx_bytes: int = 0
    rx_messages: int = 0
    rx_bad: int = 0
    rx_lost: int = 0            # sequence gaps on the own autopilot's stream
    tx_messages: int = 0
    tx_bytes: int = 0
    tx_no_peer: int = 0         # nothing sent: the vehicle's address is not known yet
    tx_errors: int = 0
    rx_drain_capped: int = 0    # drains that stopped at MAX_DRAIN datagrams with more waiting
    _last_seq: int | None = field(default=None, repr=False)
    _signing: LinkSigning | None = field(default=None, repr=False)

    def as_dict(self) -> dict[str, int]:
        out = {k: v for k, v in self.__dict__.items() if not k.startswith("_")}
        if self._signing is not None:
            out["rx_signing_rejected"] = self._signing.rejected
        return out

    def note_seq(self, seq: int) -> None:
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFF
            if gap < 128:
                self.rx_lost += gap
        self._last_seq = seq


def make_mav(sysid: int, compid: int) -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.robust_parsing = True
    return mav


class Link:
    """Interface: ``start(on_message)``, ``send(msg)``, ``send_to(msg, addr)``, ``close()``, ``mav``, ``stats``."""

    def __init__(self, sysid: int, compid: int) -> None:
        self.sysid = sysid
        self.mav = make_mav(sysid, compid)
        self.stats = LinkStats()
        self.signing: LinkSigning | None = None

    def enable_signing(self, signing: LinkSigning) -> None:
        """Sign what this link sends and refuse what arrives unsigned or wrongly signed (before start)."""
        self.signing = signing
        self.stats._signing = signing
        signing.attach(self.mav)

    def signing_rejected(self) -> int | None:
        """Packets refused for their signature, or None on an unsigned link."""
        return None if self.signing is None else self.signing.rejected

    async def start(self, on_message: OnMessage) -> None:
        raise NotImplementedError

    def send(self, msg: Any) -> None:
        raise NotImplementedError

    def send_many(self, msgs: list) -> None:
        """Several messages at once (the UDP link packs them into one datagram)."""
        for m in msgs:
            self.send(m)

    def send_to(self, msg: Any, addr: Any) -> None:
        self.send(msg)

    def close(self) -> None:
        pass


def skip_frames(data: bytes, skip_ids: frozenset[int], keep_src: frozenset[int],
                only_ids: frozenset[int] | None = None, own: tuple[int, int] | None = None,
                seq: Callable[[int], None] | None = None) -> bytes:
    """``data`` without the MAVLink frames whose message id is in ``skip_ids`` (unless their source
    system is in ``keep_src``) or, with ``only_ids``, not in ``only_ids``, found from the headers alone
    (no decode, no CRC): the node decodes only the messages it uses, and in the many-vehicle process only
    one node decodes the swarm traffic. ``seq`` is called with the sequence number of every frame from
    ``own`` (sysid, compid), dropped or kept, in stream order. Anything that does not look like a whole
    frame is kept for the parser (which counts it if it is bad)."""
    out = []
    i, n = 0, len(data)
    run = 0                      # start of the current run of kept frames (sliced once per run)
    while i < n:
        stx = data[i]
        if stx == 0xFD and i + 10 <= n:
            flen = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
            mid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            src, h = data[i + 5], 4          # h: offset of the sequence number, the component follows it
        elif stx == 0xFE and i + 6 <= n:
            flen = 8 + data[i + 1]
            mid, src, h = data[i + 5], data[i + 3], 2
        else:
            break
        if i + flen > n:
            break
        if seq is not None and src == own[0] and data[i + h + 2] == own[1]:
            seq(data[i + h])
        if (only_ids is not None and mid not in only_ids) or (mid in skip_ids and src not in keep_src):
            if run < i:
                out.append(data[run:i])
            run = i + flen
        i += flen
    if run == 0:
        return data
    if run < n:
        out.append(data[run:])
    return out[0] if len(out) == 1 else b"".join(out)


# the messages the node acts on; the rest (ATTITUDE, SYS_STATUS, ...) is dropped before decoding
NODE_MSG_IDS = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_PARAM_VALUE,
                          mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
                          mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, mavlink.MAVLINK_MSG_ID_COMMAND_LONG,
                          mavlink.MAVLINK_MSG_ID_COMMAND_ACK, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE})


class UdpServerLink(Link):
    """Listen on ``host:port``; talk back to the own autopilot's address."""

    def __init__(self, sysid: int, compid: int, host: str, port: int) -> None:
        super().__init__(sysid, compid)
        self.host, self.port = host, port
        self.peer: Any = None
        self.skip_ids: frozenset[int] = frozenset()     # see skip_frames
        self.keep_src: frozenset[int] = frozenset()
        self.only_ids: frozenset[int] | None = NODE_MSG_IDS
        self._parser = make_mav(sysid, compid)
        self._sock: socket.socket | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._on_message: OnMessage | None = None

    def enable_signing(self, signing: LinkSigning) -> None:
        super().enable_signing(signing)
        signing.attach(self._parser)
        if self.only_ids is not None:       # forged commands and setpoints are decoded far enough to be refused
            self.only_ids = self.only_ids | CHECKED_IDS

    async def start(self, on_message: OnMessage) -> None:
        self._on_message = on_message
        family = socket.AF_INET6 if ":" in self.host else socket.AF_INET
        sock = socket.socket(family, socket.SOCK_DGRAM)
        sock.setblocking(False)
        try:
            sock.bind((self.host, self.port))
        except OSError:
            sock.close()
            raise
        self._sock = sock
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(sock.fileno(), self._drain)

    def _drain(self) -> None:
        """Everything readable now, in one callback: asyncio's datagram transport reads one datagram per
        event-loop iteration, so a tick scheduled after the first of a queued burst ran before the newer
        ones were read (the node answered superseded telemetry one by one)."""
        sock = self._sock
        if sock is None:
            return
        for _ in range(MAX_DRAIN):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:          # e.g. ICMP port unreachable for an earlier send
                self.stats.tx_errors += 1
                continue
            self._on_datagram(data, addr)
        self.stats.rx_drain_capped += 1

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        wall = time.perf_counter()
        st = self.stats
        st.rx_datagrams += 1
        st.rx_bytes += len(data)
        filtered = bool(self.skip_ids) or self.only_ids is not None
        if filtered:    # the header pass also counts the own autopilot's sequence gaps, dropped frames included
            data = skip_frames(data, self.skip_ids, self.keep_src, self.only_ids, (self.sysid, AUTOPILOT_COMPID),
                               st.note_seq)
            if not data:
                return
        try:    # signed links: pymavlink verifies every frame (mavlink_wire.parse_stream)
            msgs = mavlink_wire.parse_stream(self._parser, data)
        except Exception:               # robust parsing should not raise; never let it kill the loop
            st.rx_bad += 1
            self._parser = make_mav(self.sysid, self.mav.srcComponent)
            if self.signing is not None:
                self.signing.attach(self._parser)
            return
        if not msgs:
            return
        cb = self._on_message
        for msg in msgs:
            if msg.get_msgId() < 0:      # BAD_DATA / UNKNOWN
                st.rx_bad += 1
                continue
            st.rx_messages += 1
            if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == AUTOPILOT_COMPID:
                self.peer = addr
                if not filtered:
                    st.note_seq(msg.get_seq())
            cb(msg, wall, addr)

    def send(self, msg: Any) -> None:
        self.send_to(msg, self.peer)

    def send_many(self, msgs: list) -> None:
        """``msgs`` in one datagram to the autopilot, consecutive sequence numbers: MAVLink allows several
        frames in a datagram, and PX4, ArduPilot, mavlink-router and the emulator parse a datagram as a byte
        stream (the emulator sends its telemetry so). One send instead of one per message; signed links
        send them one by one (each signature takes its own timestamp)."""
        addr, mav = self.peer, self.mav
        if addr is None or self._sock is None:
            self.stats.tx_no_peer += len(msgs)
            return
        if self.signing is not None:
            for m in msgs:
                self.send_to(m, addr)
            return
        frames, seq = [], mav.seq
        for m in msgs:
            frames.append(self._unsigned(m, seq))
            seq = (seq + 1) % 256
        if self._emit(b"".join(frames), addr, len(frames)):
            mav.seq = seq

    def send_to(self, msg: Any, addr: Any) -> None:
        if addr is None or self._sock is None:
            self.stats.tx_no_peer += 1
            return
        mav = self.mav
        if self.signing is not None:
            self.signing.before_send()
            buf = msg.pack(mav)
        else:
            buf = self._unsigned(msg, mav.seq)
        if self._emit(buf, addr, 1):
            mav.seq = (mav.seq + 1) % 256     # msg.pack does not advance it (pymavlink's send does)

    def _unsigned(self, msg: Any, seq: int) -> bytes:
        """``msg`` framed at sequence number ``seq``: MAVLink 2 with struct and a C CRC (mavlink_wire, the same
        bytes as pymavlink's packer), anything else by pymavlink."""
        mav = self.mav
        buf = mavlink_wire.pack(msg, seq, mav.srcSystem, mav.srcComponent) \
            if mav.protocol_marker == mavlink_wire.STX_V2 else None
        if buf is None:
            mav.seq = seq
            buf = msg.pack(mav)
        return buf

    def _emit(self, buf: bytes, addr: Any, n_msgs: int) -> bool:
        """One datagram of ``n_msgs`` messages; False (counted) if the socket refused it."""
        try:
            self._sock.sendto(buf, addr)
        except OSError:              # including a full send buffer (BlockingIOError): dropped, counted
            self.stats.tx_errors += 1
            return False
        self.stats.tx_messages += n_msgs
        self.stats.tx_bytes += len(buf)
        return True

    def close(self) -> None:
        if self.signing is not None:
            self.signing.save()
        if self._sock is not None:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._sock.fileno())
            self._sock.close()
            self._sock = None


class MavutilLink(Link):
    """Any pymavlink connection string; a daemon thread reads, the event loop handles."""

    def __init__(self, sysid: int, compid: int, url: str, baud: int = 57600) -> None:
        super().__init__(sysid, compid)
        self.url, self.baud = url, baud
        self._conn: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    async def start(self, on_message: OnMessage) -> None:
        from pymavlink import mavutil

        loop = asyncio.get_running_loop()
        self._conn = await loop.run_in_executor(None, lambda: mavutil.mavlink_connection(
            self.url, baud=self.baud, source_system=self.sysid, source_component=self.mav.srcComponent,
            dialect="ardupilotmega", autoreconnect=True, robust_parsing=True))
        self._conn.mav.robust_parsing = True
        if self.signing is not None:        # the connection's parser checks with the link's signing state
            self.signing.attach(self._conn.mav)

        def reader() -> None:
            while not self._stop.is_set():
                try:
                    msg = self._conn.recv_match(blocking=True, timeout=0.2)
                except Exception:
                    self.stats.rx_bad += 1
                    continue
                if msg is None:
                    continue
                wall = time.perf_counter()
                if msg.get_msgId() < 0:
                    self.stats.rx_bad += 1
                    continue
                self.stats.rx_messages += 1
                if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == AUTOPILOT_COMPID:
                    self.stats.note_seq(msg.get_seq())
                loop.call_soon_threadsafe(on_message, msg, wall, None)

        self._thread = threading.Thread(target=reader, name=f"mavlink-{self.sysid}", daemon=True)
        self._thread.start()

    def send(self, msg: Any) -> None:
        if self._conn is None:
            self.stats.tx_no_peer += 1
            return
        try:
            if self.signing is not None:
                self.signing.before_send()
            buf = msg.pack(self.mav)
            self._conn.write(buf)
        except Exception:
            self.stats.tx_errors += 1
            return
        self.stats.tx_messages += 1
        self.stats.tx_bytes += len(buf)
        self.mav.seq = (self.mav.seq + 1) % 256     # msg.pack does not advance it (pymavlink's send does)

    def close(self) -> None:
        if self.signing is not None:
            self.signing.save()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass


def open_link(sysid: int, compid: int, connect: str, baud: int = 57600, signing: LinkSigning | None = None) -> Link:
    """``udpserver:HOST:PORT`` (the ``--udp`` default) or any pymavlink connection string; signed with
    ``signing`` when given."""
    link: Link
    if connect.startswith("udpserver:"):
        host, port = connect.removeprefix("udpserver:").rsplit(":", 1)
        link = UdpServerLink(sysid, compid, host, int(port))
    else:
        link = MavutilLink(sysid, compid, connect, baud)
    if signing is not None:
        link.enable_signing(signing)
    return link

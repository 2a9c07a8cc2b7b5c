"""The live view's MAVLink connection, as a ground station's (system 255, component 190).

``udpin:HOST:PORT`` is an asyncio datagram socket bound to HOST:PORT (port 0: the OS picks; see
:attr:`UdpListener.address`) that receives every vehicle's traffic, each from its own address, and
sends a request back to the address that sysid last sent from. Anything else is a pymavlink connection
string (``tcp:``, ``udpout:``, a serial device) read by a daemon thread. Frames of messages the live
view does not read are skipped from their headers before decoding; malformed input is counted.
"""

from __future__ import annotations

import asyncio
import os
import threading
from collections.abc import Callable
from typing import Any

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from ..node.link import skip_frames  # noqa: E402
from .messages import READ_IDS  # noqa: E402

GCS_SYSID, GCS_COMPID = 255, 190
OnMessage = Callable[[Any], None]


def make_mav() -> mavlink.MAVLink:
    mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
    mav.robust_parsing = True
    return mav


def gcs_heartbeat(mav: mavlink.MAVLink) -> bytes:
    """A ground station's HEARTBEAT (MAV_TYPE_GCS, no autopilot), packed."""
    return mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0,
                                mavlink.MAV_STATE_ACTIVE).pack(mav)


def parse_udpin(connect: str) -> tuple[str, int] | None:
    """(host, port) of ``udpin:HOST:PORT``, or None for another connection string; ValueError if malformed."""
    if not connect.startswith("udpin:"):
        return None
    host, sep, port = connect.removeprefix("udpin:").rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"--connect {connect!r}: expected udpin:HOST:PORT with a port 0-65535")
    return host, int(port)


class UdpListener:
    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self.mav = make_mav()
        self.addr_of: dict[int, Any] = {}
        self.rx_messages = self.rx_bad = self.tx_messages = 0
        self._transport: asyncio.DatagramTransport | None = None
        self._on_message: OnMessage | None = None

    @property
    def address(self) -> tuple[str, int]:
        """The bound address (the OS's port when asked for port 0)."""
        return self._transport.get_extra_info("sockname")[:2] if self._transport else (self.host, self.port)

    async def start(self, on_message: OnMessage) -> None:
        self._on_message = on_message
        link = self

        class _Proto(asyncio.DatagramProtocol):
            def datagram_received(self, data: bytes, addr: Any) -> None:
                link._on_datagram(data, addr)

            def error_received(self, exc: Exception) -> None:   # ICMP port unreachable of a request
                pass

        loop = asyncio.get_running_loop()
        self._transport, _ = await loop.create_datagram_endpoint(_Proto, local_addr=(self.host, self.port))

    def _on_datagram(self, data: bytes, addr: Any) -> None:
        data = skip_frames(data, frozenset(), frozenset(), READ_IDS)
        if not data:
            return
        try:
            msgs = self.mav.parse_buffer(data) or []
        except Exception:   # robust parsing should not raise; never let it stop the view
            self.rx_bad += 1
            self.mav = make_mav()
            return
        if self.mav.buf_len():
            # a datagram holds whole frames: a partial one left over is bad, and must not swallow the
            # first frame of the next datagram (the parser is a byte stream)
            self.rx_bad += 1
            self.mav = make_mav()
        for m in msgs:
            if m.get_msgId() < 0:     # BAD_DATA
                self.rx_bad += 1
                continue
            self.rx_messages += 1
            self.addr_of[m.get_srcSystem()] = addr
            self._on_message(m)

    def heartbeat(self) -> None:
        """The ground station's HEARTBEAT to every address a vehicle was heard from (as QGroundControl and
        MAVProxy send theirs): the autopilots forward their companions' messages (the nodes' HEARTBEAT,
        DEBUG_VECT, STATUSTEXT) only onto a link on which they have heard someone."""
        if self._transport is None:
            return
        buf = gcs_heartbeat(self.mav)
        for addr in set(self.addr_of.values()):
            try:
                self._transport.sendto(buf, addr)
                self.tx_messages += 1
            except OSError:
                pass

    def send(self, msg: Any, sysid: int) -> None:
        addr = self.addr_of.get(sysid)
        if addr is None or self._transport is None:
            return
        try:
            self._transport.sendto(msg.pack(self.mav), addr)
            self.tx_messages += 1
        except OSError:
            pass

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None


class MavutilListener:
    """Any pymavlink connection string; a daemon thread reads and hands messages to the event loop."""

    def __init__(self, connect: str, baud: int = 57600) -> None:
        self.connect, self.baud = connect, baud
        self.mav = make_mav()
        self.rx_messages = self.rx_bad = self.tx_messages = 0
        self._conn: Any = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def address(self) -> str:
        return self.connect

    async def start(self, on_message: OnMessage) -> None:
        from pymavlink import mavutil

        loop = asyncio.get_running_loop()
        self._conn = await loop.run_in_executor(None, lambda: mavutil.mavlink_connection(
            self.connect, baud=self.baud, source_system=GCS_SYSID, source_component=GCS_COMPID,
            dialect="ardupilotmega", autoreconnect=True, robust_parsing=True))

        def reader() -> None:
            while not self._stop.is_set():
                try:
                    m = self._conn.recv_match(blocking=True, timeout=0.2)
                except Exception:
                    self.rx_bad += 1
                    continue
                if m is None:
                    continue
                if m.get_msgId() < 0:
                    self.rx_bad += 1
                elif m.get_msgId() in READ_IDS:
                    self.rx_messages += 1
                    loop.call_soon_threadsafe(on_message, m)

        self._thread = threading.Thread(target=reader, name="live-mavlink", daemon=True)
        self._thread.start()

    def heartbeat(self) -> None:
        """The ground station's HEARTBEAT on the connection (see :meth:`UdpListener.heartbeat`)."""
        if self._conn is None:
            return
        try:
            self._conn.write(gcs_heartbeat(self.mav))
            self.tx_messages += 1
        except Exception:
            pass

    def send(self, msg: Any, sysid: int) -> None:
        if self._conn is None:
            return
        try:
            self._conn.write(msg.pack(self.mav))
            self.tx_messages += 1
        except Exception:
            pass

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
        if self._conn is not None:
            try:
                self._conn.close()
            except Exception:
                pass


def open_listener(connect: str, baud: int = 57600) -> UdpListener | MavutilListener:
    hp = parse_udpin(connect)
    if hp is not None:
        return UdpListener(*hp)
    return MavutilListener(connect, baud)

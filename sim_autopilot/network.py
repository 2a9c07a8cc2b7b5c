"""UDP endpoints, per-datagram MAVLink decoding with drop counters, signing, and link fault injection.

One asyncio datagram socket per vehicle on 127.0.0.1. Every datagram is parsed on its own (a truncated
packet never swallows the next datagram); whatever is not a valid, accepted MAVLink 2 (or 1) message is
counted by reason and dropped. Fault injection (loss, latency, jitter) applies to both directions and is
specified in simulated time.
"""

from __future__ import annotations

import asyncio
import hashlib
import random
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

HOST = "127.0.0.1"
UNSIGNED_OK = frozenset({mavlink.MAVLINK_MSG_ID_HEARTBEAT, mavlink.MAVLINK_MSG_ID_RADIO_STATUS})


class ProtocolVersionMessage(mavlink.MAVLink_message):
    """PROTOCOL_VERSION (#300, common.xml), which pymavlink's ardupilotmega dialect lacks: encode-only.
    CRC extra 217 is the one mavgen computes from the common.xml definition."""

    id = 300
    msgname = "PROTOCOL_VERSION"
    fieldnames = ["version", "min_version", "max_version", "spec_version_hash", "library_version_hash"]
    crc_extra = 217
    unpacker = struct.Struct("<HHH8B8B")

    def __init__(self, version: int, min_version: int, max_version: int) -> None:
        super().__init__(self.id, self.msgname)
        self._fieldnames = self.fieldnames
        self.version, self.min_version, self.max_version = version, min_version, max_version
        self.spec_version_hash = self.library_version_hash = [0] * 8

    def pack(self, mav, force_mavlink1: bool = False) -> bytes:
        return self._pack(mav, self.crc_extra, self.unpacker.pack(self.version, self.min_version, self.max_version,
                                                                   *self.spec_version_hash, *self.library_version_hash),
                          force_mavlink1=force_mavlink1)


def load_signing_key(path: str | Path) -> bytes:
    """The 32-byte key in ``path``: 32 raw bytes, 64 hex digits, or else a passphrase (key = SHA-256 of it,
    as MAVProxy's ``signing setup`` does)."""
    raw = Path(path).read_bytes()
    if len(raw) == 32:
        return raw
    text = raw.decode("utf-8", "replace").strip()
    try:
        key = bytes.fromhex(text)
        if len(key) == 32:
            return key
    except ValueError:
        pass
    return hashlib.sha256(text.encode("utf-8")).digest()


def new_encoder(sysid: int, compid: int = 1, key: bytes | None = None, link_id: int = 0) -> mavlink.MAVLink:
    """A MAVLink 2 encoder (``msg.pack(enc)``); signs everything when a key is given."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = signing_now()
    return enc


def signing_now() -> int:
    """Signing timestamp: 10 us units since 2015-01-01 GMT."""
    import time

    return int((time.time() - 1420070400) * 100_000)


def pack(enc: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    data = msg.pack(enc)
    enc.seq = (enc.seq + 1) % 256
    return data


class Decoder:
    """Per-vehicle MAVLink parser; ``decode`` returns accepted messages and counts the rest in ``stats``."""

    def __init__(self, stats: Counter, key: bytes | None = None) -> None:
        self.mav = mavlink.MAVLink(None)
        self.mav.robust_parsing = True
        self.stats = stats
        if key is not None:
            self.mav.signing.secret_key = key
            self.mav.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in UNSIGNED_OK

    def decode(self, data: bytes) -> tuple[list, int]:
        """(accepted messages, number of packets dropped) for one datagram."""
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink.HEADER_LEN_V1 + 2
        out = []
        try:
            msgs = mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - any decoder failure is a malformed datagram
            self.stats["malformed"] += 1
            return out, 1
        dropped = 0
        for m in msgs:
            if m.get_type() == "BAD_DATA":
                dropped += 1
                reason = str(getattr(m, "reason", ""))
                if "signature" in reason.lower():
                    self.stats["signing_rejected"] += 1
                elif "crc" in reason.lower():
                    self.stats["bad_crc"] += 1
                elif "unknown" in reason.lower():
                    self.stats["unknown_message"] += 1
                else:
                    self.stats["malformed"] += 1
                continue
            out.append(m)
        if mav.buf_len() > 0:
            self.stats["truncated"] += 1
            dropped += 1
        return out, dropped


@dataclass(frozen=True)
class LinkFaults:
    """Fault injection in simulated time: drop probability, fixed latency and uniform extra jitter."""

    loss: float = 0.0
    latency_s: float = 0.0
    jitter_s: float = 0.0

    @property
    def active(self) -> bool:
        return self.loss > 0 or self.latency_s > 0 or self.jitter_s > 0


class VehicleEndpoint(asyncio.DatagramProtocol):
    """The UDP socket of one vehicle; hands datagrams to ``on_datagram(index, data, addr)``."""

    def __init__(self, index: int, on_datagram: Callable[[int, bytes, tuple], None], faults: LinkFaults,
                 speedup: float, rng: random.Random) -> None:
        self.index = index
        self.on_datagram = on_datagram
        self.faults = faults
        self.speedup = speedup
        self.rng = rng
        self.transport: asyncio.DatagramTransport | None = None
        self.loop: asyncio.AbstractEventLoop | None = None
        self.tx_packets = 0
        self.tx_dropped = 0

    def connection_made(self, transport) -> None:  # type: ignore[override]
        self.transport = transport
        self.loop = asyncio.get_running_loop()

    def _delay_s(self) -> float:
        f = self.faults
        return (f.latency_s + (self.rng.random() * f.jitter_s if f.jitter_s else 0.0)) / self.speedup

    def datagram_received(self, data: bytes, addr) -> None:  # type: ignore[override]
        if self.faults.active:
            if self.faults.loss and self.rng.random() < self.faults.loss:
                return
            delay = self._delay_s()
            if delay > 0:
                self.loop.call_later(delay, self.on_datagram, self.index, data, addr)
                return
        self.on_datagram(self.index, data, addr)

    def error_received(self, exc) -> None:  # ICMP port unreachable when nobody listens yet: normal
        pass

    def send(self, data: bytes, addr: tuple) -> None:
        if self.transport is None or self.transport.is_closing():
            return
        if self.faults.active:
            if self.faults.loss and self.rng.random() < self.faults.loss:
                self.tx_dropped += 1
                return
            delay = self._delay_s()
            if delay > 0:
                self.loop.call_later(delay, self._sendto, data, addr)
                return
        self._sendto(data, addr)

    def _sendto(self, data: bytes, addr: tuple) -> None:
        if self.transport is not None and not self.transport.is_closing():
            self.tx_packets += 1
            self.transport.sendto(data, addr)


async def open_endpoint(index: int, port: int, on_datagram, faults: LinkFaults, speedup: float,
                        rng: random.Random) -> VehicleEndpoint:
    """Bind 127.0.0.1:``port`` (0: any free port) for vehicle ``index``."""
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(
        lambda: VehicleEndpoint(index, on_datagram, faults, speedup, rng), local_addr=(HOST, port))
    return proto

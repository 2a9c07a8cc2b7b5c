"""UDP endpoints, per-datagram MAVLink decoding with drop counters, signing, and link fault injection.

One non-blocking UDP socket per vehicle on 127.0.0.1, read by the emulator at every physics step (so a
step never runs on stale input). Every datagram is parsed on its own (a truncated packet never swallows
the next datagram); whatever is not a valid, accepted MAVLink 2 (or 1) message is counted by reason and
dropped. Fault injection (loss, latency, jitter) applies to both directions and runs in simulated time.
"""

from __future__ import annotations

import heapq
import random
import socket
import struct
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from apf_guidance import mavlink_wire

# one key-file reader and signing clock for the emulator and the guidance node (the node never imports the
# emulator; the emulator already builds on apf_guidance)
from apf_guidance.node.signing import load_signing_key, signing_now  # noqa: F401 - re-exported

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


def new_encoder(sysid: int, compid: int = 1, key: bytes | None = None, link_id: int = 0) -> mavlink.MAVLink:
    """A MAVLink 2 encoder (``msg.pack(enc)``); signs everything when a key is given."""
    enc = mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    if key is not None:
        enc.signing.secret_key = key
        enc.signing.sign_outgoing = True
        enc.signing.link_id = link_id
        enc.signing.timestamp = signing_now()
    return enc


def pack(enc: mavlink.MAVLink, msg: mavlink.MAVLink_message) -> bytes:
    """``msg`` framed by ``enc`` (its sequence number then advances); unsigned frames by struct + a C CRC
    (apf_guidance/mavlink_wire.py, byte for byte pymavlink's), signed ones by pymavlink."""
    if enc.signing.sign_outgoing:       # at least the clock, as a GPS-timed ArduPilot: a node (re)started
        now = signing_now()             # later than a minute after this encoder accepts it as a new stream
        if now > enc.signing.timestamp:
            enc.signing.timestamp = now
        data = msg.pack(enc)
    else:
        data = mavlink_wire.pack(msg, enc.seq, enc.srcSystem, enc.srcComponent) or msg.pack(enc)
    enc.seq = (enc.seq + 1) % 256
    return data


def pack_row(enc: mavlink.MAVLink, cls: type, row: list) -> bytes:
    """The message ``cls(*row)`` framed by ``enc``, without building it when unsigned (``row``: the field
    values in wire order, as telemetry.ROWS gives them); the same bytes as ``pack(enc, cls(*row))``."""
    if enc.signing.sign_outgoing:
        return pack(enc, cls(*row))
    data = mavlink_wire.frame(cls.id, cls.crc_extra, cls.unpacker.pack(*row), enc.seq, enc.srcSystem,
                              enc.srcComponent)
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
        """(accepted messages, number of packets dropped) for one datagram. Without a key, its unsigned
        MAVLink 2 frames are decoded from the raw bytes (mavlink_wire, exactly pymavlink's result); a datagram
        with anything else in it goes through pymavlink whole, which counts what it drops."""
        if self.mav.signing.secret_key is None:
            fast, rest = mavlink_wire.decode_frames(data)
            if not rest:
                return fast, 0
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


class DelayLine:
    """Datagrams held back by injected latency, released by simulated time (``release(t_s)``)."""

    def __init__(self) -> None:
        self._heap: list = []
        self._seq = 0

    def hold(self, due_t_s: float, fn: Callable, *args) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (due_t_s, self._seq, fn, args))

    def release(self, t_s: float) -> None:
        heap = self._heap
        while heap and heap[0][0] <= t_s:
            _, _, fn, args = heapq.heappop(heap)
            fn(*args)


MAX_READ_PER_PUMP = 4096  # datagrams read from one socket in one go (the rest waits for the next step)


DATAGRAM_BYTES = 1400  # what one send packs at most (an Ethernet MTU with room)


class VehicleEndpoint:
    """The UDP socket of one vehicle (non-blocking, read by the emulator at every physics step).

    ``read()`` returns what arrived (after injected loss; delayed datagrams go through ``delay``, stamped
    in simulated time by ``now_s()``); ``send`` sends at once or after the injected latency."""

    def __init__(self, index: int, sock: socket.socket, faults: LinkFaults, rng: random.Random,
                 delay: DelayLine, now_s: Callable[[], float], on_late: Callable[[int, bytes, tuple], None]) -> None:
        self.index = index
        self.sock = sock
        self.faults = faults
        self.rng = rng
        self.delay = delay
        self.now_s = now_s
        self.on_late = on_late
        self.closed = False
        self.tx_packets = 0
        self.tx_dropped = 0
        self.tx_errors = 0

    @property
    def port(self) -> int:
        return self.sock.getsockname()[1]

    def fileno(self) -> int:
        return self.sock.fileno()

    def _delay_s(self) -> float:
        f = self.faults
        return f.latency_s + (self.rng.random() * f.jitter_s if f.jitter_s else 0.0)

    def read(self) -> list[tuple[bytes, tuple]]:
        out = []
        recv = self.sock.recvfrom
        for _ in range(MAX_READ_PER_PUMP):
            try:
                data, addr = recv(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP errors reported on the socket: nothing to read
                continue
            if self.faults.active:
                if self.faults.loss and self.rng.random() < self.faults.loss:
                    continue
                delay = self._delay_s()
                if delay > 0:
                    self.delay.hold(self.now_s() + delay, self.on_late, self.index, data, addr)
                    continue
            out.append((data, addr))
        return out

    def send(self, data: bytes, addr: tuple) -> None:
        if self.closed:
            return
        if self.faults.active:
            if self.faults.loss and self.rng.random() < self.faults.loss:
                self.tx_dropped += 1
                return
            delay = self._delay_s()
            if delay > 0:
                self.delay.hold(self.now_s() + delay, self._sendto, data, addr)
                return
        self._sendto(data, addr)

    def send_frames(self, frames: list[bytes], addr: tuple) -> None:
        """MAVLink frames as few datagrams of up to DATAGRAM_BYTES each, in order (MAVLink allows several
        frames in a datagram; routers, autopilots and ground stations parse a datagram as a stream)."""
        chunk: list[bytes] = []
        size = 0
        for f in frames:
            if chunk and size + len(f) > DATAGRAM_BYTES:
                self.send(b"".join(chunk), addr)
                chunk, size = [], 0
            chunk.append(f)
            size += len(f)
        if chunk:
            self.send(b"".join(chunk), addr)

    def _sendto(self, data: bytes, addr: tuple) -> None:
        if self.closed:
            return
        try:
            self.sock.sendto(data, addr)
            self.tx_packets += 1
        except OSError:  # a full send buffer or nobody listening: the datagram is lost, as UDP may
            self.tx_errors += 1

    def close(self) -> None:
        if not self.closed:
            self.closed = True
            self.sock.close()


def open_endpoint(index: int, port: int, faults: LinkFaults, rng: random.Random, delay: DelayLine,
                  now_s: Callable[[], float], on_late) -> VehicleEndpoint:
    """Bind 127.0.0.1:``port`` (0: any free port) for vehicle ``index``."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind((HOST, port))
    except OSError as err:
        sock.close()
        raise OSError(err.errno, f"{err.strerror} ({HOST}:{port})") from err
    sock.setblocking(False)
    return VehicleEndpoint(index, sock, faults, rng, delay, now_s, on_late)

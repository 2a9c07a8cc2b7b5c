"""MAVLink 2 frames on raw bytes: the X.25 CRC, packing and decoding without pymavlink's per-byte parser.

The hot path of the emulator and of the many-vehicle node handles thousands of small frames a second;
pymavlink's packer and its byte-by-byte parser cost ~20-35 us a frame there. These functions do the same
with ``struct`` and C-speed CRC (``binascii.crc_hqx`` on bit-reversed bytes: the X.25 / MCRF4XX CRC that
MAVLink uses is the reflected form of CRC-CCITT) and return pymavlink's own message objects, field for
field and byte for byte what pymavlink gives (tests/apf_guidance/test_mavlink_wire.py checks every message
of the dialect on random values).

Only unsigned MAVLink 2 frames take this path. Everything else -- a signed frame, MAVLink 1, a bad CRC, an
unknown id, a truncated frame, bytes that are not a frame -- is left to pymavlink (``decode_frames`` hands
back the rest of the buffer from the first frame it does not take), so what is dropped and how it is
counted stays pymavlink's. Signing (a key on the link) must use pymavlink: callers check it.
"""

from __future__ import annotations

import binascii
import os
import struct

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

_REV8 = bytes(int(f"{b:08b}"[::-1], 2) for b in range(256))
_HEADER = struct.Struct("<BBBBBBBHB")
_CRC = struct.Struct("<H")
STX_V2 = 0xFD
HEADER_LEN = 10


def x25crc(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (X.25, init 0xFFFF) of ``data``."""
    c = binascii.crc_hqx(data.translate(_REV8), 0xFFFF)
    return _REV8[c & 0xFF] << 8 | _REV8[c >> 8]


def frame(msgid: int, crc_extra: int, payload: bytes, seq: int, sysid: int, compid: int) -> bytes:
    """An unsigned MAVLink 2 frame of a full-length ``payload`` (trailing zeros cut, at least one byte kept)."""
    p = payload.rstrip(b"\0") or payload[:1]
    body = _HEADER.pack(STX_V2, len(p), 0, 0, seq & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16) + p
    return body + _CRC.pack(x25crc(body[1:] + bytes((crc_extra,))))


# ------------------------------------------------------------------------------------------ packing
def _pack_plan(cls: type) -> tuple | None:
    """How ``cls.pack`` lays out its fields: (field name, kind) in wire order; None if not a plain dialect
    message (a class of our own, such as the emulator's PROTOCOL_VERSION, keeps its own pack)."""
    if mavlink.mavlink_map.get(getattr(cls, "id", None)) is not cls:
        return None
    plan = []
    for k, name in enumerate(cls.ordered_fieldnames):      # array_lengths is in wire order, fieldtypes not
        typ, alen = cls.fieldtypes[cls.fieldnames.index(name)], cls.array_lengths[k]
        if typ == "char" and alen:
            plan.append((f"_{name}_raw", "raw"))
        elif alen:
            plan.append((name, "array"))
        else:
            plan.append((name, "scalar"))
    return tuple(plan)


_PLANS: dict[type, tuple | None] = {}


def pack(msg: mavlink.MAVLink_message, seq: int, sysid: int, compid: int) -> bytes | None:
    """The unsigned MAVLink 2 frame pymavlink's ``msg.pack`` would give with an encoder at (seq, sysid,
    compid); None for a message this does not know how to pack (use ``msg.pack``)."""
    cls = type(msg)
    plan = _PLANS.get(cls, False)
    if plan is False:
        plan = _PLANS[cls] = _pack_plan(cls)
    if plan is None:
        return None
    values = []
    for name, kind in plan:
        x = getattr(msg, name)
        if kind == "array":
            values.extend(x)
        else:
            values.append(x)
    return frame(cls.id, cls.crc_extra, cls.unpacker.pack(*values), seq, sysid, compid)


# ------------------------------------------------------------------------------------------ decoding
def _decode_plan(cls: type) -> tuple | None:
    """For a message class without arrays: the wire index of each constructor argument; None otherwise."""
    if sum(cls.lengths) != len(cls.lengths):
        return None
    return tuple(cls.orders)


_DECODE: dict[int, tuple] = {}
for _mid, _cls in mavlink.mavlink_map.items():
    _plan = _decode_plan(_cls)
    if _plan is not None:
        _DECODE[_mid] = (_cls, _plan, _cls.unpacker, _cls.unpacker.size, bytes((_cls.crc_extra,)))


def decode_frames(data: bytes) -> tuple[list, bytes]:
    """(messages, rest): the leading unsigned MAVLink 2 frames of ``data`` with a good CRC and a message id
    without arrays, decoded exactly as pymavlink decodes them, and the bytes from the first frame this does
    not take (empty when it took all) for pymavlink's parser."""
    out = []
    i, n = 0, len(data)
    while i < n:
        if data[i] != STX_V2 or i + HEADER_LEN > n or data[i + 2] & 1:     # not a frame start, or signed
            break
        mlen = data[i + 1]
        end = i + HEADER_LEN + mlen + 2
        if end > n:
            break
        mid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
        spec = _DECODE.get(mid)
        if spec is None:
            break
        cls, orders, unpacker, size, extra = spec
        buf = data[i:end]
        crc = buf[-2] | buf[-1] << 8
        if x25crc(buf[1:-2] + extra) != crc:
            break
        payload = buf[HEADER_LEN:-2]
        if len(payload) < size:
            payload += bytes(size - len(payload))
        t = unpacker.unpack(payload[:size])
        args = [t[k] for k in orders]
        for k, x in enumerate(args):
            if type(x) is bytes:
                args[k] = x.rstrip(b"\x00")
        m = cls(*args)
        msgbuf = bytearray(buf)
        m._msgbuf = msgbuf
        m._payload = msgbuf[6:-2]
        m._crc = crc
        m._header = mavlink.MAVLink_header(mid, data[i + 2], data[i + 3], mlen, data[i + 4], data[i + 5], data[i + 6])
        out.append(m)
        i = end
    return out, data[i:] if i else data


def parse_stream(parser: mavlink.MAVLink, data: bytes) -> list:
    """Every message in ``data`` for a pymavlink ``parser`` that reads a stream (a link, a ground station):
    the leading unsigned MAVLink 2 frames decoded here when the parser holds no partial frame and checks no
    signatures, the rest by the parser, which keeps a partial frame for the next call and counts bad data.
    Raises what ``parse_buffer`` raises."""
    msgs: list = []
    if parser.signing.secret_key is None and not parser.buf_len():
        msgs, data = decode_frames(data)
    if data:
        msgs += parser.parse_buffer(data) or []
    return msgs

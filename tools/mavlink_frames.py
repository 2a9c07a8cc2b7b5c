"""MAVLink frames in a datagram, read from their headers only (no CRC, no payload decoding, no pymavlink objects).

What a router or a radio needs per frame: where it starts and ends, the source system and component, the message
id, and the target system and component of messages that have one (their payload offsets come once from
pymavlink's dialect tables; MAVLink 2 truncates trailing zero bytes, so a target beyond the payload is 0).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

STX_V2, STX_V1 = 0xFD, 0xFE
SIGNED = 0x01                          # MAVLink 2 incompat flag: a 13-byte signature follows the CRC
MSG_HEARTBEAT, MSG_GLOBAL_POSITION_INT = 0, 33
NO_TARGET = -1


@dataclass(slots=True)
class Frame:
    start: int            # byte offsets in the datagram: data[start:end] is the whole frame
    end: int
    sysid: int
    compid: int
    msgid: int
    target_sys: int       # NO_TARGET for a message without a target_system field, 0 for a broadcast
    target_comp: int


_TOKEN = re.compile(r"(\d*)([a-zA-Z?])")
_SIZE = {"b": 1, "B": 1, "c": 1, "s": 1, "?": 1, "h": 2, "H": 2, "i": 4, "I": 4, "f": 4, "q": 8, "Q": 8, "d": 8}


def _target_offsets() -> dict[int, tuple[int, int]]:
    """msgid -> (payload offset of target_system, of target_component or -1), from the ardupilotmega dialect
    (a superset of common.xml)."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    out: dict[int, tuple[int, int]] = {}
    for msgid, cls in mavlink.mavlink_map.items():
        names = list(cls.ordered_fieldnames)
        if "target_system" not in names:
            continue
        tokens = _TOKEN.findall(cls.unpacker.format.lstrip("<"))
        offsets, pos = [], 0
        for count, kind in tokens:
            offsets.append(pos)
            pos += int(count or 1) * _SIZE[kind]
        if len(offsets) != len(names):          # a table we cannot read: treat as untargeted (forwarded)
            continue
        ts = offsets[names.index("target_system")]
        tc = offsets[names.index("target_component")] if "target_component" in names else -1
        out[msgid] = (ts, tc)
    return out


TARGET_OFFSETS = _target_offsets()


def frames(data: bytes, offsets: dict[int, tuple[int, int]] = TARGET_OFFSETS) -> tuple[list[Frame], int]:
    """The frames of one datagram and the number of bytes that were not part of any (garbage, a truncated tail)."""
    out: list[Frame] = []
    n = len(data)
    i = 0
    junk = 0
    while i < n:
        stx = data[i]
        if stx == STX_V2:
            if i + 12 > n:
                junk += n - i
                break
            plen = data[i + 1]
            end = i + 12 + plen + (13 if data[i + 2] & SIGNED else 0)
            sysid, compid = data[i + 5], data[i + 6]
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            p0 = i + 10
        elif stx == STX_V1:
            if i + 8 > n:
                junk += n - i
                break
            plen = data[i + 1]
            end = i + 8 + plen
            sysid, compid, msgid = data[i + 3], data[i + 4], data[i + 5]
            p0 = i + 6
        else:
            # not a frame start: skip to the next start byte (a router resynchronises the same way)
            j = i + 1
            while j < n and data[j] not in (STX_V2, STX_V1):
                j += 1
            junk += j - i
            i = j
            continue
        if end > n:
            junk += n - i
            break
        ts = tc = NO_TARGET
        off = offsets.get(msgid)
        if off is not None:
            ts = data[p0 + off[0]] if off[0] < plen else 0
            tc = (data[p0 + off[1]] if off[1] < plen else 0) if off[1] >= 0 else 0
        out.append(Frame(i, end, sysid, compid, msgid, ts, tc))
        i = end
    return out, junk


def first_sysid(data: bytes) -> int | None:
    """The source system of the first frame in a datagram (None if it does not start with a frame header)."""
    if len(data) >= 10 and data[0] == STX_V2:
        return data[5]
    if len(data) >= 6 and data[0] == STX_V1:
        return data[3]
    return None

"""The raw-bytes MAVLink 2 codec gives exactly what pymavlink gives, and leaves everything else to it."""

from __future__ import annotations

import os
import random
import struct

import pytest

from apf_guidance import mavlink_wire as wire
from apf_guidance.mavlink_wire import mavlink

INT_RANGE = {"int8_t": (-128, 127), "uint8_t": (0, 255), "int16_t": (-32768, 32767), "uint16_t": (0, 65535),
             "int32_t": (-2**31, 2**31 - 1), "uint32_t": (0, 2**32 - 1), "int64_t": (-2**63, 2**63 - 1),
             "uint64_t": (0, 2**64 - 1), "uint8_t_mavlink_version": (0, 255)}


def _value(rng: random.Random, typ: str, alen: int):
    zero = rng.random() < 0.3          # zeros (trailing ones are cut from MAVLink 2 payloads)
    if typ == "char":
        n = rng.randint(0, alen or 1)
        return b"" if zero else bytes(rng.randint(32, 126) for _ in range(n))
    one = (lambda: 0.0 if zero else struct.unpack("<f", struct.pack("<f", rng.uniform(-1e4, 1e4)))[0]) \
        if typ in ("float", "double") else (lambda: 0 if zero else rng.randint(*INT_RANGE[typ]))
    return [one() for _ in range(alen)] if alen else one()


def random_message(rng: random.Random, cls: type):
    args = []
    for name in cls.fieldnames:          # the constructor's order
        k = cls.ordered_fieldnames.index(name)
        args.append(_value(rng, cls.fieldtypes[cls.fieldnames.index(name)], cls.array_lengths[k]))
    return cls(*args)


def _same(a, b) -> None:
    assert a.get_type() == b.get_type()
    assert a.to_dict() == b.to_dict()
    assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
    assert bytes(a.get_payload()) == bytes(b.get_payload())
    assert a.get_crc() == b.get_crc() and a._signed == b._signed
    assert vars(a._header) == vars(b._header)
    assert a.get_seq() == b.get_seq() and a.get_srcSystem() == b.get_srcSystem()


def test_crc_is_mavlinks_x25():
    for n in range(0, 300, 7):
        data = os.urandom(n)
        assert wire.x25crc(data) == mavlink.x25crc(data).crc


@pytest.mark.parametrize("seed", range(3))
def test_pack_gives_pymavlinks_bytes_for_every_message_of_the_dialect(seed):
    rng = random.Random(seed)
    enc = mavlink.MAVLink(None, 7, 1)
    for cls in mavlink.mavlink_map.values():
        msg = random_message(rng, cls)
        enc.seq = rng.randint(0, 255)
        fast = wire.pack(msg, enc.seq, 7, 1)
        assert fast == msg.pack(enc), cls.msgname


@pytest.mark.parametrize("seed", range(3))
def test_decode_gives_pymavlinks_messages_on_random_frames(seed):
    rng = random.Random(seed)
    enc = mavlink.MAVLink(None, 9, 1)
    taken = 0
    for cls in mavlink.mavlink_map.values():
        enc.seq = rng.randint(0, 255)
        data = random_message(rng, cls).pack(enc)
        ref = mavlink.MAVLink(None)
        ref.robust_parsing = True
        want = ref.parse_buffer(data)
        msgs, rest = wire.decode_frames(data)
        if msgs:
            taken += 1
            assert rest == b"" and len(msgs) == 1
            _same(msgs[0], want[0])
        else:                      # arrays: left to pymavlink whole
            assert rest == data
    assert taken > 200


def test_high_rate_messages_and_a_burst_of_them_in_one_datagram():
    enc = mavlink.MAVLink(None, 3, 1)
    msgs = [mavlink.MAVLink_local_position_ned_message(1000, 1.5, -2.0, -4.0, 0.25, 0.0, 0.0),
            mavlink.MAVLink_global_position_int_message(1000, 473977420, 85455940, 488000, 4000, 12, -3, 0, 0),
            mavlink.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3),
            mavlink.MAVLink_set_position_target_local_ned_message(1000, 3, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0.0,
                                                                  0, 0, 0, 0, 0)]
    data = b""
    for m in msgs:
        data += m.pack(enc)
        enc.seq += 1
    got, rest = wire.decode_frames(data)
    ref = mavlink.MAVLink(None)
    want = ref.parse_buffer(data)
    assert rest == b"" and len(got) == len(want) == 4
    for a, b in zip(got, want, strict=True):
        _same(a, b)


def test_what_it_does_not_take_is_left_to_pymavlink_from_there_on():
    enc = mavlink.MAVLink(None, 3, 1)
    lpn = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0).pack(enc)
    bad_crc = lpn[:-1] + bytes([lpn[-1] ^ 0xFF])
    v1 = mavlink.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3).pack(enc, force_mavlink1=True)
    signer = mavlink.MAVLink(None, 3, 1)
    signer.signing.secret_key = bytes(32)
    signer.signing.sign_outgoing = True
    signed = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0).pack(signer)
    for tail in (bad_crc, v1, signed, lpn[:15], lpn[:5], b"junk", b"\xfd"):
        msgs, rest = wire.decode_frames(lpn + tail)
        assert len(msgs) == 1 and rest == tail
        msgs, rest = wire.decode_frames(tail + lpn)
        assert msgs == [] and rest == tail + lpn


def test_garbage_never_raises():
    rng = random.Random(4)
    enc = mavlink.MAVLink(None, 3, 1)
    good = mavlink.MAVLink_local_position_ned_message(1000, 1.0, 2.0, 3.0, 0.0, 0.0, 0.0).pack(enc)
    for _ in range(2000):
        data = bytearray(good * rng.randint(1, 3))
        for _ in range(rng.randint(1, 4)):      # flip, cut or insert bytes
            k = rng.randrange(len(data))
            op = rng.random()
            if op < 0.4:
                data[k] = rng.randrange(256)
            elif op < 0.7:
                del data[k:]
            else:
                data.insert(k, 0xFD)
            if not data:
                break
        msgs, rest = wire.decode_frames(bytes(data))
        ref = mavlink.MAVLink(None)
        ref.robust_parsing = True
        want = [m for m in ref.parse_buffer(bytes(data)) or [] if m.get_msgId() >= 0]
        # every frame it took, pymavlink takes too, in the same order and with the same content
        assert [m.to_dict() for m in msgs] == [m.to_dict() for m in want[:len(msgs)]]

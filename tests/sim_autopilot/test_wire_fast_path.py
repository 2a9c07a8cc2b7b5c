"""The emulator's raw-bytes fast path (apf_guidance/mavlink_wire.py) changes nothing it decodes or sends."""

from __future__ import annotations

import random
from collections import Counter

from pymavlink.dialects.v20 import ardupilotmega as M

from sim_autopilot import network


def _datagrams() -> list[bytes]:
    enc = M.MAVLink(None, 245, 190)
    sp = M.MAVLink_set_position_target_local_ned_message(1000, 3, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0.0, 0, 0, 0,
                                                         0, 0).pack(enc)
    hb = M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(enc)
    bad = bytearray(sp)
    bad[-2] ^= 0x55
    signer = M.MAVLink(None, 245, 190)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(32), True
    signed = M.MAVLink_set_position_target_local_ned_message(1000, 3, 1, 1, 3527, 0, 0, 0, 0.5, 0, 0, 0, 0, 0, 0,
                                                             0).pack(signer)
    unknown = bytearray(hb)
    unknown[7] = 0xEE      # an id the dialect does not have (CRC now wrong too)
    return [sp, hb + sp, bytes(bad), sp + bytes(bad), sp[:12], sp + sp[:9], signed, bytes(unknown),
            M.MAVLink_heartbeat_message(18, 8, 0, 0, 4, 3).pack(enc, force_mavlink1=True), b"\xfd", b"junk" + sp]


def _decode_all(datagrams, fast: bool, monkeypatch) -> tuple[list, Counter, int]:
    if not fast:
        monkeypatch.setattr(network.mavlink_wire, "decode_frames", lambda data: ([], data))
    stats = Counter()
    dec = network.Decoder(stats)
    out, dropped = [], 0
    for d in datagrams:
        msgs, k = dec.decode(d)
        out += [(m.get_type(), m.to_dict(), bytes(m.get_msgbuf())) for m in msgs]
        dropped += k
    monkeypatch.undo()
    return out, stats, dropped


def test_decoder_fast_path_accepts_and_counts_exactly_what_pymavlink_does(monkeypatch):
    rng = random.Random(3)
    data = _datagrams()
    data += [bytes(rng.randrange(256) if rng.random() < 0.05 else b for b in rng.choice(data)) for _ in range(500)]
    assert _decode_all(data, True, monkeypatch) == _decode_all(data, False, monkeypatch)
    _, stats, dropped = _decode_all(data, True, monkeypatch)
    assert dropped > 0 and stats["bad_crc"] > 0 and stats["truncated"] > 0


def test_pack_is_pymavlinks_unsigned_and_pymavlink_itself_signed():
    plain = network.new_encoder(3)
    ref = M.MAVLink(None, 3, 1)
    for k in range(300):
        m = M.MAVLink_local_position_ned_message(k, 0.5 * k, -1.0, 0.0, 0.0, 0.25, 0.0)
        ref.seq = plain.seq
        assert network.pack(plain, m) == m.pack(ref)          # seq advances and wraps at 256 as before
    assert plain.seq == 300 % 256
    signed = network.new_encoder(3, key=bytes(32))
    frame = network.pack(signed, M.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3))
    assert frame[2] & 1 and len(frame) == 12 + 9 + 13          # signed: flag and 13-byte signature
    rx = M.MAVLink(None)
    rx.signing.secret_key = bytes(32)
    assert rx.parse_buffer(frame)[0]._signed


def test_geodetic_projector_agrees_with_pymap3d():
    import numpy as np

    from apf_guidance.frames import GeoOrigin, ned_to_geodetic
    from sim_autopilot.telemetry import GeodeticProjector

    rng = np.random.default_rng(5)
    for home in (GeoOrigin(47.397742, 8.545594, 488.0), GeoOrigin(-33.9, 151.2, 10.0), GeoOrigin(0.0, -179.99, 0.0),
                 GeoOrigin(89.9, 10.0, 3000.0)):
        ned = rng.normal(0.0, 1.0, (500, 3)) * np.array([3000.0, 3000.0, 200.0])
        want, got = ned_to_geodetic(ned, home), GeodeticProjector(home)(ned)
        assert np.abs(got[0] - want[0]).max() < 1e-9 and np.abs(got[1] - want[1]).max() < 1e-9
        assert np.abs(got[2] - want[2]).max() < 1e-6

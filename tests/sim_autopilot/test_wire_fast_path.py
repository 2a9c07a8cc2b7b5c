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


def test_batched_telemetry_rows_are_the_one_vehicle_messages_byte_for_byte():
    """Streams and the relay build LOCAL_POSITION_NED, GLOBAL_POSITION_INT and ATTITUDE for all vehicles due
    at once (telemetry.ROWS) and frame them without pymavlink objects (network.pack_row): the same values as
    the per-vehicle formulas and the same bytes as pymavlink's packer."""
    import math

    import numpy as np

    from sim_autopilot import telemetry
    from sim_autopilot.config import EmulatorConfig
    from sim_autopilot.emulator import Emulator

    emu = Emulator(EmulatorConfig(origins="per-vehicle"), n=7)
    rng = np.random.default_rng(11)
    sw = emu.swarm
    sw.pos = rng.normal(0.0, 30.0, (7, 3))
    sw.vel = rng.normal(0.0, 4.0, (7, 3))
    sw.vel[0] = (400.0, -400.0, 0.0)          # beyond int16 at cm/s: clamped
    sw.acc = rng.normal(0.0, 3.0, (7, 3))
    sw.yaw = rng.uniform(-math.pi, math.pi, 7)
    emu.t_s = 12.3456
    idx = list(range(7))
    for cls, rows_of in telemetry.ROWS.values():
        rows = rows_of(emu, idx)
        for v in emu.vehicles:
            assert rows[v.i] == rows_of(emu, [v.i])[0]
            enc, ref = network.new_encoder(v.sysid), M.MAVLink(None, v.sysid, 1)
            for _ in range(3):
                ref.seq = enc.seq
                assert network.pack_row(enc, cls, rows[v.i]) == cls(*rows[v.i]).pack(ref)
    lat, lon, alt = telemetry.geodetic(emu)
    for v in emu.vehicles:     # the per-vehicle formulas the rows replace
        i = v.i
        lpn = telemetry.local_position_ned(emu, v)
        assert np.allclose([lpn.x, lpn.y, lpn.z], sw.pos[i] - v.offset_ned_m) and lpn.time_boot_ms == 12346
        gpi = telemetry.global_position_int(emu, v)
        rel = -(sw.pos[i, 2] - v.offset_ned_m[2] - v.ap.home_ned_m[2])
        assert (gpi.lat, gpi.lon, gpi.alt, gpi.relative_alt) == (
            int(round(lat[i] * 1e7)), int(round(lon[i] * 1e7)), int(round(alt[i] * 1000)), int(round(rel * 1000)))
        assert [gpi.vx, gpi.vy, gpi.vz] == [max(-32768, min(32767, int(round(x * 100)))) for x in sw.vel[i]]
        assert gpi.hdg == int(round(math.degrees(sw.yaw[i]) * 100)) % 36000
        att = telemetry.attitude(emu, v)
        c, s = math.cos(sw.yaw[i]), math.sin(sw.yaw[i])
        an, ae, ad = sw.acc[i]
        g = telemetry.G_MPS2 - ad
        assert math.isclose(att.roll, math.atan2(-s * an + c * ae, g), abs_tol=1e-12)
        assert math.isclose(att.pitch, -math.atan2(c * an + s * ae, g), abs_tol=1e-12)
    signed = network.new_encoder(3, key=bytes(32))
    frame = network.pack_row(signed, M.MAVLink_attitude_message, [5, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0])
    rx = M.MAVLink(None)
    rx.signing.secret_key = bytes(32)
    assert rx.parse_buffer(frame)[0]._signed

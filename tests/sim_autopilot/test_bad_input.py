"""Signing on and off, and a fuzz run of 100,000 random and mutated datagrams; the vehicle still flies."""

import os
import random
import socket
import struct

import numpy as np

from sim_autopilot.testing import M, sim_steps, sim_wait

VEL_ONLY = 3527


def _signed_emulator(make_emulator, tmp_path, key: bytes):
    f = tmp_path / "key.bin"
    f.write_bytes(key)
    return make_emulator(n=1, signing_key_file=str(f), speedup=4.0)


def test_signing_rejects_unsigned_and_wrongly_signed(make_emulator, clients, tmp_path):
    key = bytes(range(32))
    emu, base = _signed_emulator(make_emulator, tmp_path, key)
    c = clients(base + 1)  # unsigned client: it still hears (signed) telemetry
    assert c.hb.get_msgbuf()[2] & 0x01  # incompat_flags: signed
    c.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    c.setpoint(VEL_ONLY, vel=(1, 0, 0))
    sim_steps(emu)  # the barrier: everything sent is handled
    assert not emu.vehicles[0].ap.armed and emu.vehicles[0].stats["signing_rejected"] == 2
    c.conn.setup_signing(b"\x01" * 32, sign_outgoing=True)  # wrong key
    c.send(M.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    sim_steps(emu)  # the barrier: everything sent is handled
    assert not emu.vehicles[0].ap.armed and emu.vehicles[0].stats["signing_rejected"] == 3
    c.conn.setup_signing(key, sign_outgoing=True)
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED
    assert emu.vehicles[0].ap.armed


def test_signing_off_accepts_unsigned(make_emulator, clients):
    emu, base = make_emulator(n=1)
    c = clients(base + 1)
    assert not c.hb.get_msgbuf()[2] & 0x01
    assert c.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1) == M.MAV_RESULT_ACCEPTED


def _valid_frames(mav) -> list[bytes]:
    """Real packets the fuzzer mutates and splices. A splice can deliver one intact (that is a valid
    command from the GCS), and a mutation matches the 16-bit CRC by chance about once in 65,536, so the
    pool holds only packets that are harmless when accepted: a disarmed vehicle must not move."""
    msgs = [
        M.MAVLink_command_long_message(1, 1, 512, 0, 148, 0, 0, 0, 0, 0, 0),
        M.MAVLink_command_long_message(1, 1, 511, 0, 32, 20000, 0, 0, 0, 0, 0),
        M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 3, 3, -3, 0, 0),
        M.MAVLink_set_mode_message(1, 1, 3 << 16),
        M.MAVLink_param_set_message(1, 1, b"COM_OF_LOSS_T", 5.0, 9),
        M.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
        M.MAVLink_mission_request_list_message(1, 1, 0),
    ]
    return [m.pack(mav) for m in msgs]


def _structured(rng: random.Random, mav) -> bytes:
    """A well-formed packet (valid CRC) with hostile content: other sysids, NaN/inf, unknown ids."""
    nan, inf = float("nan"), float("inf")
    k = rng.randrange(6)
    if k == 0:  # setpoint with non-finite or huge used fields
        vals = [rng.choice([nan, inf, -inf, 1e30, rng.uniform(-5, 5)]) for _ in range(9)]
        vals[rng.randrange(9)] = rng.choice([nan, inf, -inf, 1e30])
        return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, 1, 0, *vals, 0, 0).pack(mav)
    if k == 1:  # setpoint or command for another system
        if rng.random() < 0.5:
            return M.MAVLink_set_position_target_local_ned_message(0, rng.randrange(2, 255), 1, 1, 3135, 0, 0, 0, 0, 0,
                                                                     0, 5, 5, -5, 0, 0).pack(mav)
        return M.MAVLink_command_long_message(rng.randrange(2, 255), 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(mav)
    if k == 2:  # unknown message id with a plausible header
        payload = os.urandom(rng.randrange(1, 40))
        hdr = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 0, 0, rng.randrange(256), 255, 190,
                          rng.randrange(60000, 65535), 0)
        return hdr + payload + os.urandom(2)
    if k == 3:  # commands with garbage parameters that must be refused
        p = [rng.choice([nan, inf, -1e9, 3.0, 77.0]) for _ in range(7)]
        return M.MAVLink_command_long_message(1, 1, rng.choice([400, 176, 511, 512, 22]), 0, *p).pack(mav)
    if k == 4:  # setpoints with ignored-everything masks or unsupported frames
        return M.MAVLink_set_position_target_local_ned_message(0, 1, 1, rng.choice([0, 2, 3, 6, 12, 21, 99]),
                                                                 rng.choice([4095, 511 | 3072, 3135 | 512]),
                                                                 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0).pack(mav)
    return M.MAVLink_param_set_message(1, 1, os.urandom(16), rng.choice([nan, inf, 1.0]), 9).pack(mav)


def test_fuzz_then_fly(make_emulator, clients):
    emu, base = make_emulator(n=1, speedup=4.0)
    c = clients(base + 1)
    port = emu.ports()[1]
    # The fuzzer sends from the GCS address so that the datagrams pass the source check.
    fz = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    fz.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    fz.bind(("127.0.0.1", base))
    rng = random.Random(1234)
    mav = M.MAVLink(None, 255, 190)
    frames = _valid_frames(mav)
    dest = ("127.0.0.1", port)
    n_sent = 0
    for k in range(100_000):
        kind = k % 4
        if kind == 0:
            data = os.urandom(rng.randrange(1, 300))
        elif kind == 1:  # bit/byte mutations of valid packets
            b = bytearray(rng.choice(frames))
            for _ in range(rng.randrange(1, 4)):
                b[rng.randrange(len(b))] ^= 1 << rng.randrange(8)
            data = bytes(b)
        elif kind == 2:  # truncations, duplications and splices
            b = rng.choice(frames)
            data = b[: rng.randrange(1, len(b))] + rng.choice([b"", rng.choice(frames)[rng.randrange(5):]])
        else:
            data = _structured(rng, mav)
        fz.sendto(data, dest)
        n_sent += 1
        if k % 500 == 0:  # let the emulator keep up a little (UDP may still drop some: fine)
            sim_steps(emu, 2, timeout=5)
    fz.close()
    assert n_sent >= 100_000
    sim_wait(emu, 1.0)
    v = emu.vehicles[0]
    dropped = sum(n for key, n in v.stats.items() if not key.startswith(("rx_", "ignored_")))
    assert dropped > 10_000
    assert not v.ap.armed and np.all(emu.pos[0] == 0.0) and np.all(emu.vel[0] == 0.0)
    # It still flies correctly.
    c.drain()
    c.start_stream(0.02, lambda: {"type_mask": VEL_ONLY, "vel": (0.0, 0.0, -1.0)}, emu=emu)
    sim_wait(emu, 1.5)
    assert c.command(176, 1, 6) == 0
    assert c.command(400, 1) == 0
    sim_wait(emu, 3.0)
    c.drain()
    m = c.lpn()
    assert abs(m.vz + 1.0) < 0.05 and m.z < -1.5

"""The UDP link over real loopback sockets, and the frame pre-filter."""

from __future__ import annotations

import asyncio
import contextlib
import socket

from apf_guidance.node.link import UdpServerLink, make_mav, skip_frames


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def test_udp_link_receives_counts_bad_data_and_replies_to_the_autopilot():
    port = _free_port()
    link = UdpServerLink(3, 191, "127.0.0.1", port)
    got = []
    await link.start(lambda m, wall, addr: got.append((m.get_type(), addr)))
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    gcs.bind(("127.0.0.1", 0))
    ap.setblocking(False)
    try:
        mav = make_mav(3, 1)
        ap.sendto(mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav), ("127.0.0.1", port))
        gcs_mav = make_mav(255, 190)
        gcs.sendto(gcs_mav.heartbeat_encode(6, 8, 0, 0, 4).pack(gcs_mav), ("127.0.0.1", port))
        bad = bytearray(mav.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0).pack(mav))
        bad[-1] ^= 0xFF
        ap.sendto(bytes(bad), ("127.0.0.1", port))
        ap.sendto(b"\x00garbage\xfd\x01", ("127.0.0.1", port))
        for _ in range(50):
            await asyncio.sleep(0.01)
            if len(got) >= 2 and link.stats.rx_bad >= 1:
                break
        assert [g[0] for g in got] == ["HEARTBEAT", "HEARTBEAT"]
        assert link.stats.rx_bad >= 1
        assert link.peer == ap.getsockname()           # the GCS did not steal the link
        link.send(link.mav.heartbeat_encode(18, 8, 0, 0, 4))
        await asyncio.sleep(0.05)
        data = ap.recv(1000)
        msgs = make_mav(255, 0).parse_buffer(data)
        assert msgs[0].get_srcSystem() == 3 and msgs[0].get_srcComponent() == 191 and msgs[0].type == 18
    finally:
        link.close()
        ap.close()
        gcs.close()


def test_skip_frames_drops_only_the_listed_ids_from_other_sources():
    a, b = make_mav(1, 1), make_mav(2, 1)
    lpn = a.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0).pack(a)
    gpi1 = a.global_position_int_encode(1, 1, 1, 1, 1, 0, 0, 0, 0).pack(a)
    gpi2 = b.global_position_int_encode(1, 1, 1, 1, 1, 0, 0, 0, 0).pack(b)
    data = lpn + gpi1 + gpi2
    assert skip_frames(data, frozenset({33}), frozenset()) == lpn
    assert skip_frames(data, frozenset({33}), frozenset({2})) == lpn + gpi2
    assert skip_frames(b"junk" + lpn, frozenset({33}), frozenset()) == b"junk" + lpn
    assert skip_frames(lpn[:7], frozenset({33}), frozenset()) == lpn[:7]


def test_only_ids_drops_unused_messages_before_decoding_and_counts_sequence_gaps_in_order():
    a, b = make_mav(1, 1), make_mav(2, 1)
    att = a.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(a)          # seq 0 (not used by the node)
    a.seq = 1
    lpn = a.local_position_ned_encode(1, 0, 0, 0, 0, 0, 0).pack(a)  # seq 1
    a.seq = 5                                                       # frames 2..4 lost on the way
    hb = a.heartbeat_encode(2, 12, 1, 0, 3).pack(a)                 # seq 5
    other = b.attitude_encode(1, 0, 0, 0, 0, 0, 0).pack(b)
    seqs: list[int] = []
    keep = frozenset({0, 32})
    assert skip_frames(att + lpn + other + hb, frozenset(), frozenset(), keep, (1, 1), seqs.append) == lpn + hb
    assert seqs == [0, 1, 5]
    from apf_guidance.node.link import LinkStats

    st = LinkStats()
    for q in seqs:
        st.note_seq(q)
    assert st.rx_lost == 3


def _datagrams():
    """Good frames, and good frames next to a bad CRC, a truncated frame, MAVLink 1, a signed frame, junk."""
    mav = make_mav(3, 1)
    lpn = mav.local_position_ned_encode(1000, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0).pack(mav)
    hb = mav.heartbeat_encode(2, 12, 129, 6 << 16, 4).pack(mav)
    bad = bytearray(lpn)
    bad[-1] ^= 0xFF
    signer = make_mav(3, 1)
    signer.signing.secret_key, signer.signing.sign_outgoing = bytes(range(32)), True
    signed = signer.local_position_ned_encode(1020, 1.0, 2.0, -3.0, 0.5, 0.0, 0.0).pack(signer)
    v1 = mav.heartbeat_encode(2, 12, 0, 0, 3).pack(mav, force_mavlink1=True)
    return [lpn, hb + lpn, bytes(bad), lpn + bytes(bad) + hb, lpn[:11], hb + lpn[:20], v1, lpn + v1, signed,
            hb + signed, b"\xfd\xff\x00", b"\x00garbage\xfd\x01", b"", lpn + b"\xfd" + lpn]


def _received(link: UdpServerLink, datagrams: list[bytes]) -> tuple[list, int]:
    got = []
    link._on_message = lambda m, wall, addr: got.append((m.get_type(), m.to_dict(), m.get_seq()))
    for d in datagrams:
        link._on_datagram(d, ("127.0.0.1", 1))
    return got, link.stats.rx_bad


def test_fast_decode_gives_what_pymavlink_gives_and_counts_the_same_bad_frames():
    link = UdpServerLink(3, 191, "127.0.0.1", 0)
    link.only_ids = None                                  # no header filter: compare the decoding alone
    got, bad = _received(link, _datagrams())
    ref = make_mav(3, 191)                                # the link before the fast path: pymavlink alone
    want, want_bad = [], 0
    for d in _datagrams():
        for m in ref.parse_buffer(d) or []:
            if m.get_msgId() < 0:
                want_bad += 1
            else:
                want.append((m.get_type(), m.to_dict(), m.get_seq()))
    assert got == want and bad == want_bad >= 4
    assert sum(1 for g in got if g[0] == "LOCAL_POSITION_NED") >= 6


def test_a_link_with_a_key_verifies_every_frame_with_pymavlink():
    link = UdpServerLink(3, 191, "127.0.0.1", 0)
    link._parser.signing.secret_key = bytes(32)           # not the signer's key, unsigned refused
    link._parser.signing.allow_unsigned_callback = lambda mav, msgid: False
    got, bad = _received(link, _datagrams())
    assert got == [] and bad > 0


def test_random_bytes_never_crash_the_link():
    import random

    rng = random.Random(7)
    link = UdpServerLink(3, 191, "127.0.0.1", 0)
    base = b"".join(_datagrams())
    got = []
    link._on_message = lambda m, wall, addr: got.append(m)
    for _ in range(3000):
        k = rng.randrange(len(base))
        d = bytearray(base[k:k + rng.randint(1, 120)])
        if d:
            d[rng.randrange(len(d))] = rng.randrange(256)
        link._on_datagram(bytes(d), ("127.0.0.1", 1))
    assert link.stats.rx_datagrams == 3000 and link.stats.rx_bad > 0
    assert all(m.get_msgId() >= 0 for m in got)


@contextlib.asynccontextmanager
async def _link_and_receiver(sysid: int):
    """A started link of ``sysid`` (companion 191) and a socket to send to (2 s receive timeout)."""
    link = UdpServerLink(sysid, 191, "127.0.0.1", _free_port())
    await link.start(lambda m, wall, addr: None)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.bind(("127.0.0.1", 0))
    rx.settimeout(2.0)
    try:
        yield link, rx
    finally:
        link.close()
        rx.close()


async def test_sent_frames_carry_consecutive_sequence_numbers():
    async with _link_and_receiver(3) as (link, rx):
        seqs = []
        for _ in range(3):          # 100 at a time: a socket's receive buffer holds ~200 small datagrams
            for _ in range(100):
                link.send_to(link.mav.heartbeat_encode(18, 8, 0, 0, 4), rx.getsockname())
            seqs += [make_mav(255, 0).parse_buffer(rx.recv(100))[0].get_seq() for _ in range(100)]
        assert seqs == [k % 256 for k in range(300)]


async def test_sent_frames_are_byte_for_byte_what_pymavlink_packs():
    """The link packs unsigned MAVLink 2 with mavlink_wire (struct + C CRC): the same bytes as pymavlink's
    ``msg.pack`` with the same sequence number, for the messages the node sends most."""
    ref = make_mav(7, 191)
    msgs = [lambda m: m.set_position_target_local_ned_encode(1234, 7, 1, 1, 0x0C38, 0.5, -1.25, -4.0, 1.5, 0.0,
                                                                -0.25, 0.0, 0.0, 0.0, 0.0, 0.0),
            lambda m: m.debug_vect_encode(b"APF_REP", 99, 0.125, -3.5, 0.0),
            lambda m: m.heartbeat_encode(18, 8, 0, 0, 4),
            lambda m: m.statustext_encode(6, b"stale: own state 80 ms old")]
    async with _link_and_receiver(7) as (link, rx):
        for k, make in enumerate(msgs * 2):
            ref.seq = link.mav.seq
            want = make(ref).pack(ref)
            link.send_to(make(link.mav), rx.getsockname())
            assert rx.recv(300) == want, k
        assert link.mav.seq == len(msgs) * 2


async def test_send_many_is_one_datagram_of_consecutive_frames():
    async with _link_and_receiver(7) as (link, rx):
        link.peer = rx.getsockname()
        link.mav.seq = 254
        link.send_many([link.mav.debug_vect_encode(name, 5, 1.0, 2.0, 3.0) for name in (b"A", b"B", b"C")])
        msgs = make_mav(255, 0).parse_buffer(rx.recv(1000))
        assert [(m.name, m.get_seq()) for m in msgs] == [("A", 254), ("B", 255), ("C", 0)]
        assert link.mav.seq == 1 and link.stats.tx_messages == 3

"""The UDP link over real loopback sockets, and the frame pre-filter."""

from __future__ import annotations

import asyncio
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

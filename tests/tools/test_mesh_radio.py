"""tools/mesh_radio.py, the user-space mesh impairment: loss, delay and jitter as asked (seeded), partitions in
vehicle time, counters. The radio's clock is a test clock; the datagrams go over real loopback sockets."""

from __future__ import annotations

import os
import socket
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import mesh_radio  # noqa: E402


class Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def _gpi(sysid: int, t_ms: int) -> bytes:
    return mavlink.MAVLink_global_position_int_message(t_ms, 0, 0, 0, 0, 0, 0, 0, 0).pack(mavlink.MAVLink(None, sysid, 1))


@pytest.fixture
def mesh():
    """A radio on loopback and three vehicles' mesh inputs (sockets the test reads)."""
    rx = {}
    for s in (1, 2, 3):
        k = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        k.bind(("127.0.0.1", 0))
        k.setblocking(False)
        rx[s] = k
    made = []

    def make(imp: mesh_radio.Impairment, seed: int = 7):
        clock = Clock()
        radio = mesh_radio.MeshRadio(("127.0.0.1", 0), {s: k.getsockname() for s, k in rx.items()}, imp, seed, clock)
        made.append(radio)
        return radio, clock

    yield make, rx
    for r in made:
        r.close()
    for k in rx.values():
        k.close()


def _drain(sock) -> list[bytes]:
    out = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


def test_loss_and_delay_are_what_was_asked_and_seeded(mesh):
    make, rx = mesh
    radio, clock = make(mesh_radio.Impairment(loss=0.05, delay_s=0.050, jitter_s=0.020))
    n = 4000
    arrived = []
    for k in range(n + 100):                                  # 100 ms more at the end: everything due is out
        clock.t = k * 0.001
        if k < n:
            radio.receive(_gpi(1, k), clock.t)
        radio.release(clock.t)
        if k % 50 == 0:
            arrived += [d for s in (2, 3) for d in _drain(rx[s])]
    st = radio.stats()
    offered = 2 * n                                           # to vehicles 2 and 3
    assert st["counts"]["delivered"] + st["counts"]["dropped_loss"] == offered
    assert 0.04 < st["loss_seen"] < 0.06                      # 5 % asked; 8,000 draws: +-0.5 % is 2 sigma
    # delivery time on the radio's (test) clock: released at the first 1 ms step after its due time
    d = st["delay_seen"]
    assert 29.9 <= d["min_ms"] < 31.0 and 69.0 < d["max_ms"] <= 71.0 and 48.0 < d["median_ms"] < 52.0
    arrived += [d for s in (2, 3) for d in _drain(rx[s])]
    assert len(arrived) == st["counts"]["delivered"]
    again, _ = make(mesh_radio.Impairment(loss=0.05, delay_s=0.050, jitter_s=0.020))
    for k in range(n):
        again.receive(_gpi(1, k), k * 0.001)
    assert again.counts["dropped_loss"] == st["counts"]["dropped_loss"]          # same seed, same draws


def test_delay_line_releases_nothing_early_and_everything_within_the_jitter(mesh):
    make, rx = mesh
    radio, clock = make(mesh_radio.Impairment(delay_s=0.050, jitter_s=0.020))
    radio.receive(_gpi(1, 0), 0.0)
    dues = sorted(entry[0] for entry in radio.heap)
    assert len(dues) == 2 and all(0.030 <= d <= 0.070 for d in dues)
    radio.release(0.0299)
    assert _drain(rx[2]) == [] and _drain(rx[3]) == []
    radio.release(0.0701)
    assert len(_drain(rx[2])) == 1 and len(_drain(rx[3])) == 1 and not radio.heap
    assert _drain(rx[1]) == []                                 # never back to the sender


def test_a_partition_cuts_the_vehicle_off_both_ways_in_vehicle_time(mesh):
    make, rx = mesh
    radio, clock = make(mesh_radio.Impairment(partitions=(mesh_radio.parse_partition("2@10+5"),)))

    def send(sysid: int, t_s: float) -> dict[int, int]:
        """How many datagrams the radio delivered to each vehicle for one from ``sysid`` at vehicle time t_s."""
        before = {s: radio.per_vehicle[s]["delivered"] for s in rx}
        radio.receive(_gpi(sysid, int(t_s * 1000)), clock.t)
        radio.release(clock.t)
        return {s: radio.per_vehicle[s]["delivered"] - before[s] for s in rx}
    assert send(1, 9.9) == {1: 0, 2: 1, 3: 1}
    assert send(1, 10.0) == {1: 0, 2: 0, 3: 1}                 # nothing to 2 ...
    assert send(2, 12.0) == {1: 0, 2: 0, 3: 0}                 # ... nothing from 2
    assert send(3, 14.9) == {1: 1, 2: 0, 3: 0}
    assert send(3, 15.0) == {1: 1, 2: 1, 3: 0}                 # rejoined after 5 s
    st = radio.stats()
    assert st["counts"]["dropped_partition"] == 4
    assert st["partition_seen_s"] == {"2": [10.0, 14.9]}


def test_unknown_senders_are_counted_not_carried(mesh):
    make, rx = mesh
    radio, _ = make(mesh_radio.Impairment())
    radio.receive(_gpi(9, 0), 0.0)
    radio.receive(b"\x00garbage", 0.0)
    radio.release(1.0)
    assert radio.counts["unknown_sender"] == 2 and all(_drain(k) == [] for k in rx.values())


@pytest.mark.parametrize("text", ["2", "2@10", "x@1+2", "2@1+0", "0@1+2"])
def test_bad_partitions_are_refused_with_the_form(text):
    with pytest.raises(ValueError, match="SYSID@T\\+D|sysid must be"):
        mesh_radio.parse_partition(text)


@pytest.mark.parametrize("kw", [dict(loss=1.0), dict(loss=-0.1), dict(delay_s=0.01, jitter_s=0.02)])
def test_impossible_impairments_are_refused(kw):
    with pytest.raises(ValueError):
        mesh_radio.Impairment(**kw)

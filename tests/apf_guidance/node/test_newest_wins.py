"""Newest wins (issue 10 item 1): the node ticks once per drained burst, from the newest own state, counts the
superseded ones, and refuses own state that queued longer than 3 T (explicit clocks; one test over UDP)."""

from __future__ import annotations

import asyncio
import socket

import numpy as np
import pytest

from apf_guidance.node.config import GuidanceSection, NodeSettings
from apf_guidance.node.link import UdpServerLink, make_mav
from apf_guidance.node.node import MAX_STATE_DELAY_T, GuidanceNode

from .conftest import HOME, FakeLink, one_vehicle_scenario

pytestmark = pytest.mark.timeout(30)
T = 0.02


class Clock:
    """The wall clock the node reads; the test moves it."""

    def __init__(self, t: float = 100.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def _node(link, clock=None) -> GuidanceNode:
    sc = one_vehicle_scenario()
    cfg = GuidanceSection(start_timeout_s=0.0, read_autopilot_limits=False)
    kw = {} if clock is None else {"wall": clock}
    return GuidanceNode(NodeSettings(sysid=3, connect="fake", statustext=False), sc, cfg, link, **kw)


class Vehicle:
    """Encodes the own autopilot's messages and hands them to the node at the clock's wall time."""

    def __init__(self, node: GuidanceNode, clock: Clock) -> None:
        self.node, self.clock = node, clock
        self.mav, self.parser = make_mav(3, 1), make_mav(255, 0)

    def send(self, msg) -> None:
        for m in self.parser.parse_buffer(msg.pack(self.mav)):
            self.node.on_message(m, self.clock.t, ("127.0.0.1", 1))

    def hello(self) -> None:
        self.send(self.mav.heartbeat_encode(2, 12, 1, 3 << 16, 3))
        self.send(self.mav.gps_global_origin_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1e3), 0))

    def lpn(self, ms: int, x: float = 0.0) -> None:
        self.send(self.mav.local_position_ned_encode(ms, x, 0.0, -5.0, 0.0, 0.0, 0.0))


def _setpoints(link: FakeLink) -> list:
    return link.sent_of("SET_POSITION_TARGET_LOCAL_NED")


SETTLE = 250   # periods (5 s) after which the autopilot clock's delay estimate has settled (AutopilotClock.settled)


async def _steady(veh: Vehicle, clock: Clock, ms0: int, n: int) -> int:
    """n LOCAL_POSITION_NED one period apart, each arriving on time; returns the next stamp."""
    for k in range(n):
        veh.lpn(ms0 + 20 * k)
        await asyncio.sleep(0)
        clock.t += T
    return ms0 + 20 * n


async def test_a_burst_of_twenty_queued_states_gets_one_setpoint_from_the_newest():
    clock, link = Clock(), FakeLink()
    node = _node(link, clock)
    await link.start(node.on_message)
    veh = Vehicle(node, clock)
    veh.hello()
    ms = await _steady(veh, clock, 1000, 50)
    assert len(_setpoints(link)) == 50 and node.stats.superseded == 0
    # the node stalled for 20 periods; the states queued in its socket meanwhile are read in one drain
    clock.t += 19 * T
    mark = len(_setpoints(link))
    for k in range(20):
        veh.lpn(ms + 20 * k, x=0.01 * k)
    await asyncio.sleep(0)
    await asyncio.sleep(0)
    new = _setpoints(link)[mark:]
    assert len(new) == 1
    assert new[0].time_boot_ms == ms + 20 * 19
    assert node.stats.superseded == 19 and node.stats.stale_refused == 0
    assert node.own.state.local_ned_m[0] == pytest.approx(0.19)


async def test_own_state_older_than_three_periods_gets_no_setpoint_and_is_reported_once():
    clock, link = Clock(), FakeLink()
    node = _node(link, clock)
    await link.start(node.on_message)
    veh = Vehicle(node, clock)
    veh.hello()
    ms = await _steady(veh, clock, 1000, SETTLE)
    assert node.own.clock.settled
    n_sp = len(_setpoints(link))
    # two states that each arrive 4 T after they were taken (delayed on the way, not superseded)
    for _ in range(2):
        clock.t += 4 * T
        veh.lpn(ms)
        ms += 20
        await asyncio.sleep(0)
    assert len(_setpoints(link)) == n_sp
    assert node.stats.stale_refused == 2
    assert [k for _, k, t in node.events if "no setpoint" in t] == ["stale"]     # once per episode
    # on time again: answered
    clock.t += T
    veh.lpn(ms + 20 * 7)   # the autopilot's clock ran on meanwhile: 9 T since the last on-time state
    await asyncio.sleep(0)
    assert len(_setpoints(link)) == n_sp + 1 and node.stats.stale_refused == 2


@pytest.mark.parametrize("late_t, answered", [(MAX_STATE_DELAY_T - 0.1, True), (MAX_STATE_DELAY_T + 0.1, False)])
async def test_the_bound_is_three_periods(late_t, answered):
    clock, link = Clock(), FakeLink()
    node = _node(link, clock)
    await link.start(node.on_message)
    veh = Vehicle(node, clock)
    veh.hello()
    ms = await _steady(veh, clock, 1000, SETTLE)
    n_sp = len(_setpoints(link))
    clock.t += late_t * T          # the next state, taken one period after the last, arrives late_t T late
    veh.lpn(ms)
    await asyncio.sleep(0)
    assert len(_setpoints(link)) == n_sp + answered
    assert node.stats.stale_refused == (not answered)


async def test_delays_within_the_bound_are_answered():
    clock, link = Clock(), FakeLink()
    node = _node(link, clock)
    await link.start(node.on_message)
    veh = Vehicle(node, clock)
    veh.hello()
    ms = await _steady(veh, clock, 1000, 20)
    rng = np.random.default_rng(1)
    n_sp = len(_setpoints(link))
    for _ in range(50):   # arrival jitter of up to 2 T
        clock.t = 100.0 + (ms - 1000) / 1000 + rng.uniform(0, 2 * T)
        veh.lpn(ms)
        ms += 20
        await asyncio.sleep(0)
    assert len(_setpoints(link)) == n_sp + 50 and node.stats.stale_refused == 0


async def test_an_unsettled_clock_refuses_nothing_at_start_up():
    """In its first seconds the clock's rate is a running estimate whose error reads as false delay; a node
    that refused on it skipped 2.4 s of its start-up. Newest-wins still answers only the newest state."""
    clock, link = Clock(), FakeLink()
    node = _node(link, clock)
    await link.start(node.on_message)
    veh = Vehicle(node, clock)
    veh.hello()
    ms = await _steady(veh, clock, 1000, 20)
    assert not node.own.clock.settled
    n_sp = len(_setpoints(link))
    clock.t += 4 * T
    veh.lpn(ms)
    await asyncio.sleep(0)
    assert len(_setpoints(link)) == n_sp + 1 and node.stats.stale_refused == 0


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


async def test_udp_burst_queued_in_the_socket_is_answered_once_from_the_newest():
    """The real link: 20 LOCAL_POSITION_NED sent while the node's event loop is busy queue in its socket."""
    import time

    port = _free_port()
    link = UdpServerLink(3, 191, "127.0.0.1", port)
    node = _node(link)
    await link.start(node.on_message)
    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.setblocking(False)
    mav, rx = make_mav(3, 1), make_mav(255, 0)
    dst = ("127.0.0.1", port)
    t0 = time.perf_counter()

    def stamp() -> int:
        return 1000 + round((time.perf_counter() - t0) * 1000)

    def lpn(ms: int, x: float = 0.0) -> None:
        ap.sendto(mav.local_position_ned_encode(ms, x, 0, -5, 0, 0, 0).pack(mav), dst)

    def received() -> list:
        out = []
        while True:
            try:
                data = ap.recv(65536)
            except BlockingIOError:
                return out
            out += [m for m in rx.parse_buffer(data) or [] if m.get_type() == "SET_POSITION_TARGET_LOCAL_NED"]

    async def until(pred) -> None:
        for _ in range(500):
            if pred():
                return
            await asyncio.sleep(0.002)
        raise AssertionError("timed out")

    try:
        ap.sendto(mav.heartbeat_encode(2, 12, 1, 3 << 16, 3).pack(mav), dst)
        ap.sendto(mav.gps_global_origin_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7), int(HOME[2] * 1e3), 0)
                  .pack(mav), dst)
        await until(lambda: node.vehicle.status is not None and node.own.origin is not None)
        last = 0
        for _ in range(10):                    # a steady stream: every state answered
            ms = stamp()
            if ms - last < 20:
                await asyncio.sleep((20 - (ms - last)) / 1000)
                ms = stamp()
            done = node.stats.ticks + node.stats.stale_refused
            lpn(ms)
            last = ms
            await until(lambda done=done: node.stats.ticks + node.stats.stale_refused > done)
        received()
        ticks = node.stats.ticks
        sup = node.stats.superseded
        # the burst: sent without yielding to the event loop, so all 20 wait in the node's socket
        await asyncio.sleep(0.4)               # 20 periods pass: the burst spans them, newest stamped now
        now_ms = stamp()
        stamps = [now_ms - 20 * (19 - k) for k in range(20)]
        for k, s in enumerate(stamps):
            lpn(s, 0.01 * k)
        await until(lambda: node.stats.ticks + node.stats.stale_refused > ticks)
        await asyncio.sleep(0.02)
        got = received()
        assert node.stats.superseded - sup == 19
        assert node.stats.ticks + node.stats.stale_refused == ticks + 1
        # one tick, from the newest (refused instead only if this loaded machine delayed it > 3 T)
        assert len(got) == node.stats.ticks - ticks <= 1 and all(m.time_boot_ms == stamps[-1] for m in got)
    finally:
        link.close()
        ap.close()

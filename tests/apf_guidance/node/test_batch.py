"""Batched ticks in the many-vehicle process: the nodes whose fresh LOCAL_POSITION_NED arrived in one
event-loop iteration are ticked in one vectorised field call, each still sending only its own setpoint
from its own fresh telemetry; the result equals one process per vehicle."""

from __future__ import annotations

import asyncio

import numpy as np

from apf_guidance.frames import GeoOrigin, ned_to_geodetic
from apf_guidance.node.config import GuidanceSection, NodeSettings
from apf_guidance.node.link import make_mav
from apf_guidance.node.node import GuidanceNode, TickBatcher
from apf_guidance.node.world import SwarmFrame, Traffic
from apf_guidance.scenario import parse_scenario

from .conftest import HOME, FakeLink

SYSIDS = (1, 2, 3)
START = np.array([[0.0, -1.5, -5], [0.0, 0.0, -5], [0.0, 1.5, -5]])   # within rho0 of each other


def _scenario():
    return parse_scenario({
        "name": "batch", "vehicles": [{"sysid": s, "start_ned_m": START[k].tolist()} for k, s in enumerate(SYSIDS)],
        "formations": {"a": {"shape": "explicit", "slots_ned_m": (START + [6, 0, 0]).tolist()}},
        "schedule": [{"formation": "a"}],
        "threats": [{"name": "t1", "radius_m": 0.5, "start_ned_m": [1, 0, -5], "velocity_ned_mps": [0, 1, 0]}],
        "geofence": {"min_ned_m": [-10, -10, -20], "max_ned_m": [20, 20, 0]},
        "guidance": {"start_timeout_s": 0.0, "setpoint": "accel", "read_autopilot_limits": False},  # the accelerations
    })


def _nodes(shared: bool):
    sc = _scenario()
    cfg = GuidanceSection.model_validate(sc.guidance)
    home = GeoOrigin(*HOME)
    traffic = Traffic(SwarmFrame(home), cfg.neighbour_timeout_s, cfg.threat_timeout_s) if shared else None
    batcher = TickBatcher(defer=True) if shared else None
    nodes = []
    for k, s in enumerate(SYSIDS):
        nodes.append(GuidanceNode(NodeSettings(sysid=s, connect="fake", statustext=False), sc, cfg, FakeLink(s),
                                  traffic=traffic, traffic_owner=(k == 0 or not shared),
                                  traffic_sources=frozenset({SYSIDS[0]}) if shared and k == 1 else frozenset(),
                                  batcher=batcher))
    return nodes, batcher


class _Sky:
    """Encodes what every vehicle sends (each node's link carries the whole swarm's traffic)."""

    def __init__(self) -> None:
        self.mav = {s: make_mav(s, 1) for s in SYSIDS}
        self.parser = make_mav(255, 0)
        self.home = GeoOrigin(*HOME)
        # arrival time stamp: the same for every node, so their clocks agree exactly; it advances with the
        # autopilot time (an arrival 1 s late in wall time would be 1 s of queueing to the node)
        self.wall_s = 1.0

    def msgs(self, sysid: int, msg) -> list:
        return self.parser.parse_buffer(msg.pack(self.mav[sysid])) or []

    def to(self, node, sysid: int, msg) -> None:
        for m in self.msgs(sysid, msg):
            node.on_message(m, self.wall_s, None)

    def setup(self, nodes) -> None:
        for n in nodes:
            mav = self.mav[n.sysid]
            self.to(n, n.sysid, mav.heartbeat_encode(2, 12, 1, 3 << 16, 4))
            self.to(n, n.sysid, mav.gps_global_origin_encode(int(HOME[0] * 1e7), int(HOME[1] * 1e7),
                                                             int(HOME[2] * 1000), 0))

    def lpn(self, node, ms: int, pos) -> None:
        self.to(node, node.sysid, self.mav[node.sysid].local_position_ned_encode(ms, *pos, 0.2, 0.0, 0.0))

    def gpi(self, nodes, ms: int, pos) -> None:
        lat, lon, alt = ned_to_geodetic(pos, self.home)
        for k, s in enumerate(SYSIDS):
            m = self.mav[s].global_position_int_encode(ms, int(lat[k] * 1e7), int(lon[k] * 1e7), int(alt[k] * 1000),
                                                       int(-pos[k][2] * 1000), 20, 0, 0, 0)
            for n in nodes:
                self.to(n, s, m)
        th = self.mav[1].adsb_vehicle_encode(0xABC001, int(lat[1] * 1e7), int((lon[1] + 1e-5) * 1e7), 0,
                                             int(alt[1] * 1000), 0, 0, 0, b"t1", 0, 1, 3, 0)
        for n in nodes:
            self.to(n, 1, th)


def _setpoints(node) -> list:
    return node.link.sent_of("SET_POSITION_TARGET_LOCAL_NED")


async def _fly(nodes, sky: _Sky, batched: bool, ticks: int = 5, skip: int | None = None) -> None:
    sky.setup(nodes)
    for n in nodes:
        sky.lpn(n, 1000, START[SYSIDS.index(n.sysid)])
    await asyncio.sleep(0)
    for j in range(1, ticks + 1):
        ms = 1000 + 20 * j
        sky.wall_s = ms * 1e-3
        sky.gpi(nodes, ms, START)
        for n in nodes:
            if n.sysid != skip or j < ticks:
                sky.lpn(n, ms, START[SYSIDS.index(n.sysid)] + [0.004 * j, 0, 0])
        if batched and j == ticks:
            assert all(len(_setpoints(n)) == ticks for n in nodes), "a batched tick ran before the iteration ended"
        await asyncio.sleep(0)


async def test_batched_ticks_equal_per_vehicle_processes():
    batched, batcher = _nodes(shared=True)
    single, _ = _nodes(shared=False)
    await _fly(batched, _Sky(), True)
    await _fly(single, _Sky(), False)
    assert batcher.batches == 6 and batcher.rows == 18          # one field call per instant, three rows each
    for b, s in zip(batched, single, strict=True):
        sb, ss = _setpoints(b), _setpoints(s)
        assert len(sb) == len(ss) == 6
        for mb, ms in zip(sb, ss, strict=True):
            assert mb.time_boot_ms == ms.time_boot_ms and mb.target_system == b.sysid
            np.testing.assert_allclose([mb.afx, mb.afy, mb.afz], [ms.afx, ms.afy, ms.afz], rtol=0, atol=1e-6)
    # the neighbours pushed the outer vehicles apart (the own GPI track was not a neighbour)
    last = [_setpoints(b)[-1] for b in batched]
    assert last[0].afy < 0 < last[2].afy and len(batched[0].traffic.neighbours) == 3


async def test_a_node_without_fresh_telemetry_sends_nothing_in_a_batch():
    nodes, batcher = _nodes(shared=True)
    await _fly(nodes, _Sky(), True, ticks=4, skip=2)
    counts = [len(_setpoints(n)) for n in nodes]
    assert counts == [5, 4, 5]
    stamps = [m.time_boot_ms for m in _setpoints(nodes[1])]
    assert len(stamps) == len(set(stamps)) and max(stamps) == 1060


class _Counting:
    """The least a batcher needs of a node: a pending state to claim, and a record of the batches."""

    def __init__(self, sysid: int, batches: list) -> None:
        self.sysid, self.batches = sysid, batches

    def claim_tick(self):
        return None          # nothing to compute: the test looks at when the batches run, not what they send

    def tick_key(self):
        return ()


async def test_batches_start_at_least_min_interval_apart_and_collect_what_fell_due():
    loop = asyncio.get_running_loop()
    batcher = TickBatcher(defer=True, min_interval_s=0.05)
    runs: list[tuple[float, int]] = []
    real_run = batcher._run

    def run() -> None:
        runs.append((loop.time(), len(batcher._due)))
        real_run()

    batcher._run = run
    nodes = [_Counting(s, []) for s in range(1, 5)]
    batcher.submit(nodes[0])              # the first batch: at once (nothing ran before)
    await asyncio.sleep(0)
    await asyncio.sleep(0)
    assert len(runs) == 1 and runs[0][1] == 1
    t0 = runs[0][0]
    batcher.submit(nodes[1])              # due 0 s after the last batch: waits for the interval ...
    await asyncio.sleep(0.01)
    batcher.submit(nodes[2])              # ... and these join it
    batcher.submit(nodes[3])
    batcher.submit(nodes[2])              # idempotent
    assert len(runs) == 1
    while len(runs) < 2:
        await asyncio.sleep(0.005)
    assert runs[1][0] - t0 >= 0.05 - 1e-3 and runs[1][1] == 3

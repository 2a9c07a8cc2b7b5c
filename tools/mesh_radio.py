#!/usr/bin/env python3
"""The mesh radio in user space: carries each vehicle's mesh datagrams to every other vehicle with loss, delay,
jitter and partitions, seeded, with counters.

    python3 tools/mesh_radio.py --listen 10.211.0.254:14600 --vehicle 1=10.211.0.1:14600 --vehicle 2=... \\
        --loss 0.05 --delay-ms 50 --jitter-ms 20 --partition 3@20+5 --seed 1 --stats-file radio.json

It stands where ``tc qdisc ... netem`` would on the mesh bridge's ports when the kernel has no ``sch_netem``
(tools/vehicle_network.py detects which). Every vehicle's router sends its mesh traffic to ``--listen``; the radio
knows the sending vehicle by the source system of the datagram's first MAVLink frame (one process stands for
every vehicle's radio) and, independently for each other vehicle, drops it with probability ``--loss`` or
delivers it after ``delay +- jitter`` ms (uniform, so datagrams may be reordered, as netem's jitter does), from
its own address. ``--partition SYSID@T+D`` cuts vehicle SYSID off (nothing from it, nothing to it) from T for D
seconds of *vehicle time*: the newest ``time_boot_ms`` in the GLOBAL_POSITION_INT frames it carries (the
autopilots' clock, which the nodes' logs and the emulator's ground truth share). Delay runs on the radio's wall
clock, as a radio's does.
"""

from __future__ import annotations

import argparse
import heapq
import json
import random
import re
import selectors
import socket
import statistics
import sys
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mavlink_frames import MSG_GLOBAL_POSITION_INT, STX_V1, STX_V2, first_sysid  # noqa: E402
from relay_process import serve, write_json  # noqa: E402

MAX_DELAYS_KEPT = 200_000


@dataclass(frozen=True)
class Partition:
    """Vehicle ``sysid`` cut off from vehicle time ``start_s`` for ``duration_s``."""

    sysid: int
    start_s: float
    duration_s: float

    def active(self, t_s: float) -> bool:
        return self.start_s <= t_s < self.start_s + self.duration_s


@dataclass(frozen=True)
class Impairment:
    loss: float = 0.0
    delay_s: float = 0.0
    jitter_s: float = 0.0
    partitions: tuple[Partition, ...] = ()

    def __post_init__(self) -> None:
        if not 0.0 <= self.loss < 1.0:
            raise ValueError(f"loss {self.loss}: give a probability 0 <= loss < 1")
        if self.delay_s < 0 or self.jitter_s < 0 or self.jitter_s > self.delay_s:
            raise ValueError(f"delay {self.delay_s * 1e3:g} ms +- {self.jitter_s * 1e3:g} ms: give delay >= jitter >= 0")


def parse_partition(text: str) -> Partition:
    """``SYSID@T+D``: vehicle SYSID cut off from T for D seconds (vehicle time)."""
    m = re.fullmatch(r"\s*(\d+)\s*@\s*([0-9.]+)\s*\+\s*([0-9.]+)\s*", text)
    if not m:
        raise ValueError(f"{text!r}: give SYSID@T+D, e.g. 3@20+5 (vehicle 3 cut off from t = 20 s for 5 s)")
    p = Partition(int(m.group(1)), float(m.group(2)), float(m.group(3)))
    if not 1 <= p.sysid <= 255 or p.duration_s <= 0:
        raise ValueError(f"{text!r}: the sysid must be 1..255 and the duration > 0")
    return p


def _parse_addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: give HOST:PORT, e.g. 10.211.0.1:14600")
    return host, int(port)


def gpi_time_s(data: bytes) -> float | None:
    """time_boot_ms of the first frame, if it is a GLOBAL_POSITION_INT (its first payload field), in seconds.
    MAVLink 2 drops trailing zero bytes of a payload: missing bytes are zeros."""
    if len(data) >= 12 and data[0] == STX_V2:
        if data[7] | (data[8] << 8) | (data[9] << 16) == MSG_GLOBAL_POSITION_INT:
            return int.from_bytes(data[10:10 + min(4, data[1])], "little") * 1e-3
    elif len(data) >= 8 and data[0] == STX_V1 and data[5] == MSG_GLOBAL_POSITION_INT:
        return int.from_bytes(data[6:6 + min(4, data[1])], "little") * 1e-3
    return None


class MeshRadio:
    """The radio's one socket, its delay line and its counters. ``vehicles``: sysid -> mesh input address."""

    def __init__(self, listen: tuple[str, int], vehicles: dict[int, tuple[str, int]], imp: Impairment,
                 seed: int = 0, clock=time.monotonic) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        self.sock.bind(listen)
        self.sock.setblocking(False)
        self.vehicles = dict(vehicles)
        self.imp = imp
        self.rng = random.Random(seed)
        self.clock = clock
        self.vehicle_time_s = 0.0
        self.heap: list = []
        self._seq = 0
        self.counts = Counter()
        self.per_vehicle = {s: Counter() for s in self.vehicles}
        self.delays_s: list[float] = []
        self.partition_seen: dict[int, list[float]] = {}   # sysid -> [first, last] vehicle time it was cut off

    def cut(self, sysid: int) -> bool:
        t = self.vehicle_time_s
        hit = False
        for p in self.imp.partitions:
            if p.sysid == sysid and p.active(t):
                span = self.partition_seen.setdefault(sysid, [t, t])
                span[1] = t
                hit = True
        return hit

    def receive(self, data: bytes, now: float) -> None:
        c = self.counts
        c["rx_datagrams"] += 1
        sender = first_sysid(data)
        if sender not in self.vehicles:
            c["unknown_sender"] += 1
            return
        t = gpi_time_s(data)
        if t is not None and t > self.vehicle_time_s:
            self.vehicle_time_s = t
        imp = self.imp
        sender_cut = self.cut(sender)
        for sysid, addr in self.vehicles.items():
            if sysid == sender:
                continue
            pv = self.per_vehicle[sysid]
            if sender_cut or self.cut(sysid):
                c["dropped_partition"] += 1
                pv["dropped_partition"] += 1
                continue
            if imp.loss and self.rng.random() < imp.loss:
                c["dropped_loss"] += 1
                pv["dropped_loss"] += 1
                continue
            d = imp.delay_s + (self.rng.uniform(-imp.jitter_s, imp.jitter_s) if imp.jitter_s else 0.0)
            self._seq += 1
            heapq.heappush(self.heap, (now + d, self._seq, now, data, addr, sysid))

    def release(self, now: float) -> None:
        heap = self.heap
        while heap and heap[0][0] <= now:
            _, _, t_in, data, addr, sysid = heapq.heappop(heap)
            try:
                self.sock.sendto(data, addr)
            except OSError:
                self.counts["tx_errors"] += 1
                continue
            self.counts["delivered"] += 1
            self.per_vehicle[sysid]["delivered"] += 1
            if len(self.delays_s) < MAX_DELAYS_KEPT:
                self.delays_s.append(self.clock() - t_in)

    def pump(self) -> None:
        now = self.clock()
        for _ in range(512):
            try:
                data, _addr = self.sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                continue
            self.receive(data, now)

    def stats(self) -> dict:
        c = self.counts
        offered = c["delivered"] + c["dropped_loss"] + len(self.heap)
        d = sorted(self.delays_s)
        delay = ({"n": len(d), "min_ms": d[0] * 1e3, "median_ms": statistics.median(d) * 1e3,
                  "p95_ms": d[int(0.95 * (len(d) - 1))] * 1e3, "max_ms": d[-1] * 1e3} if d else {"n": 0})
        return {"cpu_s": time.process_time(), "counts": dict(c), "loss_seen": c["dropped_loss"] / offered if offered else None,
                "delay_seen": delay, "vehicle_time_s": self.vehicle_time_s,
                "impairment": {"loss": self.imp.loss, "delay_ms": self.imp.delay_s * 1e3,
                               "jitter_ms": self.imp.jitter_s * 1e3,
                               "partitions": [f"{p.sysid}@{p.start_s:g}+{p.duration_s:g}" for p in self.imp.partitions]},
                "partition_seen_s": {str(k): v for k, v in self.partition_seen.items()},
                "per_vehicle": {str(k): dict(v) for k, v in self.per_vehicle.items()}}

    def run(self, stop, stats_file: Path | None = None) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.sock, selectors.EVENT_READ)
        next_stats = self.clock() + 1.0
        try:
            while not stop():
                now = self.clock()
                wait = 0.2 if not self.heap else max(0.0, min(0.2, self.heap[0][0] - now))
                if sel.select(wait):
                    self.pump()
                now = self.clock()
                self.release(now)
                if stats_file is not None and now >= next_stats:
                    next_stats = now + 1.0
                    write_json(stats_file, self.stats())
        finally:
            sel.close()
            if stats_file is not None:
                write_json(stats_file, self.stats())

    def close(self) -> None:
        self.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--listen", required=True, help="HOST:PORT every vehicle's router sends its mesh traffic to")
    ap.add_argument("--vehicle", action="append", default=[], metavar="SYSID=HOST:PORT",
                    help="a vehicle and its router's mesh input (repeat for each)")
    ap.add_argument("--loss", type=float, default=0.0, help="drop probability per datagram and receiver")
    ap.add_argument("--delay-ms", type=float, default=0.0, help="mean one-way delay, ms")
    ap.add_argument("--jitter-ms", type=float, default=0.0, help="uniform +- this around the delay, ms")
    ap.add_argument("--partition", action="append", default=[], metavar="SYSID@T+D",
                    help="cut vehicle SYSID off from vehicle time T for D s (repeatable)")
    ap.add_argument("--seed", type=int, default=0, help="random seed of the loss and jitter draws")
    ap.add_argument("--stats-file", type=Path, default=None, help="counters and delay seen (JSON, every second)")
    a = ap.parse_args(argv)
    try:
        vehicles = {}
        for v in a.vehicle:
            sysid, sep, addr = v.partition("=")
            if not sep or not sysid.isdigit():
                raise ValueError(f"--vehicle {v!r}: give SYSID=HOST:PORT")
            vehicles[int(sysid)] = _parse_addr(addr)
        if len(vehicles) < 2:
            raise ValueError("give --vehicle SYSID=HOST:PORT for at least two vehicles")
        imp = Impairment(a.loss, a.delay_ms * 1e-3, a.jitter_ms * 1e-3, tuple(parse_partition(p) for p in a.partition))
        radio = MeshRadio(_parse_addr(a.listen), vehicles, imp, a.seed)
    except ValueError as err:
        ap.error(str(err))
    except OSError as err:
        print(f"mesh_radio.py: cannot bind {a.listen} ({err.strerror})", file=sys.stderr)
        return 2
    return serve("mesh_radio.py", radio, a.stats_file,
                 f"{len(vehicles)} vehicles, loss {imp.loss:g}, delay {a.delay_ms:g} +- {a.jitter_ms:g} ms, "
                 f"partitions {a.partition or 'none'}, seed {a.seed}",
                 lambda: json.dumps(radio.stats()["counts"], sort_keys=True))


if __name__ == "__main__":
    sys.exit(main())

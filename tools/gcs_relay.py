"""The cluster's ground-station link, as MAVProxy's ``--out`` does it: the emulator sends its GCS traffic to a
private port this relay binds (from the OS, so a QGroundControl holding 14550 never stops a run); every
datagram is passed on unchanged to each ground-station address, and what a ground station sends back is
routed to the vehicle it targets (``target_system``; 0 or no target: every vehicle).

The relay never binds the ground station's port: it only sends to it, from its own ephemeral port, so a
ground station listening there (``mavproxy.py --master udpin:127.0.0.1:14550``, QGroundControl's UDP
autoconnect) answers that port. Send errors (nobody listening: ICMP port unreachable) are counted, not fatal.
"""

from __future__ import annotations

import os
import selectors
import socket
from collections.abc import Callable

os.environ.setdefault("MAVLINK20", "1")


def parse_address(text: str) -> tuple[str, int]:
    """``HOST:PORT`` or ``udp:HOST:PORT`` -> (host, port); ValueError naming the bad part."""
    t = text.removeprefix("udp:").removeprefix("udpout:")
    host, sep, port = t.rpartition(":")
    if not sep or not host:
        raise ValueError(f"{text!r}: give HOST:PORT, e.g. 127.0.0.1:14550")
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: {port!r} is not a port number; give 1..65535")
    return host, int(port)


def frame_source(data: bytes) -> tuple[int, int] | None:
    """(sysid, compid) of the first MAVLink frame in a datagram, from its header alone."""
    if len(data) >= 10 and data[0] == 0xFD:
        return data[5], data[6]
    if len(data) >= 6 and data[0] == 0xFE:
        return data[3], data[4]
    return None


class GcsRelay:
    """Two UDP sockets on 127.0.0.1: ``cluster`` (the emulator's GCS port) and ``out`` (to the ground stations)."""

    def __init__(self, gcs_addrs: list[tuple[str, int]], host: str = "127.0.0.1") -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        self.gcs_addrs = gcs_addrs
        self.cluster = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.cluster.bind((host, 0))
        self.cluster.setblocking(False)
        self.port = self.cluster.getsockname()[1]
        remote = any(h not in ("127.0.0.1", "localhost") for h, _ in gcs_addrs)
        self.out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.out.bind(("0.0.0.0" if remote else host, 0))
        self.out.setblocking(False)
        self.vehicles: dict[int, tuple[str, int]] = {}   # sysid -> the vehicle socket's address
        self.counts = {"to_gcs": 0, "to_gcs_errors": 0, "from_gcs": 0, "from_gcs_routed": 0, "from_gcs_dropped": 0}
        self._parser = mavlink.MAVLink(None, 255, 190)
        self._parser.robust_parsing = True
        self._sel = selectors.DefaultSelector()
        self._sel.register(self.cluster, selectors.EVENT_READ, "cluster")
        self._sel.register(self.out, selectors.EVENT_READ, "out")

    def poll(self, timeout_s: float, on_cluster: Callable[[bytes, tuple], None]) -> None:
        """Wait up to ``timeout_s`` for traffic, then move everything readable; ``on_cluster`` sees every
        datagram from the cluster (the progress view)."""
        for key, _ in self._sel.select(timeout_s):
            if key.data == "cluster":
                self._from_cluster(on_cluster)
            else:
                self._from_gcs()

    def _from_cluster(self, on_cluster: Callable[[bytes, tuple], None]) -> None:
        while True:
            try:
                data, addr = self.cluster.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            src = frame_source(data)
            if src is not None and src[1] == 1:
                self.vehicles[src[0]] = addr
            for gcs in self.gcs_addrs:
                try:
                    self.out.sendto(data, gcs)
                    self.counts["to_gcs"] += 1
                except OSError:                  # nobody listening (yet): a GCS may start at any time
                    self.counts["to_gcs_errors"] += 1
            on_cluster(data, addr)

    def _from_gcs(self) -> None:
        while True:
            try:
                data, _addr = self.out.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:                      # ICMP errors of earlier sends surface here
                continue
            self.counts["from_gcs"] += 1
            for msg in self._parser.parse_buffer(data) or []:
                if msg.get_msgId() < 0:
                    self.counts["from_gcs_dropped"] += 1
                    continue
                target = getattr(msg, "target_system", 0)
                addrs = list(self.vehicles.values()) if target == 0 else [self.vehicles.get(target)]
                raw = bytes(msg.get_msgbuf())
                for a in addrs:
                    if a is None:
                        self.counts["from_gcs_dropped"] += 1
                        continue
                    self.send_to_cluster(raw, a)
                    self.counts["from_gcs_routed"] += 1

    def send_to_cluster(self, data: bytes, addr: tuple) -> None:
        try:
            self.cluster.sendto(data, addr)
        except OSError:
            pass

    def close(self) -> None:
        self._sel.close()
        self.cluster.close()
        self.out.close()

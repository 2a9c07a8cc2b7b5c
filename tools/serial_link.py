#!/usr/bin/env python3
"""Point-to-point links between two network namespaces' worth of addresses: each flight controller's "serial line"
to its companion computer, carried over a veth pair, without loss or delay.

    python3 tools/serial_link.py --link 127.0.0.1:14551,10.212.1.1:14555,10.212.1.2:14555 [--link ...]

Each ``--link FC_SIDE,OWN,COMPANION``: what the flight controller sends to FC_SIDE (the address it expects its
companion at: the emulator's guidance peer 127.0.0.1:BASE+S) leaves from OWN to COMPANION (the router's ``fc``
endpoint in the vehicle's namespace); what comes back on OWN goes to the flight controller from FC_SIDE, so it
sees its companion at the address it expects. The bytes are untouched (a serial line carries whatever it is
given). It runs in the flight controllers' namespace, where both FC_SIDE and OWN are local addresses.
"""

from __future__ import annotations

import argparse
import selectors
import socket
import sys
import time
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from relay_process import serve, write_json  # noqa: E402


def _addr(text: str) -> tuple[str, int]:
    host, _, port = text.rpartition(":")
    if not host or not port.isdigit():
        raise ValueError(f"{text!r}: give HOST:PORT")
    return host, int(port)


class SerialLinks:
    def __init__(self, links: list[tuple[tuple, tuple, tuple]]) -> None:
        self.socks: list[socket.socket] = []
        self.route: dict[int, tuple] = {}        # fileno -> (index, side)
        self.links = []
        self.counts = Counter()
        for k, (fc_side, own, companion) in enumerate(links):
            a = self._bind(fc_side)
            b = self._bind(own)
            self.links.append({"a": a, "b": b, "fc": None, "companion": companion})
            self.route[a.fileno()] = (k, "a")
            self.route[b.fileno()] = (k, "b")

    def _bind(self, addr: tuple) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        s.bind(addr)
        s.setblocking(False)
        self.socks.append(s)
        return s

    def pump(self, sock: socket.socket) -> None:
        k, side = self.route[sock.fileno()]
        link = self.links[k]
        for _ in range(256):
            try:
                data, addr = sock.recvfrom(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            try:
                if side == "a":
                    link["fc"] = addr
                    link["b"].sendto(data, link["companion"])
                    self.counts["to_companion"] += 1
                elif link["fc"] is not None:
                    link["a"].sendto(data, link["fc"])
                    self.counts["to_fc"] += 1
                else:
                    self.counts["before_fc_spoke"] += 1
            except OSError:
                self.counts["tx_errors"] += 1

    def run(self, stop, stats_file: Path | None = None) -> None:
        sel = selectors.DefaultSelector()
        for s in self.socks:
            sel.register(s, selectors.EVENT_READ)
        next_stats = time.monotonic() + 1.0
        try:
            while not stop():
                for key, _ in sel.select(0.2):
                    self.pump(key.fileobj)
                if stats_file is not None and time.monotonic() >= next_stats:
                    next_stats += 1.0
                    write_json(stats_file, self.stats())
        finally:
            sel.close()
            if stats_file is not None:
                write_json(stats_file, self.stats())

    def stats(self) -> dict:
        return dict(self.counts) | {"cpu_s": time.process_time()}

    def close(self) -> None:
        for s in self.socks:
            s.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--link", action="append", required=True, metavar="FC_SIDE,OWN,COMPANION")
    ap.add_argument("--stats-file", type=Path, default=None, help="the counters (JSON, every second)")
    a = ap.parse_args(argv)
    try:
        links = [tuple(_addr(x) for x in spec.split(",")) for spec in a.link]
        if any(len(x) != 3 for x in links):
            raise ValueError("give --link FC_SIDE,OWN,COMPANION (three HOST:PORT)")
        sl = SerialLinks(links)
    except (ValueError, OSError) as err:
        print(f"serial_link.py: {err}", file=sys.stderr)
        return 2
    return serve("serial_link.py", sl, a.stats_file, f"{len(links)} link(s) up", lambda: str(dict(sl.counts)))


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""A MAVLink router over UDP with mavlink-router's routing rules, reading mavlink-router's own configuration file.

    python3 tools/mavlink_router.py -c deploy/3/mavlink-router.conf [--stats-file router.json]

It stands in for ``mavlink-routerd`` where that binary is absent (it is not on PyPI or in Debian): spawn_cluster's
``--router`` and ``--network netns`` use ``mavlink-routerd`` when ``APF_MAVLINK_ROUTERD`` names one, else this.
The rules, per MAVLink frame (read from its header; the payload is never decoded, the CRC is left to the
receivers):

* each frame goes to every endpoint except the one it came from;
* never to an endpoint behind which its source (system, component) was seen (no loops, no echoes);
* a frame with a target system > 0 only to endpoints behind which that system was seen (any of its components:
  mavlink-router's rule too, so a command for a component not heard yet still reaches its system);
* the filters of the configuration: ``AllowMsgIdOut``, ``BlockMsgIdOut``, ``AllowSrcSysOut``, ``BlockSrcSysOut``,
  ``AllowSrcCompOut``, ``BlockSrcCompOut`` and the same with ``In`` (on what an endpoint receives).

Endpoints: ``[UdpEndpoint NAME]`` with ``Mode = Normal`` (sends to ``Address:Port``, hears the replies on the same
socket) or ``Mode = Server`` (binds ``Address:Port``, sends to whoever spoke last). Serial and TCP endpoints are
refused with the fix (use mavlink-routerd). A frame that goes to several endpoints is sent once to each; the
frames of one datagram that go to the same endpoint leave in one datagram, in order. Counters per endpoint
(frames in and out, filtered, no route, send errors, junk bytes) go to ``--stats-file`` (JSON, every second and
at exit) and to stderr at exit.
"""

from __future__ import annotations

import argparse
import configparser
import json
import selectors
import socket
import sys
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mavlink_frames import NO_TARGET, frames  # noqa: E402
from relay_process import serve, write_json  # noqa: E402

FILTER_KEYS = tuple(f"{verb}{what}{way}" for way in ("Out", "In") for verb in ("Allow", "Block")
                    for what in ("MsgId", "SrcSys", "SrcComp"))
ENDPOINT_KEYS = {"mode", "address", "port", *(k.lower() for k in FILTER_KEYS)}
GENERAL_KEYS = {"tcpserverport", "reportstats", "debugloglevel", "mavlinkdialect", "log", "logmode",
                "minfreespace", "maxlogfiles", "logsystemid", "sniffersysid"}


class ConfError(ValueError):
    """A configuration this router cannot run, naming the file, the section and key, and the fix."""


@dataclass(frozen=True)
class Filters:
    """Per direction: allowed (None: all) and blocked message ids, source systems and source components."""

    allow: tuple[frozenset | None, frozenset | None, frozenset | None] = (None, None, None)
    block: tuple[frozenset, frozenset, frozenset] = (frozenset(), frozenset(), frozenset())

    def passes(self, msgid: int, sysid: int, compid: int) -> bool:
        (am, asys, ac), (bm, bsys, bc) = self.allow, self.block
        return not ((am is not None and msgid not in am) or (asys is not None and sysid not in asys)
                    or (ac is not None and compid not in ac) or msgid in bm or sysid in bsys or compid in bc)


@dataclass(frozen=True)
class EndpointConf:
    name: str
    server: bool          # Mode = Server: bind Address:Port; Normal: send to Address:Port
    host: str
    port: int
    out: Filters = Filters()
    into: Filters = Filters()


def _ids(text: str, where: str) -> frozenset:
    try:
        return frozenset(int(x) for x in text.replace(" ", "").split(",") if x)
    except ValueError:
        raise ConfError(f"{where}: {text!r} is not a comma-separated list of numbers, e.g. 0,33") from None


def parse_conf(text: str, source: str = "<conf>") -> list[EndpointConf]:
    """The UDP endpoints of a mavlink-router configuration (INI; keys case-insensitive, as mavlink-router's)."""
    cp = configparser.ConfigParser(interpolation=None, strict=True, inline_comment_prefixes=("#", ";"))
    try:
        cp.read_string(text, source=source)
    except configparser.Error as err:
        raise ConfError(f"{source}: not an INI file mavlink-router reads ({err})") from None
    out = []
    for section in cp.sections():
        kind, _, name = section.partition(" ")
        where = f"{source} [{section}]"
        sec = cp[section]
        if kind.lower() == "general":
            unknown = set(sec) - GENERAL_KEYS
            if unknown:
                raise ConfError(f"{where}: unknown key(s) {sorted(unknown)}; this router knows {sorted(GENERAL_KEYS)}")
            if sec.get("tcpserverport", "0").strip() != "0":
                raise ConfError(f"{where} TcpServerPort: this router has no TCP server; set TcpServerPort = 0 or "
                                "use mavlink-routerd (APF_MAVLINK_ROUTERD)")
            continue
        if kind.lower() in ("uartendpoint", "tcpendpoint"):
            raise ConfError(f"{where}: the Python router speaks UDP only; use mavlink-routerd for a {kind} "
                            "(APF_MAVLINK_ROUTERD), or give the link as a UdpEndpoint")
        if kind.lower() != "udpendpoint" or not name:
            raise ConfError(f"{where}: not a section mavlink-router knows; give [General] or [UdpEndpoint NAME]")
        unknown = set(sec) - ENDPOINT_KEYS
        if unknown:
            raise ConfError(f"{where}: unknown key(s) {sorted(unknown)}; give one of Mode, Address, Port, "
                            + ", ".join(FILTER_KEYS))
        mode = sec.get("mode", "").strip().lower()
        if mode not in ("normal", "server"):
            raise ConfError(f"{where} Mode: {sec.get('mode')!r}; give Mode = Normal or Mode = Server")
        host = sec.get("address", "").strip()
        if not host:
            raise ConfError(f"{where} Address: missing; give the IPv4 address to bind (Server) or send to (Normal)")
        try:
            port = int(sec.get("port", ""))
        except ValueError:
            raise ConfError(f"{where} Port: {sec.get('port')!r} is not a number; give 1..65535") from None
        if not 1 <= port <= 65535:
            raise ConfError(f"{where} Port: {port} is out of range; give 1..65535")
        filt = {}
        for way in ("Out", "In"):
            allow = tuple(_ids(sec[f"Allow{w}{way}".lower()], f"{where} Allow{w}{way}")
                          if f"Allow{w}{way}".lower() in sec else None for w in ("MsgId", "SrcSys", "SrcComp"))
            block = tuple(_ids(sec[f"Block{w}{way}".lower()], f"{where} Block{w}{way}")
                          if f"Block{w}{way}".lower() in sec else frozenset() for w in ("MsgId", "SrcSys", "SrcComp"))
            filt[way] = Filters(allow, block)
        out.append(EndpointConf(name, mode == "server", host, port, filt["Out"], filt["In"]))
    if len(out) < 2:
        raise ConfError(f"{source}: {len(out)} UDP endpoint(s); a router needs at least two")
    return out


@dataclass
class Endpoint:
    conf: EndpointConf
    sock: socket.socket
    remote: tuple | None                      # where frames go (Normal: fixed; Server: the last sender)
    systems: set = field(default_factory=set)           # source systems seen arriving here
    sys_comps: set = field(default_factory=set)         # (system, component) pairs seen arriving here
    stats: Counter = field(default_factory=Counter)


class Router:
    """The endpoints' sockets and the routing of each datagram that arrives on one of them."""

    def __init__(self, confs: list[EndpointConf]) -> None:
        self.endpoints: list[Endpoint] = []
        for c in confs:
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            try:
                s.bind((c.host, c.port) if c.server else ("0.0.0.0", 0))
            except OSError as err:
                s.close()
                self.close()
                raise ConfError(f"[UdpEndpoint {c.name}]: cannot bind {c.host}:{c.port} ({err.strerror}); "
                                "another program holds it, or the address is not on this host") from None
            s.setblocking(False)
            self.endpoints.append(Endpoint(c, s, None if c.server else (c.host, c.port)))

    def route(self, src: Endpoint, data: bytes, addr: tuple) -> None:
        if src.conf.server:
            src.remote = addr
        fr, junk = frames(data)
        if junk:
            src.stats["junk_bytes"] += junk
        if not fr:
            return
        src.stats["rx_frames"] += len(fr)
        into = src.conf.into
        outs: dict[int, list] = {}
        eps = self.endpoints
        for f in fr:
            if not into.passes(f.msgid, f.sysid, f.compid):
                src.stats["filtered_in"] += 1
                continue
            key = (f.sysid, f.compid)
            if key not in src.sys_comps:
                src.sys_comps.add(key)
                src.systems.add(f.sysid)
            targeted = f.target_sys != NO_TARGET and f.target_sys > 0
            routed = False
            for k, e in enumerate(eps):
                if e is src or key in e.sys_comps:
                    continue
                if targeted and f.target_sys not in e.systems:
                    continue
                if not e.conf.out.passes(f.msgid, f.sysid, f.compid):
                    e.stats["filtered_out"] += 1
                    continue
                outs.setdefault(k, []).append(data[f.start:f.end])
                routed = True
            if not routed and targeted:
                src.stats["no_route"] += 1
        for k, parts in outs.items():
            e = eps[k]
            if e.remote is None:            # a server endpoint nobody has spoken to yet
                e.stats["no_peer"] += len(parts)
                continue
            try:
                e.sock.sendto(parts[0] if len(parts) == 1 else b"".join(parts), e.remote)
                e.stats["tx_frames"] += len(parts)
            except OSError:                 # nobody listening yet (ICMP), a full buffer: lost, as UDP may
                e.stats["tx_errors"] += len(parts)

    def pump(self, ep: Endpoint) -> None:
        recv = ep.sock.recvfrom
        for _ in range(256):
            try:
                data, addr = recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:                 # an ICMP error reported on a Normal endpoint: nothing to read
                continue
            self.route(ep, data, addr)

    def stats(self) -> dict:
        out = {e.conf.name: dict(e.stats) | {"systems": sorted(e.systems)} for e in self.endpoints}
        out["process"] = {"cpu_s": time.process_time()}
        return out

    def run(self, stop, stats_file: Path | None = None) -> None:
        """Route until ``stop()`` is true; write the counters every second."""
        sel = selectors.DefaultSelector()
        for e in self.endpoints:
            sel.register(e.sock, selectors.EVENT_READ, e)
        next_stats = time.monotonic() + 1.0
        try:
            while not stop():
                for key, _ in sel.select(0.2):
                    self.pump(key.data)
                if stats_file is not None and time.monotonic() >= next_stats:
                    next_stats += 1.0
                    write_json(stats_file, self.stats())
        finally:
            sel.close()
            if stats_file is not None:
                write_json(stats_file, self.stats())

    def close(self) -> None:
        for e in self.endpoints:
            e.sock.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-c", "--conf", required=True, type=Path, help="mavlink-router configuration (INI)")
    ap.add_argument("--stats-file", type=Path, default=None, help="write the counters here (JSON) every second")
    a = ap.parse_args(argv)
    try:
        router = Router(parse_conf(a.conf.read_text(encoding="utf-8"), str(a.conf)))
    except OSError as err:
        print(f"mavlink_router.py: cannot read {a.conf} ({err.strerror})", file=sys.stderr)
        return 2
    except ConfError as err:
        print(f"mavlink_router.py: {err}", file=sys.stderr)
        return 2
    names = ", ".join(f"{e.conf.name} ({'server' if e.conf.server else 'to'} {e.conf.host}:{e.conf.port})"
                      for e in router.endpoints)
    return serve("mavlink_router.py", router, a.stats_file, f"routing {names}",
                 lambda: json.dumps(router.stats(), sort_keys=True))


if __name__ == "__main__":
    sys.exit(main())

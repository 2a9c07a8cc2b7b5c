#!/usr/bin/env python3
"""Command a formation change from a ground station: ``python tools/set_formation.py NAME``.

Sends COMMAND_LONG MAV_CMD_USER_1 (31010) to the guidance node(s) (component 191): param1 = index of
formation NAME in the config's ``formations`` (file order), param2 = CRC-24 of NAME (both sides must
use the same config). Each node answers COMMAND_ACK: ACCEPTED, or DENIED for an unknown formation.
Unanswered commands are retried with ``confirmation`` incremented.

By default it talks UDP to the local nodes directly (node of sysid S listens on BASE_PORT + S; an
autopilot does not route messages for component 191). ``--connect URL`` sends through any pymavlink
connection instead (e.g. a telemetry radio whose autopilot forwards to the companion computer).

Exit status: 0 every addressed node accepted; 1 a denial or no answer; 2 bad arguments or config.
"""

from __future__ import annotations

import argparse
import os
import socket
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("name", help="formation name, as in the config's formations: section")
    ap.add_argument("--config", default="configs/formation_change.yaml", help="the scenario the nodes fly")
    ap.add_argument("--sysid", default="all", help="one vehicle's sysid, or 'all' (every sysid of the config)")
    ap.add_argument("--base-port", type=int, default=14550, help="node of sysid S listens on BASE_PORT + S (UDP)")
    ap.add_argument("--host", default="127.0.0.1", help="host the nodes run on")
    ap.add_argument("--connect", default=None, help="pymavlink connection string instead of direct UDP")
    ap.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for each COMMAND_ACK")
    ap.add_argument("--retries", type=int, default=3, help="retries after the first attempt")
    ap.add_argument("--source-system", type=int, default=255, help="our MAVLink sysid (a GCS)")
    args = ap.parse_args(argv)
    # after parsing, so that --help stays fast (the node's modules load numpy, scipy and pymavlink)
    from apf_guidance.node.protocol import MAV_CMD_USER_1, formation_crc
    from apf_guidance.scenario import ScenarioError, load_scenario

    cfg = Path(args.config)
    try:
        sc = load_scenario(cfg if cfg.exists() else REPO / cfg)
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return 2
    names = list(sc.formations)
    if args.name not in names:
        print(f"set_formation.py: unknown formation {args.name!r}; {sc.source} has {names}", file=sys.stderr)
        return 2
    idx, crc = names.index(args.name), formation_crc(args.name)
    targets = list(sc.sysids) if args.sysid == "all" else [int(args.sysid)]

    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    mav = mavlink.MAVLink(None, args.source_system, 190)
    mav.robust_parsing = True
    if args.connect:
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(args.connect, source_system=args.source_system, source_component=190)
        send = {s: (lambda buf, c=conn: c.write(buf)) for s in targets}

        def recv(timeout: float) -> list:
            m = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=timeout)
            return [m] if m is not None else []
    else:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("0.0.0.0" if args.host not in ("127.0.0.1", "localhost") else "127.0.0.1", 0))
        send = {s: (lambda buf, s=s: sock.sendto(buf, (args.host, args.base_port + s))) for s in targets}

        def recv(timeout: float) -> list:
            sock.settimeout(timeout)
            try:
                data = sock.recv(65536)
            except (TimeoutError, ConnectionRefusedError):
                return []
            return mav.parse_buffer(data) or []

    results: dict[int, int] = {}
    for confirmation in range(args.retries + 1):
        pending = [s for s in targets if s not in results]
        if not pending:
            break
        for s in pending:
            msg = mav.command_long_encode(s, 191, MAV_CMD_USER_1, confirmation, idx, crc, 0, 0, 0, 0, 0)
            try:
                send[s](msg.pack(mav))
            except OSError:
                pass
        t_end = time.monotonic() + args.timeout
        while time.monotonic() < t_end and any(s not in results for s in pending):
            for m in recv(max(0.01, t_end - time.monotonic())):
                if m.get_type() == "COMMAND_ACK" and m.command == MAV_CMD_USER_1 and m.get_srcSystem() in pending:
                    results[m.get_srcSystem()] = m.result
    ok = True
    for s in targets:
        r = results.get(s)
        if r != 0:
            ok = False
        print(f"sysid {s}: {'ACCEPTED' if r == 0 else 'no answer' if r is None else f'result {r}'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

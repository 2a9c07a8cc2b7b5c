#!/usr/bin/env python3
"""Latency of one guidance node: LOCAL_POSITION_NED in -> SET_POSITION_TARGET_LOCAL_NED out.

Starts ``apf-guidance`` as a separate process on loopback UDP and plays a minimal vehicle to it (this
script: HEARTBEAT, GPS_GLOBAL_ORIGIN, LOCAL_POSITION_NED at 50 Hz, eight neighbours' GLOBAL_POSITION_INT
at 10 Hz and two ADSB threats at 5 Hz, all in the formation_change scenario's geometry). The node is
not armed, so as for a pilot's OFFBOARD switch it streams setpoints. Reports:

* round trip: this script sends a LOCAL_POSITION_NED and waits for the setpoint with the same
  ``time_boot_ms`` (loopback + decode + tick + encode, both ways; an upper bound of the node's latency);
* in-node: the node's own measure from datagram arrival to the setpoint leaving (its /node/timing log), and
  the states it did not answer: superseded by a newer one read in the same drain, or refused as older than
  3 T (this script stamps each state with its schedule, so a send that is late on a loaded machine is late).

Prints numbers; no pass/fail.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measurement time (s)")
    ap.add_argument("--port", type=int, default=29553, help="UDP port for the node (sysid 3)")
    args = ap.parse_args(argv)
    from pymavlink.dialects.v20 import ardupilotmega as mavlink

    from apf_guidance.frames import GeoOrigin, ned_to_geodetic
    from apf_guidance.logging_mcap import read_run
    from apf_guidance.scenario import load_scenario

    sc = load_scenario(REPO / "configs/formation_change.yaml")
    home = GeoOrigin(sc.home_lat_deg, sc.home_lon_deg, sc.home_alt_msl_m)
    tmp = Path(tempfile.mkdtemp(prefix="bench_node_"))
    log = tmp / "node_3.mcap"
    node = subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "3", "--udp", str(args.port),
                             "--config", str(REPO / "configs/formation_change.yaml"), "--log", str(log)],
                            cwd=REPO, start_new_session=True)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    dst = ("127.0.0.1", args.port)
    me = {s: mavlink.MAVLink(None, s, 1) for s in sc.sysids}
    rx = mavlink.MAVLink(None, 255, 0)
    rx.robust_parsing = True
    sent_at: dict[int, float] = {}
    rtt: list[float] = []
    pos = np.array(sc.starts_ned_m, float)
    lat, lon, alt = ned_to_geodetic(pos, home)
    try:
        time.sleep(2.0)            # python + numpy start-up
        t0 = time.perf_counter()
        k = 0
        t_end = t0 + args.seconds + 2.0
        while time.perf_counter() < t_end:
            target = t0 + k * 0.02
            while time.perf_counter() < target:
                try:
                    data = sock.recv(65536)
                except BlockingIOError:
                    time.sleep(0.0002)
                    continue
                now = time.perf_counter()
                for m in rx.parse_buffer(data) or []:
                    if m.get_msgId() == 84 and m.time_boot_ms in sent_at:
                        rtt.append(now - sent_at.pop(m.time_boot_ms))
            ms = 1000 + k * 20
            own = me[3]
            if k % 25 == 0:
                sock.sendto(own.heartbeat_encode(2, 12, 1, 3 << 16, 3).pack(own), dst)
                sock.sendto(own.gps_global_origin_encode(int(home.lat_deg * 1e7), int(home.lon_deg * 1e7),
                                                         int(home.alt_m * 1000), 0).pack(own), dst)
            if k % 5 == 0:
                buf = b"".join(me[s].global_position_int_encode(ms, int(lat[i] * 1e7), int(lon[i] * 1e7),
                                                               int(alt[i] * 1000), 10000, 0, 0, 0, 0).pack(me[s])
                               for i, s in enumerate(sc.sysids) if s != 3)
                sock.sendto(buf, dst)
            if k % 10 == 0:
                for j, th in enumerate(sc.threats):
                    p, _ = th.state_at(k * 0.02, 0.02)
                    la, lo, al = ned_to_geodetic(p, home)
                    m = own.adsb_vehicle_encode(0xABC000 + j, int(la * 1e7), int(lo * 1e7), 0, int(al * 1000),
                                                0, 0, 0, th.name.encode(), 0, 1, 3, 0)
                    sock.sendto(m.pack(own), dst)
            p3 = pos[2]
            sent_at[ms] = time.perf_counter()
            sock.sendto(own.local_position_ned_encode(ms, p3[0], p3[1], p3[2], 0, 0, 0).pack(own), dst)
            k += 1
    finally:
        os.killpg(node.pid, 15)
        node.wait(10)
    skip = int(2.0 / 0.02)
    a = np.array(rtt[skip:]) * 1e6
    print(f"setpoints received: {len(rtt)} for {k} LOCAL_POSITION_NED sent")
    if len(a):
        print(f"round trip (loopback both ways): p50 {np.percentile(a, 50):.0f} us, p99 {np.percentile(a, 99):.0f} us, "
              f"max {a.max():.0f} us")
    run = read_run(log)
    timing = run.extra.get("/node/timing", [])
    if timing:
        last = timing[-1][1]
        print(f"in-node (datagram in -> setpoint out, last {min(4096, last['setpoints'])} ticks): "
              f"p50 {last.get('latency_p50_us', float('nan')):.0f} us, p99 {last.get('latency_p99_us', float('nan')):.0f} us, "
              f"max {last.get('latency_max_us', float('nan')):.0f} us; tick compute p50 "
              f"{last.get('compute_p50_us', float('nan')):.0f} us, p99 {last.get('compute_p99_us', float('nan')):.0f} us")
        print(f"not answered: superseded {last.get('superseded', 0)} (a newer state was already read), "
              f"stale_refused {last.get('stale_refused', 0)} (queued > 3 T before the node read it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

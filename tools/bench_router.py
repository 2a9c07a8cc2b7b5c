#!/usr/bin/env python3
"""CPU cost of tools/mavlink_router.py per datagram, on one vehicle's deployment configuration, and what that
means for N vehicles at the emulator's rates.

    python3 tools/bench_router.py [--n 9] [--seconds 20]

The router of vehicle 1 (fc, guidance, mesh_in, one mesh output per other vehicle, tools/deploy_config.py's
filters) routes, in process, the traffic one companion sees per second of flight: from its autopilot 50
LOCAL_POSITION_NED, 10 GLOBAL_POSITION_INT, 1 HEARTBEAT and 10 ATTITUDE; from its node 50 setpoints and 1
HEARTBEAT; from the mesh 11 datagrams of each other vehicle. The sockets are real (127.0.0.1, nobody reads the
destinations). CPU time is ``time.process_time``; the number quoted is the median of 5 repetitions.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import mavlink_router  # noqa: E402
from deploy_config import DeployPlan, Endpoint, router_conf  # noqa: E402
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--n", type=int, default=9, help="vehicles")
    ap.add_argument("--seconds", type=int, default=20, help="seconds of flight traffic per repetition")
    a = ap.parse_args(argv)
    plan = DeployPlan(sysid=1, fc_udp=Endpoint("127.0.0.1", 47001), node_port=47002,
                      mesh_in=Endpoint("127.0.0.1", 47003),
                      peers=tuple(Endpoint("127.0.0.1", 47100 + k) for k in range(2, a.n + 1)))
    router = mavlink_router.Router(mavlink_router.parse_conf(router_conf(plan)))
    fc, node, mesh_in = router.endpoints[0], router.endpoints[1], router.endpoints[2]
    fc_enc, node_enc = mavlink.MAVLink(None, 1, 1), mavlink.MAVLink(None, 1, 191)
    lpn = mavlink.MAVLink_local_position_ned_message(1000, 1, 2, -5, 0.1, 0.2, 0).pack(fc_enc)
    gpi = mavlink.MAVLink_global_position_int_message(1000, 473977420, 85455940, 493000, 5000, 1, 2, 0, 0).pack(fc_enc)
    hb = mavlink.MAVLink_heartbeat_message(2, 12, 157, 0, 4, 3).pack(fc_enc)
    att = mavlink.MAVLink_attitude_message(1000, 0.01, 0.02, 0.3, 0, 0, 0).pack(fc_enc)
    sp = mavlink.MAVLink_set_position_target_local_ned_message(1000, 1, 1, 1, 3527, 0, 0, 0, 1, 0.5, 0, 0, 0, 0, 0,
                                                                 0).pack(node_enc)
    nhb = mavlink.MAVLink_heartbeat_message(18, 8, 0, 0, 0, 3).pack(node_enc)
    neigh = [mavlink.MAVLink_global_position_int_message(1000, 473977420 + k, 85455940, 493000, 5000, 0, 0, 0, 0).pack(
        mavlink.MAVLink(None, k, 1)) for k in range(2, a.n + 1)]
    second = ([(fc, lpn)] * 50 + [(fc, gpi)] * 10 + [(fc, hb)] + [(fc, att)] * 10 + [(node, sp)] * 50 + [(node, nhb)]
              + [(mesh_in, g) for g in neigh for _ in range(11)])
    node.remote = ("127.0.0.1", 47002)
    mesh_in.remote = ("127.0.0.1", 47200)
    router.route(fc, hb, ("127.0.0.1", 47300))            # every endpoint has seen its systems
    router.route(node, nhb, ("127.0.0.1", 47002))
    for g in neigh:
        router.route(mesh_in, g, ("127.0.0.1", 47200))
    reps = []
    for _ in range(5):
        t0 = time.process_time()
        for _ in range(int(a.seconds)):
            for ep, data in second:
                router.route(ep, data, ("127.0.0.1", 47300) if ep is fc else node.remote if ep is node
                             else mesh_in.remote)
        reps.append(time.process_time() - t0)
    router.close()
    per_s = statistics.median(reps) / a.seconds
    per_dgram_us = per_s / len(second) * 1e6
    print(f"router of 1 of {a.n} vehicles: {len(second)} datagrams per second of flight, "
          f"{per_dgram_us:.1f} us CPU per datagram (median of 5), {per_s * 100:.2f} % of a core per router, "
          f"{per_s * a.n * 100:.1f} % of a core for {a.n} routers")
    return 0


if __name__ == "__main__":
    sys.exit(main())

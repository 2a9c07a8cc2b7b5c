#!/usr/bin/env python3
"""Swarm commands from a ground station: ``python3 tools/swarm.py hold|land|rtl|resume|formation NAME``.

hold, land, rtl and resume change every vehicle's flight mode at once: MAV_CMD_DO_SET_MODE to each autopilot it
hears (component 1), in the mode numbers of its own firmware, read from its HEARTBEAT:

| action | ArduCopter | PX4 |
|---|---|---|
| hold   | BRAKE (stops, then holds position) | AUTO.LOITER (Hold) |
| land   | LAND | AUTO.LAND |
| rtl    | RTL (each to its own home: no avoidance between them) | AUTO.RTL |
| resume | GUIDED | OFFBOARD |

The guidance nodes act on it as on a pilot's mode change: once the mode leaves GUIDED/OFFBOARD they stop
commanding and never change the mode back; ``resume`` hands control back to them. ``formation NAME`` is
tools/set_formation.py (the nodes' formation command). Every vehicle's COMMAND_ACK is collected (unanswered
commands are retried with ``confirmation`` + 1), then the modes the vehicles report.

It listens where a ground station does: by default ``udpin:127.0.0.1:14550``, where spawn_cluster's relay
(``--gcs-out``) and a companion's mavlink-router send the cluster's traffic.

Exit status: 0 every vehicle accepted and reports the mode; 1 a denial, no answer or a mode not reached;
2 bad arguments or no vehicle heard.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")

ACTIONS = ("hold", "land", "rtl", "resume")
ARDUPILOT, PX4 = 3, 12          # MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4
NOT_AUTOPILOTS = (6, 18)        # MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER


def mode_for(action: str, autopilot: int) -> tuple[int, int, str] | None:
    """(param2, param3, name) of DO_SET_MODE for ``action`` on this firmware; None if it has no such mode."""
    from pymavlink import mavutil

    if autopilot == ARDUPILOT:
        name = {"hold": "BRAKE", "land": "LAND", "rtl": "RTL", "resume": "GUIDED"}[action]
        number = {v: k for k, v in mavutil.mode_mapping_acm.items()}[name]
        return number, 0, name
    if autopilot == PX4:
        auto = mavutil.PX4_CUSTOM_MAIN_MODE_AUTO
        main, sub, name = {"hold": (auto, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER, "AUTO.LOITER"),
                           "land": (auto, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND, "AUTO.LAND"),
                           "rtl": (auto, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL, "AUTO.RTL"),
                           "resume": (mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0, "OFFBOARD")}[action]
        return main, sub, name
    return None


def reached(autopilot: int, custom_mode: int, want: tuple[int, int, str]) -> bool:
    """Whether a HEARTBEAT's custom_mode is the mode asked for (PX4 packs main mode << 16, sub mode << 24)."""
    if autopilot == PX4:
        main, sub = (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
        return main == want[0] and (want[1] == 0 or sub == want[1])
    return custom_mode == want[0]


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("action", choices=ACTIONS, help="or: formation NAME [set_formation.py options]")
    ap.add_argument("--connect", default="udpin:127.0.0.1:14550", help="where the cluster's traffic arrives")
    ap.add_argument("--sysid", default="all", help="'all' (every vehicle heard) or a list such as 1,2,5")
    ap.add_argument("--listen", type=float, default=2.0, help="seconds to hear the vehicles' HEARTBEATs first")
    ap.add_argument("--timeout", type=float, default=1.0, help="seconds to wait for each round of COMMAND_ACKs")
    ap.add_argument("--retries", type=int, default=3, help="retries after the first attempt")
    ap.add_argument("--verify", type=float, default=3.0, help="seconds to wait for the vehicles to report the mode")
    ap.add_argument("--source-system", type=int, default=255, help="our MAVLink sysid (a ground station)")
    return ap.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "formation":       # the nodes' formation command: tools/set_formation.py
        sys.path.insert(0, str(REPO / "tools"))
        import set_formation

        return set_formation.main(argv[1:])
    args = parse_args(argv)
    try:
        only = None if args.sysid == "all" else {int(s) for s in args.sysid.split(",")}
    except ValueError:
        print(f"swarm.py: --sysid {args.sysid!r}: give 'all' or sysids such as 1,2,5", file=sys.stderr)
        return 2
    from pymavlink import mavutil
    from pymavlink.dialects.v20 import ardupilotmega as m

    try:
        conn = mavutil.mavlink_connection(args.connect, source_system=args.source_system, source_component=190,
                                          dialect="ardupilotmega")
    except Exception as err:  # noqa: BLE001 - pymavlink raises anything for a bad connection string
        print(f"swarm.py: cannot open --connect {args.connect}: {err}", file=sys.stderr)
        return 2
    vehicles: dict[int, int] = {}    # sysid -> MAV_AUTOPILOT
    modes: dict[int, int] = {}       # sysid -> custom_mode last heard

    def pump(seconds: float, on_ack=None) -> None:
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            msg = conn.recv_match(blocking=True, timeout=max(0.01, t_end - time.monotonic()))
            if msg is None:
                continue
            src = msg.get_srcSystem()
            if msg.get_type() == "HEARTBEAT" and msg.get_srcComponent() == 1 and msg.type not in NOT_AUTOPILOTS:
                if only is None or src in only:
                    vehicles[src] = msg.autopilot
                    modes[src] = msg.custom_mode
            elif msg.get_type() == "COMMAND_ACK" and on_ack is not None:
                on_ack(src, msg)

    pump(args.listen)
    if not vehicles:
        print(f"swarm.py: no vehicle heard on {args.connect} within {args.listen:g} s "
              f"(is the cluster forwarding to it? spawn_cluster --gcs-out)", file=sys.stderr)
        return 2
    want = {s: mode_for(args.action, ap) for s, ap in vehicles.items()}
    results: dict[int, int] = {}
    for s in [s for s, w in want.items() if w is None]:
        print(f"sysid {s}: autopilot {vehicles[s]} has no mode table here; skipped")
    targets = sorted(s for s, w in want.items() if w is not None)

    def on_ack(src: int, ack) -> None:
        if ack.command == m.MAV_CMD_DO_SET_MODE and src in targets:
            results.setdefault(src, ack.result)

    for confirmation in range(args.retries + 1):
        pending = [s for s in targets if s not in results]
        if not pending:
            break
        for s in pending:     # every vehicle at once, then the answers
            p2, p3, _ = want[s]
            conn.mav.command_long_send(s, 1, m.MAV_CMD_DO_SET_MODE, confirmation,
                                       m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, p2, p3, 0, 0, 0, 0)
        pump(args.timeout, on_ack)
    accepted = [s for s in targets if results.get(s) == m.MAV_RESULT_ACCEPTED]
    t_end = time.monotonic() + args.verify
    while time.monotonic() < t_end and not all(reached(vehicles[s], modes.get(s, -1), want[s]) for s in accepted):
        pump(0.2)
    ok = bool(targets) and len(accepted) == len(targets)
    silent = []
    for s in targets:
        r = results.get(s)
        name = want[s][2]
        if r is None:
            silent.append(s)
            print(f"sysid {s}: no answer to {name}")
            continue
        if r != m.MAV_RESULT_ACCEPTED:
            label = m.enums["MAV_RESULT"][r].name if r in m.enums["MAV_RESULT"] else str(r)
            print(f"sysid {s}: {name} refused ({label})")
            continue
        now = reached(vehicles[s], modes.get(s, -1), want[s])
        ok &= now
        print(f"sysid {s}: {name} accepted; {'now in ' + name if now else 'mode not reported yet'}")
    print(f"swarm.py: {args.action}: {len(accepted)}/{len(targets)} accepted"
          + (f"; no answer from sysid {silent}" if silent else ""))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())

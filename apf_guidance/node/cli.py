"""``apf-guidance``: run the guidance node for one vehicle, or for many in one process.

Exit status: 0 after a clean stop (SIGINT/SIGTERM or ``--duration``), 2 on a bad command line or config.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import logging
import signal
import sys
import time
from pathlib import Path

from ..frames import GeoOrigin
from ..scenario import ScenarioError, load_scenario
from .config import GuidanceSection, NodeSettings, load_guidance
from .flavours import flavour_names
from .link import open_link
from .node import GuidanceNode, TickBatcher
from .systemd import SystemdNotifier
from .world import SwarmFrame, Traffic

DEFAULT_CONFIG = "configs/formation_change.yaml"


def parse_sysids(text: str) -> list[int]:
    """``3``, ``1-100`` or ``1,2,7-9``; each 1..250."""
    out: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if "-" in part:
            a, b = part.split("-", 1)
            lo, hi = int(a), int(b)
            if lo > hi:
                raise ValueError(f"range {part!r} runs backwards")
            out.extend(range(lo, hi + 1))
        elif part:
            out.append(int(part))
    if not out or any(not 1 <= s <= 250 for s in out) or len(set(out)) != len(out):
        raise ValueError(f"{text!r}: give distinct sysids 1..250, e.g. 3 or 1-100")
    return out


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="apf-guidance",
        description="APF guidance node: reads the vehicle's LOCAL_POSITION_NED, neighbours "
                    "(GLOBAL_POSITION_INT) and threats (ADSB_VEHICLE) over MAVLink 2 and streams "
                    "setpoints (SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED; the APF's velocity by default, "
                    "guidance.setpoint in the config). "
                    "Positions are local NED metres (z down).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--sysid", required=True,
                    help="MAVLink system id of the vehicle to guide (1..250); a range such as 1-100 or a "
                         "list 1,2,5 runs one node per sysid in this one process")
    ap.add_argument("--udp", type=int, default=None, metavar="PORT",
                    help="UDP port to listen on for the vehicle (default: BASE_PORT + sysid, e.g. 14553 for "
                         "sysid 3); replies go to the address the vehicle sends from")
    ap.add_argument("--base-port", type=int, default=14550, metavar="P",
                    help="with no --udp: each node listens on P + sysid")
    ap.add_argument("--udp-host", default="127.0.0.1",
                    help="address to bind the UDP socket to (0.0.0.0 for a vehicle on another machine)")
    ap.add_argument("--connect", default=None, metavar="URL",
                    help="any pymavlink connection string instead of --udp, e.g. /dev/ttyACM0 (with --baud), "
                         "tcp:127.0.0.1:5760, udpin:0.0.0.0:14540, udpout:192.168.1.10:14550 "
                         "(single sysid only)")
    ap.add_argument("--baud", type=int, default=57600, help="serial baud rate for --connect DEVICE (bit/s)")
    ap.add_argument("--config", default=DEFAULT_CONFIG, metavar="FILE",
                    help="scenario YAML: params (gains, T, limits), formations and schedule, obstacles, "
                         "geofence, home, and the node's 'guidance:' section")
    ap.add_argument("--log", default=None, metavar="PATH",
                    help="write the node's MCAP log here; with several sysids a folder "
                         "(node_<sysid>.mcap each) or a name containing {sysid}; {utc} becomes the start time")
    ap.add_argument("--arm", action="store_true",
                    help="allow the node to arm, change mode and take off (without it the node waits for a pilot "
                         "or ground station to select OFFBOARD/GUIDED and never arms)")
    ap.add_argument("--takeoff-alt", type=float, default=None, metavar="M",
                    help="take-off altitude above the origin in metres (default: the scenario's start altitude, "
                         "-start_down)")
    ap.add_argument("--flavor", choices=("auto", *flavour_names()), default="auto",
                    help="autopilot flavour; auto reads the autopilot field of the vehicle's HEARTBEAT")
    ap.add_argument("--telemetry-timeout", type=float, default=None, metavar="S",
                    help="stop commanding when LOCAL_POSITION_NED is older than this, in autopilot seconds "
                         "(default: the config's guidance.telemetry_timeout_s, 0.5)")
    ap.add_argument("--compid", type=int, default=191,
                    help="the node's own MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    ap.add_argument("--no-statustext", action="store_true", help="do not send STATUSTEXT reports")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stop cleanly after this many wall-clock seconds (default: run until SIGINT/SIGTERM)")
    ap.add_argument("-v", "--verbose", action="count", default=0, help="more log output on stderr (-vv: debug)")
    return ap


def _resolve_config(path: str) -> Path:
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    repo = Path(__file__).resolve().parents[2] / path
    return repo if repo.exists() else p


def _log_path(arg: str | None, sysid: int, many: bool, utc: str | None = None) -> Path | None:
    """``--log``: a file, a folder (node_<sysid>.mcap), or a name with ``{sysid}`` and/or ``{utc}`` (the start
    time, e.g. 20261216T210000Z: a service restarted after a crash keeps the crashed run's log)."""
    if arg is None:
        return None
    if "{utc}" in arg:
        arg = arg.replace("{utc}", utc or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
    if "{sysid}" in arg:
        p = Path(arg.replace("{sysid}", str(sysid)))
        p.parent.mkdir(parents=True, exist_ok=True)
        return p
    p = Path(arg)
    if many or p.is_dir() or arg.endswith("/"):
        p.mkdir(parents=True, exist_ok=True)
        return p / f"node_{sysid}.mcap"
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


async def run_nodes(args: argparse.Namespace, sysids: list[int], scenario, cfg: GuidanceSection) -> None:
    from ..logging_mcap import RunLogWriter

    many = len(sysids) > 1
    started_utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    home = GeoOrigin(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_msl_m)
    shared = None
    if many:
        shared = Traffic(SwarmFrame(home), cfg.neighbour_timeout_s, cfg.threat_timeout_s,
                         {th.name: th.radius_m for th in scenario.threats}, cfg.threat_radius_m)
    nodes: list[GuidanceNode] = []
    writers = []
    batcher = TickBatcher(defer=many)   # many nodes: the ticks due together run as one vectorised call
    try:
        for k, sid in enumerate(sysids):
            if args.connect:
                url = args.connect
            else:
                port = args.udp if args.udp is not None else args.base_port + sid
                url = f"udpserver:{args.udp_host}:{port}"
            settings = NodeSettings(sysid=sid, connect=url, baud=args.baud, compid=args.compid, arm=args.arm,
                                    takeoff_alt_m=args.takeoff_alt, flavor=args.flavor,
                                    log_path=None, statustext=not args.no_statustext)
            lp = _log_path(args.log, sid, many, started_utc)
            writer = None
            if lp is not None:
                # the 3D scene at 2 Hz: a node's log is mostly for plots; the emulator's truth log has the
                # cluster's scene (at 10 Hz it was a third of the logging cost of the 100-node process)
                writer = RunLogWriter(lp, f"node:{sid}", {"sysid": sid, "connect": url, "arm": args.arm,
                                                          "config": str(scenario.source)}, scene_period_s=0.5)
                writer.scenario(scenario)
                writers.append(writer)
            link = open_link(sid, args.compid, url, args.baud)
            if many and k > 0 and hasattr(link, "skip_ids"):
                # only node 0 (and node 1 for node 0's vehicle) decodes the swarm traffic
                link.skip_ids = frozenset({33, 246})
                link.keep_src = frozenset(sysids[:1]) if k == 1 else frozenset()
            # one shared picture of the swarm: node 0 feeds it with everything it hears, node 1 adds
            # node 0's own vehicle (which node 0 never hears as a neighbour)
            nodes.append(GuidanceNode(settings, scenario, cfg, link, traffic=shared, traffic_owner=(k == 0),
                                      traffic_sources=frozenset(sysids[:1]) if k == 1 else frozenset(),
                                      log_writer=writer, batcher=batcher))
        for n in nodes:
            await n.start()
        # the start-up objects (modules, configs, dialect tables) will live as long as the process: keep
        # them out of the garbage collector's scans, so that a collection during a tick stays short
        gc.collect()
        gc.freeze()
        logging.getLogger("apf_guidance.node").info("%d node(s) running: sysid %s", len(nodes),
                                                    args.sysid)
        # under systemd (configs/deploy/apf-guidance@.service): started, and alive while this loop runs
        systemd = SystemdNotifier()
        systemd.ready(f"guiding sysid {args.sysid}")
        watchdog = asyncio.create_task(systemd.keep_alive())
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                loop.add_signal_handler(sig, stop.set)
        if args.duration is not None:
            loop.call_later(args.duration, stop.set)
        pending = {t for n in nodes for t in n._tasks}
        waiter = asyncio.create_task(stop.wait())
        pending.add(waiter)
        while not stop.is_set():
            # a task that ends normally (e.g. the take-off sequence after a pilot took over) is fine;
            # one that raised is logged and its node keeps running what it still can
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is not waiter and not t.cancelled() and t.exception() is not None:
                    logging.getLogger("apf_guidance.node").error("node task failed: %r", t.exception())
        waiter.cancel()
        watchdog.cancel()
        systemd.stopping()
    finally:
        for n in nodes:
            await n.close()
        for w in writers:
            with contextlib.suppress(Exception):
                w.close()


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    logging.basicConfig(level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        sysids = parse_sysids(args.sysid)
    except ValueError as err:
        ap.error(f"--sysid {err}")
    if len(sysids) > 1 and (args.connect or args.udp is not None):
        ap.error("--connect and --udp take one sysid; with a range each node listens on --base-port + sysid")
    try:
        scenario = load_scenario(_resolve_config(args.config))
        if args.telemetry_timeout is not None:
            scenario.guidance["telemetry_timeout_s"] = args.telemetry_timeout
        cfg = load_guidance(scenario)
        for s in sysids:
            scenario.index_of(s)
    except (ScenarioError, KeyError) as err:
        print(f"apf-guidance: {err}".replace('"', ""), file=sys.stderr)
        return 2
    try:
        asyncio.run(run_nodes(args, sysids, scenario, cfg))
    except KeyboardInterrupt:
        pass
    except OSError as err:
        print(f"apf-guidance: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

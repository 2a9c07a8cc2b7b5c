"""``apf-guidance``: run the guidance node for one vehicle, or for many in one process.

Talkative by default: the node says what it waits for (no HEARTBEAT from its autopilot, and which
sysids it hears instead) and prints its state changes (in control, pilot took over, refusals) without
``-v``. Every bad input (port, address, connection string, log path, config) is one line naming the
value and the fix, exit status 2, no traceback. Only the standard library is imported before the
arguments are parsed, so ``--help`` and argument errors are fast.

Exit status: 0 after a clean stop (SIGINT/SIGTERM or ``--duration``), 1 no HEARTBEAT within
``--connect-timeout``, 2 a bad command line, config, port, address or log path.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import math
import os
import signal
import sys
import time
from pathlib import Path

from ..version import VersionAction
from .startup import (  # noqa: F401 - re-exported: the CLI's messages, tested through it
    HEARTBEAT_FIRST_WARN_S,
    HEARTBEAT_REPEAT_S,
    STATE_KINDS,
    HeartbeatWatch,
    _ranges,
    describe_os_error,
    heard_autopilots,
    setup_logging,
    waiting_message,
    watch_heartbeats,
)

DEFAULT_CONFIG = "configs/formation_change.yaml"
LOG = logging.getLogger("apf_guidance.node")
# pymavlink connection-string schemes (mavutil.mavlink_connection) that take HOST:PORT
URL_SCHEMES = ("tcp", "tcpin", "udp", "udpin", "udpout", "udpbcast")
URL_EXAMPLES = "e.g. udpin:0.0.0.0:14540, tcp:127.0.0.1:5760 or /dev/ttyACM0"
# the node's event kinds (GuidanceNode.report) printed at the default log level: its state changes


class StartError(Exception):
    """A resource the node cannot use (port taken, address not on this machine, log path): one line."""


def parse_sysids(text: str) -> list[int]:
    """``3``, ``1-100`` or ``1,2,7-9``; each 1..250."""
    out: list[int] = []
    try:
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
    except ValueError as err:
        if "backwards" in str(err):
            raise
        out = []
    if not out or any(not 1 <= s <= 250 for s in out) or len(set(out)) != len(out):
        raise ValueError(f"{text!r}: give distinct sysids 1..250, e.g. 3 or 1-100")
    return out


def port_number(text: str) -> int:
    """An argparse type: a UDP/TCP port 1..65535."""
    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number; give 1..65535") from None
    if not 1 <= port <= 65535:
        raise argparse.ArgumentTypeError(f"{port} is not a port number; give 1..65535")
    return port


def rate_hz(text: str) -> float:
    """An argparse type: a rate in Hz, >= 0 (0: off)."""
    try:
        hz = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a rate; give a number of Hz >= 0 (0: off)") from None
    if not 0 <= hz < float("inf"):
        raise argparse.ArgumentTypeError(f"{text!r} is not a rate; give a number of Hz >= 0 (0: off)")
    return hz


def check_connect(url: str) -> str:
    """``url`` if pymavlink can open it as given, else ValueError naming what is wrong and a fix.

    Accepted: SCHEME:HOST:PORT for the schemes in URL_SCHEMES, HOST:PORT (pymavlink: UDP, listening),
    or a serial device that exists (/dev/ttyACM0, COM3)."""
    if "://" in url:
        raise ValueError(f"{url!r} is not a pymavlink connection string ({URL_EXAMPLES})")
    scheme, sep, rest = url.partition(":")
    if sep and scheme.lower() in URL_SCHEMES:
        host, sep2, port = rest.rpartition(":")
        if not sep2 or not host:
            raise ValueError(f"{url!r}: give {scheme}:HOST:PORT, e.g. {scheme}:127.0.0.1:14550")
        _check_port_text(url, port)
        return url
    if sep:
        if rest.isdigit() and scheme and "/" not in scheme:     # HOST:PORT, which pymavlink reads as UDP
            _check_port_text(url, rest)
            return url
        raise ValueError(f"{url!r}: unknown scheme {scheme!r}; use one of {', '.join(URL_SCHEMES)} "
                         f"({URL_EXAMPLES})")
    if not os.path.exists(url):
        raise ValueError(f"{url!r}: no such serial device; connect the autopilot, check the device name "
                         f"(ls /dev/tty*) or give a network link ({URL_EXAMPLES})")
    return url


def _check_port_text(url: str, port: str) -> None:
    if not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{url!r}: {port!r} is not a port number; give 1..65535")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="apf-guidance",
        description="APF guidance node: reads the vehicle's LOCAL_POSITION_NED, neighbours "
                    "(GLOBAL_POSITION_INT) and threats (ADSB_VEHICLE) over MAVLink 2 and streams "
                    "setpoints (SET_POSITION_TARGET_LOCAL_NED, MAV_FRAME_LOCAL_NED; the APF's velocity by default, "
                    "guidance.setpoint in the config). "
                    "Positions are local NED metres (z down).",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--version", action=VersionAction)
    ap.add_argument("--sysid", required=True,
                    help="MAVLink system id of the vehicle to guide (1..250); a range such as 1-100 or a "
                         "list 1,2,5 runs one node per sysid in this one process")
    ap.add_argument("--udp", type=port_number, default=None, metavar="PORT",
                    help="UDP port to listen on for the vehicle (default: BASE_PORT + sysid, e.g. 14553 for "
                         "sysid 3); replies go to the address the vehicle sends from")
    ap.add_argument("--base-port", type=port_number, default=14550, metavar="P",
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
    ap.add_argument("--flavor", default="auto", metavar="NAME",
                    help="autopilot flavour: auto (read from the autopilot field of the vehicle's HEARTBEAT), px4, "
                         "ardupilot (checked against apf_guidance.node.flavours after parsing: --help stays fast)")
    ap.add_argument("--telemetry-timeout", type=float, default=None, metavar="S",
                    help="stop commanding when LOCAL_POSITION_NED is older than this, in autopilot seconds "
                         "(default: the config's guidance.telemetry_timeout_s, 0.5)")
    ap.add_argument("--connect-timeout", type=float, default=None, metavar="S",
                    help="exit with status 1 if no HEARTBEAT from the autopilot arrives within S wall-clock "
                         f"seconds (default: keep waiting, saying so after {HEARTBEAT_FIRST_WARN_S:g} s and every "
                         f"{HEARTBEAT_REPEAT_S:g} s)")
    ap.add_argument("--compid", type=int, default=191,
                    help="the node's own MAVLink component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER)")
    ap.add_argument("--no-statustext", action="store_true", help="do not send STATUSTEXT reports")
    ap.add_argument("--signing-key", default=None, metavar="FILE",
                    help="MAVLink 2 signing key file: 32 bytes, 64 hex digits, or a passphrase (key = SHA-256 of "
                         "it, as MAVProxy's 'signing setup'). The node then signs everything it sends and refuses "
                         "unsigned or wrongly signed messages. None: the config's guidance.signing_key_file, "
                         "if any, else no signing")
    ap.add_argument("--signing-state", default=None, metavar="FILE",
                    help="with a key: keep the last signing timestamp in FILE and start 20 s past it (as ArduPilot "
                         "keeps its own), so a node restarted with its clock behind is not refused as a replay; "
                         "several sysids: {sysid} in the name, else FILE.<sysid> each. None: the clock only")
    ap.add_argument("--debug-vectors", type=rate_hz, default=5.0, metavar="HZ",
                    help="send the command's attraction, repulsion and safety parts (DEBUG_VECT APF_ATT, APF_REP, "
                         "APF_SAF, NED m/s^2) with the setpoints, at most HZ per second (default 5; 0: off); the "
                         "live view draws them as arrows")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stop cleanly after this many wall-clock seconds (default: run until SIGINT/SIGTERM)")
    ap.add_argument("-v", "--verbose", action="count", default=0,
                    help="more log output on stderr (default: warnings and state changes; -v: every event; "
                         "-vv: debug)")
    return ap


def _resolve_config(path: str) -> Path:
    p = Path(path)
    if p.exists() or p.is_absolute():
        return p
    repo = Path(__file__).resolve().parents[2] / path
    return repo if repo.exists() else p


def _config_key_file(scenario, cfg) -> str | None:
    """``guidance.signing_key_file`` of the config, relative to the config file's folder."""
    name = getattr(cfg, "signing_key_file", None)
    if name is None:
        return None
    p = Path(name)
    src = str(scenario.source)
    return str(p if p.is_absolute() or src.startswith("<") else Path(src).parent / p)


def _link_signing(args: argparse.Namespace, sysid: int, many: bool):
    """One node's link signing from ``args.signing_key_bytes`` (loaded once in main), or None."""
    key = getattr(args, "signing_key_bytes", None)
    if key is None:
        return None
    from .signing import LinkSigning

    state = args.signing_state
    if state is not None and "{sysid}" in state:
        state = state.replace("{sysid}", str(sysid))
    elif state is not None and many:
        state = f"{state}.{sysid}"
    return LinkSigning(key, state_file=state)


def _log_path(arg: str | None, sysid: int, many: bool, utc: str | None = None) -> Path | None:
    """``--log``: a file, a folder (node_<sysid>.mcap), or a name with ``{sysid}`` and/or ``{utc}`` (the start
    time, e.g. 20261216T210000Z: a service restarted after a crash keeps the crashed run's log)."""
    if arg is None:
        return None
    if "{utc}" in arg:
        arg = arg.replace("{utc}", utc or time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()))
    if "{sysid}" in arg:
        p = Path(arg.replace("{sysid}", str(sysid)))
    else:
        p = Path(arg)
        if many or p.is_dir() or arg.endswith("/"):
            p = p / f"node_{sysid}.mcap"
    try:
        p.parent.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise StartError(f"--log {arg}: cannot create the folder {p.parent} ({err.strerror or err}); "
                         "give a --log path in a writable folder") from None
    return p


async def run_nodes(args: argparse.Namespace, sysids: list[int], scenario, cfg) -> bool:
    """Run the nodes until SIGINT/SIGTERM or ``--duration``; False if ``--connect-timeout`` expired."""
    import asyncio
    import gc

    import numpy as np

    from ..logging_mcap import RunLogWriter
    from .config import NodeSettings
    from .link import open_link
    from .mission import takeoff_slots
    from .node import GuidanceNode, TickBatcher
    from .systemd import SystemdNotifier
    from .tick import goals_navigation, node_goals
    from .world import SwarmFrame, Traffic, swarm_roles

    many = len(sysids) > 1
    started_utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    home = scenario.home
    roles = swarm_roles(sysids)
    shared = None
    if many:
        shared = Traffic(SwarmFrame(home), cfg.neighbour_timeout_s, cfg.threat_timeout_s,
                         {th.name: th.radius_m for th in scenario.threats}, cfg.threat_radius_m,
                         frozenset(scenario.sysids))
    nodes: list[GuidanceNode] = []
    watches: list[HeartbeatWatch] = []
    places: list[tuple[str, str]] = []   # per node: where it listens, and the flag that sets it
    writers = []
    # many nodes: the ticks due together run as one vectorised call, batches at least T/2 apart
    batcher = TickBatcher(defer=many, min_interval_s=0.5 * scenario.params.dt_s if many else 0.0)
    # many nodes: one geodesic field of all their goals, each goal solved once (a node alone builds its own)
    navigation = None
    if many:
        takeoff = takeoff_slots(scenario, args.takeoff_alt)
        rows = [scenario.index_of(sid) for sid in sysids]
        navigation = goals_navigation(scenario.params, scenario,
                                      np.vstack([node_goals(scenario, i, takeoff[i]) for i in rows]))
    try:
        for k, sid in enumerate(sysids):
            if args.connect:
                url, where, flag = args.connect, args.connect, "--connect URL"
            else:
                port = args.udp if args.udp is not None else args.base_port + sid
                url = f"udpserver:{args.udp_host}:{port}"
                where = f"udp {args.udp_host}:{port}"
                flag = "--udp PORT" if args.udp is not None else "--base-port"
            settings = NodeSettings(sysid=sid, connect=url, baud=args.baud, compid=args.compid, arm=args.arm,
                                    takeoff_alt_m=args.takeoff_alt, flavor=args.flavor,
                                    log_path=None, statustext=not args.no_statustext,
                                    debug_vect_hz=args.debug_vectors)
            lp = _log_path(args.log, sid, many, started_utc)
            writer = None
            if lp is not None:
                # the 3D scene at 2 Hz: a node's log is mostly for plots; the emulator's truth log has the
                # cluster's scene (at 10 Hz it was a third of the logging cost of the 100-node process), so
                # the many-node process writes each vehicle's scene once, at the start (then it was 4 % of it)
                try:
                    writer = RunLogWriter(lp, f"node:{sid}", {"sysid": sid, "connect": url, "arm": args.arm,
                                                              "config": str(scenario.source)},
                                          scene_period_s=math.inf if many else 0.5)
                except OSError as err:
                    raise StartError(f"--log {args.log}: cannot write {lp} ({err.strerror or err}); "
                                     "give a --log path in a writable folder") from None
                writer.scenario(scenario)
                writers.append(writer)
            link = open_link(sid, args.compid, url, args.baud, _link_signing(args, sid, many))
            # one shared picture of the swarm: node 0 feeds it with everything it hears, node 1 adds
            # node 0's own vehicle (which node 0 never hears as a neighbour); the others' links skip it
            role, skip_ids, keep_src = roles[k]
            if skip_ids and hasattr(link, "skip_ids"):
                link.skip_ids, link.keep_src = skip_ids, keep_src
            node = GuidanceNode(settings, scenario, cfg, link, traffic=shared, traffic_owner=role.owner,
                                traffic_sources=role.sources, log_writer=writer, batcher=batcher,
                                shared_navigation=navigation)
            nodes.append(node)
            watches.append(HeartbeatWatch(node, where))
            places.append((where, flag))
        for n, (where, flag) in zip(nodes, places, strict=True):
            try:
                await n.start()
            except OSError as err:
                raise StartError(describe_os_error(err, where, flag)) from None
        # the start-up objects (modules, configs, dialect tables) will live as long as the process: keep
        # them out of the garbage collector's scans, so that a collection during a tick stays short
        gc.collect()
        gc.freeze()
        LOG.info("%d node(s) running: sysid %s", len(nodes), args.sysid)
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
        watcher = asyncio.create_task(watch_heartbeats(watches, stop, args.connect_timeout))
        pending = {t for n in nodes for t in n._tasks}
        waiter = asyncio.create_task(stop.wait())
        pending.add(waiter)
        while not stop.is_set():
            # a task that ends normally (e.g. the take-off sequence after a pilot took over) is fine;
            # one that raised is logged and its node keeps running what it still can
            done, pending = await asyncio.wait(pending, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t is not waiter and not t.cancelled() and t.exception() is not None:
                    LOG.error("node task failed: %r", t.exception())
        waiter.cancel()
        watchdog.cancel()
        systemd.stopping()
        connected = not watcher.done() or watcher.result()
        watcher.cancel()
        return connected
    finally:
        for n in nodes:         # every vehicle brakes before any node's slower close (logs, stats)
            n.brake_to_hover()
        for n in nodes:
            await n.close()
        for w in writers:
            with contextlib.suppress(Exception):
                w.close()


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        sysids = parse_sysids(args.sysid)
    except ValueError as err:
        ap.error(f"--sysid {err}")
    if len(sysids) > 1 and (args.connect or args.udp is not None):
        ap.error("--connect and --udp take one sysid; with a range each node listens on --base-port + sysid")
    if args.connect is not None:
        try:
            check_connect(args.connect)
        except ValueError as err:
            ap.error(f"argument --connect: {err}")
    elif args.udp is None and args.base_port + max(sysids) > 65535:
        ap.error(f"argument --base-port: {args.base_port} + sysid {max(sysids)} is above 65535; "
                 f"give at most {65535 - max(sysids)}")
    from .flavours import flavour_names

    if args.flavor not in ("auto", *flavour_names()):
        ap.error(f"argument --flavor: {args.flavor!r}; give one of auto, {', '.join(flavour_names())}")
    if args.connect_timeout is not None and not args.connect_timeout > 0:
        ap.error(f"argument --connect-timeout: {args.connect_timeout:g}; give a positive number of seconds")
    setup_logging(args.verbose)
    import asyncio

    from ..scenario import ScenarioError, load_scenario
    from .config import load_guidance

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
    key_file = args.signing_key or _config_key_file(scenario, cfg)
    args.signing_key_bytes = None
    if key_file is not None:
        from .signing import SigningKeyError, load_signing_key

        try:
            args.signing_key_bytes = load_signing_key(key_file)
        except SigningKeyError as err:
            print(f"apf-guidance: {err}", file=sys.stderr)
            return 2
    elif args.signing_state is not None:
        ap.error("--signing-state needs a signing key (--signing-key FILE or guidance.signing_key_file)")
    try:
        connected = asyncio.run(run_nodes(args, sysids, scenario, cfg))
    except KeyboardInterrupt:
        return 0
    except StartError as err:
        print(f"apf-guidance: {err}", file=sys.stderr)
        return 2
    except OSError as err:
        print(f"apf-guidance: {err.strerror or err} ({args.connect or 'udp'}); check --connect / --udp",
              file=sys.stderr)
        return 2
    return 0 if connected else 1


if __name__ == "__main__":
    sys.exit(main())

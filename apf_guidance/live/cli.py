"""``python3 -m apf_guidance.live``: the live 3-D view of a cluster, for Foxglove.

Listens to MAVLink like a ground station, keeps a :class:`~.picture.LivePicture`, and every
``1/--rate`` seconds publishes it on the Foxglove WebSocket server (:mod:`.server`). It knows the
swarm only through MAVLink and the scenario YAML (slots, obstacles, geofence, home), so it works the
same against the emulator and real vehicles.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import signal
import sys
import time
from collections.abc import Sequence

DEFAULT_PORT = 8765
HEARTBEAT_PERIOD_S = 1.0   # the view's own GCS HEARTBEAT, as any ground station sends it
LAYOUT = "configs/foxglove/cluster_layout.json"


def build_parser(prog: str = "python3 -m apf_guidance.live") -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", required=True, help="the cluster's scenario YAML (home, slots, obstacles, geofence)")
    p.add_argument("--connect", default="udpin:127.0.0.1:14550",
                   help="MAVLink: udpin:HOST:PORT (port 0: the OS picks) or a pymavlink connection string")
    p.add_argument("--baud", type=int, default=57600, help="serial baud rate")
    p.add_argument("--host", default="127.0.0.1", help="WebSocket server address")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="WebSocket server port (0: the OS picks)")
    p.add_argument("--rate", type=float, default=10.0, help="scene updates per second")
    p.add_argument("--trail-s", type=float, default=30.0, help="trail length in seconds")
    p.add_argument("--stale-s", type=float, default=3.0, help="forget a vehicle, threat or arrow after this silence")
    p.add_argument("--arrow-scale", type=float, default=0.5, help="arrow length, metres per m/s^2")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds (default: run until signalled)")
    return p


class _Stats:
    def __init__(self) -> None:
        self.frames = 0
        self.build_s = 0.0
        self.build_max_s = 0.0
        self.logs = 0

    def add(self, dt: float) -> None:
        self.frames += 1
        self.build_s += dt
        self.build_max_s = max(self.build_max_s, dt)


async def run(args: argparse.Namespace) -> int:
    from ..scenario import ScenarioError, load_scenario
    from . import scene
    from .link import open_listener
    from .messages import GPI_INTERVAL_US, MAV_CMD_SET_MESSAGE_INTERVAL, MSG_GPI, Reader, Status
    from .picture import LivePicture
    from .server import LiveServer

    try:
        scenario = load_scenario(args.scenario)
    except (ScenarioError, OSError) as err:
        print(f"live: {err}", file=sys.stderr)
        return 2
    try:
        listener = open_listener(args.connect, args.baud)
    except ValueError as err:
        print(f"live: {err}", file=sys.stderr)
        return 2
    picture = LivePicture(scenario, stale_s=args.stale_s, trail_s=args.trail_s)
    reader = Reader(picture)
    try:
        server = LiveServer(args.host, args.port)
    except Exception as err:   # foxglove-sdk raises its own error type for a taken or bad address
        print(f"live: cannot serve WebSocket on {args.host}:{args.port}: {err}", file=sys.stderr)
        return 2
    stats = _Stats()

    def on_message(m) -> None:
        res = reader.apply(m, time.monotonic())
        if isinstance(res, Status):
            server.log("/log", scene.status_log(time.time_ns(), res.sysid, res.compid, res.severity, res.text),
                       time.time_ns())
            stats.logs += 1
        elif res is not None:
            listener.send(listener.mav.command_long_encode(res, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0, MSG_GPI,
                                                           GPI_INTERVAL_US, 0, 0, 0, 0, 0), res)

    try:
        await listener.start(on_message)
    except Exception as err:   # OSError for a socket; pymavlink raises what its transports raise
        server.stop()
        why = err.strerror if isinstance(err, OSError) and err.strerror else err
        print(f"live: cannot open MAVLink connection {args.connect}: {why}", file=sys.stderr)
        return 2
    addr = listener.address
    where = f"udp {addr[0]}:{addr[1]}" if isinstance(addr, tuple) else addr
    print(f"live: MAVLink from {where}", flush=True)
    print(f"live: Foxglove WebSocket at {server.url} (Foxglove: Open connection > Foxglove WebSocket; "
          f"layout {LAYOUT})", flush=True)

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError):
            loop.add_signal_handler(sig, stop.set)
    diameter = float(scenario.params.body_size_m)
    period = 1.0 / max(args.rate, 0.1)
    static_period_s = 5.0
    last_static = -1e18
    last_trails = -1e18
    last_heartbeat = -1e18
    t_end = None if args.duration is None else time.monotonic() + args.duration
    try:
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            now = time.monotonic()
            t_ns = time.time_ns()
            t0 = time.perf_counter()
            if server.subs.new.is_set() or now - last_static >= static_period_s:
                server.subs.new.clear()
                last_static = now
                server.log("/tf", scene.tf(t_ns), t_ns)
                server.log("/scene/scenario", scene.static_scene(scenario, t_ns), t_ns)
            if now - last_heartbeat >= HEARTBEAT_PERIOD_S:
                last_heartbeat = now
                listener.heartbeat()
            frame = picture.frame(now)
            server.log("/scene/vehicles", scene.vehicles_scene(frame, t_ns, diameter), t_ns)
            server.log("/scene/formation", scene.formation_scene(frame, t_ns), t_ns)
            server.log("/scene/forces", scene.arrows_scene(frame, t_ns, args.arrow_scale), t_ns)
            server.log("/scene/threats", scene.threats_scene(frame, t_ns), t_ns)
            if now - last_trails >= picture.trail_period_s or frame.gone_vehicles:
                last_trails = now
                server.log("/scene/trails", scene.trails_scene(frame, t_ns), t_ns)
            stats.add(time.perf_counter() - t0)
            with contextlib.suppress(asyncio.TimeoutError):
                await asyncio.wait_for(stop.wait(), max(0.0, period - (time.monotonic() - now)))
    finally:
        listener.close()
        server.stop()
    mean_ms = 1e3 * stats.build_s / max(stats.frames, 1)
    dropped = ", ".join(f"{k} {v}" for k, v in sorted(picture.dropped.items())) or "none"
    print(f"live: {stats.frames} frames, build+publish mean {mean_ms:.2f} ms, max {1e3 * stats.build_max_s:.2f} ms; "
          f"{server.bytes_sent / 1e6:.1f} MB published; MAVLink {listener.rx_messages} messages read, "
          f"{listener.rx_bad} bad, {reader.asked_total} position requests, {stats.logs} STATUSTEXT; dropped: {dropped}", flush=True)
    return 0


def main(argv: Sequence[str] | None = None, prog: str = "python3 -m apf_guidance.live") -> int:
    args = build_parser(prog).parse_args(argv)
    try:
        return asyncio.run(run(args))
    except KeyboardInterrupt:
        return 0


if __name__ == "__main__":
    sys.exit(main())

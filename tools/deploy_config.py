#!/usr/bin/env python3
"""Write one companion computer's deployment: a mavlink-router configuration and the node's systemd environment.

    python3 tools/deploy_config.py --sysid 3 --fc /dev/ttyAMA0:921600 --mesh 0.0.0.0:14600 \\
        --peer 10.10.0.1 --peer 10.10.0.2 --gcs 0.0.0.0:14550 --out deploy/3

The network it sets up (docs/deploy.md has the picture and the install steps):

* ``fc``: the flight controller (serial ``DEVICE:BAUD``, or ``udpserver:HOST:PORT`` for SITL / the emulator).
  Only the companion's own traffic (sysid = this vehicle) and the ground station's (sysid 255) go to it:
  the other vehicles' positions would only load the serial link.
* ``guidance``: the node, ``apf-guidance --udp NODE_PORT`` on 127.0.0.1; it hears everything (own state,
  neighbours, threats, ground station).
* ``mesh_in``: the mesh radio, where the other vehicles' routers send; nothing is sent back on it.
* ``mesh_peer_K``: one per other vehicle. Only *this* vehicle's HEARTBEAT and GLOBAL_POSITION_INT go out
  (what a neighbour's node needs), so the routers never relay each other's traffic: no loops, no
  duplicates, and the mesh carries N x 2 messages per vehicle instead of everything.
* ``gcs`` (optional): a ground station, as a server endpoint: it receives everything once it has spoken.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

MSG_HEARTBEAT = 0              # pymavlink: mavlink.MAVLINK_MSG_ID_HEARTBEAT
MSG_GLOBAL_POSITION_INT = 33   # mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
GCS_SYSID = 255
DEFAULT_MESH_PORT = 14600
DEFAULT_NODE_PORT = 14541


class PlanError(ValueError):
    """A deployment that cannot work, with the option to fix."""


@dataclass(frozen=True)
class Endpoint:
    host: str
    port: int


@dataclass(frozen=True)
class DeployPlan:
    """One vehicle's companion network. Hosts are IPv4 addresses of the companion's interfaces."""

    sysid: int
    fc_device: str | None = None          # serial device of the flight controller ...
    fc_baud: int = 921600                 # ... and its baud rate
    fc_udp: Endpoint | None = None        # or a UDP server endpoint (SITL, the emulator)
    node_port: int = DEFAULT_NODE_PORT
    mesh_in: Endpoint | None = None
    peers: tuple[Endpoint, ...] = ()
    gcs: Endpoint | None = None


def _port(text: str, what: str) -> int:
    try:
        p = int(text)
    except ValueError:
        raise PlanError(f"{what}: port {text!r} is not a number; give 1..65535") from None
    if not 1 <= p <= 65535:
        raise PlanError(f"{what}: port {p} is out of range; give 1..65535")
    return p


def parse_endpoint(text: str, what: str, default_port: int | None = None) -> Endpoint:
    """``HOST:PORT`` or ``HOST`` (with a default port)."""
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = text, ""
    if not host:
        raise PlanError(f"{what}: {text!r} has no host; give HOST:PORT, e.g. 127.0.0.1:{default_port or 14600}")
    if not port:
        if default_port is None:
            raise PlanError(f"{what}: {text!r} has no port; give HOST:PORT")
        return Endpoint(host, default_port)
    return Endpoint(host, _port(port, what))


def parse_fc(text: str) -> dict:
    """``/dev/ttyAMA0:921600``, ``/dev/ttyACM0`` or ``udpserver:HOST:PORT``."""
    if text.startswith("udpserver:"):
        return {"fc_udp": parse_endpoint(text[len("udpserver:"):], "--fc")}
    if not text.startswith("/dev/"):
        raise PlanError(f"--fc: {text!r} is neither a serial device (/dev/...:BAUD) nor udpserver:HOST:PORT")
    dev, sep, baud = text.partition(":")
    if sep:
        try:
            return {"fc_device": dev, "fc_baud": int(baud)}
        except ValueError:
            raise PlanError(f"--fc: baud {baud!r} is not a number, e.g. /dev/ttyAMA0:921600") from None
    return {"fc_device": dev}


def check(plan: DeployPlan) -> DeployPlan:
    if not 1 <= plan.sysid <= 250:
        raise PlanError(f"--sysid {plan.sysid}: give the autopilot's SYSID_THISMAV / MAV_SYS_ID, 1..250")
    if (plan.fc_device is None) == (plan.fc_udp is None):
        raise PlanError("--fc: give exactly one flight-controller link")
    if plan.peers and plan.mesh_in is None:
        raise PlanError("--peer needs --mesh HOST:PORT, where the other vehicles' routers send to this one")
    used = [e for e in (plan.fc_udp, plan.mesh_in, plan.gcs) if e is not None]
    ports = [("127.0.0.1", plan.node_port)] + [(e.host, e.port) for e in used]
    if len({p for _, p in ports}) != len(ports):
        raise PlanError(f"ports collide: {sorted(p for _, p in ports)}; give each endpoint its own port")
    return plan


def router_conf(plan: DeployPlan) -> str:
    """mavlink-router's INI configuration (examples/config.sample of mavlink-router v4)."""
    plan = check(plan)
    own = str(plan.sysid)
    lines = [f"# mavlink-router for vehicle sysid {plan.sysid}; written by tools/deploy_config.py", "",
             "[General]", "TcpServerPort = 0", "ReportStats = false", ""]
    if plan.fc_device is not None:
        lines += ["[UartEndpoint fc]", f"Device = {plan.fc_device}", f"Baud = {plan.fc_baud}"]
    else:
        lines += ["[UdpEndpoint fc]", "Mode = Server", f"Address = {plan.fc_udp.host}", f"Port = {plan.fc_udp.port}"]
    lines += [f"AllowSrcSysOut = {own},{GCS_SYSID}", ""]
    lines += ["[UdpEndpoint guidance]", "Mode = Normal", "Address = 127.0.0.1", f"Port = {plan.node_port}", ""]
    if plan.mesh_in is not None:
        # sysid 0 is never a source: the mesh input sends nothing back (each peer has its own output)
        lines += ["[UdpEndpoint mesh_in]", "Mode = Server", f"Address = {plan.mesh_in.host}",
                  f"Port = {plan.mesh_in.port}", "AllowSrcSysOut = 0", f"BlockSrcSysIn = {own}", ""]
    for k, peer in enumerate(plan.peers, 1):
        lines += [f"[UdpEndpoint mesh_peer_{k}]", "Mode = Normal", f"Address = {peer.host}", f"Port = {peer.port}",
                  f"AllowSrcSysOut = {own}", f"AllowMsgIdOut = {MSG_HEARTBEAT},{MSG_GLOBAL_POSITION_INT}", ""]
    if plan.gcs is not None:
        lines += ["[UdpEndpoint gcs]", "Mode = Server", f"Address = {plan.gcs.host}", f"Port = {plan.gcs.port}", ""]
    return "\n".join(lines)


def node_env(plan: DeployPlan, mission: str) -> str:
    """The environment file the systemd unit reads (configs/deploy/apf-guidance@.service)."""
    plan = check(plan)
    return (f"# apf-guidance@{plan.sysid}.service; written by tools/deploy_config.py\n"
            f"APF_UDP_PORT={plan.node_port}\n"
            f"APF_MISSION={mission}\n"
            "# e.g. --arm (the node then arms and takes off by itself: only for supervised tests)\n"
            "APF_EXTRA_ARGS=\n")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--sysid", type=int, required=True, help="this vehicle's SYSID_THISMAV / MAV_SYS_ID")
    ap.add_argument("--fc", required=True, help="flight controller: /dev/ttyAMA0:921600 or udpserver:HOST:PORT")
    ap.add_argument("--node-port", type=int, default=DEFAULT_NODE_PORT, help="UDP port the node listens on")
    ap.add_argument("--mesh", default=None, metavar="HOST:PORT",
                    help=f"where this router hears the other vehicles (default port {DEFAULT_MESH_PORT})")
    ap.add_argument("--peer", action="append", default=[], metavar="HOST[:PORT]",
                    help="another vehicle's mesh address (repeat for each)")
    ap.add_argument("--gcs", default=None, metavar="HOST:PORT", help="a ground-station server endpoint")
    ap.add_argument("--mission", default="/etc/apf-guidance/mission.yaml", help="the scenario YAML on the vehicle")
    ap.add_argument("--out", required=True, help="folder for mavlink-router.conf and apf-guidance.env")
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    a = ap.parse_args(argv)
    try:
        plan = check(DeployPlan(
            sysid=a.sysid, **parse_fc(a.fc), node_port=_port(str(a.node_port), "--node-port"),
            mesh_in=parse_endpoint(a.mesh, "--mesh", DEFAULT_MESH_PORT) if a.mesh else None,
            peers=tuple(parse_endpoint(p, "--peer", DEFAULT_MESH_PORT) for p in a.peer),
            gcs=parse_endpoint(a.gcs, "--gcs") if a.gcs else None))
    except PlanError as err:
        ap.error(str(err))
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "mavlink-router.conf").write_text(router_conf(plan), encoding="utf-8")
    (out / "apf-guidance.env").write_text(node_env(plan, a.mission), encoding="utf-8")
    print(f"wrote {out / 'mavlink-router.conf'} and {out / 'apf-guidance.env'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

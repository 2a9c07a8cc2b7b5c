#!/usr/bin/env python3
"""A vehicle network in Linux network namespaces: per vehicle a companion namespace (its router and its guidance
node), one namespace for the flight controllers (the emulator), one for the mesh radio, veth pairs between them.

    sudo python3 tools/vehicle_network.py --sysids 1-4 --prefix apf- up      # build it and print the layout
    sudo python3 tools/vehicle_network.py --prefix apf- down                 # remove every namespace it made
    sudo python3 tools/vehicle_network.py --prefix apf- check                # CAP_NET_ADMIN? sch_netem?

The layout (``PREFIX`` default ``apf-``; tests use ``net-``), all addresses private to these namespaces:

* ``PREFIXfc``: the flight controllers. One interface ``fcS`` per vehicle, 10.212.S.1/24, the flight controller's
  end of its "serial line"; tools/serial_link.py there carries each emulated autopilot's companion link
  (127.0.0.1:BASE+S, where the emulator sends) to the companion.
* ``PREFIXvS``: vehicle S's companion computer: ``fc0`` 10.212.S.2/24 (the serial line), ``mesh0`` 10.211.0.S/24
  (its mesh radio), and the MAVLink router (``fc`` endpoint 10.212.S.2:14555, ``guidance`` 127.0.0.1:14541 where
  the node listens, ``mesh_in`` 10.211.0.S:14600, and the mesh output) and ``apf-guidance --udp 14541``.
* ``PREFIXmesh``: the radio medium, a Linux bridge ``br0`` (10.211.0.254/24) with one port ``mS`` per vehicle.
  Loss, delay, jitter and partitions are applied either by ``tc qdisc ... netem`` on the ports (when the kernel
  has sch_netem) or by tools/mesh_radio.py on 10.211.0.254:14600 (user space), which then carries every mesh
  datagram (the routers send their mesh traffic to it instead of to each other).

Every namespace is removed on exit (``VehicleNetwork`` is a context manager; ``down`` removes leftovers of a
killed run by their exact names). Needs CAP_NET_ADMIN (root); ``check`` says which parts this kernel has.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import shutil
import subprocess
import sys
import threading
from dataclasses import dataclass, field
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

MESH_NET = "10.211.0"
RADIO_HOST = f"{MESH_NET}.254"
FC_NET = "10.212"
MESH_PORT = 14600
FC_PORT = 14555         # the router's fc endpoint (Server) and the serial link's own port, on the 10.212.S.0/24 line
NODE_PORT = 14541       # tools/deploy_config.py's default: the node's port on its companion's loopback
DEFAULT_PREFIX = "apf-"


class NetworkError(RuntimeError):
    """The network cannot be built here, with the reason (no CAP_NET_ADMIN, no ``ip``, a command that failed)."""


@dataclass(frozen=True)
class Layout:
    """Names and addresses of one vehicle network (pure: no system call)."""

    prefix: str
    sysids: tuple[int, ...]

    def __post_init__(self) -> None:
        if not re.fullmatch(r"[a-z][a-z0-9-]{0,7}", self.prefix):
            raise ValueError(f"prefix {self.prefix!r}: give 1-8 of a-z, 0-9, '-' starting with a letter (e.g. apf-)")
        bad = [s for s in self.sysids if not 1 <= s <= 250]
        if bad or len(set(self.sysids)) != len(self.sysids) or len(self.sysids) < 1:
            raise ValueError(f"sysids {list(self.sysids)}: give distinct sysids 1..250 (one address byte each)")

    @property
    def fc_ns(self) -> str:
        return f"{self.prefix}fc"

    @property
    def mesh_ns(self) -> str:
        return f"{self.prefix}mesh"

    def vehicle_ns(self, sysid: int) -> str:
        return f"{self.prefix}v{sysid}"

    def namespaces(self) -> list[str]:
        return [self.fc_ns, self.mesh_ns, *(self.vehicle_ns(s) for s in self.sysids)]

    @staticmethod
    def mesh_host(sysid: int) -> str:
        return f"{MESH_NET}.{sysid}"

    @staticmethod
    def fc_line(sysid: int) -> tuple[str, str]:
        """(the flight controller's end, the companion's end) of vehicle ``sysid``'s serial line."""
        return f"{FC_NET}.{sysid}.1", f"{FC_NET}.{sysid}.2"

    def setup_commands(self) -> list[list[str]]:
        """The ``ip`` commands that build it; every interface is created inside a namespace (none in the host's)."""
        cmds = [["ip", "netns", "add", ns] for ns in self.namespaces()]
        cmds += [["ip", "-n", ns, "link", "set", "lo", "up"] for ns in self.namespaces()]
        m = self.mesh_ns
        cmds += [["ip", "-n", m, "link", "add", "br0", "type", "bridge"],
                 ["ip", "-n", m, "addr", "add", f"{RADIO_HOST}/24", "dev", "br0"],
                 ["ip", "-n", m, "link", "set", "br0", "up"]]
        for s in self.sysids:
            v = self.vehicle_ns(s)
            fc_end, comp_end = self.fc_line(s)
            cmds += [["ip", "-n", m, "link", "add", f"m{s}", "type", "veth", "peer", "name", "mesh0", "netns", v],
                     ["ip", "-n", m, "link", "set", f"m{s}", "master", "br0"],
                     ["ip", "-n", m, "link", "set", f"m{s}", "up"],
                     ["ip", "-n", v, "addr", "add", f"{self.mesh_host(s)}/24", "dev", "mesh0"],
                     ["ip", "-n", v, "link", "set", "mesh0", "up"],
                     ["ip", "-n", self.fc_ns, "link", "add", f"fc{s}", "type", "veth", "peer", "name", "fc0", "netns", v],
                     ["ip", "-n", self.fc_ns, "addr", "add", f"{fc_end}/24", "dev", f"fc{s}"],
                     ["ip", "-n", self.fc_ns, "link", "set", f"fc{s}", "up"],
                     ["ip", "-n", v, "addr", "add", f"{comp_end}/24", "dev", "fc0"],
                     ["ip", "-n", v, "link", "set", "fc0", "up"]]
        return cmds

    def netem_commands(self, loss: float, delay_ms: float, jitter_ms: float) -> list[list[str]]:
        """netem on every bridge port's egress (towards its vehicle): each mesh datagram passes exactly one."""
        args = ["netem"]
        if delay_ms or jitter_ms:
            args += ["delay", f"{delay_ms:g}ms", f"{jitter_ms:g}ms"]
        if loss:
            args += ["loss", f"{loss * 100:g}%"]
        return [["ip", "netns", "exec", self.mesh_ns, "tc", "qdisc", "add", "dev", f"m{s}", "root", *args]
                for s in self.sysids]


def _run(cmd: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=False)


def own_prefix(tag: str) -> str:
    """A namespace prefix no other process uses now (``tag`` + 4 hex digits of the pid + '-', e.g. b1a2f-):
    two suites or test workers that build networks at the same moment keep apart."""
    return f"{tag}{os.getpid() & 0xFFFF:04x}-"


def netns_unavailable_reason(prefix: str = DEFAULT_PREFIX) -> str | None:
    """None if network namespaces can be made here, else why not (for a test's skip and a clean exit)."""
    if shutil.which("ip") is None:
        return "no `ip` command (iproute2) on this machine"
    probe = f"{prefix}probe{os.getpid()}"      # per process: two test workers probe at the same moment
    r = _run(["ip", "netns", "add", probe])
    if r.returncode != 0:
        return f"cannot create a network namespace (needs CAP_NET_ADMIN, e.g. root): {r.stderr.strip()}"
    try:
        r = _run(["ip", "-n", probe, "link", "add", "a0", "type", "veth", "peer", "name", "b0"])
        if r.returncode != 0:
            return f"cannot create a veth pair in a namespace: {r.stderr.strip()}"
        r = _run(["ip", "-n", probe, "link", "add", "br0", "type", "bridge"])
        if r.returncode != 0:
            return f"cannot create a Linux bridge in a namespace: {r.stderr.strip()}"
    finally:
        _run(["ip", "netns", "del", probe])
    return None


def netem_unavailable_reason(prefix: str = DEFAULT_PREFIX) -> str | None:
    """None if ``tc qdisc add ... netem`` works (tried on the loopback of a scratch namespace), else why not."""
    if shutil.which("tc") is None:
        return "no `tc` command (iproute2)"
    probe = f"{prefix}netem{os.getpid()}"
    r = _run(["ip", "netns", "add", probe])
    if r.returncode != 0:
        return f"cannot create a scratch namespace: {r.stderr.strip()}"
    try:
        _run(["ip", "-n", probe, "link", "set", "lo", "up"])
        r = _run(["ip", "netns", "exec", probe, "tc", "qdisc", "add", "dev", "lo", "root", "netem", "delay", "1ms"])
        if r.returncode != 0:
            return f"the kernel has no sch_netem (`tc qdisc add ... netem`: {r.stderr.strip() or r.returncode})"
    finally:
        _run(["ip", "netns", "del", probe])
    return None


def leftover_namespaces(prefix: str) -> list[str]:
    """Namespaces with exactly this tool's names for ``prefix`` (fc, mesh, vN, probe, netem)."""
    r = _run(["ip", "netns", "list"])
    names = [line.split()[0] for line in r.stdout.splitlines() if line.strip()]
    pat = re.compile(re.escape(prefix) + r"(fc|mesh|v\d+|probe\d*|netem\d*)")
    return [n for n in names if pat.fullmatch(n)]


def remove_namespaces(names: list[str]) -> list[str]:
    """Delete them (their veths and bridge go with them); the names that could not be deleted."""
    failed = []
    for n in names:
        r = _run(["ip", "netns", "del", n])
        if r.returncode != 0 and "No such file" not in r.stderr:
            failed.append(f"{n}: {r.stderr.strip()}")
    return failed


@dataclass
class VehicleNetwork:
    """Builds the layout's namespaces on ``__enter__`` and removes them on ``__exit__`` (also after a failure
    half-way through). ``netem`` is set to the tc arguments applied, or None (user-space impairment)."""

    layout: Layout
    made: list[str] = field(default_factory=list)

    def __enter__(self) -> VehicleNetwork:
        why = netns_unavailable_reason(self.layout.prefix)
        if why:
            raise NetworkError(why)
        stale = leftover_namespaces(self.layout.prefix)
        if stale:
            raise NetworkError(f"namespaces {stale} exist already (another run, or a killed one): stop it, or "
                               f"remove them with `python3 tools/vehicle_network.py --prefix {self.layout.prefix} down`")
        try:
            for cmd in self.layout.setup_commands():
                r = _run(cmd)
                if r.returncode != 0:
                    raise NetworkError(f"`{' '.join(cmd)}` failed: {r.stderr.strip()}")
                if cmd[:3] == ["ip", "netns", "add"]:
                    self.made.append(cmd[3])
        except BaseException:
            self.close()
            raise
        return self

    def apply_netem(self, loss: float, delay_ms: float, jitter_ms: float) -> None:
        for cmd in self.layout.netem_commands(loss, delay_ms, jitter_ms):
            r = _run(cmd)
            if r.returncode != 0:
                raise NetworkError(f"`{' '.join(cmd)}` failed: {r.stderr.strip()}")

    def close(self) -> list[str]:
        failed = remove_namespaces(list(reversed(self.made)))
        self.made.clear()
        return failed

    def __exit__(self, *exc) -> None:
        self.close()


def enter_netns(name: str):
    """Move the calling thread into namespace ``name`` (setns(2); Python 3.11 has no os.setns) and return a
    function that moves it back. Processes it starts meanwhile are born there; sockets keep their namespace."""
    import ctypes
    import os

    libc = ctypes.CDLL(None, use_errno=True)
    clone_newnet = 0x40000000

    def _setns(path: str) -> None:
        fd = os.open(path, os.O_RDONLY)
        try:
            if libc.setns(fd, clone_newnet) != 0:
                raise NetworkError(f"setns into {path}: {os.strerror(ctypes.get_errno())}")
        finally:
            os.close(fd)

    home = os.open(f"/proc/self/task/{threading.get_native_id()}/ns/net", os.O_RDONLY)
    try:
        _setns(f"/var/run/netns/{name}")
    except BaseException:
        os.close(home)
        raise

    def back() -> None:
        try:
            if libc.setns(home, clone_newnet) != 0:
                raise NetworkError(f"setns back: {os.strerror(ctypes.get_errno())}")
        finally:
            os.close(home)

    return back


@dataclass(frozen=True)
class MeshImpairment:
    """What the mesh does to each datagram (the radio's or netem's numbers) and the partitions (SYSID@T+D)."""

    loss: float = 0.0
    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    partitions: tuple[str, ...] = ()
    seed: int = 1

    @property
    def active(self) -> bool:
        return bool(self.loss or self.delay_ms or self.jitter_ms or self.partitions)


@dataclass(frozen=True)
class Child:
    """One process of the network: its name, its command line (already wrapped in ``ip netns exec`` when it runs
    in another namespace) and its kind (router, radio, serial, node)."""

    name: str
    cmd: list[str]
    kind: str


@dataclass(frozen=True)
class ClusterNetwork:
    """Which processes carry a cluster's MAVLink: per vehicle a router (and, in namespaces, the serial line to the
    emulator), the mesh (direct between routers, or through the user-space radio) and where each node listens.

    ``mode`` "loopback": every router on 127.0.0.1 (router S's ``fc`` endpoint is where the emulator sends,
    BASE+S; node S on BASE+2000+S; mesh inputs on BASE+3000+S, the radio on BASE+3000). ``mode`` "netns": the
    layout of ``Layout``. ``netem``: the impairment is tc netem's (the routers send to each other directly)."""

    mode: str
    sysids: tuple[int, ...]
    base_port: int
    impairment: MeshImpairment = MeshImpairment()
    netem: bool = False
    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if self.mode not in ("loopback", "netns"):
            raise ValueError(f"network {self.mode!r}: give loopback or netns")
        if self.netem and (self.mode != "netns" or self.impairment.partitions):
            raise ValueError("tc netem impairs only the namespaced mesh, and cannot schedule partitions: "
                             "use the user-space radio (--mesh-impairment userspace)")

    @property
    def layout(self) -> Layout:
        return Layout(self.prefix, self.sysids)

    @property
    def radio(self) -> bool:
        return self.impairment.active and not self.netem

    def node_port(self, sysid: int) -> int:
        return NODE_PORT if self.mode == "netns" else self.base_port + 2000 + sysid

    def mesh_in(self, sysid: int) -> tuple[str, int]:
        if self.mode == "netns":
            return Layout.mesh_host(sysid), MESH_PORT
        return "127.0.0.1", self.base_port + 3000 + sysid

    def radio_addr(self) -> tuple[str, int]:
        return (RADIO_HOST, MESH_PORT) if self.mode == "netns" else ("127.0.0.1", self.base_port + 3000)

    def router_conf(self, sysid: int) -> str:
        """Vehicle ``sysid``'s mavlink-router configuration, written by tools/deploy_config.py (the deployment's
        own recipe): fc, guidance, mesh_in and one mesh output per peer (the radio, or every other vehicle)."""
        from deploy_config import DeployPlan, Endpoint, router_conf

        if self.mode == "netns":
            fc = Endpoint(Layout.fc_line(sysid)[1], FC_PORT)
        else:
            fc = Endpoint("127.0.0.1", self.base_port + sysid)
        peers = ([Endpoint(*self.radio_addr())] if self.radio
                 else [Endpoint(*self.mesh_in(k)) for k in self.sysids if k != sysid])
        return router_conf(DeployPlan(sysid=sysid, fc_udp=fc, node_port=self.node_port(sysid),
                                      mesh_in=Endpoint(*self.mesh_in(sysid)), peers=tuple(peers)))

    def children(self, py: str, folder: Path, routerd: str | None) -> tuple[list[Child], dict[Path, str]]:
        """The network's processes (routers, radio, serial links; not the nodes) and the files they read."""
        tools = Path(__file__).resolve().parent
        files: dict[Path, str] = {}
        kids: list[Child] = []
        lay = self.layout if self.mode == "netns" else None
        for s in self.sysids:
            conf = folder / f"router_{s}.conf"
            files[conf] = self.router_conf(s)
            cmd = ([routerd, "-c", str(conf)] if routerd else
                   [py, str(tools / "mavlink_router.py"), "-c", str(conf), "--stats-file",
                    str(folder / f"router_{s}.json")])
            kids.append(Child(f"router{s}", exec_in(lay.vehicle_ns(s), cmd) if lay else cmd, "router"))
        if lay is not None:
            links = [f"127.0.0.1:{self.base_port + s},{Layout.fc_line(s)[0]}:{FC_PORT},{Layout.fc_line(s)[1]}:{FC_PORT}"
                     for s in self.sysids]
            kids.append(Child("serial", [py, str(tools / "serial_link.py"), *(x for lk in links for x in ("--link", lk)),
                                         "--stats-file", str(folder / "serial_link.json")],
                              "serial"))   # started from the flight controllers' namespace
        if self.radio:
            imp = self.impairment
            h, p = self.radio_addr()
            cmd = [py, str(tools / "mesh_radio.py"), "--listen", f"{h}:{p}",
                   *(x for s in self.sysids for x in ("--vehicle", "{}={}:{}".format(s, *self.mesh_in(s)))),
                   "--loss", f"{imp.loss:g}", "--delay-ms", f"{imp.delay_ms:g}", "--jitter-ms", f"{imp.jitter_ms:g}",
                   *(x for q in imp.partitions for x in ("--partition", q)), "--seed", str(imp.seed),
                   "--stats-file", str(folder / "mesh_radio.json")]
            kids.append(Child("radio", exec_in(lay.mesh_ns, cmd) if lay else cmd, "radio"))
        return kids, files

    def node_wrap(self, sysid: int, cmd: list[str]) -> list[str]:
        """A node's command line in its vehicle's namespace (netns) or as is (loopback)."""
        return exec_in(self.layout.vehicle_ns(sysid), cmd) if self.mode == "netns" else cmd


def exec_in(ns: str, cmd: list[str]) -> list[str]:
    """``cmd`` run inside namespace ``ns`` (``ip netns exec`` execs it: the pid, its signals and its process group
    stay those of the command)."""
    return ["ip", "netns", "exec", ns, *cmd]


def parse_sysids(text: str) -> tuple[int, ...]:
    out: list[int] = []
    for part in text.split(","):
        a, _, b = part.partition("-")
        out += list(range(int(a), int(b) + 1)) if b else [int(a)]
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("action", choices=("up", "down", "check"))
    ap.add_argument("--prefix", default=DEFAULT_PREFIX, help="namespace name prefix")
    ap.add_argument("--sysids", default="1-4", help="vehicles, e.g. 1-4 or 1,2,5 (for up)")
    a = ap.parse_args(argv)
    try:
        layout = Layout(a.prefix, parse_sysids(a.sysids))
    except ValueError as err:
        ap.error(str(err))
    if a.action == "check":
        why = netns_unavailable_reason(a.prefix)
        print(f"network namespaces: {'yes' if why is None else 'no: ' + why}")
        if why is None:
            why_netem = netem_unavailable_reason(a.prefix)
            print(f"tc netem: {'yes' if why_netem is None else 'no: ' + why_netem}"
                  + ("" if why_netem is None else " (the mesh is impaired in user space: tools/mesh_radio.py)"))
        return 0 if why is None else 1
    if a.action == "down":
        names = leftover_namespaces(a.prefix)
        failed = remove_namespaces(names)
        print(f"removed {len(names) - len(failed)} namespace(s) {names}" + (f"; failed: {failed}" if failed else ""))
        return 1 if failed else 0
    net = VehicleNetwork(layout)
    try:
        net.__enter__()
    except NetworkError as err:
        print(f"vehicle_network.py: {err}", file=sys.stderr)
        return 1
    net.made.clear()       # `up` leaves them for the operator; `down` removes them
    print("\n".join(layout.namespaces()))
    return 0


if __name__ == "__main__":
    with contextlib.suppress(BrokenPipeError):
        sys.exit(main())

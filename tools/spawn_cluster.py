#!/usr/bin/env python3
"""Fly a cluster over MAVLink: the emulator plus one guidance node per vehicle (or all in one process).

Ground stations beside it: the emulator's GCS link goes to a private port this script binds, and every
datagram is forwarded to ``--gcs-out`` (default udp 127.0.0.1:14550, as MAVProxy's ``--out``), both ways,
so QGroundControl or ``mavproxy.py --master udpin:127.0.0.1:14550`` see and command every vehicle, and a
ground station holding 14550 never stops a run. Shows progress (a live line on a terminal, plain periodic
lines when piped), stops everything on completion, timeout or a signal (SIGINT, SIGTERM, SIGHUP: nodes
first, emulator last, each child in its own process group; a second signal kills them at once; children
die with this process even if it is killed), gathers the node logs and the emulator's ground truth in a
new run folder per run (``runs/cluster-<scenario>-<flavor>-<date>-<time>``, ``runs/cluster-latest``
links to the newest), prints the summary and the emulator's real-time verdict, writes the figures.

Exit status: 0 all arrived without collision; 1 a collision, a vehicle that did not arrive, a timeout or
a child that died; 2 a bad command line or config; 3 not real time (the emulator fell behind: the run says
nothing about the algorithm); 128 + the signal when interrupted (SIGINT 130, SIGTERM 143, SIGHUP 129).
``--speedup auto`` flies at 1x, and again at 0.5x and 0.25x while a run is not real time (exit 3): every
attempt keeps its folder and summary, and the exit status is the last attempt's.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools"))

from apf_guidance import run_report  # noqa: E402
from apf_guidance.version import VersionAction  # noqa: E402

# numpy, pymavlink and the scenario loader (scipy) are imported after parsing: --help stays fast

DEFAULT_BY_N = {9: "configs/formation_change.yaml", 100: "configs/hundred_uavs.yaml"}
AUTO_PACES = (1.0, 0.5, 0.25)     # --speedup auto: the paces tried in turn while a run is not real time


def _speedup(text: str) -> float | str:
    """--speedup: a positive finite number, or 'auto'."""
    if text == "auto":
        return text
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"give a positive number of simulated s per real s, or auto; got {text!r}")
    return value


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    ap.add_argument("--version", action=VersionAction)
    ap.add_argument("--n", type=int, default=None,
                    help="number of vehicles (must match the scenario; without --scenario: 9 flies "
                         "formation_change, 100 flies hundred_uavs)")
    ap.add_argument("--scenario", default=None, help="scenario YAML (default: configs/formation_change.yaml)")
    ap.add_argument("--flavor", default="px4",
                    help="emulated autopilot: a flavour of sim_autopilot/flavours.py (px4, ardupilot)")
    ap.add_argument("--single-process", action="store_true",
                    help="all guidance nodes in one process (apf-guidance --sysid 1-N)")
    ap.add_argument("--speedup", type=_speedup, default=1.0,
                    help="emulator speed-up (simulated s per real s), or auto: fly at "
                         f"{', '.join(f'{p:g}' for p in AUTO_PACES)} in turn, each only if the one before was not "
                         "real time (each attempt its own run folder; the last one's exit status)"),
    ap.add_argument("--base-port", type=int, default=14550,
                    help="UDP base: node of sysid S at P+S, vehicles at P+1000+S")
    ap.add_argument("--gcs-out", action="append", default=None, metavar="HOST:PORT",
                    help="forward the cluster's ground-station traffic to this address and its answers back to "
                         "the vehicles, as MAVProxy --out (repeatable; 'none': no forwarding; default "
                         "127.0.0.1:14550)")
    ap.add_argument("--origins", choices=("shared", "per-vehicle"), default="shared",
                    help="EKF origins of the emulated vehicles")
    ap.add_argument("--out", type=Path, default=None,
                    help="run folder (default: a new runs/cluster-<scenario>-<flavor>-<date>-<time>, linked from "
                         "runs/cluster-latest); an existing one that holds files is moved aside, never overwritten")
    ap.add_argument("--timeout", type=float, default=None,
                    help="give up after this many simulated seconds (default: scenario duration + 60)")
    ap.add_argument("--hold", type=float, default=2.0,
                    help="complete once every vehicle has stayed at its final slot this long (simulated s)")
    ap.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    ap.add_argument("--quiet", action="store_true", help="no periodic progress lines (events are still printed)")
    ap.add_argument("--node-arg", action="append", default=[], help="extra argument for every node (repeatable)")
    ap.add_argument("--emulator-arg", action="append", default=[], help="extra argument for the emulator")
    ap.add_argument("--no-arm", action="store_true", help="do not pass --arm to the nodes (they will wait for a pilot)")
    ap.add_argument("--signing-key", type=Path, default=None, metavar="FILE",
                    help="MAVLink 2 signing: the emulator and every node use this key file (32 bytes, 64 hex digits "
                         "or a passphrase); unsigned commands and setpoints are refused. A ground station beside "
                         "the cluster needs the same key (MAVProxy: signing key PASSPHRASE)")
    ap.add_argument("--live", nargs="?", type=int, const=8765, default=None, metavar="WSPORT",
                    help="also run the live 3-D view (python3 -m apf_guidance.live, docs/live.md) on the cluster's "
                         "ground-station traffic; open ws://127.0.0.1:WSPORT in Foxglove (default port 8765)")
    net = ap.add_argument_group("vehicle network (docs/cluster.md, \"Vehicle network\")")
    net.add_argument("--router", action="store_true",
                     help="neighbours through a MAVLink router per vehicle, as on real vehicles (mavlink-routerd if "
                          "APF_MAVLINK_ROUTERD names one, else tools/mavlink_router.py), not the emulator's relay")
    net.add_argument("--network", choices=("loopback", "netns"), default="loopback",
                     help="netns: every vehicle's router and node in its own network namespace, the emulator in "
                          "another, a bridge as the mesh radio (needs CAP_NET_ADMIN; implies --router)")
    net.add_argument("--netns-prefix", default="apf-", help="names of the namespaces: PREFIXfc, PREFIXmesh, PREFIXvS")
    net.add_argument("--mesh-loss", type=float, default=0.0, help="mesh datagram loss probability (per receiver)")
    net.add_argument("--mesh-delay-ms", type=float, default=0.0, help="mesh one-way delay, ms")
    net.add_argument("--mesh-jitter-ms", type=float, default=0.0, help="mesh delay jitter, +- ms (uniform)")
    net.add_argument("--partition", action="append", default=[], metavar="SYSID@T+D",
                     help="cut vehicle SYSID off the mesh from vehicle time T for D s (repeatable)")
    net.add_argument("--mesh-seed", type=int, default=1, help="seed of the mesh's loss and jitter draws")
    net.add_argument("--mesh-impairment", choices=("auto", "netem", "userspace"), default="auto",
                     help="who impairs the mesh: tc netem on the bridge ports, or tools/mesh_radio.py; auto: netem "
                          "when the kernel has it and no partition is asked for")
    return ap.parse_args(argv)


SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


def _child_setup() -> None:
    """In the child, before exec: take the stop signals again (the parent blocks them around the fork, and a
    blocked mask survives exec), and get SIGTERM when spawn_cluster dies, even by SIGKILL (Linux prctl)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, SIGNALS)
    if sys.platform == "linux":
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)   # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass


class Children:
    """Child processes, each in its own session/process group; stopped with SIGTERM, then SIGKILL."""

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, cmd: list[str], log_path: Path) -> subprocess.Popen:
        f = open(log_path, "wb")  # noqa: SIM115 - closed with the process
        # no signal handler may run between fork and the bookkeeping: a child must never go unrecorded
        old = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
        try:
            p = subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, start_new_session=True, cwd=REPO,
                                 preexec_fn=_child_setup)
            p._logfile = f  # type: ignore[attr-defined]
            self.procs[name] = p
        finally:
            signal.pthread_sigmask(signal.SIG_SETMASK, old)
        return p

    def kill_now(self) -> None:
        """SIGKILL every child's group (the second signal); never blocks."""
        for p in self.procs.values():
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)

    def stop(self, names: list[str] | None = None, grace_s: float = 10.0) -> None:
        names = list(self.procs) if names is None else names
        for n in names:
            p = self.procs[n]
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for n in names:
            p = self.procs[n]
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGKILL)
                p.wait(5)
            # the group may hold grandchildren: make sure none survive
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p.pid, signal.SIGKILL)
            p._logfile.close()  # type: ignore[attr-defined]


class Interrupted(Exception):
    """A stop signal arrived while the cluster flew (or while the report was written)."""


class StopSignals:
    """SIGINT, SIGTERM and SIGHUP: the first stops the run (nodes first, emulator last); one more while the
    children stop kills them at once. ``first`` is the signal number that interrupted the run."""

    def __init__(self, kids: Children) -> None:
        self.kids = kids
        self.first: int | None = None
        self.phase = "run"          # run: raise; stopping: escalate; report: raise (skip the figures)
        for sig in SIGNALS:
            signal.signal(sig, self._on_signal)

    def _on_signal(self, signum: int, _frame) -> None:
        name = signal.Signals(signum).name
        if self.first is None:
            self.first = signum
            print(f"\nspawn_cluster.py: {name}: stopping every child (nodes first, then the emulator; "
                  "again to kill them at once)", file=sys.stderr, flush=True)
            if self.phase != "stopping":
                raise Interrupted(name)
        elif self.phase == "stopping":
            print(f"\nspawn_cluster.py: {name} again: killing every child now", file=sys.stderr, flush=True)
            self.kids.kill_now()
        elif self.phase == "report":
            raise Interrupted(name)


PROGRESS_MSG_IDS = frozenset({0, 33, 253})


def _cannot_bind(log_path: Path) -> str | None:
    """The emulator's own reason when it exited because it could not bind a vehicle's socket (its bind
    error names the address), else None: an emulator that failed on its log file is retried without it."""
    try:
        lines = log_path.read_text(errors="replace").splitlines()
    except OSError:
        return None
    for line in reversed(lines):
        if "cannot open sockets:" in line and "(127.0.0.1:" in line:
            return line.split("cannot open sockets:", 1)[1].strip()
    return None


class Progress:
    """Live view from the GCS link: GLOBAL_POSITION_INT of every vehicle, in the swarm frame."""

    def __init__(self, scenario, send, quiet_streams: bool = False) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink

        from apf_guidance.frames import GeoOrigin, NedProjector
        from apf_guidance.mavlink_wire import parse_stream
        from apf_guidance.node.link import skip_frames

        self._skip, self._parse = skip_frames, parse_stream

        self.sc = scenario
        self.send = send                      # (bytes, addr) -> None, towards a vehicle
        self.home = GeoOrigin(scenario.home_lat_deg, scenario.home_lon_deg, scenario.home_alt_msl_m)
        self._to_ned = NedProjector(self.home)   # plain floats: ~500 GLOBAL_POSITION_INT a second at 100
        self.final = scenario.formations[scenario.schedule[-1].formation]
        self.pos: dict = {}                   # sysid -> NED position (numpy)
        self.heartbeats: set[int] = set()
        self.t_s = 0.0
        self.min_sep = math.inf
        self.arrived_since: float | None = None
        self.texts: list[str] = []
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self._asked: dict[int, float] = {}   # sysid -> when GLOBAL_POSITION_INT was last asked for
        self._heard: dict[int, float] = {}   # sysid -> when it last arrived
        # no ground station beyond this view (--gcs-out none, no live view): ATTITUDE, which PX4 streams to
        # a GCS link at 15 Hz unasked, is turned off, as a ground station asks only for what it shows
        # (100 vehicles: 1,500 datagrams a second that the emulator built and this process read unused)
        self.quiet_streams = quiet_streams
        self._quieted: set[int] = set()

    def _ask_positions(self, sysid: int, addr: tuple) -> None:
        """Ask a vehicle that is not streaming GLOBAL_POSITION_INT for it at 5 Hz, as a ground station
        does (ArduCopter streams nothing but HEARTBEAT until asked); at most once a second per vehicle."""
        now = time.monotonic()
        if now - self._asked.get(sysid, -math.inf) < 1.0:
            return
        self._asked[sysid] = now
        msg = self.mav.command_long_encode(sysid, 1, 511, 0, 33, 200000, 0, 0, 0, 0, 0)
        self.send(msg.pack(self.mav), addr)

    def feed(self, data: bytes, addr: tuple) -> None:
        # decode only what the progress view uses (GLOBAL_POSITION_INT, STATUSTEXT), found from the headers
        data = self._skip(data, frozenset(), frozenset(), PROGRESS_MSG_IDS)
        if not data:
            return
        for m in self._parse(self.mav, data):     # unsigned MAVLink 2 without pymavlink's byte parser
            mid = m.get_msgId()
            if mid == 33:
                sid = m.get_srcSystem()
                if sid in self.sc.sysids:
                    self.pos[sid] = self._to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3)
                    self.t_s = max(self.t_s, m.time_boot_ms * 1e-3)
                self._heard[sid] = time.monotonic()
            elif mid == 253:
                self.texts.append(f"{m.get_srcSystem()}: {m.text}")
            elif mid == 0 and m.get_srcComponent() == 1:
                sid = m.get_srcSystem()
                if sid in self.sc.sysids:
                    self.heartbeats.add(sid)
                    if time.monotonic() - self._heard.get(sid, -math.inf) > 1.0:
                        self._ask_positions(sid, addr)
                    if self.quiet_streams and sid not in self._quieted:
                        self._quieted.add(sid)
                        msg = self.mav.command_long_encode(sid, 1, 511, 0, 30, -1, 0, 0, 0, 0, 0)
                        self.send(msg.pack(self.mav), addr)

    def update(self) -> None:
        import numpy as np

        if len(self.pos) >= 2:
            p = np.array(list(self.pos.values()))
            airborne = p[:, 2] < -0.5
            if airborne.sum() >= 2:
                q = p[airborne]
                d = np.linalg.norm(q[:, None] - q[None], axis=2)
                d[np.diag_indices(len(q))] = np.inf
                self.min_sep = min(self.min_sep, float(d.min()))

    def arrived(self) -> int:
        import numpy as np

        rows = [k for k, s in enumerate(self.sc.sysids) if s in self.pos]
        if not rows:
            return 0
        p = np.array([self.pos[self.sc.sysids[k]] for k in rows])
        d = np.linalg.norm(p - np.asarray(self.final)[rows], axis=1)
        return int(np.count_nonzero(d < self.sc.arrival_tolerance_m))

    def done(self, hold_s: float) -> bool:
        if self.arrived() == self.sc.n:
            self.arrived_since = self.t_s if self.arrived_since is None else self.arrived_since
            return self.t_s - self.arrived_since >= hold_s
        self.arrived_since = None
        return False

    def line(self) -> str:
        sep = "none yet" if not math.isfinite(self.min_sep) else f"{self.min_sep:5.2f} m"
        return (f"t={self.t_s:6.1f}s  seen {len(self.pos)}/{self.sc.n}  at final slots {self.arrived()}/{self.sc.n}"
                f"  min separation {sep}")


def summarize_run(out: Path, scenario):
    """The run's metrics from the run folder (ground truth + node goals), and the sysids whose node never
    logged a goal (measured against their final slot instead of a stand-in)."""
    import numpy as np

    from apf_guidance.logging_mcap import read_run
    from apf_guidance.metrics import summarize

    run = read_run(out)
    p = scenario.params
    keep = np.all(np.isfinite(run.pos_ned_m.reshape(len(run.t_s), -1)), axis=1)
    if not keep.any():
        raise ValueError("no step with every vehicle's position in the logs")
    pos = run.pos_ned_m[keep]
    t = run.t_s[keep]
    vel = np.nan_to_num(run.vel_ned_mps[keep])
    acc = np.nan_to_num(run.accel_ned_mps2[keep])
    goal = run.goal_ned_m[keep].copy()
    final = scenario.formations[scenario.schedule[-1].formation]
    no_goal = []
    # before a node logged its first goal, use its first goal (the take-off point)
    for j, sid in enumerate(run.sysids):
        col = goal[:, j]
        ok = np.all(np.isfinite(col), axis=1)
        if ok.any():
            first = int(np.argmax(ok))
            col[:first] = col[first]
            for k in range(first + 1, len(col)):
                if not ok[k]:
                    col[k] = col[k - 1]
        else:
            no_goal.append(int(sid))
            col[:] = final[scenario.index_of(int(sid))] if int(sid) in scenario.sysids else pos[-1, j]
    radii = run.threat_radii_m
    thr = run.threats_ned_m[keep] if run.threats_ned_m.shape[1] else np.zeros((len(t), 0, 3))
    s = summarize(t, pos, vel, acc, goal, run.sysids, scenario.obstacles, np.nan_to_num(thr),
                  radii, arrival_tolerance_m=scenario.arrival_tolerance_m, body_size_m=p.body_size_m,
                  rho0_m=p.rho0_m, v_max_mps=p.v_max_mps, a_max_mps2=p.a_max_mps2)
    return s, no_goal


def new_run_folder(out: Path | None, runs: Path, stem: str, stamp: str) -> tuple[Path, str | None]:
    """The run's folder and a note, never reusing a previous run's files: the default is a new
    ``runs/<stem>-<stamp>`` (``-2``, ``-3`` on a clash) linked from ``runs/cluster-latest``; an explicit
    ``--out`` that already holds files is moved aside to ``<out>-<its date>`` first."""
    note = None
    if out is None:
        runs.mkdir(parents=True, exist_ok=True)
        out = runs / f"{stem}-{stamp}"
        k = 2
        while out.exists():
            out = runs / f"{stem}-{stamp}-{k}"
            k += 1
        out.mkdir(parents=True)
        link = runs / "cluster-latest"
        tmp = runs / f".cluster-latest-{os.getpid()}"
        try:
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            tmp.symlink_to(out.name)
            os.replace(tmp, link)
        except OSError as err:        # e.g. no symlinks on this filesystem: the run folder is still printed
            note = f"cannot link {link} ({err})"
        return out, note
    if out.exists() and any(out.iterdir()):
        when = time.strftime("%Y%m%d-%H%M%S", time.localtime(out.stat().st_mtime))
        aside = out.with_name(f"{out.name}-{when}")
        k = 2
        while aside.exists():
            aside = out.with_name(f"{out.name}-{when}-{k}")
            k += 1
        out.rename(aside)
        note = f"moved the previous run in {out} to {aside}"
    out.mkdir(parents=True, exist_ok=True)
    return out, note


def emulator_has_stats_file(py: str) -> bool:
    """Whether this emulator takes --stats-file (older ones reject unknown flags)."""
    try:
        r = subprocess.run([py, "-m", "sim_autopilot", "--help"], capture_output=True, text=True, timeout=60,
                           cwd=REPO)
    except (OSError, subprocess.TimeoutExpired):
        return False
    return "--stats-file" in r.stdout


def read_stats(path: Path | None) -> tuple[object, str]:
    """The emulator's stats object (None if absent) and why it is absent."""
    if path is None:
        return None, "this emulator has no --stats-file"
    try:
        return json.loads(path.read_text()), ""
    except FileNotFoundError:
        return None, f"the emulator wrote no {path.name}"
    except (OSError, ValueError) as err:
        return f"{type(err).__name__}: {err}", ""


def read_node_stats(out: Path) -> dict[int, dict[str, float]]:
    """Each node's final ``node N stats ...`` line from the run folder's node logs (the last one per sysid)."""
    found: dict[int, dict[str, float]] = {}
    for log in sorted(out.glob("node*.log")):
        for ln in log.read_text(errors="replace").splitlines():
            got = run_report.parse_node_stats(ln)
            if got is not None and got[1]:
                found[got[0]] = got[1]
    return found


def free_udp_port() -> int:
    """A UDP port on 127.0.0.1 that the OS says is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def plan_network(args, sc):
    """(the cluster's router network, or None without --router / --network netns; and why a bad request is bad)."""
    from vehicle_network import ClusterNetwork, MeshImpairment

    impaired = bool(args.mesh_loss or args.mesh_delay_ms or args.mesh_jitter_ms or args.partition)
    if not (args.router or args.network == "netns"):
        return None, ("--mesh-loss, --mesh-delay-ms, --mesh-jitter-ms and --partition need --router or "
                      "--network netns" if impaired else None)
    if args.single_process and args.network == "netns":
        return None, "--single-process cannot put each vehicle's node in its own namespace; drop it or --network"
    if args.network == "netns" and args.live is not None:
        return None, "--live serves on the host's loopback; the namespaced cluster's traffic is in its namespace"
    if args.mesh_impairment == "netem" and args.network != "netns":
        return None, "--mesh-impairment netem needs --network netns (netem on loopback would delay every link)"
    try:
        from mesh_radio import Impairment, parse_partition

        parts = tuple(parse_partition(p) for p in args.partition)
        Impairment(args.mesh_loss, args.mesh_delay_ms * 1e-3, args.mesh_jitter_ms * 1e-3, parts)
        bad = [p.sysid for p in parts if p.sysid not in sc.sysids]
        if bad:
            return None, f"--partition: sysid(s) {bad} are not vehicles of {sc.source}"
        # the radio (and netem) delay on the wall clock: at --speedup s, D ms of vehicle time are D / s ms of wall
        imp = MeshImpairment(args.mesh_loss, args.mesh_delay_ms / args.speedup, args.mesh_jitter_ms / args.speedup,
                             tuple(args.partition), args.mesh_seed)
        return ClusterNetwork(args.network, tuple(sc.sysids), args.base_port, imp, netem=False,
                              prefix=args.netns_prefix), None
    except ValueError as err:
        return None, str(err)


def start_network(plan, args, out: Path, py: str):
    """Build the namespaces (netns), choose netem or the user-space radio, write the routers' configurations, move
    this thread into the flight controllers' namespace; returns (network or None, the way back, the children, plan)."""
    import dataclasses

    from vehicle_network import NetworkError, VehicleNetwork, enter_netns, netem_unavailable_reason

    network = back = None
    if plan.mode == "netns":
        why_no_netem = netem_unavailable_reason(plan.prefix)
        want = args.mesh_impairment
        if want == "netem" and why_no_netem:
            raise NetworkError(f"--mesh-impairment netem: {why_no_netem}")
        if want == "netem" and plan.impairment.partitions:
            raise NetworkError("--mesh-impairment netem cannot schedule --partition; use userspace (or auto)")
        use_netem = (plan.impairment.active and why_no_netem is None and want != "userspace"
                     and not plan.impairment.partitions)
        plan = dataclasses.replace(plan, netem=use_netem)
        network = VehicleNetwork(plan.layout).__enter__()
        try:
            if use_netem:
                imp = plan.impairment
                network.apply_netem(imp.loss, imp.delay_ms, imp.jitter_ms)
            (out / "network.txt").write_text(
                f"netem: {'yes' if why_no_netem is None else 'no: ' + why_no_netem}\n"
                f"impairment by: {'tc netem on the bridge ports' if use_netem else 'tools/mesh_radio.py (user space)' if plan.impairment.active else 'none'}\n")
            back = enter_netns(plan.layout.fc_ns)
        except BaseException:
            network.close()
            raise
    routerd = os.environ.get("APF_MAVLINK_ROUTERD") or None
    kids, files = plan.children(py, out, routerd)
    for path, text in files.items():
        path.write_text(text, encoding="utf-8")
    return network, back, kids, plan


def describe_network(plan, args) -> str:
    routerd = os.environ.get("APF_MAVLINK_ROUTERD")
    who = f"mavlink-routerd ({routerd})" if routerd else "tools/mavlink_router.py"
    imp = plan.impairment
    wall = f" (wall clock: {imp.delay_ms:g} +- {imp.jitter_ms:g} ms at --speedup {args.speedup:g})" \
        if args.speedup != 1 and imp.delay_ms else ""
    mesh = (f"loss {imp.loss:g}, delay {args.mesh_delay_ms:g} +- {args.mesh_jitter_ms:g} ms vehicle time{wall}, partitions "
            f"{list(imp.partitions) or 'none'}, by {'tc netem' if plan.netem else 'tools/mesh_radio.py (user space)'}"
            if imp.active else "no impairment")
    where = (f"in namespaces {plan.layout.fc_ns}, {plan.layout.mesh_ns}, {plan.layout.vehicle_ns(plan.sysids[0])}.."
             if plan.mode == "netns" else "on loopback")
    return (f"vehicle network {where}: one {who} per vehicle, the emulator's neighbour relay off; mesh: {mesh}")


def network_report(out: Path, args) -> list[str]:
    """The mesh as the radio saw it, and the routers' counters (from their stats files)."""
    lines = []
    radio = out / "mesh_radio.json"
    if radio.exists():
        r = json.loads(radio.read_text())
        c, d = r["counts"], r["delay_seen"]
        loss = "n/a" if r["loss_seen"] is None else f"{r['loss_seen'] * 100:.1f} %"
        k = args.speedup        # wall ms -> vehicle-time ms
        delay = (f"{d['min_ms'] * k:.0f} / {d['median_ms'] * k:.0f} / {d['p95_ms'] * k:.0f} / {d['max_ms'] * k:.0f} ms "
                 f"vehicle time (min / median / p95 / max, n {d['n']})" if d.get("n") else "n/a")
        part = ", ".join(f"sysid {k} cut off {v[0]:.1f}-{v[1]:.1f} s" for k, v in r["partition_seen_s"].items())
        lines.append(f"mesh radio: loss seen {loss} ({c.get('dropped_loss', 0)} of "
                     f"{c.get('delivered', 0) + c.get('dropped_loss', 0)}), delay seen {delay}, dropped by partition "
                     f"{c.get('dropped_partition', 0)}" + (f" ({part})" if part else ""))
    routers = sorted(out.glob("router_*.json"))
    if routers:
        tot: dict[str, int] = {}
        cpu = []
        for f in routers:
            with contextlib.suppress(ValueError, OSError):
                st = json.loads(f.read_text())
                cpu.append(st.pop("process", {}).get("cpu_s", math.nan))
                for ep in st.values():
                    for k, v in ep.items():
                        if isinstance(v, int):
                            tot[k] = tot.get(k, 0) + v
        cpu_txt = f", CPU {min(cpu):.1f}-{max(cpu):.1f} s per router" if cpu else ""
        lines.append(f"routers (tools/mavlink_router.py, {len(routers)}): frames in {tot.get('rx_frames', 0)}, out "
                     f"{tot.get('tx_frames', 0)}, held back by the endpoint filters "
                     f"{tot.get('filtered_out', 0) + tot.get('filtered_in', 0)}, no route {tot.get('no_route', 0)}, "
                     f"send errors {tot.get('tx_errors', 0)}{cpu_txt}")
    net = out / "network.txt"
    if net.exists():
        lines += net.read_text().splitlines()
    return lines


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    from gcs_relay import parse_address

    from apf_guidance.scenario import ScenarioError, load_scenario
    from sim_autopilot import flavours

    if args.flavor not in flavours.names():    # checked after parsing: the registry imports pymavlink
        print(f"spawn_cluster.py: --flavor {args.flavor!r}: give one of {', '.join(flavours.names())}",
              file=sys.stderr)
        return 2

    if args.scenario is None:
        n = args.n or 9
        if n not in DEFAULT_BY_N:
            print(f"spawn_cluster.py: no default scenario for --n {n}; give --scenario", file=sys.stderr)
            return 2
        args.scenario = DEFAULT_BY_N[n]
    try:
        sc = load_scenario(REPO / args.scenario if not Path(args.scenario).exists() else args.scenario)
    except ScenarioError as err:
        print(err, file=sys.stderr)
        return 2
    if args.n is not None and args.n != sc.n:
        print(f"spawn_cluster.py: --n {args.n} but {sc.source} has {sc.n} vehicles", file=sys.stderr)
        return 2
    if any(a.split("=")[0] == "--gcs-port" for a in args.emulator_arg):
        print("spawn_cluster.py: --emulator-arg=--gcs-port would take the ground-station link from spawn_cluster "
              "(its progress view and relay); give --gcs-out 127.0.0.1:PORT to have the traffic sent to PORT",
              file=sys.stderr)
        return 2
    gcs_out = ["127.0.0.1:14550"] if args.gcs_out is None else args.gcs_out
    try:
        gcs_addrs = [parse_address(a) for a in gcs_out if a != "none"]
    except ValueError as err:
        print(f"spawn_cluster.py: --gcs-out {err}", file=sys.stderr)
        return 2
    if args.signing_key is not None:   # checked before any child starts; _fly loads it again for its own link
        from apf_guidance.node.signing import SigningKeyError, load_signing_key

        try:
            load_signing_key(args.signing_key)
        except SigningKeyError as err:
            print(f"spawn_cluster.py: --signing-key: {err}", file=sys.stderr)
            return 2
        args.signing_key = args.signing_key.resolve()     # the children run in the repository folder
    paces = AUTO_PACES if args.speedup == "auto" else (args.speedup,)
    args.speedup = paces[0]
    netplan, why = plan_network(args, sc)
    if netplan is None and why:
        print(f"spawn_cluster.py: {why}", file=sys.stderr)
        return 2
    os.environ.setdefault("MAVLINK20", "1")
    tried: list[str] = []
    for k, pace in enumerate(paces):
        args.speedup = pace
        code = _attempt(args, sc, gcs_addrs, plan_network(args, sc)[0])
        tried.append(f"{pace:g}x " + ("not real time" if code == 3 else f"exit {code}"))
        if code != 3 or k == len(paces) - 1:
            break
        print(f"\nspawn_cluster.py: --speedup auto: the run at {pace:g}x was not real time on this machine "
              f"(its folder and summary above are kept); flying it again at {paces[k + 1]:g}x\n", flush=True)
    if len(paces) > 1:
        print(f"spawn_cluster.py: --speedup auto: {'; '.join(tried)}"
              + (f"; the result above is the run at {pace:g}x" if code != 3 else "; not real time at any pace"),
              flush=True)
    return code


def _attempt(args, sc, gcs_addrs, netplan) -> int:
    """One run at ``args.speedup``: its run folder, the network if asked for, the flight, the summary."""
    out, note = new_run_folder(args.out, REPO / "runs", f"cluster-{sc.name}-{args.flavor}",
                               time.strftime("%Y%m%d-%H%M%S"))
    if note:
        print(f"spawn_cluster.py: {note}", file=sys.stderr)
    timeout_sim = args.timeout if args.timeout is not None else sc.duration_s + 60.0
    py = sys.executable
    tty = sys.stdout.isatty()
    stats_path = out / "emulator_stats.json" if emulator_has_stats_file(py) else None
    kids = Children()
    network = None          # the namespaces, removed in the finally below
    back_home = None        # returns this thread to the host's namespace
    net_kids: list = []
    old_mask = None

    def teardown_network() -> None:
        nonlocal network, back_home
        if back_home is not None:
            back_home()
            back_home = None
        if network is not None:
            failed = network.close()
            network = None
            if failed:
                print(f"spawn_cluster.py: could not remove namespaces {failed}", file=sys.stderr)

    if netplan is not None:
        # no stop signal may land between building the namespaces and the try that removes them: held until then
        old_mask = signal.pthread_sigmask(signal.SIG_BLOCK, SIGNALS)
        try:
            network, back_home, net_kids, netplan = start_network(netplan, args, out, py)
        except Exception as err:  # noqa: BLE001 - a network that cannot be built: say why, leave nothing behind
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)
            print(f"spawn_cluster.py: cannot build the vehicle network: {err}", file=sys.stderr)
            return 1
        print(f"spawn_cluster.py: {describe_network(netplan, args)}", flush=True)
    try:
        return _fly(args, sc, out, py, kids, gcs_addrs, stats_path, timeout_sim, tty, netplan, net_kids, old_mask,
                    teardown_network)
    finally:
        teardown_network()


def _fly(args, sc, out, py, kids, gcs_addrs, stats_path, timeout_sim, tty, netplan, net_kids, old_mask,
         teardown_network) -> int:
    """Start the children, follow the flight, stop everything, report (the vehicle network is already built)."""
    from gcs_relay import GcsRelay

    live_cmd = None
    if args.live is not None:   # the live view hears the cluster as one more ground station of the relay
        live_port = free_udp_port()
        gcs_addrs.append(("127.0.0.1", live_port))
        live_cmd = [py, "-m", "apf_guidance.live", "--scenario", str(sc.source), "--connect",
                    f"udpin:127.0.0.1:{live_port}", "--port", str(args.live)]
    relay = GcsRelay(gcs_addrs)
    progress = Progress(sc, relay.send_to_cluster, quiet_streams=not gcs_addrs)
    signing_arg = [] if args.signing_key is None else ["--signing-key", str(args.signing_key)]
    if args.signing_key is not None:    # the progress view's position requests are signed too
        from apf_guidance.node.signing import LinkSigning, load_signing_key

        LinkSigning(load_signing_key(args.signing_key)).attach(progress.mav)
    emu_cmd = [py, "-m", "sim_autopilot", "--scenario", str(sc.source), "--flavor", args.flavor,
               "--speedup", str(args.speedup), "--base-port", str(args.base_port), "--gcs-port", str(relay.port),
               "--origins", args.origins, "--log", str(out / "emulator.mcap"), "--duration", str(timeout_sim + 30),
               *(["--stats-file", str(stats_path)] if stats_path else []), *signing_arg,
               *(["--relay-rate", "0"] if netplan is not None else []),
               # the many-node process decodes the swarm on its first two links only (node.world.swarm_roles):
               # the relay goes there, not 100 times over to links that would drop it
               *(["--relay-listeners", ",".join(map(str, sc.sysids[:2]))]
                 if args.single_process and netplan is None and sc.n > 2 else []), *args.emulator_arg]
    # behind routers on loopback, node S listens on BASE+2000+S (BASE+S is its router's flight-controller side)
    node_base = args.base_port + 2000 if netplan is not None else args.base_port
    # no ground station hears the cluster (--gcs-out none, no live view): the nodes' DEBUG_VECT, which only a
    # ground station shows, stay off (100 vehicles: 1,500 messages a second built, forwarded and read unused);
    # the user's --node-arg=--debug-vectors --node-arg=HZ comes later and wins
    quiet_vectors = [] if gcs_addrs else ["--debug-vectors", "0"]
    node_common = ["--base-port", str(node_base), "--config", str(sc.source), *signing_arg, *quiet_vectors,
                   *args.node_arg]
    if not args.no_arm:
        node_common.append("--arm")
    status = 1
    t_wall0 = time.monotonic()
    signals = StopSignals(kids)

    def wait_for_emulator(limit_s: float = 30.0) -> bool:
        """Until the first vehicle HEARTBEAT reaches the GCS link (the emulator is up), or it exits."""
        t_end = time.monotonic() + limit_s
        while not progress.heartbeats and time.monotonic() < t_end:
            if kids.procs["emulator"].poll() is not None:
                return False
            relay.poll(0.05, progress.feed)
        return bool(progress.heartbeats)

    try:
        if old_mask is not None:
            signal.pthread_sigmask(signal.SIG_SETMASK, old_mask)    # a held signal lands here: Interrupted
        for child in net_kids:         # the routers (and radio, serial lines) before the emulator starts sending
            kids.start(child.name, child.cmd, out / f"{child.name}.log")
        if live_cmd is not None:
            kids.start("live", live_cmd, out / "live.log")
            print(f"spawn_cluster.py: live view: open ws://127.0.0.1:{args.live} in Foxglove "
                  f"(layout configs/foxglove/cluster_layout.json; log {out}/live.log)", flush=True)
        kids.start("emulator", emu_cmd, out / "emulator.log")
        up = wait_for_emulator()
        why = None if up or kids.procs["emulator"].poll() is None else _cannot_bind(out / "emulator.log")
        if why is not None:
            # its ports are taken (another cluster, a ground station or SITL on them): no retry, no summary
            print(f"spawn_cluster.py: the emulator cannot bind its UDP ports ({why}): another cluster or program "
                  f"holds them; stop it or pick another --base-port", file=sys.stderr)
            return 1
        if not up and kids.procs["emulator"].poll() is not None and "--log" in emu_cmd:
            # an emulator that cannot write its ground-truth log: fly without it (node logs only)
            print("spawn_cluster.py: the emulator failed with --log; running it without a ground-truth log "
                  f"(see {out}/emulator-failed.log)", file=sys.stderr)
            kids.procs.pop("emulator")._logfile.close()  # type: ignore[attr-defined]
            (out / "emulator.log").rename(out / "emulator-failed.log")
            i = emu_cmd.index("--log")
            del emu_cmd[i:i + 2]
            kids.start("emulator", emu_cmd, out / "emulator.log")
            wait_for_emulator()
        where = ", ".join(f"{h}:{p}" for h, p in gcs_addrs) or "nowhere (--gcs-out none)"
        print(f"spawn_cluster.py: emulator up ({sc.n} {args.flavor} vehicles); ground-station traffic forwarded to "
              f"{where}; run folder {out}", flush=True)
        if args.single_process:
            kids.start("nodes", [py, "-m", "apf_guidance.node.cli", "--sysid", f"{sc.sysids[0]}-{sc.sysids[-1]}"
                                 if list(sc.sysids) == list(range(sc.sysids[0], sc.sysids[-1] + 1))
                                 else ",".join(map(str, sc.sysids)), "--log", str(out), *node_common],
                       out / "nodes.log")
        else:
            for s in sc.sysids:
                cmd = [py, "-m", "apf_guidance.node.cli", "--sysid", str(s), "--log", str(out / f"node_{s}.mcap"),
                       *(["--udp", str(netplan.node_port(s))] if netplan is not None else []), *node_common]
                kids.start(f"node{s}", netplan.node_wrap(s, cmd) if netplan is not None else cmd,
                           out / f"node_{s}.log")
        n_nodes = len([n for n in kids.procs if n.startswith("node")])
        print(f"spawn_cluster.py: {n_nodes} guidance process(es) started", flush=True)
        last_print = time.monotonic()
        all_seen = False
        live_gone = False
        last_eval = -math.inf
        while True:
            relay.poll(0.05, progress.feed)
            now = time.monotonic()
            if now - last_eval < 0.05:      # the checks below at 20 Hz, not once per datagram
                continue
            last_eval = now
            progress.update()
            if "live" in kids.procs and kids.procs["live"].poll() is not None and not live_gone:
                live_gone = True    # a viewer that died never stops the flight
                print(f"\nspawn_cluster.py: the live view exited; see {out}/live.log", file=sys.stderr)
            dead = [n for n, p in kids.procs.items() if p.poll() is not None and n != "live"]
            if dead:
                print(f"\nspawn_cluster.py: {', '.join(dead)} exited early; see {out}/*.log", file=sys.stderr)
                break
            if not all_seen and len(progress.pos) == sc.n:
                all_seen = True
                print(("\n" if tty and not args.quiet else "")
                      + f"spawn_cluster.py: all {sc.n} vehicles heard (positions on the ground-station link)",
                      flush=True)
            if progress.done(args.hold):
                status = 0
                break
            if progress.t_s > timeout_sim or time.monotonic() - t_wall0 > timeout_sim / args.speedup + 60:
                print(f"\nspawn_cluster.py: timeout after {progress.t_s:.1f} simulated s", file=sys.stderr)
                break
            if not args.quiet:
                now = time.monotonic()
                if tty and now - last_print > 0.5:
                    last_print = now
                    print(f"\r{progress.line()}   ", end="", flush=True)
                elif not tty and now - last_print > 5.0:
                    last_print = now
                    print(progress.line(), flush=True)
    except Interrupted:
        pass
    finally:
        signals.phase = "stopping"
        net_names = {c.name for c in net_kids}
        kids.stop([n for n in kids.procs if n != "emulator" and n not in net_names])     # nodes first
        kids.stop([n for n in kids.procs if n in net_names])
        if "emulator" in kids.procs:
            kids.stop(["emulator"])
        relay.close()
        teardown_network()
        signals.phase = "report"
    try:
        return report(out, sc, args, progress, signals.first, stats_path, time.monotonic() - t_wall0, status)
    except Interrupted:
        return run_report.signal_exit_status(signals.first or signal.SIGINT)


def report(out: Path, sc, args, progress: Progress, interrupted: int | None, stats_path: Path | None,
           wall_s: float, status: int) -> int:
    """The summary: run folder, ground truth, the emulator's pace, the table, the verdict; then the figures."""
    print(("\n" if sys.stdout.isatty() else "") + f"run folder: {out}  ({wall_s:.1f} s wall)")
    emu_log = (out / "emulator.log").read_text(errors="replace") if (out / "emulator.log").exists() else ""
    truth = [ln for ln in emu_log.splitlines() if ln.startswith("truth:")]
    if truth:
        print(truth[-1])
    stats, why = read_stats(stats_path)
    rt = run_report.realtime_verdict(stats, args.speedup, why)
    if stats is None:      # an emulator without --stats-file: its last status line still tells the largest lag
        status_lines = [ln for ln in emu_log.splitlines() if ln.startswith("sim_autopilot t=")]
        rt = run_report.realtime_from_status_line(status_lines[-1] if status_lines else None, args.speedup) or rt
    print(rt.line)
    pace = run_report.nodes_verdict(read_node_stats(out), args.speedup)
    print(pace.line)
    rt = run_report.combined(rt, pace)
    if args.router or args.network == "netns":
        for line in network_report(out, args):
            print(line)
    ok: bool | None
    try:
        s, no_goal = summarize_run(out, sc)
        if no_goal:
            print(f"note: the node(s) of sysid {no_goal} logged no goal: final_err_m is to the final slot")
        print(run_report.vehicle_table(s))
        ok = s.ok and len(s.vehicles) == sc.n
        if len(s.vehicles) != sc.n:
            print(f"note: {len(s.vehicles)} of {sc.n} vehicles in the logs")
        totals = run_report.totals_line(s) + "; "
    except Exception as err:  # noqa: BLE001 - report, never hide the exit status
        print(f"spawn_cluster.py: cannot summarise the run ({type(err).__name__}: {err})", file=sys.stderr)
        ok, totals = False, ""
    if truth and not truth[-1].startswith("truth: 0 collisions"):
        ok = False
    word, code = run_report.verdict(ok and status == 0, rt, interrupted)
    print(f"{totals}result: {word}")
    if rt.advice:
        print(rt.advice)
    if not args.no_figures and interrupted is None:
        subprocess.run([sys.executable, str(REPO / "tools" / "plot_run.py"), str(out)], cwd=REPO, check=False)
    return code


if __name__ == "__main__":
    sys.exit(main())

#!/usr/bin/env python3
"""The MAVLink hot path, side by side (prints numbers; no pass/fail).

    python tools/bench_hotpath.py codec                      # pymavlink vs raw bytes, CPU us per operation
    python tools/bench_hotpath.py link --ref main            # the node links' receive path: REF vs this tree
    python tools/bench_hotpath.py emulator --ref main~3      # the emulator at REF vs this tree, alternating

``codec``: in one process, CPU time (``time.process_time``) per operation of what the 100-vehicle run does
thousands of times a second: pack LOCAL_POSITION_NED / GLOBAL_POSITION_INT / ATTITUDE / HEARTBEAT, decode
one datagram (a setpoint, a LOCAL_POSITION_NED, a heartbeat), the node's header filter on a relayed
datagram of 35 neighbours, and the geodetic conversion of 100 vehicles; medians of ``--repeat`` rounds.

``link``: the receive path of the 100 links of the many-vehicle node process (header filter by swarm role,
decode, the per-message callback) on one simulated second of the emulator's traffic (each vehicle: 50
LOCAL_POSITION_NED, 10 ATTITUDE, 10 own GLOBAL_POSITION_INT, the 1 Hz messages; 10 relays of the 99
others' GLOBAL_POSITION_INT in 1,400-byte datagrams), ``link.py`` of ``--ref`` against this tree's,
alternating in one process; CPU s per simulated second, medians.

``steps``: the emulator of ``--ref`` and of this tree, each in a subprocess, stepped as fast as it goes
(``Emulator.step``, hundred_short, no input, its datagrams sent to ports nobody reads): CPU s per simulated
second of the output side (streams, relay, physics, truth) and datagrams per vehicle per simulated second;
alternating, medians. Deterministic enough for a loaded machine.

``emulator``: ``tools/bench_emulator.py`` (100 vehicles in real time, 50 Hz telemetry, relay and a load
generator sending 50 Hz setpoints) run from a checkout of ``--ref`` (a temporary git worktree) and from this
tree, alternating ``--rounds`` times: the emulator's CPU seconds per simulated second (its need; on a loaded
machine its share of a core is what the scheduler gave it), medians and their ratio. This tree's
bench_emulator.py (a setpoint answers each LOCAL_POSITION_NED) drives both emulators.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
os.environ.setdefault("MAVLINK20", "1")


def _per_op_us(fn, n: int, repeat: int) -> float:
    """Median over ``repeat`` rounds of the CPU time of one call (us)."""
    out = []
    for _ in range(repeat):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        out.append((time.process_time() - t0) / n * 1e6)
    return statistics.median(out)


def bench_codec(repeat: int, n: int) -> None:
    import numpy as np
    from pymavlink.dialects.v20 import ardupilotmega as M

    from apf_guidance import mavlink_wire as wire
    from apf_guidance.frames import GeoOrigin, ned_to_geodetic
    from apf_guidance.node.link import NODE_MSG_IDS, skip_frames
    from sim_autopilot.telemetry import GeodeticProjector

    enc = M.MAVLink(None, 3, 1)
    msgs = {"LOCAL_POSITION_NED": M.MAVLink_local_position_ned_message(123456, 1.5, -2.25, -4.0, 0.5, -0.25, 0.1),
            "GLOBAL_POSITION_INT": M.MAVLink_global_position_int_message(123456, 473977420, 85455940, 488000, 4000,
                                                                         12, -3, 1, 9000),
            "ATTITUDE": M.MAVLink_attitude_message(123456, 0.01, -0.02, 0.3, 0.0, 0.0, 0.0),
            "HEARTBEAT": M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)}
    print(f"== codec: CPU us per operation, median of {repeat} rounds of {n} (load average {os.getloadavg()[0]:.1f}) ==")
    print(f"{'operation':52s} {'pymavlink':>10s} {'raw bytes':>10s} {'ratio':>6s}")

    def row(name: str, slow: float, fast: float) -> None:
        print(f"{name:52s} {slow:10.2f} {fast:10.2f} {slow / fast:6.1f}")

    for name, m in msgs.items():
        assert wire.pack(m, 7, 3, 1) == (setattr(enc, "seq", 7) or m.pack(enc))
        row(f"pack {name}", _per_op_us(lambda m=m: m.pack(enc), n, repeat),
            _per_op_us(lambda m=m: wire.pack(m, 7, 3, 1), n, repeat))
    sp = M.MAVLink_set_position_target_local_ned_message(123456, 3, 1, 1, 3527, 0, 0, 0, 0.5, -0.25, 0.0, 0, 0, 0,
                                                         0, 0).pack(enc)
    datagrams = {"SET_POSITION_TARGET_LOCAL_NED": sp, "LOCAL_POSITION_NED": msgs["LOCAL_POSITION_NED"].pack(enc),
                 "HEARTBEAT": msgs["HEARTBEAT"].pack(enc),
                 "LPN + GPI + ATTITUDE + HEARTBEAT (one step, batched)":
                     b"".join(m.pack(enc) for m in msgs.values())}
    parser = M.MAVLink(None)
    parser.robust_parsing = True

    def slow_decode(data: bytes) -> list:
        parser.buf, parser.buf_index, parser.expected_length = bytearray(), 0, M.HEADER_LEN_V1 + 2
        return parser.parse_buffer(data)

    for name, data in datagrams.items():
        assert [x.to_dict() for x in wire.decode_frames(data)[0]] == [x.to_dict() for x in slow_decode(data)]
        row(f"decode {name}"[:52], _per_op_us(lambda d=data: slow_decode(d), n, repeat),
            _per_op_us(lambda d=data: wire.decode_frames(d), n, repeat))
    relay_enc = {s: M.MAVLink(None, s, 1) for s in range(2, 37)}
    relay = b"".join(M.MAVLink_global_position_int_message(123456, 473977420 + s, 85455940, 488000, 4000, 12, -3, 1,
                                                           9000).pack(e) for s, e in relay_enc.items())
    seqs: list[int] = []
    print(f"node header filter, a relayed datagram of 35 GLOBAL_POSITION_INT ({len(relay)} B), dropped whole: "
          f"{_per_op_us(lambda: skip_frames(relay, NODE_MSG_IDS - {33}, frozenset(), NODE_MSG_IDS, (1, 1), seqs.append), n // 10, repeat):.1f} us")
    home = GeoOrigin(47.397742, 8.545594, 488.0)
    pos = np.random.default_rng(0).normal(0.0, 20.0, (100, 3))
    proj = GeodeticProjector(home)
    row("geodetic of 100 vehicles (pymap3d | projector)", _per_op_us(lambda: ned_to_geodetic(pos, home), n // 10, repeat),
        _per_op_us(lambda: proj(pos), n // 10, repeat))


def _traffic(n: int) -> dict[int, list[bytes]]:
    """One simulated second of what the emulator sends each vehicle's node (unbatched: one frame a datagram,
    the relay in 1,400-byte datagrams)."""
    from pymavlink.dialects.v20 import ardupilotmega as M

    enc = {s: M.MAVLink(None, s, 1) for s in range(1, n + 1)}
    out: dict[int, list[bytes]] = {}

    def pk(s: int, m) -> bytes:
        data = m.pack(enc[s])
        enc[s].seq = (enc[s].seq + 1) % 256
        return data

    for s in range(1, n + 1):
        d = [pk(s, M.MAVLink_local_position_ned_message(20 * k, 1.0 + k, 2.0, -4.0, 0.5, 0.0, 0.0)) for k in range(50)]
        d += [pk(s, M.MAVLink_attitude_message(100 * k, 0.01, 0.02, 0.3, 0.0, 0.0, 0.0)) for k in range(10)]
        d += [pk(s, M.MAVLink_global_position_int_message(100 * k, 473977420 + s, 85455940, 492000, 4000, 50, 0, 0,
                                                          0)) for k in range(10)]
        d += [pk(s, M.MAVLink_heartbeat_message(2, 12, 129, 6 << 16, 4, 3)),
              pk(s, M.MAVLink_sys_status_message(1, 1, 1, 200, 12600, -1, 100, 0, 0, 0, 0, 0, 0))]
        out[s] = d
    for k in range(10):
        gpi = {s: pk(s, M.MAVLink_global_position_int_message(100 * k, 473977420 + s, 85455940, 492000, 4000, 50, 0,
                                                              0, 0)) for s in range(1, n + 1)}
        for s in range(1, n + 1):
            buf = b""
            for j, p in gpi.items():
                if j == s:
                    continue
                if len(buf) + len(p) > 1400:
                    out[s].append(buf)
                    buf = b""
                buf += p
            out[s].append(buf)
    return out


def _link_module(ref: str):
    """``apf_guidance/node/link.py`` at git revision ``ref``, imported beside this tree's."""
    import importlib.util
    import types

    src = subprocess.run(["git", "-C", str(REPO), "show", f"{ref}:apf_guidance/node/link.py"], capture_output=True,
                         text=True, check=True).stdout
    mod = types.ModuleType("apf_guidance.node._link_ref")
    mod.__package__ = "apf_guidance.node"
    mod.__spec__ = importlib.util.spec_from_loader(mod.__name__, loader=None)
    sys.modules[mod.__name__] = mod
    exec(compile(src, f"{ref}:apf_guidance/node/link.py", "exec"), mod.__dict__)
    return mod


def bench_link(ref: str, n: int, repeat: int) -> None:
    from apf_guidance.node import link as this_link
    from apf_guidance.node.world import swarm_roles

    ref_link = _link_module(ref)
    traffic = _traffic(n)
    sysids = list(range(1, n + 1))
    roles = swarm_roles(sysids)
    got = {"ref": 0, "this": 0}

    def links(mod) -> list:
        out = []
        for k, s in enumerate(sysids):
            ln = mod.UdpServerLink(s, 191, "127.0.0.1", 0)
            _, ln.skip_ids, ln.keep_src = roles[k]
            out.append(ln)
        return out

    def one_second(name: str, lns: list) -> float:
        count = [0]

        def cb(msg, wall, addr) -> None:
            count[0] += 1

        for ln in lns:
            ln._on_message = cb
        t0 = time.process_time()
        for ln in lns:
            on = ln._on_datagram
            for d in traffic[ln.sysid]:
                on(d, ("127.0.0.1", 1))
        got[name] = count[0]
        return time.process_time() - t0

    res: dict[str, list[float]] = {"ref": [], "this": []}
    for k in range(repeat):
        for name, mod in (("ref", ref_link), ("this", this_link)) if k % 2 == 0 else (("this", this_link),
                                                                                      ("ref", ref_link)):
            res[name].append(one_second(name, links(mod)))
    a, b = statistics.median(res["ref"]), statistics.median(res["this"])
    print(f"== link receive path, {n} nodes in one process, one simulated second of traffic "
          f"({sum(len(v) for v in traffic.values())} datagrams; load average {os.getloadavg()[0]:.1f}) ==")
    print(f"CPU s per simulated s, median of {repeat}: link.py at {ref} {a:.3f}, this tree {b:.3f}; this / ref = "
          f"{b / a:.2f}; messages handed on {got['ref']} / {got['this']}")


STEPS_SCRIPT = """
import sys, time
from apf_guidance.scenario import load_scenario
from sim_autopilot.config import EmulatorConfig
from sim_autopilot.emulator import Emulator
from sim_autopilot.testing import free_base_port
sc = load_scenario(sys.argv[1])
base = free_base_port(1101)
emu = Emulator(EmulatorConfig(base_port=base, gcs_port=base), sc)
emu.open()
emu.step(200)
tx0, c0 = sum(v.endpoint.tx_packets for v in emu.vehicles), time.process_time()
emu.step(int(sys.argv[2]))
sim_s = int(sys.argv[2]) * emu.dt_s
print((time.process_time() - c0) / sim_s, (sum(v.endpoint.tx_packets for v in emu.vehicles) - tx0) / sim_s / emu.n)
emu.close()
"""


def bench_steps(ref: str, this: Path, rounds: int, steps: int) -> None:
    base = _checkout(ref)
    scenario = REPO / "tests" / "e2e" / "configs" / "hundred_short.yaml"
    res: dict[str, list[tuple[float, float]]] = {"ref": [], "this": []}
    try:
        for k in range(rounds):
            for name, tree in (("ref", base), ("this", this)) if k % 2 == 0 else (("this", this), ("ref", base)):
                p = subprocess.run([sys.executable, "-c", STEPS_SCRIPT, str(scenario), str(steps)], cwd=tempfile.gettempdir(),
                                   env={**os.environ, "PYTHONPATH": str(tree)}, capture_output=True, text=True)
                cpu, tx = (float(x) for x in p.stdout.split()[-2:])
                res[name].append((cpu, tx))
    finally:
        if base != Path(ref):
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)
    a = statistics.median(c for c, _ in res["ref"])
    b = statistics.median(c for c, _ in res["this"])
    print(f"== emulator stepped, 100 vehicles, no input, {steps} steps x {rounds} rounds (load average "
          f"{os.getloadavg()[0]:.1f}) ==")
    print(f"CPU s per simulated s, median: {ref} {a:.3f}, {this} {b:.3f}; ratio {b / a:.2f}; datagrams per vehicle "
          f"per simulated s {res['ref'][0][1]:.1f} -> {res['this'][0][1]:.1f}")


def _checkout(ref: str) -> Path:
    """A git worktree of ``ref`` (or ``ref`` itself, if it is a folder holding a tree)."""
    if Path(ref, "sim_autopilot").is_dir():
        return Path(ref)
    path = Path(tempfile.mkdtemp(prefix="bench_hotpath_")) / "tree"
    subprocess.run(["git", "-C", str(REPO), "worktree", "add", "--detach", str(path), ref], check=True,
                   capture_output=True)
    return path


def _emulator_cpu(tree: Path, seconds: float, n: int) -> float:
    """This tree's bench_emulator.py (closed loop, per simulated second) on the emulator of ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree)}
    p = subprocess.run([sys.executable, str(REPO / "tools" / "bench_emulator.py"), "--n", str(n), "--seconds",
                        str(seconds)], cwd=tree, env=env, capture_output=True, text=True, timeout=seconds + 120)
    text = p.stdout + p.stderr
    m = re.search(r"emulator CPU: ([0-9.]+) s per simulated s", text)
    return float(m.group(1)) if m else float("nan")


def bench_emulator(ref: str, rounds: int, seconds: float, n: int, this: Path = REPO) -> None:
    base = _checkout(ref)
    try:
        label = subprocess.run(["git", "-C", str(REPO), "rev-parse", "--short", ref], capture_output=True,
                               text=True).stdout.strip() or "a folder"
        print(f"== emulator, {n} vehicles, {seconds:g} s windows: {ref} ({label}) vs this tree, {rounds} rounds ==")
        res: dict[str, list[float]] = {"ref": [], "this": []}
        for k in range(rounds):
            for name, tree in (("ref", base), ("this", this)) if k % 2 == 0 else (("this", this), ("ref", base)):
                load = os.getloadavg()[0]
                cpu = _emulator_cpu(tree, seconds, n)
                res[name].append(cpu)
                print(f"round {k + 1} {name:4s}: emulator {cpu:.3f} CPU s per simulated s, load {load:.1f}")
        a, b = statistics.median(res["ref"]), statistics.median(res["this"])
        print(f"median CPU s per simulated s: {ref} {a:.3f}, this tree {b:.3f}; this / ref = {b / a:.2f}")
    finally:
        if base != Path(ref):
            subprocess.run(["git", "-C", str(REPO), "worktree", "remove", "--force", str(base)], capture_output=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("which", nargs="*", default=["codec"], choices=["codec", "link", "steps", "emulator"])
    ap.add_argument("--repeat", type=int, default=7)
    ap.add_argument("--n", type=int, default=2000, help="codec: calls per round")
    ap.add_argument("--ref", default="HEAD", help="emulator: the git revision (or a tree's folder) to compare with")
    ap.add_argument("--this", type=Path, default=REPO, help="emulator: the tree compared with REF (default: this one)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=15.0)
    ap.add_argument("--steps", type=int, default=1000, help="steps: physics steps per round (200 per simulated s)")
    ap.add_argument("--vehicles", type=int, default=100)
    args = ap.parse_args(argv)
    if "codec" in args.which:
        bench_codec(args.repeat, args.n)
    if "link" in args.which:
        bench_link(args.ref, args.vehicles, args.repeat)
    if "steps" in args.which:
        bench_steps(args.ref, args.this, args.rounds, args.steps)
    if "emulator" in args.which:
        bench_emulator(args.ref, args.rounds, args.seconds, args.vehicles, args.this)
    return 0


if __name__ == "__main__":
    sys.exit(main())

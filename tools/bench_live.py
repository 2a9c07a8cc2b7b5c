#!/usr/bin/env python3
"""What the live view costs at 100 vehicles (prints numbers; no pass/fail).

One run, phases side by side: the emulator with 100 vehicles (``configs/hundred_uavs.yaml``, PX4) and, by
default, the 100 guidance nodes in one process (``--arm``: they take off and fly, sending their setpoints
and DEBUG_VECT arrows) run throughout; in phases ``A`` the emulator's ground-station traffic goes to a
port nobody reads, in phases ``B`` the live view listens there with a Foxglove WebSocket client subscribed
to every topic (so the scene is really built and sent). Per phase:

* the live view's scene rate (``/scene/vehicles`` messages the client received per second) and CPU
  (process time per wall second, from /proc);
* the emulator's and the nodes' CPU;
* the emulator's setpoint age p50 / p99 (simulated time from a setpoint's ``time_boot_ms`` to its arrival:
  the whole loop, only the setpoints of that phase) and its physics lag (max, and the share of wall time
  beyond 2 T), from a snapshot the emulator child writes at each phase boundary;
* what the emulator forwarded to the ground-station link (the nodes' DEBUG_VECT and HEARTBEAT), and the
  1-minute load average of the machine.

The emulator forwards a companion's messages only after it has heard someone on the ground-station link
(as the firmware does); routes are never forgotten, so an ``A`` phase after a ``B`` phase still forwards
(to nobody): A1 is "no view, no forwarding", A2 "forwarding, no view".

    python3 tools/bench_live.py                       # phases ABAB, 20 s each after a 20 s warm-up
    python3 tools/bench_live.py --phases ABAB --phase-s 30 --no-nodes   # the emulator alone (no setpoints)
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / "configs" / "hundred_uavs.yaml"
CLK = os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (its own, not its children's)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / CLK


# --------------------------------------------------------------------------------- the emulator child
def emulator_child(args: argparse.Namespace) -> int:
    """The emulator in its own process; SIGUSR1 writes a snapshot (setpoint-age histogram, lag) to
    ``--snapshot`` and restarts the lag maximum, so the parent gets per-phase numbers."""
    os.environ.setdefault("MAVLINK20", "1")
    sys.path.insert(0, str(REPO))
    import numpy as np

    from apf_guidance.scenario import load_scenario
    from sim_autopilot.config import build_config
    from sim_autopilot.emulator import Emulator
    from sim_autopilot.realtime import write_json_atomic

    sc = load_scenario(args.scenario)
    cfg = build_config(sc.emulator, {"base_port": args.base_port, "gcs_port": args.gcs_port, "vehicle_port_base": 0,
                                     "flavor": "px4", "stats_interval_s": 0}, str(args.scenario))
    emu = Emulator(cfg, sc)

    def snapshot() -> None:
        rt = emu.realtime
        hist = emu.setpoint_age_hist
        nz = np.flatnonzero(hist)
        write_json_atomic(args.snapshot, {
            "t_sim_s": emu.t_s, "wall": time.monotonic(), "hist": {int(k): int(hist[k]) for k in nz},
            "lag_max_s": rt.lag_max_s, "over_bound_wall_s": rt.over_bound_wall_s, "counted_wall_s": rt.counted_wall_s,
            "forwarded": int(sum(v.stats.get("forwarded_to_gcs", 0) for v in emu.vehicles)),
            "seq": snapshot.seq})
        snapshot.seq += 1
        rt.lag_max_s = 0.0

    snapshot.seq = 0

    async def run() -> None:
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGUSR1, snapshot)
        loop.add_signal_handler(signal.SIGTERM, emu.stop)
        task = asyncio.create_task(emu.run(None))
        while not emu.ready.is_set():
            await asyncio.sleep(0.01)
        print("emulator ready", flush=True)
        await task

    asyncio.run(run())
    return 0


class EmulatorProbe:
    """The parent's side of the child's snapshots."""

    def __init__(self, proc: subprocess.Popen, path: Path) -> None:
        self.proc, self.path, self.seq = proc, path, -1

    def take(self, timeout_s: float = 10.0) -> dict:
        self.proc.send_signal(signal.SIGUSR1)
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                snap = json.loads(self.path.read_text())
                if snap["seq"] > self.seq:
                    self.seq = snap["seq"]
                    return snap
            except (OSError, ValueError, KeyError):
                pass
            time.sleep(0.05)
        raise RuntimeError("the emulator child wrote no snapshot")


def phase_numbers(a: dict, b: dict) -> dict:
    """Setpoint ages (ms percentiles of the setpoints that arrived between snapshots a and b) and lag."""
    import numpy as np

    size = 1 + max([0, *map(int, a["hist"]), *map(int, b["hist"])])
    h = np.zeros(size, dtype=np.int64)
    for k, c in b["hist"].items():
        h[int(k)] += c
    for k, c in a["hist"].items():
        h[int(k)] -= c
    cum = np.cumsum(h)
    ages = ([float(np.searchsorted(cum, q * cum[-1])) for q in (0.5, 0.99)] if cum.size and cum[-1] > 0
            else [float("nan")] * 2)
    counted = b["counted_wall_s"] - a["counted_wall_s"]
    over = b["over_bound_wall_s"] - a["over_bound_wall_s"]
    return {"age_p50_ms": ages[0], "age_p99_ms": ages[1], "setpoints": int(cum[-1]) if cum.size else 0,
            "lag_max_ms": 1e3 * b["lag_max_s"], "over_bound_pct": 100.0 * over / counted if counted > 0 else float("nan"),
            "sim_per_wall": (b["t_sim_s"] - a["t_sim_s"]) / max(b["wall"] - a["wall"], 1e-9),
            "forwarded_per_s": (b["forwarded"] - a["forwarded"]) / max(b["wall"] - a["wall"], 1e-9)}


# --------------------------------------------------------------------------------- the live view + client
async def start_view(gcs_port: int, log) -> tuple[subprocess.Popen, int]:
    proc = subprocess.Popen([sys.executable, "-u", "-m", "apf_guidance.live", "--scenario", str(SCENARIO),
                             "--connect", f"udpin:127.0.0.1:{gcs_port}", "--port", "0"],
                            stdout=subprocess.PIPE, stderr=log, cwd=REPO)
    loop = asyncio.get_running_loop()
    while True:
        line = (await loop.run_in_executor(None, proc.stdout.readline)).decode()
        if not line:
            raise RuntimeError("the live view did not start (see its log)")
        if line.startswith("live: Foxglove WebSocket at ws://"):
            return proc, int(line.split("ws://", 1)[1].split()[0].rsplit(":", 1)[1])


class CountingClient:
    """A Foxglove WebSocket client that subscribes to every channel and counts messages per topic."""

    def __init__(self) -> None:
        self.counts: dict[str, int] = {}
        self.bytes = 0
        self._topics: dict[int, str] = {}
        self._channels: set[int] = set()
        self._task: asyncio.Task | None = None
        self._ws = None

    async def start(self, ws_port: int) -> None:
        from websockets.asyncio.client import connect

        self._ws = await connect(f"ws://127.0.0.1:{ws_port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                                 max_size=None)
        self._task = asyncio.create_task(self._run())

    async def _run(self) -> None:
        import struct

        async for frame in self._ws:
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    subs = []
                    for ch in msg["channels"]:
                        if ch["id"] in self._channels:     # advertised again: already subscribed
                            continue
                        self._channels.add(ch["id"])
                        sid = len(self._topics) + 1
                        self._topics[sid] = ch["topic"]
                        subs.append({"id": sid, "channelId": ch["id"]})
                    await self._ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))
                continue
            if frame[:1] == b"\x01":
                (sid,) = struct.unpack_from("<I", frame, 1)
                topic = self._topics.get(sid, "?")
                self.counts[topic] = self.counts.get(topic, 0) + 1
                self.bytes += len(frame)

    async def stop(self) -> None:
        if self._ws is not None:
            await self._ws.close()
        if self._task is not None:
            self._task.cancel()


# --------------------------------------------------------------------------------- the node's own cost
def debug_vector_cost(n: int = 3000) -> tuple[float, float]:
    """CPU microseconds the node spends per DEBUG_VECT send (components of a 100-row tick result, three
    encodes and packs; the link's sendto is not included) and per rate-limited (skipped) call."""
    import numpy as np

    sys.path.insert(0, str(REPO))
    from apf_guidance.node.debug_vectors import DebugVectors
    from apf_guidance.node.link import make_mav

    rows = np.random.default_rng(0).normal(size=(100, 3))
    field = type("Field", (), {"attraction": rows, "repulsion_obstacles": rows, "repulsion_threats": rows,
                               "interaction": rows, "accel_mps2": rows})()
    res = type("Result", (), {"field": field, "accel_ned_mps2": rows})()
    mav = make_mav(3, 191)
    every = DebugVectors(mav, lambda m: m.pack(mav), 1.0, rate_hz=1e9)
    every.after_tick(0.0, res, 0)
    t0 = time.process_time()
    for k in range(n):
        every.after_tick(1.0 + k, res, k % 100)
    sent_us = 1e6 * (time.process_time() - t0) / n
    limited = DebugVectors(mav, lambda m: m.pack(mav), 1.0, rate_hz=5.0)
    limited.after_tick(0.0, res, 0)
    t0 = time.process_time()
    for k in range(100 * n):
        limited.after_tick(0.001 * (k % 10), res, 0)
    return sent_us, 1e6 * (time.process_time() - t0) / (100 * n)


# --------------------------------------------------------------------------------- the run
async def bench(args: argparse.Namespace) -> None:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sent_us, skipped_us = debug_vector_cost()
    print(f"node: {sent_us:.1f} us CPU per DEBUG_VECT send (3 messages), {skipped_us:.2f} us per rate-limited call; "
          f"100 vehicles at 5 Hz: {100 * 5 * sent_us / 1e4:.2f} % of one core", flush=True)
    # a range below the ephemeral ports: the emulator's own sockets (port 0) cannot land in the nodes' range
    sys.path.insert(0, str(REPO))
    from sim_autopilot.testing import free_base_port

    base = args.base_port or free_base_port(102)
    gcs_port = base            # the emulator's default: the nodes listen on base + sysid
    snap_path = out / "emulator_snapshot.json"
    logs = {k: open(out / f"{k}.log", "ab") for k in ("emulator", "nodes", "live")}  # noqa: SIM115
    emu = subprocess.Popen([sys.executable, str(Path(__file__).resolve()), "--emulator-child", "--scenario", str(SCENARIO),
                            "--base-port", str(base), "--gcs-port", str(gcs_port), "--snapshot", str(snap_path)],
                           stdout=subprocess.PIPE, stderr=logs["emulator"], cwd=REPO)
    procs = [emu]
    try:
        loop = asyncio.get_running_loop()
        line = (await loop.run_in_executor(None, emu.stdout.readline)).decode()
        if "ready" not in line:
            raise RuntimeError(f"emulator did not start (see {out / 'emulator.log'})")
        nodes = None
        if not args.no_nodes:
            nodes = subprocess.Popen([sys.executable, "-m", "apf_guidance.node.cli", "--sysid", "1-100", "--base-port",
                                      str(base), "--config", str(SCENARIO), "--arm"],
                                     stdout=logs["nodes"], stderr=subprocess.STDOUT, cwd=REPO)
            procs.append(nodes)
        print(f"warm-up {args.warmup_s:g} s (100 vehicles{', 100 nodes taking off' if nodes else ', no nodes'}) ...",
              flush=True)
        await asyncio.sleep(args.warmup_s)
        probe = EmulatorProbe(emu, snap_path)
        rows = []
        for k, kind in enumerate(args.phases):
            view = client = None
            if kind == "B":
                view, ws_port = await start_view(gcs_port, logs["live"])
                client = CountingClient()
                await client.start(ws_port)
                await asyncio.sleep(2.0)          # subscribed, scene flowing, the view's HEARTBEAT heard
            s0 = probe.take()
            load0 = os.getloadavg()[0]
            t0 = time.monotonic()
            c0 = {name: cpu_s(p.pid) for name, p in (("emulator", emu), ("nodes", nodes), ("view", view)) if p}
            c0["client"] = time.process_time()     # this process: the WebSocket client (a Foxglove app's part)
            n0 = dict(client.counts) if client else {}
            b0 = client.bytes if client else 0
            await asyncio.sleep(args.phase_s)
            wall = time.monotonic() - t0
            c1 = {name: cpu_s(p.pid) for name, p in (("emulator", emu), ("nodes", nodes), ("view", view)) if p}
            c1["client"] = time.process_time()
            s1 = probe.take()
            row = {"phase": f"{kind}{args.phases[:k + 1].count(kind)}", "wall_s": wall,
                   "load1": 0.5 * (load0 + os.getloadavg()[0]),
                   **{f"{name}_cpu_pct": 100.0 * (c1[name] - c0[name]) / wall for name in c1},
                   **phase_numbers(s0, s1)}
            if client:
                row["scene_hz"] = (client.counts.get("/scene/vehicles", 0) - n0.get("/scene/vehicles", 0)) / wall
                row["forces_hz"] = (client.counts.get("/scene/forces", 0) - n0.get("/scene/forces", 0)) / wall
                row["ws_kB_s"] = (client.bytes - b0) / wall / 1e3
                await client.stop()
            if view is not None:
                view.terminate()
                rest = (await loop.run_in_executor(None, view.stdout.read)).decode()
                view.wait(10)
                row["view_summary"] = next((ln for ln in rest.splitlines() if ln.startswith("live: ") and "frames" in ln), "")
            rows.append(row)
            print(json.dumps(row), flush=True)
        report(rows, args)
    finally:
        for p in reversed(procs):
            if p.poll() is None:
                p.terminate()
                try:
                    p.wait(15)
                except subprocess.TimeoutExpired:
                    p.kill()
        for f in logs.values():
            f.close()


def report(rows: list[dict], args: argparse.Namespace) -> None:
    def f(x, fmt="{:.1f}"):
        return "-" if x is None or x != x else fmt.format(x)

    print(f"\n100 vehicles, {args.phase_s:g} s phases; A: no live view, B: live view + a client on every topic; "
          f"CPU = process time per wall second (% of one core); emu CPU s / sim s: the emulator's work per "
          f"simulated second, which a machine too busy to keep real time does not hide; lag max: how far the "
          f"physics is behind the wall clock (it accumulates while not real time)")
    head = ("phase", "load1", "view Hz", "view CPU %", "client CPU %", "ws kB/s", "emu CPU %", "emu CPU s / sim s", "nodes CPU %",
            "age p50/p99 ms", "lag max ms", ">2T %", "sim/wall", "fwd/s")
    print(" | ".join(head))
    print(" | ".join("---" for _ in head))
    for r in rows:
        print(" | ".join([r["phase"], f(r["load1"]), f(r.get("scene_hz")), f(r.get("view_cpu_pct")),
                          f(r.get("client_cpu_pct")), f(r.get("ws_kB_s"), "{:.0f}"),
                          f(r.get("emulator_cpu_pct")),
                          f(r["emulator_cpu_pct"] / 100 / r["sim_per_wall"] if r["sim_per_wall"] > 0 else None, "{:.2f}"),
                          f(r.get("nodes_cpu_pct")),
                          f"{f(r['age_p50_ms'], '{:.0f}')} / {f(r['age_p99_ms'], '{:.0f}')}",
                          f(r["lag_max_ms"], "{:.0f}"), f(r["over_bound_pct"]), f(r["sim_per_wall"], "{:.2f}"),
                          f(r["forwarded_per_s"], "{:.0f}")]))
    for r in rows:
        if r.get("view_summary"):
            print(f"{r['phase']}: {r['view_summary']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--phases", default="ABAB", help="A: without the live view, B: with it (default ABAB)")
    ap.add_argument("--phase-s", type=float, default=20.0, help="wall seconds per phase (default 20)")
    ap.add_argument("--warmup-s", type=float, default=20.0, help="wall seconds before the first phase (default 20)")
    ap.add_argument("--no-nodes", action="store_true", help="the emulator alone with its GCS stream (no setpoints)")
    ap.add_argument("--base-port", type=int, default=None, help="the emulator's base port (default: from the OS)")
    ap.add_argument("--out", default="runs/bench_live", help="folder for the processes' logs")
    ap.add_argument("--emulator-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--scenario", default=str(SCENARIO), help=argparse.SUPPRESS)
    ap.add_argument("--gcs-port", type=int, default=None, help=argparse.SUPPRESS)
    ap.add_argument("--snapshot", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.emulator_child:
        return emulator_child(args)
    if set(args.phases) - {"A", "B"}:
        ap.error("--phases: a string of A and B")
    asyncio.run(bench(args))
    return 0


if __name__ == "__main__":
    sys.exit(main())

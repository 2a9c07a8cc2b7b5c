"""Benchmark the emulator: N vehicles in one process, LOCAL_POSITION_NED at 50 Hz each, neighbour relay,
and a setpoint in for every LOCAL_POSITION_NED out (as the nodes answer; ``--paced``: 50 Hz of wall time)
from one load-generator process; prints CPU use per simulated second and achieved rates.

    python tools/bench_emulator.py --n 100 --seconds 20 [--relay-rate 10] [--no-relay-batch] [--hogs 2]

Numbers, not assertions: the emulator runs in a subprocess (its CPU time is measured from /proc), the
load generator in this process (one socket per vehicle, udpin on BASE+S, like N guidance nodes).
``--hogs K`` runs K busy-loop processes beside it (a loaded companion computer); the emulator's own
real-time verdict (its --stats-file) is printed at the end.
"""

from __future__ import annotations

import argparse
import json
import os
import selectors
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sim_autopilot.testing import free_base_port


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--relay-rate", type=float, default=10.0)
    ap.add_argument("--no-relay-batch", action="store_true")
    ap.add_argument("--setpoint-rate", type=float, default=50.0)
    ap.add_argument("--hogs", type=int, default=0, help="CPU-hog processes to run beside the emulator")
    ap.add_argument("--paced", action="store_true",
                    help="setpoints at --setpoint-rate of wall time, not one per LOCAL_POSITION_NED (on a loaded "
                         "machine a lagging emulator then gets more setpoints per simulated second)")
    args = ap.parse_args()
    load0 = os.getloadavg()[0]
    stats_file = Path(tempfile.mkdtemp(prefix="bench_emulator_")) / "stats.json"
    hogs = [subprocess.Popen([sys.executable, "-c", "while 1: pass"]) for _ in range(args.hogs)]
    n = args.n
    base = free_base_port(n + 1)  # the GCS port and one guidance port per vehicle
    cmd = [sys.executable, "-m", "sim_autopilot", "--n", str(n), "--base-port", str(base), "--vehicle-port-base", "0",
           "--relay-rate", str(args.relay_rate), "--stats-interval", "0", "--stats-file", str(stats_file)]
    if args.no_relay_batch:
        cmd.append("--no-relay-batch")
    sel = selectors.DefaultSelector()
    socks = {}
    for s in range(1, n + 1):
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
        sock.bind(("127.0.0.1", base + s))
        sock.setblocking(False)
        sel.register(sock, selectors.EVENT_READ, s)
        socks[s] = sock
    # stderr to a file: a pipe read only at the end fills up (64 KiB) and blocks the emulator's logging
    err_file = open(stats_file.with_name("emulator.log"), "w+")  # noqa: SIM115 - closed in finally
    proc = subprocess.Popen(cmd, stderr=err_file, text=True)
    enc = mavlink.MAVLink(None, 245, 190)
    packets = {s: mavlink.MAVLink_set_position_target_local_ned_message(0, s, 1, 1, 3135, 0, 0, 0, 0, 0, 0, 0, 0, 0,
                                                                         0, 0).pack(enc) for s in socks}
    addr: dict[int, tuple] = {}
    lpn = relay = other = 0
    sim_ms = 0          # the newest time_boot_ms seen (the emulator's simulated time)
    warm_s = 3.0  # after the emulator's first datagram (its start-up, imports included, can take seconds)
    t_start = None
    cpu0 = None
    next_sp = time.monotonic()
    period = 1.0 / args.setpoint_rate
    sent_sp = 0
    try:
        while True:
            now = time.monotonic()
            if t_start is None and addr:
                t_start = next_sp = now
            if cpu0 is None and t_start is not None and now - t_start >= warm_s:
                cpu0, t0, lpn, relay, other, sent_sp = _cpu_s(proc.pid), now, 0, 0, 0, 0
                sim0_ms = sim_ms
            if cpu0 is not None and now - t0 >= args.seconds:
                break
            if args.paced and now >= next_sp:
                next_sp += period
                for s, a in addr.items():
                    socks[s].sendto(packets[s], a)
                    sent_sp += 1
            for key, _ in sel.select(timeout=max(0.0, min(next_sp - time.monotonic(), 0.01))):
                sock = key.fileobj
                while True:
                    try:
                        data, a = sock.recvfrom(65536)
                    except BlockingIOError:
                        break
                    addr.setdefault(key.data, a)
                    i, end = 0, len(data)
                    while i + 12 <= end and data[i] == 0xFD:  # cheap MAVLink 2 framing: count, don't decode
                        msgid = data[i + 7] | data[i + 8] << 8 | data[i + 9] << 16
                        if msgid == 32:
                            lpn += 1
                            if not args.paced:
                                sock.sendto(packets[key.data], a)
                                sent_sp += 1
                            sim_ms = max(sim_ms, int.from_bytes(data[i + 10:i + 14], "little"))
                        elif msgid == 33 and data[i + 5] != key.data:
                            relay += 1
                        else:
                            other += 1
                        i += 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        elapsed = time.monotonic() - t0
        cpu = _cpu_s(proc.pid) - cpu0
        sim_s = (sim_ms - sim0_ms) / 1000.0
    finally:
        proc.terminate()
        proc.wait(timeout=20)
        err_file.seek(0)
        err = err_file.read()
        err_file.close()
        for h in hogs:
            h.kill()
            h.wait()
    stats = [line for line in err.splitlines() if line.startswith("sim_autopilot t=")]
    print(f"load average before: {load0:.1f}; vehicles {n}, relay {args.relay_rate:g} Hz {'unbatched' if args.no_relay_batch else 'batched'}, "
          f"window {elapsed:.1f} s")
    # per simulated second: on a loaded machine the share of a core is what the scheduler gave, not the need
    print(f"emulator CPU: {cpu / max(sim_s, 1e-9):.3f} s per simulated s ({sim_s:.1f} simulated s in "
          f"{elapsed:.1f} s wall: {100 * cpu / elapsed:.0f}% of one core)")
    print(f"LOCAL_POSITION_NED received: {lpn / elapsed / n:.1f} Hz per vehicle (target 50)")
    print(f"neighbour GLOBAL_POSITION_INT received: {relay / elapsed / n:.0f} msgs/s per vehicle "
          f"(target {args.relay_rate * (n - 1):.0f})")
    if stats:
        print("emulator:", stats[-1])
    print(f"setpoints sent: {sent_sp / elapsed / n:.1f} Hz per vehicle; other messages {other / elapsed:.0f}/s")
    if stats_file.exists():
        rep = json.loads(stats_file.read_text())
        print(f"emulator verdict: {'real time' if rep['real_time'] else 'NOT real time'} (lag max "
              f"{rep['lag_max_s']:.3f} sim-s, beyond {rep['lag_bound_s']:g} s for {100 * rep['lag_over_bound_frac']:.1f} % "
              f"of {rep['wall_s']:.1f} s; setpoints superseded {rep['setpoints_superseded']}, expired "
              f"{rep['setpoints_expired']}){f' with {args.hogs} CPU hogs' if args.hogs else ''}")


if __name__ == "__main__":
    main()

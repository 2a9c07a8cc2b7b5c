"""spawn_cluster.py as an operator runs it: a ground station beside the cluster sees and commands every
vehicle, a ground station holding the default port does not stop the run, and SIGINT, double SIGINT,
SIGTERM and SIGHUP stop every child with an "interrupted" summary and the conventional exit status.

Real subprocesses on 127.0.0.1 (run the suite in a network namespace: fixed ports cannot collide);
readiness comes from spawn_cluster's own output lines and MAVLink traffic, never from sleeps.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim_autopilot.testing import free_base_port

REPO = Path(__file__).resolve().parents[2]
THREE = REPO / "tests" / "e2e" / "configs" / "three_short.yaml"
pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]
os.environ.setdefault("MAVLINK20", "1")


class Cluster:
    """spawn_cluster.py as a subprocess whose output lines are collected as they come."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(
            [sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--scenario", str(THREE), "--out", str(out),
             "--no-figures", "--base-port", str(free_base_port(8)), *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:          # bytes: a carriage return would survive (text mode translates it)
            with self._cond:
                self.lines.append(raw.decode(errors="replace").rstrip("\n"))
                self._cond.notify_all()
        with self._cond:
            self._cond.notify_all()

    def text(self) -> str:
        with self._cond:
            return "\n".join(self.lines)

    def wait_line(self, needle: str, timeout_s: float = 120.0) -> None:
        t_end = time.monotonic() + timeout_s
        with self._cond:
            while not any(needle in ln for ln in self.lines):
                left = t_end - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and not self._reader.is_alive()):
                    raise AssertionError(f"no line with {needle!r}:\n" + "\n".join(self.lines[-40:]))
                self._cond.wait(min(left, 0.5))

    def finish(self, timeout_s: float = 90.0) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
            kill_children(self.out)
        self._reader.join(10)
        return rc


def children(out: Path) -> list[int]:
    """Every process whose command line names the run folder (the emulator and the nodes log there)."""
    pids = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if str(out) in cmd and "spawn_cluster.py" not in cmd:
            pids.append(int(d.name))
    return pids


def kill_children(out: Path) -> None:
    """Test hygiene only (after the assertions): never leave a child of a failed test behind."""
    for pid in children(out):
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def _assert_interrupted(c: Cluster, rc: int, sig: signal.Signals) -> None:
    text = c.text()
    assert rc == 128 + sig, text[-3000:]
    assert "\r" not in text, "piped output must be plain lines, not a \\r progress line"
    assert f"result: interrupted ({sig.name})" in text, text[-3000:]
    assert "result: FAIL" not in text and "Traceback" not in text, text[-3000:]
    assert children(c.out) == [], "children survived spawn_cluster"


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_every_child_and_the_summary_says_interrupted(tmp_path, sig):
    c = Cluster(tmp_path / "run", "--gcs-out", "none")
    try:
        c.wait_line("all 3 vehicles heard")
        running = children(c.out)
        assert len(running) >= 4, running           # the emulator and three nodes
        c.proc.send_signal(sig)
    finally:
        rc = c.finish()
    _assert_interrupted(c, rc, sig)
    assert (c.out / "emulator.log").read_text().count("truth:") == 1    # the emulator stopped cleanly, last


def test_a_second_sigint_kills_the_children_at_once(tmp_path):
    c = Cluster(tmp_path / "run", "--gcs-out", "none")
    try:
        c.wait_line("all 3 vehicles heard")
        assert len(children(c.out)) >= 4
        c.proc.send_signal(signal.SIGINT)
        c.wait_line("SIGINT: stopping every child")
        c.proc.send_signal(signal.SIGINT)
    finally:
        rc = c.finish()
    _assert_interrupted(c, rc, signal.SIGINT)


def test_a_ground_station_beside_the_cluster_sees_every_vehicle_and_commands_one(tmp_path):
    from pymavlink import mavutil

    gcs = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190,
                                     dialect="ardupilotmega")
    port = gcs.port.getsockname()[1]
    c = Cluster(tmp_path / "run", "--gcs-out", f"127.0.0.1:{port}")
    try:
        beats, positions = set(), set()
        t_end = time.monotonic() + 120
        while (beats != {1, 2, 3} or positions != {1, 2, 3}) and time.monotonic() < t_end:
            m = gcs.recv_match(type=["HEARTBEAT", "GLOBAL_POSITION_INT"], blocking=True, timeout=1.0)
            if m is not None and m.get_srcComponent() == 1:
                (beats if m.get_type() == "HEARTBEAT" else positions).add(m.get_srcSystem())
        assert beats == {1, 2, 3} and positions == {1, 2, 3}, (beats, positions, c.text()[-2000:])
        # a command from the ground station reaches vehicle 2 through the relay, and its ACK comes back
        ack = None
        for confirmation in range(5):
            gcs.mav.command_long_send(2, 1, 511, confirmation, 30, 200000, 0, 0, 0, 0, 0)  # ATTITUDE at 5 Hz
            t_end = time.monotonic() + 2.0
            while ack is None and time.monotonic() < t_end:
                m = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.5)
                if m is not None and m.get_srcSystem() == 2 and m.command == 511 and m.target_system == 255:
                    ack = m
            if ack is not None:
                break
        assert ack is not None and ack.result == 0, ack
        c.wait_line("seen 3/3", 30)                # a periodic progress line, as plain text when piped
        c.proc.send_signal(signal.SIGINT)
    finally:
        rc = c.finish()
        gcs.close()
    _assert_interrupted(c, rc, signal.SIGINT)


def test_a_ground_station_holding_the_default_port_does_not_stop_the_run(tmp_path):
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        holder.bind(("127.0.0.1", 14550))          # QGroundControl's port; if taken, someone already holds it
        holder.settimeout(60)
    except OSError:
        holder.close()
        holder = None
    c = Cluster(tmp_path / "run")                  # default --gcs-out 127.0.0.1:14550
    try:
        c.wait_line("all 3 vehicles heard")
        if holder is not None:
            data = holder.recv(65536)              # the cluster's traffic reaches whoever holds the port
            assert data[:1] in (b"\xfd", b"\xfe")
        c.proc.send_signal(signal.SIGTERM)
    finally:
        rc = c.finish()
        if holder is not None:
            holder.close()
    assert "Errno 98" not in c.text() and "Address already in use" not in c.text()
    _assert_interrupted(c, rc, signal.SIGTERM)


def test_a_vehicle_port_taken_by_another_program_is_named_and_nothing_flies(tmp_path):
    base = free_base_port(8)
    holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    holder.bind(("127.0.0.1", base + 1000 + 2))    # vehicle 2's socket (base + 1000 + sysid)
    try:
        p = subprocess.run([sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--scenario", str(THREE),
                            "--out", str(tmp_path / "run"), "--no-figures", "--base-port", str(base)],
                           capture_output=True, text=True, cwd=REPO, timeout=120)
    finally:
        holder.close()
    assert p.returncode == 1
    assert f"cannot bind its UDP ports ([Errno 98] Address already in use (127.0.0.1:{base + 1002}))" in p.stderr
    assert "pick another --base-port" in p.stderr
    assert "guidance process(es) started" not in p.stdout + p.stderr      # no node was started
    assert "ground-truth log" not in p.stderr and "Traceback" not in p.stderr
    sys.path.insert(0, str(REPO / "tools"))
    import spawn_cluster

    log = tmp_path / "emulator.log"     # an emulator that failed on its log file is retried without it instead
    log.write_text("sim-autopilot: cannot open sockets: [Errno 13] Permission denied: '/x/emulator.mcap'\n")
    assert spawn_cluster._cannot_bind(log) is None


def test_each_run_gets_its_own_folder_and_an_explicit_out_is_moved_aside(tmp_path):
    sys.path.insert(0, str(REPO / "tools"))
    import spawn_cluster

    runs = tmp_path / "runs"
    a, note = spawn_cluster.new_run_folder(None, runs, "cluster-x-px4", "20260101-000000")
    b, _ = spawn_cluster.new_run_folder(None, runs, "cluster-x-px4", "20260101-000000")
    assert a != b and a.is_dir() and b.is_dir() and note is None
    assert (runs / "cluster-latest").resolve() == b.resolve()
    out = tmp_path / "mine"
    out.mkdir()
    (out / "emulator.mcap").write_text("previous run")
    again, note = spawn_cluster.new_run_folder(out, runs, "cluster-x-px4", "20260101-000001")
    assert again == out and not any(out.iterdir())
    moved = [p for p in tmp_path.iterdir() if p.name.startswith("mine-")]
    assert len(moved) == 1 and (moved[0] / "emulator.mcap").read_text() == "previous run"
    assert str(moved[0]) in note


def _live_test_module():
    """tests/apf_guidance/test_live.py's Foxglove WebSocket client (a test module: loaded by path)."""
    import importlib.util

    path = REPO / "tests" / "apf_guidance" / "test_live.py"
    spec = importlib.util.spec_from_file_location("live_client_for_spawn_cluster", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod
    spec.loader.exec_module(mod)
    return mod


def test_live_view_beside_the_cluster_shows_every_vehicle(tmp_path):
    """``--live PORT``: the live view hears the cluster as one more ground station of the relay; a Foxglove
    WebSocket client sees every vehicle of the run, and the view stops with the run."""
    pytest.importorskip("websockets")
    import asyncio

    live = _live_test_module()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ws_port = s.getsockname()[1]
    c = Cluster(tmp_path / "run", "--gcs-out", "none", "--live", str(ws_port))
    try:
        c.wait_line("live view: open ws://")
        c.wait_line("all 3 vehicles heard")

        async def watch() -> dict:
            ws = await live._client(ws_port)
            try:
                fc = live.FoxgloveClient(ws)
                await fc.pump(lambda f: len(live._vehicles(f)) == 3, 60)
                return live._vehicles(fc)
            finally:
                await ws.close()

        seen = asyncio.run(watch())
        assert sorted(seen) == [1, 2, 3]
        c.proc.send_signal(signal.SIGINT)
        c.finish()
    finally:
        if c.proc.poll() is None:
            c.proc.kill()
        kill_children(c.out)
    assert children(c.out) == []


def _wait_logs(out: Path, needle: str, count: int = 1, timeout_s: float = 90.0) -> None:
    """Until every node's log holds ``needle`` at least ``count`` times (the nodes' own event lines)."""
    t_end = time.monotonic() + timeout_s
    logs = [out / f"node_{s}.log" for s in (1, 2, 3)]
    while time.monotonic() < t_end:
        if all(p.exists() and p.read_text(errors="replace").count(needle) >= count for p in logs):
            return
        time.sleep(0.2)
    raise AssertionError(f"not every node logged {needle!r} x{count}: "
                         + " | ".join(p.read_text(errors="replace")[-500:] for p in logs if p.exists()))


def test_swarm_hold_then_resume_every_vehicle_from_a_ground_station(tmp_path):
    """tools/swarm.py hold / resume through spawn_cluster's ground-station relay: every ArduCopter answers and
    switches to BRAKE, every node sees a pilot's takeover and stops commanding; resume hands back (GUIDED)."""
    gcs = free_base_port(1)
    c = Cluster(tmp_path / "run", "--flavor", "ardupilot", "--hold", "120", "--gcs-out", f"127.0.0.1:{gcs}")

    def swarm(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, str(REPO / "tools" / "swarm.py"), *args, "--connect",
                               f"udpin:127.0.0.1:{gcs}"], capture_output=True, text=True, timeout=60, cwd=REPO)

    try:
        c.wait_line("all 3 vehicles heard")
        _wait_logs(c.out, "in control (GUIDED)")
        r = swarm("hold")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "hold: 3/3 accepted" in r.stdout and r.stdout.count("now in BRAKE") == 3, r.stdout
        _wait_logs(c.out, "pilot took over (BRAKE)")
        r = swarm("resume")
        assert r.returncode == 0 and r.stdout.count("now in GUIDED") == 3, r.stdout + r.stderr
        _wait_logs(c.out, "in control (GUIDED)", count=2)
        c.proc.send_signal(signal.SIGINT)
        c.finish()
    finally:
        if c.proc.poll() is None:
            c.proc.kill()
        kill_children(c.out)

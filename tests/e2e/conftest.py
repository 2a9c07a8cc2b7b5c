"""End-to-end helpers: child processes in their own process groups (always killed), a ground station."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

from apf_guidance.frames import GeoOrigin, geodetic_to_ned  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
CONFIGS = Path(__file__).resolve().parent / "configs"


class Procs:
    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.procs: dict[str, subprocess.Popen] = {}

    def start(self, name: str, args: list[str]) -> subprocess.Popen:
        f = open(self.folder / f"{name}.log", "wb")  # noqa: SIM115
        p = subprocess.Popen([sys.executable, *args], stdout=f, stderr=subprocess.STDOUT, cwd=REPO,
                             start_new_session=True)
        p._f = f  # type: ignore[attr-defined]
        self.procs[name] = p
        return p

    def send_signal(self, name: str, sig: int) -> None:
        p = self.procs[name]
        try:
            os.killpg(p.pid, sig)
        except ProcessLookupError:
            pass

    def stop(self, name: str, sig: int = signal.SIGTERM, wait_s: float = 10.0) -> None:
        p = self.procs[name]
        self.send_signal(name, sig)
        try:
            p.wait(wait_s)
        except subprocess.TimeoutExpired:
            self.send_signal(name, signal.SIGKILL)
            p.wait(5)
        self.send_signal(name, signal.SIGKILL)
        p._f.close()  # type: ignore[attr-defined]

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def stop_all(self) -> None:
        for name, p in list(self.procs.items()):
            if not p._f.closed:  # type: ignore[attr-defined]
                self.stop(name)


@pytest.fixture
def procs(tmp_path):
    pr = Procs(tmp_path)
    try:
        yield pr
    finally:
        pr.stop_all()


class Gcs:
    """A ground station on 127.0.0.1:BASE: vehicle positions (GLOBAL_POSITION_INT), modes, commands."""

    def __init__(self, base_port: int, home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)) -> None:
        self.base = base_port
        self.home = GeoOrigin(*home)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", base_port))
        self.sock.setblocking(False)
        self.mav = mavlink.MAVLink(None, 255, 190)
        self.mav.robust_parsing = True
        self.pos: dict[int, np.ndarray] = {}
        self.mode: dict[int, int] = {}
        self.armed: dict[int, bool] = {}
        self.t_s = 0.0
        self.min_sep = np.inf
        self.texts: list[tuple[int, str]] = []
        self._asked: dict[int, float] = {}

    def poll(self, duration_s: float = 0.0) -> None:
        t_end = time.monotonic() + duration_s
        while True:
            try:
                data, addr = self.sock.recvfrom(65536)
            except BlockingIOError:
                if time.monotonic() >= t_end:
                    break
                time.sleep(0.005)
                continue
            for m in self.mav.parse_buffer(data) or []:
                mid, src = m.get_msgId(), m.get_srcSystem()
                if mid == 33:
                    self.pos[src] = geodetic_to_ned(m.lat * 1e-7, m.lon * 1e-7, m.alt * 1e-3, self.home)
                    self.t_s = max(self.t_s, m.time_boot_ms * 1e-3)
                elif mid == 0 and m.get_srcComponent() == 1:
                    self.mode[src], self.armed[src] = m.custom_mode, bool(m.base_mode & 128)
                    if src not in self.pos and time.monotonic() - self._asked.get(src, -1e9) > 1.0:
                        # ArduCopter streams no position until asked: ask as a ground station does (5 Hz)
                        self._asked[src] = time.monotonic()
                        ask = self.mav.command_long_encode(src, 1, 511, 0, 33, 200000, 0, 0, 0, 0, 0)
                        self.sock.sendto(ask.pack(self.mav), addr)
                elif mid == 253:
                    self.texts.append((src, m.text))
        if len(self.pos) > 1:
            p = np.array([v for v in self.pos.values() if v[2] < -0.5])
            if len(p) > 1:
                d = np.linalg.norm(p[:, None] - p[None], axis=2)
                d[np.diag_indices(len(p))] = np.inf
                self.min_sep = min(self.min_sep, float(d.min()))

    def wait(self, pred, timeout_s: float, what: str) -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            self.poll(0.05)
            if pred():
                return
        raise AssertionError(f"timed out waiting for {what}; positions {self.pos}, modes {self.mode}")

    def wait_sim(self, duration_s: float, timeout_s: float, what: str) -> None:
        """Wait until the vehicles' own clock (GLOBAL_POSITION_INT time_boot_ms) has run ``duration_s``: on a
        busy machine the emulator falls behind the wall clock, and a wall-clock wait sees less flight."""
        self.poll(0.0)
        t0 = self.t_s
        self.wait(lambda: self.t_s >= t0 + duration_s, timeout_s, f"{duration_s} s of vehicle time ({what})")

    def command(self, sysid: int, cmd: int, *params: float) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        msg = self.mav.command_long_encode(sysid, 1, cmd, 0, *p)
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.base + 1000 + sysid))

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def gcs_factory():
    made = []

    def factory(base_port: int) -> Gcs:
        g = Gcs(base_port)
        made.append(g)
        return g

    yield factory
    for g in made:
        g.close()


def emulator_args(config: Path | str, base: int, *extra: str, flavor: str = "px4", speedup: float = 1.0,
                  log: Path | None = None) -> list[str]:
    args = ["-m", "sim_autopilot", "--scenario", str(config), "--flavor", flavor, "--base-port", str(base),
            "--speedup", str(speedup), "--duration", "300", "-v", *extra]
    if log is not None:
        args += ["--log", str(log)]
    return args


def node_args(config: Path | str, sysid: str, base: int, *extra: str, log: Path | None = None) -> list[str]:
    args = ["-m", "apf_guidance.node.cli", "--sysid", sysid, "--base-port", str(base), "--config", str(config),
            "-v", *extra]
    if log is not None:
        args += ["--log", str(log)]
    return args


NOT_REAL_TIME = 3   # spawn_cluster's exit status when the emulator or a node fell behind real time (docs/cluster.md)


def skip_if_not_real_time(rc: int, text: str) -> None:
    """A run that says it was not real time (exit 3, with its own numbers) tested the loaded machine, not
    the algorithm: skip with its verdict line. Exit 3 without that line is a bug and fails."""
    if rc == NOT_REAL_TIME:
        verdict = [ln for ln in text.splitlines() if "not real time" in ln.lower()]
        assert verdict, text[-3000:]
        pace = [ln.strip() for ln in text.splitlines() if ln.startswith(("emulator lag", "nodes' pace"))]
        pytest.skip(" | ".join([f"run was not real time on this machine: {verdict[-1].strip()}", *pace]))


"""Issue 11 items 1-2: the formation change with neighbours heard only through a MAVLink router per vehicle (the
emulator's internal relay off), on loopback and in network namespaces with an impaired mesh and a partition.

Six vehicles (tests/e2e/configs/net_six.yaml) at --speedup 0.5 (APF_E2E_NET_SPEEDUP), so that six nodes, six routers, the radio and the
emulator keep real time on two cores (the mesh delay is scaled to stay 50 +- 20 ms of vehicle time). The mesh is
impaired by ``tc netem`` when the kernel has sch_netem and by tools/mesh_radio.py (user space) otherwise: the
test ids say which. Ground truth is the emulator's (``truth:`` line). A run the emulator reports as not real time
(spawn_cluster exit 3) skips: its collisions or late arrivals say nothing about the network or the algorithm.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from sim_autopilot.testing import free_base_port

from .conftest import skip_if_not_real_time

REPO = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(REPO / "tools"))
import vehicle_network as vn  # noqa: E402

SIX = REPO / "tests" / "e2e" / "configs" / "net_six.yaml"
NO_NETNS = vn.netns_unavailable_reason("net-") if sys.platform == "linux" else "network namespaces are Linux only"
NO_NETEM = vn.netem_unavailable_reason("net-") if NO_NETNS is None else NO_NETNS
IMPAIRMENT = "netem" if NO_NETEM is None else "userspace-radio"
needs_netns = pytest.mark.skipif(NO_NETNS is not None, reason=f"no network namespaces here: {NO_NETNS}")
pytestmark = [pytest.mark.slow, pytest.mark.timeout(400)]
SPEEDUP = os.environ.get("APF_E2E_NET_SPEEDUP", "0.5")      # e.g. 0.25 on a machine busy with other work


def _children(out: Path) -> list[int]:
    """Processes whose command line names the run folder (routers, radio, serial lines, nodes, emulator)."""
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


class Run:
    """spawn_cluster.py as a subprocess, its output lines collected as they come."""

    def __init__(self, out: Path, *args: str) -> None:
        self.out = out
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self.proc = subprocess.Popen(
            [sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--scenario", str(SIX), "--out", str(out),
             "--no-figures", "--quiet", "--gcs-out", "none", "--speedup", SPEEDUP, "--base-port",
             str(free_base_port(8)), *args],
            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, cwd=REPO, start_new_session=True)
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for raw in self.proc.stdout:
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

    def finish(self, timeout_s: float = 300.0) -> int:
        try:
            rc = self.proc.wait(timeout_s)
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(10)
        self._reader.join(10)
        return rc


def _finished(run: Run, prefix: str | None) -> tuple[int, str]:
    """Exit status and output, after checking that no process and no namespace is left behind."""
    rc = run.finish()
    text = run.text()
    left = _children(run.out)
    for pid in left:               # hygiene after a failure; the assertion below still fails the test
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    assert left == [], f"processes survived spawn_cluster: {left}"
    if prefix is not None:
        assert vn.leftover_namespaces(prefix) == [], "namespaces survived spawn_cluster"
    assert "Traceback" not in text, text[-4000:]
    assert "neighbour relay off" in text
    return rc, text


def _verdict(rc: int, text: str) -> None:
    """Real time (else skip: the flight's numbers say nothing), then every vehicle arrived, 0 collisions."""
    skip_if_not_real_time(rc, text)
    assert rc == 0, text[-4000:]
    assert "truth: 0 collisions" in text and "arrived 6/6" in text, text[-4000:]


def _radio_numbers(text: str) -> tuple[float, float, float, float]:
    """(loss seen %, delay min, median, max ms vehicle time) from the summary's mesh radio line."""
    m = re.search(r"loss seen ([0-9.]+) %.*delay seen ([0-9]+) / ([0-9]+) / ([0-9]+) / ([0-9]+) ms", text)
    assert m, text[-3000:]
    return float(m.group(1)), float(m.group(2)), float(m.group(3)), float(m.group(5))


@pytest.mark.extended   # the namespaced flight below flies the same routers (tools/mavlink_router.py), one a vehicle
def test_formation_change_through_a_router_per_vehicle_on_loopback(tmp_path):
    rc, text = _finished(Run(tmp_path / "run", "--router"), None)
    assert "one tools/mavlink_router.py per vehicle" in text or "mavlink-routerd" in text
    assert re.search(r"routers \(tools/mavlink_router.py, 6\): frames in [1-9]", text) or "mavlink-routerd" in text
    _verdict(rc, text)


@needs_netns
@pytest.mark.parametrize("impairment", [IMPAIRMENT])
def test_formation_change_in_namespaces_with_loss_jitter_and_a_partition(tmp_path, impairment):
    """One flight for both of issue 11's network checks (a flight costs about a minute of the suite): the mesh
    loses 5 % and delays 50 +- 20 ms all along, and vehicle 2 is cut off the mesh for 5 s of vehicle time while the
    block flies: it hears nobody, nobody hears it; it and the neighbours within its reach brake and hold (the
    stale-neighbour rule) and fly on once it is heard. The formation change completes with 0 collisions."""
    prefix = vn.own_prefix("b")
    rc, text = _finished(Run(tmp_path / "run", "--network", "netns", "--netns-prefix", prefix, "--mesh-loss", "0.05",
                             "--mesh-delay-ms", "50", "--mesh-jitter-ms", "20", "--partition", "2@20+5"), prefix)
    if impairment == "userspace-radio":
        assert "impairment by: tools/mesh_radio.py (user space)" in text
        loss, d_min, d_med, _ = _radio_numbers(text)
        assert 3.0 < loss < 7.0, text[-2000:]
        assert 29 <= d_min and 45 <= d_med <= 58, text[-2000:]        # 50 +- 20 ms asked, plus scheduling
    else:
        assert "impairment by: tc netem" in text
    assert re.search(r"dropped by partition [1-9]\d* \(sysid 2 cut off 20\.\d-2[45]\.\d s\)", text), text[-2000:]
    log2 = (tmp_path / "run" / "node_2.log").read_text()
    held = log2.index("braking to hold")
    assert "flying on" in log2[held:], log2[-3000:]
    stats = re.search(r"node 2 stats .* stale_holds=(\d+) hold_stale_s=([0-9.]+)", log2)
    assert stats and int(stats.group(1)) >= 1 and 1.0 <= float(stats.group(2)) <= 8.0, log2[-1500:]
    others = [s for s in (1, 3, 4, 5, 6) if re.search(r"neighbour\(s\) [0-9, ]*\b2\b[0-9, ]* not heard",
                                                       (tmp_path / "run" / f"node_{s}.log").read_text())]
    assert others, "no other node held for the cut-off vehicle"
    _verdict(rc, text)


@needs_netns
def test_sigint_in_namespaces_stops_everything_and_removes_every_namespace(tmp_path):
    prefix = vn.own_prefix("c")
    run = Run(tmp_path / "run", "--network", "netns", "--netns-prefix", prefix, "--mesh-loss", "0.05")
    run.wait_line("guidance process(es) started")
    assert sorted(vn.leftover_namespaces(prefix)) == sorted(vn.Layout(prefix, tuple(range(1, 7))).namespaces())
    os.killpg(run.proc.pid, signal.SIGINT)
    rc = run.finish(120)
    assert rc == 130 and "result: interrupted (SIGINT)" in run.text(), run.text()[-3000:]
    assert _children(run.out) == [] and vn.leftover_namespaces(prefix) == []

"""spawn_cluster.py --signing-key: the emulator and every node get the key. A bad key file stops the run before
any child starts (one line naming the file, exit 2); three vehicles fly signed. The nodes refuse unsigned input,
so their flight also shows that the emulator signed (it had the key); the emulator refuses unsigned commands
(tests/sim_autopilot/test_bad_input.py, tests/apf_guidance/node/test_signing.py)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import pytest

from sim_autopilot.testing import free_base_port

REPO = Path(__file__).resolve().parents[2]
THREE = REPO / "tests" / "e2e" / "configs" / "three_short.yaml"


def _spawn(tmp_path: Path, *args: str, timeout: float = 200) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(REPO / "tools" / "spawn_cluster.py"), "--scenario", str(THREE),
                           "--out", str(tmp_path / "run"), "--no-figures", "--quiet", "--gcs-out", "none",
                           "--base-port", str(free_base_port(8)), *args],
                          capture_output=True, text=True, cwd=REPO, timeout=timeout)


def test_a_bad_key_file_stops_before_any_child(tmp_path):
    bad = tmp_path / "zero.key"
    bad.write_bytes(bytes(32))
    r = _spawn(tmp_path, "--signing-key", str(bad), timeout=60)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines() == [f"spawn_cluster.py: --signing-key: signing key file {bad}: an all-zero "
                                             "key (it disables signing on the autopilot); give a real key"]
    assert not (tmp_path / "run").exists()


@pytest.mark.slow
@pytest.mark.timeout(240)
def test_three_vehicles_fly_signed(tmp_path):
    key = tmp_path / "swarm.pass"
    key.write_text("correct horse battery staple\n")          # a passphrase, as MAVProxy's signing setup takes
    r = _spawn(tmp_path, "--signing-key", str(key), "--timeout", "60")
    text = r.stdout + r.stderr
    for s in (1, 2, 3):
        log = (tmp_path / "run" / f"node_{s}.log").read_text()
        m = re.search(rf"node {s} stats .* signing_rejected=(\d+)", log)   # present only on a signed link
        assert m and m.group(1) == "0", log[-2000:]
    if r.returncode == 3:
        pytest.skip("the nodes ran signed with nothing refused, but the flight's verdict is not real time on this "
                    "machine (the emulator fell behind): " + text[-300:])
    assert r.returncode == 0 and "arrived 3/3" in text and "result: OK" in text, text[-3000:]

"""A real third-party client: MAVProxy (headless) on the ground-station port arms and changes mode.

Needs ``pip install --no-deps mavproxy pyserial`` (``tools/test.sh`` installs both). Outside CI it is
skipped when MAVProxy is missing; under CI (``CI`` set) a missing MAVProxy fails the test instead, so a
broken install step cannot pass as a skip.
"""

import os
import shutil
import subprocess
import time

import pytest

from sim_autopilot.testing import free_base_port


def _missing(reason: str) -> None:
    if os.environ.get("CI"):
        pytest.fail(f"{reason}: tools/test.sh installs it; CI must run the interop test", pytrace=False)
    pytest.skip(reason, allow_module_level=True)


try:
    import MAVProxy  # noqa: F401
except ImportError:
    _missing("MAVProxy is not installed")


def _until(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


# MAVProxy 1.8's "mode NAME" passes pymavlink's PX4 mode tuple where a float is expected, so for PX4 the
# mode goes through its generic "long" command (COMMAND_LONG DO_SET_MODE, base_mode 1, main mode 3).
@pytest.mark.parametrize("flavor,mode_cmd,custom", [("ardupilot", "mode GUIDED", 4),
                                                    ("px4", "long DO_SET_MODE 1 3 0", 3 << 16)])
def test_mavproxy_arms_and_sets_mode(make_emulator, tmp_path, flavor, mode_cmd, custom):
    exe = shutil.which("mavproxy.py")
    if exe is None:
        _missing("mavproxy.py not on PATH")
    base = free_base_port(4)
    emu, _ = make_emulator(n=1, flavor=flavor, base=base, speedup=1.0)
    p = subprocess.Popen([exe, f"--master=udpin:127.0.0.1:{base}", "--nodtr", "--no-state",
                          "--default-modules=mode,arm,param,cmdlong", "--state-basedir", str(tmp_path)],
                         stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         cwd=tmp_path)
    try:
        ap = emu.vehicles[0].ap
        assert _until(lambda: emu.vehicles[0].stats["rx_HEARTBEAT"] > 0, 20), "MAVProxy never spoke"
        time.sleep(1.0)
        p.stdin.write(mode_cmd + "\n")
        p.stdin.flush()
        assert _until(lambda: ap.custom_mode == custom, 10)
        p.stdin.write("arm throttle\n")
        p.stdin.flush()
        assert _until(lambda: ap.armed, 10)
    finally:
        p.terminate()
        out = p.communicate(timeout=10)[0]
    assert "COMPONENT_ARM_DISARM: ACCEPTED" in out, out[-2000:]

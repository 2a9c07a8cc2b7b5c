"""The sd_notify client: what systemd receives, and silence outside systemd."""

import asyncio
import os
import socket

import pytest

from apf_guidance.node.systemd import SystemdNotifier


@pytest.fixture
def notify_socket(tmp_path):
    path = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.settimeout(2.0)
    yield s, str(path)
    s.close()


def test_outside_systemd_every_call_is_a_no_op():
    n = SystemdNotifier(env={})
    assert not n.enabled and n.watchdog_period_s is None
    assert n.notify("READY=1") is False
    asyncio.run(n.keep_alive())   # returns at once
    assert n.sent == 0


def test_ready_and_status_reach_the_socket(notify_socket):
    s, path = notify_socket
    n = SystemdNotifier(env={"NOTIFY_SOCKET": path})
    n.ready("guiding sysid 3")
    assert s.recv(256) == b"READY=1\nSTATUS=guiding sysid 3"
    n.stopping()
    assert s.recv(256) == b"STOPPING=1"
    assert n.sent == 2 and n.errors == 0


def test_abstract_socket_name():
    name = f"apf-test-{os.getpid()}"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    s.settimeout(2.0)
    try:
        SystemdNotifier(env={"NOTIFY_SOCKET": "@" + name}).notify("READY=1")
        assert s.recv(64) == b"READY=1"
    finally:
        s.close()


def test_watchdog_pings_at_half_the_interval_from_the_loop(notify_socket):
    s, path = notify_socket
    n = SystemdNotifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "40000"})
    assert n.watchdog_period_s == pytest.approx(0.02)

    async def run() -> None:
        task = asyncio.create_task(n.keep_alive())
        while n.sent < 3:
            await asyncio.sleep(0.005)
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task

    asyncio.run(run())
    assert [s.recv(64) for _ in range(3)] == [b"WATCHDOG=1"] * 3


def test_watchdog_meant_for_another_process_is_ignored(notify_socket):
    _, path = notify_socket
    n = SystemdNotifier(env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": "1"}, pid=4242)
    assert n.watchdog_period_s is None


def test_a_vanished_socket_is_counted_not_raised(tmp_path):
    n = SystemdNotifier(env={"NOTIFY_SOCKET": str(tmp_path / "gone.sock")})
    assert n.notify("READY=1") is False and n.errors == 1

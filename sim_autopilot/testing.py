"""Test helpers for clients of the emulator: free UDP ports, a plain pymavlink client, and barriers in
simulated time, so that protocol tests wait for the emulator's steps, never for wall-clock sleeps.

The emulator reads every socket at every physics step, so after ``sim_steps(emu, 2)`` everything sent
before the call has been acted on (the step under way may have read its sockets just before the datagram
arrived; the next one cannot miss it). A test can also drive an emulator itself: ``emu.open()`` then
``emu.step(n)`` in the test thread, no event loop, no clock.

Used by tests/sim_autopilot; handy for any test that drives an in-process :class:`Emulator`.
"""

from __future__ import annotations

import os
import random
import socket
import threading
import time

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from .emulator import Emulator  # noqa: E402

M = mavutil.mavlink


def ports_free(base: int, n_ports: int) -> bool:
    """Whether UDP ports base..base+n_ports-1 can all be bound on 127.0.0.1 now."""
    socks = []
    try:
        for k in range(n_ports):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            socks.append(s)
            s.bind(("127.0.0.1", base + k))
        return True
    except OSError:
        return False
    finally:
        for s in socks:
            s.close()


def _ephemeral_low() -> int:
    """The first port of the OS's ephemeral range (Linux: net.ipv4.ip_local_port_range; 32768 if unknown)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            return int(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return 32768


def free_base_port(n_ports: int = 12) -> int:
    """A base port B with B..B+n_ports-1 free on 127.0.0.1 (UDP), from a random probe below the OS's
    ephemeral ports: a socket bound to port 0 (the emulator's own, a node's, another test's) gets an
    ephemeral port, so it can never take a port of the range between the probe and the bind. (A
    1,101-port range drawn from 20000-60000 did: one of three bench_hundred runs in a row failed "Address
    already in use".)
    Anywhere in 20000-60000 only if the ephemeral range leaves no room below it."""
    low = _ephemeral_low()
    lo, hi = (10000, low - n_ports) if low - n_ports > 11000 else (20000, 60000 - n_ports)
    for _ in range(200):
        base = random.randrange(lo, hi)
        if ports_free(base, n_ports):
            return base
    raise RuntimeError("no free port range")


class Client:
    """A plain pymavlink client on 127.0.0.1:port (udpin: it answers the vehicle's source address)."""

    def __init__(self, port: int, sysid: int = 1, source_system: int = 245, key: bytes | None = None) -> None:
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=source_system,
                                               source_component=190, dialect="ardupilotmega")
        self.sysid = sysid
        self.lock = threading.Lock()
        self._stream: threading.Thread | None = None
        self._stop = threading.Event()
        if key is not None:
            self.conn.setup_signing(key, sign_outgoing=True)
        self.hb = self.wait("HEARTBEAT", timeout=10)

    @property
    def mav(self):
        return self.conn.mav

    def close(self) -> None:
        self.stop_stream()
        self.conn.close()

    def wait(self, mtype, cond=None, timeout: float = 5.0):
        """The next message of ``mtype`` from our vehicle satisfying ``cond``; AssertionError on timeout."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = self.conn.recv_match(type=mtype, blocking=True, timeout=0.2)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            if cond is None or cond(m):
                return m
        raise AssertionError(f"no {mtype} from sysid {self.sysid} within {timeout}s")

    def drain(self) -> None:
        while self.conn.recv_match(blocking=False) is not None:
            pass

    def send(self, msg) -> None:
        with self.lock:
            self.conn.mav.send(msg)

    def command(self, cmd: int, *params: float, timeout: float = 5.0) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        self.drain()
        self.send(M.MAVLink_command_long_message(self.sysid, 1, cmd, 0, *p))
        return self.wait("COMMAND_ACK", lambda a: a.command == cmd, timeout).result

    def set_mode(self, base_mode: int, custom_mode: int) -> int:
        """SET_MODE; the result of its ACK (ArduPilot ACKs it as command 11, PX4 as DO_SET_MODE 176)."""
        self.drain()
        self.send(M.MAVLink_set_mode_message(self.sysid, base_mode, custom_mode))
        return self.wait("COMMAND_ACK", lambda a: a.command in (11, 176)).result

    def setpoint(self, type_mask: int, pos=(0, 0, 0), vel=(0, 0, 0), acc=(0, 0, 0), frame: int = 1,
                 target: int | None = None, yaw: float = 0.0) -> None:
        self.send(M.MAVLink_set_position_target_local_ned_message(
            0, self.sysid if target is None else target, 1, frame, type_mask, *pos, *vel, *acc, yaw, 0.0))

    def start_stream(self, period_s: float, make, emu: Emulator | None = None) -> None:
        """Send ``make()`` (args of ``setpoint``) every ``period_s`` in a thread: simulated seconds paced by
        ``emu``'s steps when given (the rate holds however loaded the machine is), else real seconds."""
        self.stop_stream()
        self._stop.clear()

        def run():
            while not self._stop.is_set():
                kw = make()
                self.setpoint(**kw)
                if emu is None:
                    time.sleep(period_s)
                else:
                    try:
                        sim_wait(emu, period_s, timeout=10.0, stop=self._stop)
                    except AssertionError:
                        return

        self._stream = threading.Thread(target=run, daemon=True)
        self._stream.start()

    def stop_stream(self) -> None:
        self._stop.set()
        if self._stream is not None:
            self._stream.join(2)
            self._stream = None

    def lpn(self, timeout: float = 5.0):
        return self.wait("LOCAL_POSITION_NED", timeout=timeout)


def _wait_until(emu: Emulator, done, timeout: float, stop: threading.Event | None = None) -> None:
    deadline = time.monotonic() + timeout
    with emu.stepped:
        while not done():
            if stop is not None and stop.is_set():
                return
            left = deadline - time.monotonic()
            if left <= 0:
                raise AssertionError("emulator did not advance")
            emu.stepped.wait(min(left, 0.5))


def sim_wait(emu: Emulator, sim_s: float, timeout: float = 30.0, stop: threading.Event | None = None) -> None:
    """Block until ``sim_s`` more simulated seconds have passed (woken by the emulator's steps; the
    timeout, in wall seconds, only catches an emulator that stopped)."""
    end_steps = emu.steps + max(0, int(round(sim_s / emu.dt_s)))
    _wait_until(emu, lambda: emu.steps >= end_steps, timeout, stop)


def sim_steps(emu: Emulator, n_steps: int = 2, timeout: float = 30.0) -> None:
    """The barrier: block until ``n_steps`` more physics steps have run. Each step reads every socket, so
    with n_steps >= 2 whatever was sent before the call has been handled."""
    end_steps = emu.steps + n_steps
    _wait_until(emu, lambda: emu.steps >= end_steps, timeout)



"""systemd's notify protocol (sd_notify(3)) for the companion-computer service, without a dependency.

Under ``Type=notify`` the unit (configs/deploy/apf-guidance@.service) counts the node as started only when it
says ``READY=1`` (its link is open and its tasks run), and with ``WatchdogSec=`` it restarts the node when the
``WATCHDOG=1`` pings stop. The pings come from the node's event loop itself, so a loop that hangs (a blocked
tick, a deadlock) stops them, while a node that merely waits for telemetry keeps pinging: waiting is a healthy
state, and the autopilot's own failsafe covers a node that stopped sending setpoints.

Outside systemd (no ``NOTIFY_SOCKET``) every call is a no-op.
"""

from __future__ import annotations

import asyncio
import os
import socket
from collections.abc import Mapping


class SystemdNotifier:
    """Datagrams to the socket named by ``NOTIFY_SOCKET`` (a path, or ``@name`` for an abstract socket)."""

    def __init__(self, env: Mapping[str, str] | None = None, pid: int | None = None) -> None:
        env = os.environ if env is None else env
        addr = env.get("NOTIFY_SOCKET", "")
        self.address: str | None = ("\0" + addr[1:]) if addr.startswith("@") else (addr or None)
        usec = env.get("WATCHDOG_USEC", "")
        owner = env.get("WATCHDOG_PID", "")
        mine = not owner or (owner.isdigit() and int(owner) == (os.getpid() if pid is None else pid))
        # ping at half the watchdog interval, as sd_watchdog_enabled(3) recommends
        self.watchdog_period_s: float | None = (int(usec) / 2e6) if (usec.isdigit() and int(usec) > 0
                                                                     and mine) else None
        self.sent = 0
        self.errors = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, text: str) -> bool:
        """Send one state string (e.g. ``READY=1``); False (and counted) if systemd did not take it."""
        if self.address is None:
            return False
        try:
            with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
                s.sendto(text.encode(), self.address)
        except OSError:
            self.errors += 1
            return False
        self.sent += 1
        return True

    def ready(self, status: str) -> None:
        self.notify(f"READY=1\nSTATUS={status}")

    def status(self, status: str) -> None:
        self.notify(f"STATUS={status}")

    def stopping(self) -> None:
        self.notify("STOPPING=1")

    async def keep_alive(self) -> None:
        """Ping the watchdog from the event loop until cancelled (returns at once without a watchdog)."""
        if self.watchdog_period_s is None or self.address is None:
            return
        while True:
            self.notify("WATCHDOG=1")
            await asyncio.sleep(self.watchdog_period_s)

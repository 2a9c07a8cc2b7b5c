"""What the node says while it starts, at the default log level: no HEARTBEAT yet (and which sysids it hears
instead), a port or address it cannot use, and which of its log lines are state changes worth printing
without ``-v``. Standard library only, so that the CLI stays fast to start."""

from __future__ import annotations

import errno
import logging
import sys
import time
from typing import Any

LOG = logging.getLogger("apf_guidance.node")
# MAVLink MAV_TYPE of a ground station and of an onboard computer (not autopilots; no pymavlink at start-up)
MAV_TYPE_GCS, MAV_TYPE_ONBOARD = 6, 18

STATE_KINDS = frozenset({"control", "takeover", "failsafe", "stale", "resume", "mission", "formation", "takeoff",
                         "error", "mode", "origin", "limits", "waiting", "command"})
HEARTBEAT_FIRST_WARN_S = 5.0     # say that no HEARTBEAT came after this long...
HEARTBEAT_REPEAT_S = 30.0        # ...and again at this slow rate while it does not come


def describe_os_error(err: OSError, where: str, flag: str) -> str:
    """One line for a socket/device error: what (``where``), why, and the fix (``flag`` to change)."""
    if err.errno == errno.EADDRINUSE:
        return (f"{where} is already in use (another apf-guidance, an emulator or a ground station holds it); "
                f"stop that program or give another {flag}")
    if err.errno == errno.EADDRNOTAVAIL:
        return f"{where}: that address is not on this machine; bind 127.0.0.1 or 0.0.0.0 ({flag})"
    if err.errno == errno.EACCES:
        return f"{where}: permission denied (ports below 1024 need root); give a port above 1023 ({flag})"
    return f"{where}: {err.strerror or err}; check {flag}"


def heard_autopilots(heard: dict[tuple[int, int], int], own: int) -> list[int]:
    """Sysids whose autopilot (component 1, not a ground station or companion) sent a HEARTBEAT."""
    return sorted({s for (s, c), mav_type in heard.items()
                   if c == 1 and s != own and mav_type not in (MAV_TYPE_GCS, MAV_TYPE_ONBOARD)})


def waiting_message(sysid: int, where: str, waited_s: float, heard: list[int], received: int,
                    signing_rejected: int = 0) -> str:
    """What a node without its autopilot's HEARTBEAT says (pure, so it is tested as text)."""
    head = f"sysid {sysid}: no HEARTBEAT from sysid {sysid} on {where} after {waited_s:.0f} s"
    if signing_rejected:
        return (f"{head}; refused {signing_rejected} message(s) unsigned or wrongly signed: is --signing-key the "
                "autopilot's key, and this computer's clock within a minute of the autopilot's?")
    if heard:
        return (f"{head}; heard sysids {heard} instead: is --sysid right (the autopilot's MAV_SYS_ID / "
                "SYSID_THISMAV)?")
    if received:
        return f"{head}; received {received} datagram(s) but no autopilot HEARTBEAT"
    return f"{head}; nothing received: is the autopilot (or emulator) running and sending to this address?"


class _DefaultLevel(logging.Filter):
    """The default log level: warnings, the node's state changes and its start-up line."""

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.WARNING:
            return True
        args = record.args
        if record.name == LOG.name and isinstance(args, tuple):
            if record.msg == "sysid %d: %s: %s" and len(args) == 3:
                return args[1] in STATE_KINDS
            return isinstance(record.msg, str) and record.msg.startswith("%d node(s) running")
        return False


def setup_logging(verbose: int) -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(name)s %(levelname)s %(message)s"))
    if verbose == 0:
        handler.addFilter(_DefaultLevel())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(logging.DEBUG if verbose >= 2 else logging.INFO)


class HeartbeatWatch:
    """Per node: which HEARTBEATs came (wrapped around its message callback), and the waiting messages."""

    def __init__(self, node: Any, where: str) -> None:
        self.node, self.where = node, where
        self.heard: dict[tuple[int, int], int] = {}
        self.warned = False
        inner = node.on_message

        def on_message(msg: Any, wall: float, addr: Any = None) -> None:
            if msg.get_msgId() == 0:
                self.heard[(msg.get_srcSystem(), msg.get_srcComponent())] = getattr(msg, "type", -1)
            inner(msg, wall, addr)

        node.on_message = on_message      # the link takes the callback at start: wrap before it

    def connected(self) -> bool:
        return self.node.vehicle.status is not None

    def message(self, waited_s: float) -> str:
        st = self.node.link.stats
        rejected = getattr(self.node.link, "signing_rejected", lambda: None)() or 0
        return waiting_message(self.node.sysid, self.where, waited_s, heard_autopilots(self.heard, self.node.sysid),
                               st.rx_datagrams or st.rx_messages, rejected)


async def watch_heartbeats(watches: list[HeartbeatWatch], stop: Any, connect_timeout_s: float | None,
                           first_s: float = HEARTBEAT_FIRST_WARN_S, every_s: float = HEARTBEAT_REPEAT_S) -> bool:
    """Say which nodes still have no HEARTBEAT from their autopilot, first after ``first_s`` and then every
    ``every_s``; say when it comes after all. Returns False (and sets ``stop``) at ``connect_timeout_s``."""
    import asyncio

    t0 = time.monotonic()
    next_say = first_s
    while True:
        await asyncio.sleep(0.2)
        waited = time.monotonic() - t0
        missing = [w for w in watches if not w.connected()]
        for w in watches:
            if w.warned and w.connected():
                w.warned = False
                LOG.warning("sysid %d: HEARTBEAT from the autopilot on %s after %.1f s", w.node.sysid, w.where, waited)
        if not missing:
            return True
        if connect_timeout_s is not None and waited >= connect_timeout_s:
            for w in missing[:3]:
                LOG.error("%s; giving up (--connect-timeout %g)", w.message(waited), connect_timeout_s)
            if len(missing) > 3:
                LOG.error("no HEARTBEAT for %d of %d nodes; giving up (--connect-timeout %g)", len(missing),
                          len(watches), connect_timeout_s)
            stop.set()
            return False
        if waited >= next_say:
            next_say = waited + every_s
            for w in missing[:3]:
                w.warned = True
                LOG.warning("%s", w.message(waited))
            if len(missing) > 3:
                for w in missing[3:]:
                    w.warned = True
                LOG.warning("no HEARTBEAT for %d of %d nodes after %.0f s (sysids %s)", len(missing), len(watches),
                            waited, _ranges([w.node.sysid for w in missing]))


def _ranges(ids: list[int]) -> str:
    """1,2,3,5 -> '1-3,5'."""
    out, ids = [], sorted(ids)
    i = 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        out.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    return ",".join(out)

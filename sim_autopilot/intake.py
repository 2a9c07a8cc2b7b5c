"""Everything a vehicle receives, once per physics step: read every socket, check the source, decode, keep
only each vehicle's newest setpoint, drop copies, and hand each message to its handler.

Newest wins: in one step's input, a setpoint followed by a newer (valid) setpoint for the same vehicle,
with no command in between that could depend on it (COMMAND_*, SET_MODE, PARAM_SET), is superseded:
counted, not applied. Applying it would change nothing (both act at the same simulated instant) but cost time exactly
when the emulator is behind. Each datagram is stamped with the emulator time at which it was read; a
setpoint is never applied later than the flavour's offboard timeout after that (setpoints.py).
"""

from __future__ import annotations

import logging
import selectors
from typing import TYPE_CHECKING

from pymavlink.dialects.v20 import ardupilotmega as M

from . import commands, services, setpoints
from .autopilot import SEV_WARNING
from .routing import PEER_GCS, PEER_GUIDANCE

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

log = logging.getLogger("sim_autopilot")

HANDLERS = {**commands.HANDLERS, **services.HANDLERS, **setpoints.HANDLERS}
SETPOINT_ID = M.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED
# messages whose effect may depend on the setpoint before them (OFFBOARD needs a recent one), so a
# setpoint before one of them is applied even when a newer setpoint follows
ORDERING_IDS = frozenset({M.MAVLINK_MSG_ID_COMMAND_LONG, M.MAVLINK_MSG_ID_COMMAND_INT, M.MAVLINK_MSG_ID_SET_MODE,
                          M.MAVLINK_MSG_ID_PARAM_SET})


class Intake:
    """The input side of one emulator: ``pump()`` at every physics step."""

    def __init__(self, emu: Emulator) -> None:
        self.emu = emu
        self.selector = selectors.DefaultSelector()
        self.pending: list[tuple[int, bytes, tuple, float]] = []  # (vehicle index, data, source, read at t_s)
        self.rx_t_s = 0.0  # when the message being handled was read (emulator time)

    def register(self, v: Vehicle) -> None:
        self.selector.register(v.endpoint.sock, selectors.EVENT_READ, v.endpoint)

    def close(self) -> None:
        self.selector.close()

    def on_late(self, index: int, data: bytes, addr: tuple) -> None:
        """A datagram released by the injected latency (network.DelayLine): received now."""
        self.pending.append((index, data, addr, self.emu.t_s))

    def read(self) -> None:
        """Read whatever every socket holds (one poll for all), stamped with the emulator time."""
        t_s = self.emu.t_s
        for key, _ in self.selector.select(0):
            ep = key.data
            for data, addr in ep.read():
                self.pending.append((ep.index, data, addr, t_s))

    def pump(self, process: bool = True) -> None:
        self.read()
        if process and self.pending:
            batch, self.pending = self.pending, []
            self.process(batch)
            self.emu.router.flush_forwarded()

    # ------------------------------------------------------------------ decoding
    def process(self, batch: list) -> None:
        emu = self.emu
        items = []
        for index, data, addr, rx in batch:
            v = emu.vehicles[index]
            try:
                for m, peer, extra in self._decode(v, data, addr):
                    items.append((v, m, peer, extra, rx))
            except Exception as err:  # noqa: BLE001 - bad input must never stop the emulator
                emu.count(v, "handler_error")
                log.debug("decode error on sysid %d: %r", v.sysid, err)
        for k in self._superseded(items):
            items[k] = None
            emu.realtime.setpoints_superseded += 1
        for item in items:
            if item is None:
                continue
            v, m, peer, extra, rx = item
            self.rx_t_s = rx
            try:
                self.handle(v, m, peer, extra, routed=False)
            except Exception as err:  # noqa: BLE001 - bad input must never stop the emulator
                emu.count(v, "handler_error")
                log.debug("handler error on sysid %d: %r", v.sysid, err)

    def _decode(self, v: Vehicle, data: bytes, addr: tuple) -> list:
        emu = self.emu
        addr = (addr[0], addr[1])
        if addr == v.peers[PEER_GUIDANCE]:
            peer, extra = PEER_GUIDANCE, None
        elif addr == v.peers[PEER_GCS]:
            peer, extra = PEER_GCS, None
        elif emu.cfg.accept_any_source:
            peer, extra = PEER_GUIDANCE, addr
        else:
            emu.count(v, "unexpected_source")
            return []
        emu.stats["rx_datagrams"] += 1
        msgs, dropped = v.decoder.decode(data)
        if dropped:
            emu.stats["rx_dropped"] += dropped
            v.rx_dropped += dropped
            if emu.t_s - v.last_warn_s >= 5.0:
                v.last_warn_s = emu.t_s
                emu.router.statustext(v, SEV_WARNING, f"sim: dropped bad packets ({v.rx_dropped} so far)")
        return [(m, peer, extra) for m in msgs]

    def _superseded(self, items: list) -> list[int]:
        """Indices of setpoints that a newer setpoint for the same vehicle replaces (see the module doc)."""
        router = self.emu.router
        last: dict[int, int] = {}
        out = []
        bad: dict[int, bool] = {}  # checked only where two setpoints meet, each at most once

        def is_bad(k: int, dest) -> bool:
            if k not in bad:
                bad[k] = setpoints.bad_value(dest, items[k][1])
            return bad[k]

        for k, (v, m, peer, _extra, _rx) in enumerate(items):
            msgid = m.get_msgId()
            if msgid != SETPOINT_ID and msgid not in ORDERING_IDS:
                continue
            dest = router.destination(v, m, peer)
            if dest is None:
                continue
            if msgid == SETPOINT_ID:
                prev = last.get(dest.i)
                if prev is not None:
                    # bad input is never superseded nor supersedes: it is dropped and counted as such
                    if is_bad(k, dest):
                        continue
                    if not is_bad(prev, dest):
                        out.append(prev)
                last[dest.i] = k
            else:
                last.pop(dest.i, None)
        return out

    # ------------------------------------------------------------------ dispatch
    def handle(self, v: Vehicle, m, peer: int, extra, routed: bool) -> None:
        emu = self.emu
        t = m.get_type()
        if m.get_srcSystem() == v.sysid and m.get_srcComponent() == 1:
            v.stats["own_echo"] += 1
            return
        emu.router.observe(v, m, peer)   # the GCS link's sources; the companion's messages the firmware forwards
        if hasattr(m, "target_system") and not emu.router.target_ok(v, m, peer, extra):
            return
        if emu.router.duplicate(v, m, peer):
            return
        handler = HANDLERS.get(t)
        if handler is None:
            v.stats["ignored_" + t] += 1
            return
        v.stats["rx_" + t] += 1
        handler(emu, v, m, peer, extra)
        emu.sync(v)

"""COMMAND_LONG with COMMAND_ACK: timeout, retries with ``confirmation`` incremented, MAV_RESULT reporting."""

from __future__ import annotations

import asyncio
from collections.abc import Awaitable, Callable

from .link import mavlink

# names of MAV_RESULT (common.xml); pymavlink 2.4's table stops at 8 and calls 9 ENUM_END, so it is spelled out
MAV_RESULT = {0: "ACCEPTED", 1: "TEMPORARILY_REJECTED", 2: "DENIED", 3: "UNSUPPORTED", 4: "FAILED",
              5: "IN_PROGRESS", 6: "CANCELLED", 7: "COMMAND_LONG_ONLY", 8: "COMMAND_INT_ONLY",
              9: "UNSUPPORTED_MAV_FRAME", 10: "NOT_IN_CONTROL"}
MAV_RESULT_ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
MAV_RESULT_TEMPORARILY_REJECTED = mavlink.MAV_RESULT_TEMPORARILY_REJECTED
MAV_RESULT_IN_PROGRESS = mavlink.MAV_RESULT_IN_PROGRESS


def result_name(result: int) -> str:
    return MAV_RESULT.get(result, f"MAV_RESULT {result}")


class Commander:
    """Sends one command at a time and waits for its ACK.

    ``send(command_id, confirmation, params)`` puts a COMMAND_LONG on the link; ``gate()`` is awaited
    before every attempt (the node blocks it while its telemetry is stale, so nothing but the heartbeat
    leaves then); ``report(kind, text)`` records results. A TEMPORARILY_REJECTED answer is retried like a
    timeout; IN_PROGRESS extends the wait; any other result ends the command and is returned.
    """

    def __init__(self, send: Callable[[int, int, tuple[float, ...]], None], gate: Callable[[], Awaitable[None]],
                 report: Callable[[str, str], None], timeout_s: float = 1.0, retries: int = 4) -> None:
        self._send = send
        self._gate = gate
        self._report = report
        self.timeout_s = timeout_s
        self.retries = retries
        self._pending: dict[int, asyncio.Future[int]] = {}
        self._lock = asyncio.Lock()
        self.sent = 0
        self.acks = 0

    def on_ack(self, command_id: int, result: int) -> None:
        fut = self._pending.get(command_id)
        if fut is None:
            return
        self.acks += 1
        if result == MAV_RESULT_IN_PROGRESS:
            self._in_progress = True
            return
        if not fut.done():
            fut.set_result(result)

    async def command(self, name: str, command_id: int, *params: float, gated: bool = True,
                      retries: int | None = None, quiet: bool = False) -> int | None:
        """The final MAV_RESULT, or None when every attempt timed out. ``gated`` False: a command that needs
        no fresh telemetry (asking for the telemetry itself) is never held behind the gate. ``quiet``: the
        result is returned, not reported."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        retries = self.retries if retries is None else retries
        async with self._lock:
            last: int | None = None
            for confirmation in range(retries + 1):
                if gated:
                    await self._gate()
                fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
                self._pending[command_id] = fut
                self._in_progress = False
                self._send(command_id, confirmation, p)
                self.sent += 1
                try:
                    while True:
                        try:
                            last = await asyncio.wait_for(asyncio.shield(fut), self.timeout_s)
                            break
                        except TimeoutError:
                            if not self._in_progress:
                                raise
                            self._in_progress = False
                except TimeoutError:
                    last = None
                    continue
                finally:
                    self._pending.pop(command_id, None)
                if last == MAV_RESULT_TEMPORARILY_REJECTED and confirmation < retries:
                    await asyncio.sleep(self.timeout_s)
                    continue
                break
            if quiet:
                return last
            if last == MAV_RESULT_ACCEPTED:
                self._report("command", f"{name}: ACCEPTED")
            elif last is None:
                self._report("command", f"{name}: no COMMAND_ACK after {retries + 1} attempts")
            else:
                self._report("command", f"{name}: denied, {result_name(last)} ({last})")
            return last

"""What the node asks of its autopilot: the telemetry streams it needs, and the flight limits read from the
autopilot's parameters (asyncio; the decisions are in ``autopilot_limits`` and the flavour).

ArduCopter streams nothing on a companion port until asked, so the requests are never held behind the
node's staleness: LOCAL_POSITION_NED every T, the own GLOBAL_POSITION_INT at the neighbour rate (what the
router forwards to the other vehicles as their neighbour) and GPS_GLOBAL_ORIGIN, asked again while they do
not come (also after an outage: an autopilot that rebooted streams its defaults again).
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass

from .autopilot_limits import AutopilotLimits, flight_limits, stop_distance_m, timeout_fix
from .commands import Commander
from .config import GuidanceSection
from .flavours import Flavour
from .link import mavlink
from .protocol import Encoder, stream_requests

log = logging.getLogger("apf_guidance.node")


@dataclass(frozen=True)
class FlightLimits:
    """The outcome of reading the autopilot's limits: what the node flies with, or why it refuses."""

    limits: AutopilotLimits
    a_max_mps2: float
    v_max_mps: float
    stop_bound_m: float
    text: str                     # what was read and what follows (logged, reported)
    refused: str | None           # why the node will not fly this vehicle, or None


def decide_limits(flavour: Flavour, values: dict[str, float], missing: list[str], cfg: GuidanceSection,
                  a_max_mps2: float, v_max_mps: float, rho0_m: float, body_m: float) -> FlightLimits:
    """Pure: the parameters read -> the flight limits, the stopping bound and a refusal where it exceeds
    ``guidance.max_stop_distance_m``."""
    lim = flavour.limits_from_params(values)
    a_max, v_max = flight_limits(a_max_mps2, v_max_mps, lim, cfg.setpoint, rho0_m, body_m, cfg.velocity_response_s)
    bound = stop_distance_m(cfg.setpoint, v_max, a_max, lim, cfg.telemetry_timeout_s, cfg.velocity_response_s)
    read = ", ".join(f"{k} {v:g}" for k, v in values.items()) or "none"
    text = (f"autopilot limits ({read}{'; stock assumed for ' + ', '.join(missing) if missing else ''}): "
            f"flying {cfg.setpoint} setpoints, a_max {a_max:.2f} m/s^2 (config {a_max_mps2:g}), "
            f"v_max {v_max:.2f} m/s; stops within {bound:.1f} m if this node dies")
    refused = None
    if bound > cfg.max_stop_distance_m:
        refused = (f"refusing to fly: the vehicle could travel {bound:.1f} m after this node dies "
                   f"(guidance.max_stop_distance_m {cfg.max_stop_distance_m:g}); "
                   + timeout_fix(lim, cfg.setpoint, v_max, a_max, cfg.max_stop_distance_m,
                                 cfg.telemetry_timeout_s, cfg.velocity_response_s))
    return FlightLimits(lim, a_max, v_max, bound, text, refused)


class AutopilotRequests:
    """Stream requests and parameter reads for one vehicle. ``stale()``/``has_origin()`` read the node's
    state; ``went_stale`` is set by the node's watchdog when its own telemetry stops."""

    def __init__(self, sysid: int, cfg: GuidanceSection, dt_s: float, commander: Commander, encoder: Encoder,
                 send: Callable[[object], None], report: Callable[[str, str], None], stale: Callable[[], bool],
                 has_origin: Callable[[], bool], went_stale: asyncio.Event) -> None:
        self.sysid, self.cfg, self.dt_s = sysid, cfg, dt_s
        self.commander, self.encoder, self.send, self.report = commander, encoder, send, report
        self.stale, self.has_origin, self.went_stale = stale, has_origin, went_stale
        self._param_wait: dict[str, asyncio.Future[float]] = {}

    async def keep_streams(self) -> None:
        """Ask for the streams, again while they do not come, and say what is missing."""
        cfg = self.cfg
        req = stream_requests(self.dt_s, cfg.neighbour_rate_hz)
        lpn_id, lpn_us = req["LOCAL_POSITION_NED"]
        gpi_id, gpi_us = req["GLOBAL_POSITION_INT"]
        interval = mavlink.MAV_CMD_SET_MESSAGE_INTERVAL
        gpi_ok = False
        said = time.monotonic() - 10.0 + cfg.stream_retry_s   # first word once a retry period has passed
        while True:
            if self.stale() and cfg.setpoint_interval_request:
                r = await self.commander.command("LOCAL_POSITION_NED interval", interval, lpn_id, lpn_us,
                                                 gated=False, retries=0, quiet=True)
                if self.stale() and time.monotonic() - said > 10.0:
                    said = time.monotonic()
                    answer = "no answer" if r is None else ("accepted" if r == 0 else f"refused ({r})")
                    msg = (f"waiting for LOCAL_POSITION_NED from sysid {self.sysid} (asked for "
                           f"{1e6 / lpn_us:g} Hz: {answer})")
                    log.warning("sysid %d: %s", self.sysid, msg)
                    self.report("waiting", msg)
            if not gpi_ok:
                r = await self.commander.command("GLOBAL_POSITION_INT interval", interval, gpi_id, gpi_us,
                                                 gated=False, retries=0, quiet=True)
                gpi_ok = r == 0
                if r not in (0, None):
                    self.report("command", f"GLOBAL_POSITION_INT interval refused ({r}): neighbours will "
                                           "not hear this vehicle unless the autopilot streams it")
                    gpi_ok = True      # a refusal is final; a missing answer is asked again
            if not self.has_origin():
                await self.commander.command("request GPS_GLOBAL_ORIGIN", mavlink.MAV_CMD_REQUEST_MESSAGE,
                                             mavlink.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN, gated=False, retries=0,
                                             quiet=True)
            await asyncio.sleep(cfg.stream_retry_s)
            if not self.stale() and gpi_ok and self.has_origin():
                self.went_stale.clear()
                await self.went_stale.wait()                 # asked again only after an outage
                gpi_ok = False

    def on_param(self, name: str, value: float) -> None:
        fut = self._param_wait.get(name)
        if fut is not None and not fut.done():
            fut.set_result(value)

    async def read_param(self, name: str, attempts: int = 3) -> float | None:
        for _ in range(attempts):
            fut: asyncio.Future[float] = asyncio.get_running_loop().create_future()
            self._param_wait[name] = fut
            self.send(self.encoder.param_request(name))
            try:
                return await asyncio.wait_for(fut, self.cfg.command_timeout_s)
            except TimeoutError:
                continue
            finally:
                self._param_wait.pop(name, None)
        return None

    async def read_limits(self, flavour: Flavour) -> tuple[dict[str, float], list[str]]:
        """The flavour's limit parameters: the values read, and the names that did not answer."""
        names = list(flavour.limit_params)
        got = await asyncio.gather(*(self.read_param(name, attempts=2) for name in names))
        values = {n: x for n, x in zip(names, got, strict=True) if x is not None}
        return values, [n for n, x in zip(names, got, strict=True) if x is None]

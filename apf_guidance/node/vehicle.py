"""The vehicle manager: flavour, mode and arming decisions, and the take-off sequence per flavour.

Rules (safety first):

* It arms, changes mode and takes off only with ``--arm``. Without it, it waits for a pilot or ground
  station to select OFFBOARD (PX4) or GUIDED (ArduPilot).
* PX4: stream setpoints for ``offboard_warmup_s`` (the vehicle needs a >= 2 Hz stream for ~1 s), then
  DO_SET_MODE OFFBOARD, then ARM; the setpoints then lift it to its take-off point.
  ArduPilot: ARM, DO_SET_MODE GUIDED (4), NAV_TAKEOFF to the take-off altitude; no setpoint is sent
  until the climb has reached ``takeoff_reached_fraction`` of it, then guided targets (``guidance.setpoint``).
* Never fight: if the mode leaves OFFBOARD/GUIDED, a pilot or ground station took over, unless the node's
  own silence could have caused it: only PX4 leaves OFFBOARD when setpoints stop (COM_OF_LOSS_T), so only a
  change after at least that long without a setpoint counts as the autopilot's failsafe (ArduCopter's
  GUID_TIMEOUT brakes and stays in GUIDED: every mode change there is a pilot's). After a takeover this
  process sends no mode, arm or take-off command (for the rest of its life), says so (STATUSTEXT and its
  log), and keeps streaming setpoints only from fresh telemetry: the autopilot ignores them outside
  OFFBOARD/GUIDED, and on PX4 the stream is what lets the pilot hand back by selecting OFFBOARD; the node
  then resumes control.
* After the autopilot's own failsafe (the node's stream stopped: its telemetry was stale, or it was not
  running), with ``--arm`` it asks for OFFBOARD/GUIDED again once its telemetry is fresh (PX4 after a new
  warm-up of the stream). That is how a restarted node takes its vehicle back; it never re-arms a vehicle
  that it has seen armed and that was then disarmed.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from .flavours import Flavour, flavour_for
from .link import mavlink


@dataclass(frozen=True)
class VehicleStatus:
    """What a vehicle HEARTBEAT says, read by its flavour."""

    flavor: Flavour
    armed: bool
    guided: bool
    mode: str
    custom_mode: int
    system_status: int


def decode_heartbeat(autopilot: int, base_mode: int, custom_mode: int, system_status: int,
                     forced_flavor: str = "auto") -> VehicleStatus | None:
    """The status from an autopilot HEARTBEAT (None if it is not from an autopilot we know)."""
    fl = flavour_for(autopilot, forced_flavor)
    if fl is None:
        return None
    return VehicleStatus(fl, bool(base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED), fl.is_guided(custom_mode),
                         fl.mode_name(custom_mode), custom_mode, system_status)


class Context(Protocol):
    """What the take-off sequence needs from the node (a fake in the tests)."""

    async def command(self, name: str, command_id: int, *params: float) -> int | None: ...
    async def wait_for(self, predicate: Callable[[], bool], timeout_s: float | None = None) -> bool: ...
    def streaming_s(self) -> float: ...       # autopilot seconds of continuous setpoint stream
    def altitude_m(self) -> float | None: ...  # height above the own origin (-z of LOCAL_POSITION_NED)
    def fresh(self) -> bool: ...              # own telemetry is fresh


class VehicleManager:
    """Mode/arming state for one vehicle; ``on_status`` is pure, ``run`` drives the commands."""

    def __init__(self, arm: bool, takeoff_alt_m: float, warmup_s: float, reached_fraction: float,
                 report: Callable[[str, str], None]) -> None:
        self.arm = arm
        self.takeoff_alt_m = takeoff_alt_m
        self.warmup_s = warmup_s
        self.reached_fraction = reached_fraction
        self.report = report                    # (kind, text)
        self.status: VehicleStatus | None = None
        self.hold = False                       # a pilot took over: never command again
        self.climbing = False                   # ArduPilot take-off climb: no setpoints
        self.seen_armed = False
        self.had_control = False
        self.want_mode = False                  # ask for OFFBOARD/GUIDED again (failsafe recovery)

    # --------------------------------------------------------------------------------- pure decisions
    @property
    def flavor(self) -> Flavour | None:
        return None if self.status is None else self.status.flavor

    @property
    def in_control(self) -> bool:
        s = self.status
        return s is not None and s.armed and s.guided

    def setpoints_allowed(self) -> bool:
        """Whether a fresh tick may send its setpoint (never during the ArduPilot take-off climb)."""
        return self.status is not None and not self.climbing

    def on_status(self, st: VehicleStatus, commanding: bool) -> None:
        """A new HEARTBEAT. ``commanding``: the node's stream was not silent long enough since the previous
        heartbeat for the autopilot's own setpoint-timeout failsafe to have changed the mode."""
        prev = self.status
        self.status = st
        if st.armed:
            self.seen_armed = True
        if prev is None:
            self.report("mode", f"vehicle {st.flavor.name} {st.mode} {'armed' if st.armed else 'disarmed'}")
        elif prev.mode != st.mode or prev.armed != st.armed:
            self.report("mode", f"mode {prev.mode} -> {st.mode}, {'armed' if st.armed else 'disarmed'}")
        if self.in_control:
            if not self.had_control or (prev is not None and not (prev.guided and prev.armed)):
                self.report("control", f"in control ({st.mode})")
            self.had_control, self.want_mode = True, False
        elif prev is not None and prev.guided and not st.guided and self.had_control:
            if commanding or self.hold:
                if not self.hold:
                    self.report("takeover", f"pilot took over ({st.mode}); not commanding modes")
                self.hold = True
                self.climbing = False
            else:
                self.report("failsafe", f"left {prev.mode} while not commanding ({st.mode})")
                self.want_mode = self.arm and st.armed

    # --------------------------------------------------------------------------------- the sequence
    async def run(self, ctx: Context) -> None:
        """With ``--arm``: take the vehicle (take-off or resume); then recover from failsafes. Returns
        only when cancelled or when a pilot took over."""
        if not self.arm:
            return
        await ctx.wait_for(lambda: self.status is not None and ctx.fresh() and ctx.altitude_m() is not None)
        st = self.status
        airborne = st.armed and (ctx.altitude_m() or 0.0) > 1.0
        if airborne:
            self.want_mode = not st.guided
        else:
            await st.flavor.take_off(self, ctx)
        while not self.hold:
            await ctx.wait_for(lambda: self.hold or (self.want_mode and ctx.fresh()))
            if self.hold:
                return
            await self.request_mode(ctx)
            self.want_mode = False

    async def request_mode(self, ctx: Context) -> int | None:
        """Ask for the flavour's guided mode (PX4: after the warm-up stream); the MAV_RESULT or None."""
        st = self.status
        if self.hold or st is None or st.guided:
            return None
        fl = st.flavor
        if fl.needs_stream_before_mode:
            await ctx.wait_for(lambda: self.hold or ctx.streaming_s() >= self.warmup_s)
            if self.hold:
                return None
        return await ctx.command(f"set mode {fl.guided_mode}", mavlink.MAV_CMD_DO_SET_MODE, *fl.guided_mode_params())

    async def wait_guided(self, ctx: Context, timeout_s: float = 5.0) -> bool:
        return await ctx.wait_for(lambda: self.hold or (self.status is not None and self.status.guided), timeout_s)

    async def arm_vehicle(self, ctx: Context) -> bool:
        if self.hold:
            return False
        if self.status is not None and self.status.armed:
            return True
        return await ctx.command("arm", mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1) == 0

"""Autopilot flavours on the node side: everything the node does differently for PX4 and ArduPilot.

One class per autopilot, registered by the ``autopilot`` field of its HEARTBEAT (MAV_AUTOPILOT_PX4 = 12,
MAV_AUTOPILOT_ARDUPILOTMEGA = 3), as skybrush-server's ``autopilots/`` registry does. A flavour says:

* how the current mode is read from a HEARTBEAT (``mode_name``, ``is_guided``) and which command enters the
  mode the node flies in (OFFBOARD / GUIDED: ``guided_mode_params``, acknowledged with ``mode_ack_id``);
* how the vehicle is taken off (``take_off``: the order of mode, arm and take-off command);
* which parameters bound the flight (``limit_params``: name -> stock value) and how they become
  :class:`AutopilotLimits`; what the autopilot does when setpoints stop (``failsafe_action``);
* which firmware its numbers come from (``firmware``).

Adding an autopilot is one subclass with ``@register`` here (and, for the emulator, its state machine).
Mode numbers come from pymavlink (``mavutil.mode_mapping_acm``, ``mavutil.interpret_px4_mode``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

from pymavlink import mavutil

from .autopilot_limits import G_MPS2, AutopilotLimits
from .link import mavlink

if TYPE_CHECKING:
    from .vehicle import Context, VehicleManager

CUSTOM_MODE_ENABLED = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


class Flavour:
    """The hooks of one autopilot family; subclasses fill them in."""

    name: ClassVar[str] = ""
    autopilot_id: ClassVar[int] = -1        # MAV_AUTOPILOT_*
    firmware: ClassVar[str] = ""            # the firmware version the parameter names and stock values are from
    guided_mode: ClassVar[str] = ""         # the mode the node flies in
    failsafe_action: ClassVar[str] = ""     # what the autopilot does when the setpoint stream stops
    limit_params: ClassVar[dict[str, float]] = {}   # parameter -> stock value
    timeout_param: ClassVar[str] = ""       # the parameter of the setpoint timeout
    # whether the setpoint timeout makes the autopilot leave OFFBOARD/GUIDED (PX4's offboard-loss failsafe
    # does; ArduCopter's guided timeout only brakes and stays in GUIDED): a mode change after a shorter
    # silence was not caused by the node, so it is a pilot's or a ground station's
    leaves_mode_on_timeout: ClassVar[bool] = False
    mode_ack_id: ClassVar[int] = mavlink.MAV_CMD_DO_SET_MODE   # the command id of the mode change's ACK
    needs_stream_before_mode: ClassVar[bool] = False   # a setpoint stream must run before the mode is accepted

    def mode_name(self, custom_mode: int) -> str:
        raise NotImplementedError

    def is_guided(self, custom_mode: int) -> bool:
        raise NotImplementedError

    def guided_mode_params(self) -> tuple[float, ...]:
        """DO_SET_MODE params (base mode, custom mode, ...) that select ``guided_mode``."""
        raise NotImplementedError

    def limits_from_params(self, values: dict[str, float]) -> AutopilotLimits:
        raise NotImplementedError

    def stock_merged(self, values: dict[str, float]) -> dict[str, float]:
        """The values read, over the stock ones (non-finite values ignored)."""
        return {**self.limit_params, **{k: float(x) for k, x in values.items() if math.isfinite(float(x))}}

    async def take_off(self, vm: VehicleManager, ctx: Context) -> None:
        raise NotImplementedError

    def __repr__(self) -> str:
        return f"<flavour {self.name}>"


REGISTRY: dict[int, Flavour] = {}
BY_NAME: dict[str, Flavour] = {}


def register(cls: type[Flavour]) -> type[Flavour]:
    inst = cls()
    REGISTRY[cls.autopilot_id] = inst
    BY_NAME[cls.name] = inst
    return cls


def flavour_names() -> tuple[str, ...]:
    """The registered names, for the CLI's ``--flavor`` choices (besides ``auto``)."""
    return tuple(BY_NAME)


def flavour_for(autopilot: int, forced: str = "auto") -> Flavour | None:
    """The flavour of a HEARTBEAT's ``autopilot`` field, or the one forced by name (None: not one we know)."""
    if forced != "auto":
        return BY_NAME.get(forced)
    return REGISTRY.get(autopilot)


@register
class PX4(Flavour):
    """PX4: OFFBOARD (main mode 6 in bits 16-23 of custom_mode, ``px4_custom_mode.h``) needs a setpoint
    stream of >= 2 Hz for about a second before the switch; take-off is flown by the setpoints."""

    name = "px4"
    autopilot_id = mavlink.MAV_AUTOPILOT_PX4
    firmware = "PX4 1.15"
    guided_mode = "OFFBOARD"
    failsafe_action = "COM_OBL_RC_ACT (stock: Position hold)"
    limit_params = {"MPC_TILTMAX_AIR": 45.0, "MPC_ACC_HOR_MAX": 3.0, "MPC_XY_VEL_MAX": 12.0, "COM_OF_LOSS_T": 1.0}
    timeout_param = "COM_OF_LOSS_T"
    leaves_mode_on_timeout = True
    needs_stream_before_mode = True

    def mode_name(self, custom_mode: int) -> str:
        name = mavutil.interpret_px4_mode(0, custom_mode)
        if name == "UNKNOWN":
            return f"MODE{(custom_mode >> 16) & 0xFF}.{(custom_mode >> 24) & 0xFF}"
        return name

    def is_guided(self, custom_mode: int) -> bool:
        return (custom_mode >> 16) & 0xFF == mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD

    def guided_mode_params(self) -> tuple[float, ...]:
        return (CUSTOM_MODE_ENABLED, mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD, 0)

    def limits_from_params(self, values: dict[str, float]) -> AutopilotLimits:
        """PX4 flies an offboard velocity through its velocity controller, limited by the tilt only; its
        failsafe hold brakes with MPC_ACC_HOR_MAX; a velocity target's feed-forward is not integrated."""
        v = self.stock_merged(values)
        lean = G_MPS2 * math.tan(math.radians(v["MPC_TILTMAX_AIR"]))
        return AutopilotLimits(self.name, lean, 0.8 * lean, v["MPC_ACC_HOR_MAX"], v["MPC_XY_VEL_MAX"],
                               v["COM_OF_LOSS_T"], math.inf, self.timeout_param, holds_feedforward=False)

    async def take_off(self, vm: VehicleManager, ctx: Context) -> None:
        """Stream (warm-up), OFFBOARD, then arm: the setpoints lift the vehicle to its take-off point."""
        if await vm.request_mode(ctx) not in (0, None):
            return
        await vm.wait_guided(ctx)
        if not vm.hold:
            await vm.arm_vehicle(ctx)


@register
class ArduPilot(Flavour):
    """ArduCopter: GUIDED (custom_mode 4, ``mode_mapping_acm``); its guided controllers do nothing while
    disarmed or landed, so arm -> GUIDED -> NAV_TAKEOFF, and no setpoint during the climb."""

    name = "ardupilot"
    autopilot_id = mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA
    firmware = "ArduCopter 4.7"
    guided_mode = "GUIDED"
    failsafe_action = "after GUID_TIMEOUT: brake and hold"
    limit_params = {"ANGLE_MAX": 3000.0, "WPNAV_ACCEL": 250.0, "WPNAV_SPEED": 1000.0, "GUID_TIMEOUT": 3.0,
                    "PSC_JERK_XY": 5.0}
    timeout_param = "GUID_TIMEOUT"
    _GUIDED = next(k for k, v in mavutil.mode_mapping_acm.items() if v == "GUIDED")

    def mode_name(self, custom_mode: int) -> str:
        return mavutil.mode_mapping_acm.get(custom_mode, f"MODE{custom_mode}")

    def is_guided(self, custom_mode: int) -> bool:
        return custom_mode == self._GUIDED

    def guided_mode_params(self) -> tuple[float, ...]:
        return (CUSTOM_MODE_ENABLED, self._GUIDED)

    def limits_from_params(self, values: dict[str, float]) -> AutopilotLimits:
        """ArduCopter shapes guided velocity targets and the stop after GUID_TIMEOUT with WPNAV_ACCEL and
        PSC_JERK_XY (ModeGuided::init -> AC_PosControl); it integrates a velocity target's feed-forward."""
        v = self.stock_merged(values)
        lean = G_MPS2 * math.tan(math.radians(v["ANGLE_MAX"] / 100.0))
        acc = v["WPNAV_ACCEL"] / 100.0
        return AutopilotLimits(self.name, lean, acc, acc, v["WPNAV_SPEED"] / 100.0, v["GUID_TIMEOUT"],
                               v["PSC_JERK_XY"], self.timeout_param, holds_feedforward=True)

    async def take_off(self, vm: VehicleManager, ctx: Context) -> None:
        """Arm, GUIDED, NAV_TAKEOFF to the take-off altitude; setpoints only once the climb reached
        ``reached_fraction`` of it."""
        vm.climbing = True
        try:
            if not await vm.arm_vehicle(ctx):
                return
            if await vm.request_mode(ctx) not in (0, None):
                return
            await vm.wait_guided(ctx)
            if vm.hold:
                return
            if await ctx.command("take-off", mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, vm.takeoff_alt_m) != 0:
                return
            target = vm.reached_fraction * vm.takeoff_alt_m
            ok = await ctx.wait_for(lambda: vm.hold or (ctx.altitude_m() or 0.0) >= target, 60.0)
            if not ok:
                vm.report("takeoff", f"climb did not reach {target:.1f} m in time; taking over anyway")
        finally:
            vm.climbing = False

"""PX4 flavour: custom modes packed as main (bits 16-23) and sub mode (bits 24-31), OFFBOARD entry checks,
COM_OF_LOSS_T offboard-loss failsafe, COM_DISARM_PRFLT / COM_DISARM_LAND auto-disarm.

Behaviour follows PX4 (commander, mavlink_receiver) as described in ../shared/mavlink-facts.md (beside
this repository):
refused commands answer TEMPORARILY_REJECTED; SET_POSITION_TARGET_LOCAL_NED is taken in frames
LOCAL_NED (1) and BODY_NED (8) only, is always proof of life, and is flown only in OFFBOARD.
NAV_TAKEOFF's param7 is an AMSL altitude (NaN: MIS_TAKEOFF_ALT above home), as on PX4.
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as M

from . import airframe
from .autopilot import (
    ACC_BITS,
    ACCEPTED,
    FORCE_BIT,
    POS_BITS,
    SEV_CRITICAL,
    SEV_INFO,
    SEV_WARNING,
    TEMPORARILY_REJECTED,
    VEL_BITS,
    YAW_BIT,
    Autopilot,
    Setpoint,
    Target,
    VehicleView,
    register,
    rotate_yaw,
    used_axes,
)

# px4_custom_mode.h, as pymavlink has it
MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL = (mavutil.PX4_CUSTOM_MAIN_MODE_MANUAL, mavutil.PX4_CUSTOM_MAIN_MODE_ALTCTL,
                                         mavutil.PX4_CUSTOM_MAIN_MODE_POSCTL)
MAIN_AUTO, MAIN_ACRO, MAIN_OFFBOARD = (mavutil.PX4_CUSTOM_MAIN_MODE_AUTO, mavutil.PX4_CUSTOM_MAIN_MODE_ACRO,
                                       mavutil.PX4_CUSTOM_MAIN_MODE_OFFBOARD)
MAIN_STABILIZED = mavutil.PX4_CUSTOM_MAIN_MODE_STABILIZED
SUB_READY, SUB_TAKEOFF, SUB_LOITER = (mavutil.PX4_CUSTOM_SUB_MODE_AUTO_READY, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_TAKEOFF,
                                      mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LOITER)
SUB_MISSION, SUB_RTL, SUB_LAND = (mavutil.PX4_CUSTOM_SUB_MODE_AUTO_MISSION, mavutil.PX4_CUSTOM_SUB_MODE_AUTO_RTL,
                                  mavutil.PX4_CUSTOM_SUB_MODE_AUTO_LAND)


# MAV_MODE_FLAG bits, MAV_STATE and MAV_FRAME values used below
CUSTOM, AUTO_F, GUIDED_F = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.MAV_MODE_FLAG_AUTO_ENABLED,
                            M.MAV_MODE_FLAG_GUIDED_ENABLED)
STABILIZE_F, MANUAL_F, ARMED_F = (M.MAV_MODE_FLAG_STABILIZE_ENABLED, M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
                                  M.MAV_MODE_FLAG_SAFETY_ARMED)


def pack_mode(main: int, sub: int = 0) -> int:
    """PX4 custom_mode of a main and sub mode (e.g. OFFBOARD: 0x00060000)."""
    return (main << 16) | (sub << 24)


POSCTL = pack_mode(MAIN_POSCTL)
ALTCTL = pack_mode(MAIN_ALTCTL)
OFFBOARD = pack_mode(MAIN_OFFBOARD)
AUTO_TAKEOFF = pack_mode(MAIN_AUTO, SUB_TAKEOFF)
AUTO_LOITER = pack_mode(MAIN_AUTO, SUB_LOITER)
AUTO_MISSION = pack_mode(MAIN_AUTO, SUB_MISSION)
AUTO_RTL = pack_mode(MAIN_AUTO, SUB_RTL)
AUTO_LAND = pack_mode(MAIN_AUTO, SUB_LAND)
MODE_NAMES = {POSCTL: "POSCTL", ALTCTL: "ALTCTL", OFFBOARD: "OFFBOARD", AUTO_TAKEOFF: "AUTO.TAKEOFF",
              AUTO_LOITER: "AUTO.LOITER", AUTO_MISSION: "AUTO.MISSION", AUTO_RTL: "AUTO.RTL",
              AUTO_LAND: "AUTO.LAND", pack_mode(MAIN_MANUAL): "MANUAL", pack_mode(MAIN_STABILIZED): "STABILIZED",
              pack_mode(MAIN_ACRO): "ACRO"}
_NEEDS_RC = {pack_mode(MAIN_MANUAL), pack_mode(MAIN_STABILIZED), pack_mode(MAIN_ACRO)}


@register
class Px4Autopilot(Autopilot):
    flavor = "px4"
    default = True
    reject = TEMPORARILY_REJECTED
    mav_autopilot = M.MAV_AUTOPILOT_PX4
    airframe = airframe.PX4
    set_mode_ack_command = M.MAV_CMD_DO_SET_MODE  # commander turns SET_MODE into a DO_SET_MODE command
    # evaluate_target_ok: only these may be broadcast; any other misaddressed command is answered FAILED
    broadcast_commands = frozenset({M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, M.MAV_CMD_REQUEST_PROTOCOL_VERSION})
    ack_misaddressed = True
    unknown_message_result = M.MAV_RESULT_DENIED
    unknown_interval_result = ACCEPTED  # and MESSAGE_INTERVAL 0 (not available)
    has_protocol_version = True
    param_encoding = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    software_version = (1 << 24) | (15 << 16) | (0 << 8) | 255  # 1.15.0 release

    @classmethod
    def stock_params(cls, sysid: int, failsafe_action: str) -> dict[str, float]:
        # stock PX4 1.15 values (reported; airframe.py has the response)
        return {"MAV_SYS_ID": float(sysid), "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4.0 if failsafe_action == "land" else 0.0,
                "COM_DISARM_PRFLT": 10.0, "COM_DISARM_LAND": 2.0, "MIS_TAKEOFF_ALT": 2.5,
                "MPC_TKO_SPEED": 1.5, "MPC_LAND_SPEED": 0.7, "RTL_RETURN_ALT": 30.0,
                "MPC_XY_VEL_MAX": 12.0, "MPC_ACC_HOR_MAX": 3.0, "MPC_TILTMAX_AIR": 45.0, "MPC_JERK_MAX": 8.0,
                # forwarding on the GCS (0) and companion (1) links: on, as SITL starts both UDP links with -f;
                # a flight controller's stock MAV_1_FORWARD is 0 (module.yaml default [1, 0, 0])
                "MAV_0_FORWARD": 1.0, "MAV_1_FORWARD": 1.0, "MAV_HB_FORW_EN": 1.0}

    def forwards_to_gcs(self, msgid: int, target_system: int, target_component: int,
                        gcs_seen: set[tuple[int, int]]) -> bool:
        """PX4's Mavlink::forward_message: only if the receiving instance forwards (MAV_1_FORWARD) and the
        GCS instance does too (MAV_0_FORWARD); never a message only for this autopilot (sysid, 1), a
        HEARTBEAT only with MAV_HB_FORW_EN; and only if the GCS instance has seen the target component
        (a broadcast: any component). A missing target field counts as 0."""
        p = self.params
        if not (p["MAV_1_FORWARD"] and p["MAV_0_FORWARD"]):
            return False
        ts, tc = max(target_system, 0), max(target_component, 0)
        if ts == self.sysid and tc == 1:
            return False
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT and not p["MAV_HB_FORW_EN"]:
            return False
        if ts == 0:
            return bool(gcs_seen)
        return any(s == ts and (tc == 0 or c == tc) for s, c in gcs_seen)

    def interval_refused(self, msgid: int, response_target: float) -> bool:
        """PX4 refuses to change HEARTBEAT and any response target (param7) other than 0."""
        return msgid == M.MAVLINK_MSG_ID_HEARTBEAT or (math.isfinite(response_target) and round(response_target) != 0)

    def offboard_timeout_s(self) -> float:
        return self.params["COM_OF_LOSS_T"]

    def __init__(self, sysid: int, **kw) -> None:
        super().__init__(sysid, **kw)
        self.custom_mode = AUTO_LOITER
        self.last_sp_s = -math.inf
        self.sp_target = Target()

    # ------------------------------------------------------------------ reporting
    def heartbeat(self) -> tuple[int, int, int, int, int]:
        # base_mode from the control-mode flags, as PX4's HEARTBEAT stream does since v1.12:
        # manual input -> MANUAL_INPUT, attitude control -> STABILIZE, auto -> AUTO|GUIDED|STABILIZE.
        # OFFBOARD sets only STABILIZE (17, armed 145), and only once a setpoint has arrived.
        main = (self.custom_mode >> 16) & 0xFF
        base = CUSTOM
        if main == MAIN_AUTO:
            base |= AUTO_F | GUIDED_F | STABILIZE_F
        elif main == MAIN_OFFBOARD:
            base |= STABILIZE_F if self.last_sp_s > -math.inf else 0
        elif main == MAIN_ACRO:
            base |= MANUAL_F
        else:  # MANUAL, STABILIZED, ALTCTL, POSCTL (multicopter: stabilised)
            base |= MANUAL_F | STABILIZE_F
        if self.armed:
            base |= ARMED_F
        status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
        return M.MAV_TYPE_QUADROTOR, self.mav_autopilot, base, self.custom_mode, status

    def mode_name(self) -> str:
        return MODE_NAMES.get(self.custom_mode, f"0x{self.custom_mode:08x}")

    def stream_ok(self, t_s: float) -> bool:
        """The offboard signal is present: as PX4's OffboardChecks, a setpoint within COM_OF_LOSS_T.

        PX4's docs ask for a >= 2 Hz stream for about a second first, but the check itself only looks at
        the age of the last setpoint, so one setpoint followed at once by the mode switch (what MAVSDK's
        ``offboard.set_*()`` then ``offboard.start()`` does) is accepted.
        """
        return t_s - self.last_sp_s < self.params["COM_OF_LOSS_T"]

    # ------------------------------------------------------------------ modes
    def _cannot_run(self, mode: int, t_s: float) -> str | None:
        """Why ``mode`` cannot run now (PX4's mode requirements), or None."""
        if mode == OFFBOARD and not self.stream_ok(t_s):
            return "no offboard signal"
        if mode in _NEEDS_RC:
            return "no RC"
        if mode == AUTO_MISSION:
            return "no mission"
        return None

    def _enter(self, mode: int, t_s: float, view: VehicleView) -> int:
        """Commander's user-mode intention: any mode while disarmed; while armed only a mode that can run."""
        if mode == self.custom_mode:
            return ACCEPTED  # TRANSITION_NOT_CHANGED: nothing is re-initialised
        if mode not in MODE_NAMES:
            return TEMPORARILY_REJECTED
        why = self._cannot_run(mode, t_s) if self.armed else None
        if why is not None:
            self.text(SEV_CRITICAL, f"Switching to {MODE_NAMES[mode]} is currently not available: {why}")
            return TEMPORARILY_REJECTED
        self.event("mode", f"mode {self.mode_name()} -> {MODE_NAMES[mode]}")
        self.custom_mode = mode
        self.failsafe = False
        if not self.armed:
            return ACCEPTED
        if mode == OFFBOARD:
            self.activity = "external"
            self.target = self.sp_target
        elif mode == AUTO_LAND:
            self._start_land(view, self.params["MPC_LAND_SPEED"])
        elif mode == AUTO_RTL:
            self._start_rtl(view, self.params["RTL_RETURN_ALT"])
        elif mode == AUTO_TAKEOFF:
            self._start_takeoff(view, max(self.params["MIS_TAKEOFF_ALT"], -float(view.pos_ned_m[2])),
                                self.params["MPC_TKO_SPEED"])
        else:
            self._hold_here(view)
        return ACCEPTED

    @staticmethod
    def decode_mode(base_mode: int, main: int, sub: int) -> int | None:
        """Commander's DO_SET_MODE decoding: the packed custom mode, None for 'no change' (still ACCEPTED),
        or -1 for an unsupported AUTO sub mode (TEMPORARILY_REJECTED)."""
        if base_mode & CUSTOM:
            if main == MAIN_AUTO:
                if sub == 0:
                    return AUTO_MISSION
                return pack_mode(MAIN_AUTO, sub) if pack_mode(MAIN_AUTO, sub) in MODE_NAMES else -1
            if main in (MAIN_MANUAL, MAIN_ALTCTL, MAIN_POSCTL, MAIN_ACRO, MAIN_OFFBOARD, MAIN_STABILIZED):
                return pack_mode(main)  # POSCTL's sub modes other than SLOW are plain POSCTL
            return None  # an unknown main mode changes nothing and is ACCEPTED
        if base_mode & AUTO_F:
            return AUTO_MISSION
        if base_mode & MANUAL_F:
            return (POSCTL if base_mode & GUIDED_F else pack_mode(MAIN_STABILIZED) if base_mode & STABILIZE_F
                    else pack_mode(MAIN_MANUAL))
        return None

    def _set_mode(self, base_mode: int, main: int, sub: int, t_s: float, view: VehicleView) -> int:
        mode = self.decode_mode(base_mode, main, sub)
        if mode is None:
            return ACCEPTED
        if mode < 0:
            self.text(SEV_CRITICAL, "Unsupported auto mode")
            return TEMPORARILY_REJECTED
        return self._enter(mode, t_s, view)

    def set_mode_command(self, base_mode: int, p2: float, p3: float, t_s: float, view: VehicleView) -> int:
        return self._set_mode(base_mode, int(p2) & 0xFF, int(p3) & 0xFF, t_s, view)

    def set_mode_message(self, base_mode: int, custom_mode: int, t_s: float, view: VehicleView) -> int:
        return self._set_mode(base_mode, (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF, t_s, view)

    # ------------------------------------------------------------------ arming and flight commands
    def _arm_action(self, p1: float) -> bool | None:
        a = round(p1) if math.isfinite(p1) else -1  # PX4 rounds (lroundf)
        return {1: True, 0: False}.get(a)

    def _forced(self, arm: bool, p2: float) -> bool:
        # 21196 forces a disarm; an arm from MAVLink runs the preflight checks regardless.
        return not arm and math.isfinite(p2) and round(p2) == 21196

    def _arm_denied(self, view: VehicleView) -> str | None:
        return self.arm_blocker(self._now)

    def arm_blocker(self, t_s: float) -> str | None:
        """Why arming in the current mode would fail now, or None (PX4's can_arm for the current mode)."""
        if self.custom_mode in (AUTO_LAND, AUTO_RTL):
            return f"arming not allowed in {self.mode_name()}"
        return self._cannot_run(self.custom_mode, t_s)

    def prearm_ok(self, t_s: float) -> bool | None:
        """SYS_STATUS's MAV_SYS_STATUS_PREARM_CHECK health bit: PX4 sets it when the health report's
        can_arm_mode_flags include the current navigation state (SYS_STATUS.hpp)."""
        return self.arm_blocker(t_s) is None

    _now = 0.0

    def arm_disarm(self, arm: bool, force: bool, t_s: float, view: VehicleView) -> int:
        self._now = t_s
        return super().arm_disarm(arm, force, t_s, view)

    def _after_arm(self, t_s: float, view: VehicleView) -> None:
        if self.custom_mode == OFFBOARD:
            self.activity = "external"
            self.target = self.sp_target
        elif self.custom_mode == AUTO_TAKEOFF:
            self._start_takeoff(view, self.pending_takeoff_m or self.params["MIS_TAKEOFF_ALT"],
                                self.params["MPC_TKO_SPEED"])
        elif self.custom_mode == AUTO_LAND:  # not reached (arming is refused), kept for completeness
            self._start_land(view, self.params["MPC_LAND_SPEED"])
        else:
            self._hold_here(view)

    pending_takeoff_m: float | None = None

    def _disarm_delay_s(self, landed_after_flight: bool) -> float:
        return self.params["COM_DISARM_LAND"] if landed_after_flight else self.params["COM_DISARM_PRFLT"]

    def takeoff(self, alt_param: float, t_s: float, view: VehicleView, p3: float = 0.0) -> int:
        """NAV_TAKEOFF selects AUTO.TAKEOFF (always allowed while disarmed: arming then takes off)."""
        min_rel = self.params["MIS_TAKEOFF_ALT"]
        if math.isfinite(alt_param):
            rel = alt_param - self.home_alt_msl_m
            if rel < min_rel - 0.1:
                self.text(SEV_WARNING, f"Using minimum takeoff altitude: {min_rel:.2f} m")
            rel = max(rel, min_rel)
        else:
            rel = min_rel
        if rel > 1000.0:
            return TEMPORARILY_REJECTED
        if rel < -float(view.pos_ned_m[2]):
            self.text(SEV_CRITICAL, "Already higher than takeoff altitude")
            rel = -float(view.pos_ned_m[2])
        if self.custom_mode != AUTO_TAKEOFF:
            self.event("mode", f"mode {self.mode_name()} -> AUTO.TAKEOFF")
        self.custom_mode = AUTO_TAKEOFF
        self.failsafe = False
        self.pending_takeoff_m = rel
        if self.armed:
            self._start_takeoff(view, rel, self.params["MPC_TKO_SPEED"])
        return ACCEPTED

    def _takeoff_done(self, t_s: float, view: VehicleView) -> None:
        self.event("mode", "mode AUTO.TAKEOFF -> AUTO.LOITER (takeoff complete)")
        self.custom_mode = AUTO_LOITER
        self.pending_takeoff_m = None
        self._hold_at_takeoff_target()

    def land(self, t_s: float, view: VehicleView) -> int:
        return self._enter(AUTO_LAND, t_s, view)

    def rtl(self, t_s: float, view: VehicleView) -> int:
        return self._enter(AUTO_RTL, t_s, view)

    def _rtl_arrived(self, t_s: float, view: VehicleView) -> None:
        self._start_land(view, self.params["MPC_LAND_SPEED"])

    # ------------------------------------------------------------------ offboard
    def _tick_flavor(self, t_s: float, view: VehicleView) -> None:
        if self.custom_mode == OFFBOARD and t_s - self.last_sp_s > self.params["COM_OF_LOSS_T"]:
            self._offboard_lost(view)

    def _offboard_lost(self, view: VehicleView) -> None:
        """COM_OBL_RC_ACT: the fallback becomes the user-intended mode (PX4 does not return to OFFBOARD)."""
        act = int(self.params["COM_OBL_RC_ACT"])
        self.failsafe = True
        if act in (6, 7):  # terminate / disarm: motors off
            self.text(SEV_CRITICAL, "Failsafe activated: no offboard signal, " + ("terminating" if act == 6 else "disarming"))
            self.event("failsafe", "offboard signal lost: " + ("terminate" if act == 6 else "disarm"))
            self._disarm("offboard loss failsafe")
            return
        mode, what = {1: (ALTCTL, "altitude mode"), 2: (pack_mode(MAIN_STABILIZED), "stabilized mode"),
                      3: (AUTO_RTL, "return"), 4: (AUTO_LAND, "landing"),
                      5: (AUTO_LOITER, "hold")}.get(act, (POSCTL, "position mode"))
        self.text(SEV_CRITICAL, f"Failsafe activated: no offboard signal, {what}")
        self.event("failsafe", f"offboard signal lost: {what}")
        self.custom_mode = mode
        if mode == AUTO_LAND:
            self._start_land(view, self.params["MPC_LAND_SPEED"])
        elif mode == AUTO_RTL:
            self._start_rtl(view, self.params["RTL_RETURN_ALT"])
        else:
            self._hold_here(view)

    def setpoint(self, sp: Setpoint, t_s: float, view: VehicleView) -> str | None:
        if sp.frame not in (M.MAV_FRAME_LOCAL_NED, M.MAV_FRAME_BODY_NED):
            return "unsupported frame"
        m = sp.type_mask
        use_p, use_v, use_a = used_axes(m, 1), used_axes(m, 8), used_axes(m, 64)
        if (m & (POS_BITS | VEL_BITS | ACC_BITS)) == POS_BITS | VEL_BITS | ACC_BITS:
            return "no position, velocity or acceleration"
        if any(use_a) and m & FORCE_BIT:
            return "force setpoints unsupported"
        # the used fields, NaN for the ignored ones (plain floats: 5,000 setpoints a second at 100 vehicles)
        pos, vel, acc = (tuple(float(x[k]) if u[k] else math.nan for k in range(3))
                         for u, x in ((use_p, sp.pos), (use_v, sp.vel), (use_a, sp.acc)))
        if sp.frame == M.MAV_FRAME_BODY_NED:  # rotate vel/acc by heading; position is not used
            pos = (math.nan, math.nan, math.nan)
            vel = tuple(rotate_yaw(np.array(vel), view.yaw_rad).tolist())
            acc = tuple(rotate_yaw(np.array(acc), view.yaw_rad).tolist())
        self.last_sp_s = t_s
        self.sp_target = Target(pos, vel, acc, speed_cap_mps=self.v_max_mps, idle=False)
        if not (m & YAW_BIT):
            self.yaw_target_rad = sp.yaw_rad
        if self.custom_mode == OFFBOARD and self.armed:
            if self.activity != "external":
                self.text(SEV_INFO, "Offboard control resumed")
            self.activity = "external"
            self.target = self.sp_target
        return None

    yaw_target_rad = math.nan

"""ArduCopter flavour: numbered custom modes (GUIDED = 4), GUIDED targets only while armed and airborne,
GUID_TIMEOUT for velocity/acceleration targets (then brake and hold), refusals answered FAILED.

Behaviour follows ArduCopter (GCS_MAVLink_Copter.cpp, mode_guided.cpp, takeoff.cpp) as described in
../shared/mavlink-facts.md (beside this repository): NAV_TAKEOFF's param7 is the altitude above home in
metres and works only armed, landed and in a takeoff-capable mode; targets in frames 1/7/8/9 with the allowed field mixes
(pos, vel, acc, pos+vel, vel+acc, pos+vel+acc); any other mix, FORCE, a bad frame or a bad value makes
the vehicle stop and hold (``mode_guided.init(true)``).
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
    DENIED,
    FAILED,
    FORCE_BIT,
    POS_BITS,
    SEV_CRITICAL,
    SEV_INFO,
    VEL_BITS,
    YAW_BIT,
    Autopilot,
    Setpoint,
    Target,
    VehicleView,
    register,
    rotate_yaw,
)

# MAV_MODE_FLAG bits, MAV_STATE and MAV_FRAME values used below
CUSTOM, AUTO_F, GUIDED_F = (M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, M.MAV_MODE_FLAG_AUTO_ENABLED,
                            M.MAV_MODE_FLAG_GUIDED_ENABLED)
STABILIZE_F, MANUAL_F, ARMED_F = (M.MAV_MODE_FLAG_STABILIZE_ENABLED, M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
                                  M.MAV_MODE_FLAG_SAFETY_ARMED)
BODY_FRAMES = (M.MAV_FRAME_BODY_NED, M.MAV_FRAME_BODY_OFFSET_NED)
OFFSET_FRAMES = (M.MAV_FRAME_LOCAL_OFFSET_NED, *BODY_FRAMES)  # relative to the vehicle's position
FRAMES = (M.MAV_FRAME_LOCAL_NED, *OFFSET_FRAMES)

# ArduCopter's custom modes (Copter::Mode::Number), from pymavlink's mode map
MODE_NAMES: dict[int, str] = dict(mavutil.mode_mapping_acm)
_MODE = {name: number for number, name in MODE_NAMES.items()}
STABILIZE, ACRO, ALT_HOLD, AUTO, GUIDED = (_MODE[k] for k in ("STABILIZE", "ACRO", "ALT_HOLD", "AUTO", "GUIDED"))
LOITER, RTL, LAND, SPORT, POSHOLD, BRAKE = (_MODE[k] for k in ("LOITER", "RTL", "LAND", "SPORT", "POSHOLD", "BRAKE"))
_HOLDING = {STABILIZE, ALT_HOLD, LOITER, POSHOLD, BRAKE}  # no pilot input here: these hover in place
_TAKEOFF_MODES = {GUIDED, LOITER, ALT_HOLD, POSHOLD}
_TAKEOFF_NEEDS_NAV_OK = {ALT_HOLD, POSHOLD}  # has_user_takeoff(must_navigate): only with param3 != 0
_POS_CONTROLLED = {GUIDED, AUTO, RTL, LAND, LOITER, POSHOLD, BRAKE}
_ARMABLE = {STABILIZE, ALT_HOLD, GUIDED, LOITER, POSHOLD, BRAKE, ACRO, SPORT}
# the ArduCopter data streams of REQUEST_DATA_STREAM (MAV_DATA_STREAM) and what each carries here
DATA_STREAMS = {M.MAV_DATA_STREAM_EXTENDED_STATUS: (M.MAVLINK_MSG_ID_SYS_STATUS, M.MAVLINK_MSG_ID_GPS_RAW_INT),
                M.MAV_DATA_STREAM_POSITION: (M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
                M.MAV_DATA_STREAM_EXTRA1: (M.MAVLINK_MSG_ID_ATTITUDE,),
                M.MAV_DATA_STREAM_EXTRA3: (M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,)}


# never forwarded by MAVLink_routing (ADS-B has its own stream rate)
NOT_ROUTED = frozenset({M.MAVLINK_MSG_ID_RADIO, M.MAVLINK_MSG_ID_RADIO_STATUS, M.MAVLINK_MSG_ID_ADSB_VEHICLE})


@register
class ArduPilotAutopilot(Autopilot):
    flavor = "ardupilot"
    reject = FAILED
    mav_autopilot = M.MAV_AUTOPILOT_ARDUPILOTMEGA
    airframe = airframe.ARDUCOPTER
    set_mode_ack_command = M.MAVLINK_MSG_ID_SET_MODE  # a SET_MODE message is ACKed with "command" 11
    broadcast_commands = None  # executes broadcast commands; ignores others' silently
    ack_misaddressed = False
    unknown_message_result = FAILED
    unknown_interval_result = FAILED  # and MESSAGE_INTERVAL 0
    has_protocol_version = False  # no PROTOCOL_VERSION: 519 is UNSUPPORTED
    data_streams = DATA_STREAMS
    checks_setpoint_velocity = True  # a NaN or huge velocity stops and holds (mode_guided.init(true))
    param_encoding = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    software_version = (4 << 24) | (5 << 16) | 255  # 4.5 release
    home_position_local = False

    @classmethod
    def stock_params(cls, sysid: int, failsafe_action: str) -> dict[str, float]:
        # stock ArduCopter 4.7 values (the emulator's airframe response uses ANGLE_MAX, PSC_JERK_*, ATC_INPUT_TC
        # as the defaults of sim_autopilot/airframe.py; WPNAV_* are reported for clients such as the node)
        return {"SYSID_THISMAV": float(sysid), "GUID_TIMEOUT": 3.0, "DISARM_DELAY": 10.0,
                "WPNAV_SPEED_UP": 250.0, "LAND_SPEED": 50.0, "RTL_ALT": 1500.0,
                "WPNAV_SPEED": 1000.0, "WPNAV_ACCEL": 250.0, "ANGLE_MAX": 3000.0,
                "PSC_JERK_XY": 5.0, "PSC_JERK_Z": 5.0, "ATC_INPUT_TC": 0.15, "FS_GCS_ENABLE": 0.0}

    def firmware_stream_hz(self, msgid: int) -> float | None:
        """Copter's MAVn_* / SRn_* stream rates all default to 0 (GCS_MAVLink_Parameters.cpp): nothing but
        the HEARTBEAT until a ground station or companion asks."""
        return 1.0 if msgid == M.MAVLINK_MSG_ID_HEARTBEAT else 0.0

    def offboard_timeout_s(self) -> float:
        return self.params["GUID_TIMEOUT"]

    def forwards_to_gcs(self, msgid: int, target_system: int, target_component: int,
                        gcs_seen: set[tuple[int, int]]) -> bool:
        """MAVLink_routing::check_and_forward: only onto a link with a learned route (something heard on
        it); RADIO, RADIO_STATUS and ADSB_VEHICLE never; a HEARTBEAT to every active link; a broadcast
        (no target, or 0) always; a message for another system if that system was heard on the link, for
        this system if the target component was. No SERIALn_OPTIONS private links are modelled."""
        if not gcs_seen or msgid in NOT_ROUTED:
            return False
        if msgid == M.MAVLINK_MSG_ID_HEARTBEAT or target_system in (-1, 0):
            return True
        if target_system != self.sysid:
            return any(s == target_system for s, _ in gcs_seen)
        return any(s == target_system and (target_component in (-1, 0) or c == target_component)
                   for s, c in gcs_seen)

    def __init__(self, sysid: int, **kw) -> None:
        super().__init__(sysid, **kw)
        self.custom_mode = STABILIZE
        self.last_sp_s = -math.inf
        self.sp_kind = "none"  # none | pos | vel | acc: what the last accepted target commands

    def heartbeat(self) -> tuple[int, int, int, int, int]:
        base = CUSTOM | STABILIZE_F | MANUAL_F
        landed = self._last_view is None or self._last_view.on_ground
        # GUIDED_ENABLED while the horizontal position controller runs: armed, airborne, in a position mode
        if self.armed and not landed and self.custom_mode in _POS_CONTROLLED:
            base |= GUIDED_F
        if self.armed:
            base |= ARMED_F
        status = M.MAV_STATE_CRITICAL if self.failsafe else (M.MAV_STATE_STANDBY if landed else M.MAV_STATE_ACTIVE)
        return M.MAV_TYPE_QUADROTOR, self.mav_autopilot, base, self.custom_mode, status

    def mode_name(self) -> str:
        return MODE_NAMES.get(self.custom_mode, str(self.custom_mode))

    # ------------------------------------------------------------------ modes
    def _enter(self, mode: int, t_s: float, view: VehicleView) -> int:
        if mode == self.custom_mode:
            return ACCEPTED  # Copter::set_mode returns at once when already in the mode
        if mode not in MODE_NAMES:
            return FAILED
        if mode == AUTO:
            self.text(SEV_CRITICAL, "Mode change to AUTO failed: no mission")
            return FAILED
        if mode not in _HOLDING | {GUIDED, LAND, RTL}:
            self.text(SEV_CRITICAL, f"Mode change to {MODE_NAMES[mode]} failed: not supported by the emulator")
            return FAILED
        self.event("mode", f"mode {self.mode_name()} -> {MODE_NAMES[mode]}")
        self.custom_mode = mode
        self.failsafe = False
        self.sp_kind = "none"
        if not self.armed:
            return ACCEPTED
        if mode == LAND:
            self._start_land(view, self.params["LAND_SPEED"] / 100.0)
        elif mode == RTL:
            self._start_rtl(view, self.params["RTL_ALT"] / 100.0)
        else:
            self._hold_here(view)
        return ACCEPTED

    # _set_mode_common: without CUSTOM_MODE_ENABLED the command is invalid (DENIED); a refused mode FAILED
    def set_mode_command(self, base_mode: int, p2: float, p3: float, t_s: float, view: VehicleView) -> int:
        if not base_mode & CUSTOM:
            return DENIED
        return self._enter(int(p2), t_s, view) if 0 <= p2 < 2**32 else FAILED

    def set_mode_message(self, base_mode: int, custom_mode: int, t_s: float, view: VehicleView) -> int:
        if not base_mode & CUSTOM:
            return DENIED
        return self._enter(int(custom_mode), t_s, view)

    # ------------------------------------------------------------------ arming and flight commands
    def _arm_denied(self, view: VehicleView) -> str | None:
        if self.custom_mode not in _ARMABLE:
            return f"Mode not armable ({self.mode_name()})"
        return None

    def _forced(self, arm: bool, p2: float) -> bool:
        return p2 == (2989.0 if arm else 21196.0)  # magic_force_arm_value / magic_force_disarm_value

    def _disarm_delay_s(self, landed_after_flight: bool) -> float:
        if landed_after_flight and self.custom_mode in (LAND, RTL):  # LAND and RTL disarm on touchdown
            return 1.0
        return self.params["DISARM_DELAY"]

    def takeoff(self, alt_param: float, t_s: float, view: VehicleView, p3: float = 0.0) -> int:
        if not self.armed:
            self.text(SEV_CRITICAL, "Takeoff failed: not armed")
            return FAILED
        if not view.on_ground or self.activity == "takeoff":
            return FAILED
        if self.custom_mode not in _TAKEOFF_MODES or (self.custom_mode in _TAKEOFF_NEEDS_NAV_OK and p3 == 0):
            self.text(SEV_CRITICAL, f"Takeoff failed: not supported in {self.mode_name()}")
            return FAILED
        if not math.isfinite(alt_param) or alt_param <= -float(view.pos_ned_m[2]) or alt_param > 1000.0:
            return FAILED
        self._start_takeoff(view, float(alt_param), self.params["WPNAV_SPEED_UP"] / 100.0)
        self.sp_kind = "none"
        return ACCEPTED

    def land(self, t_s: float, view: VehicleView) -> int:
        return self._enter(LAND, t_s, view)

    def rtl(self, t_s: float, view: VehicleView) -> int:
        return self._enter(RTL, t_s, view)

    def _rtl_arrived(self, t_s: float, view: VehicleView) -> None:
        self.event("mode", "RTL: over home, landing")
        self._start_land(view, self.params["LAND_SPEED"] / 100.0)

    def _tick_flavor(self, t_s: float, view: VehicleView) -> None:
        if (self.custom_mode == GUIDED and self.activity == "external" and self.sp_kind in ("vel", "acc", "posvel")
                and t_s - self.last_sp_s > self.params["GUID_TIMEOUT"]):
            self.event("guided_timeout", "GUID_TIMEOUT: velocity/acceleration zeroed")
            self.text(SEV_INFO, "Guided: target timeout, velocity and acceleration zeroed")
            if self.sp_kind == "posvel":  # the position target stays; its feed-forward is dropped
                self.target = Target(pos_ned_m=self.target.pos_ned_m, speed_cap_mps=self.v_max_mps, idle=False)
                self.sp_kind = "pos"
            else:
                self.sp_kind = "none"
                self._hold_here(view)

    # ------------------------------------------------------------------ guided targets
    def _stop_and_hold(self, view: VehicleView, why: str) -> str:
        self.sp_kind = "none"
        self._hold_here(view)
        return why

    def setpoint(self, sp: Setpoint, t_s: float, view: VehicleView) -> str | None:
        if self.custom_mode != GUIDED:
            return "ignored: not in GUIDED"
        if not self.armed or view.on_ground:
            return "ignored: disarmed or landed"
        m = sp.type_mask
        if sp.frame not in FRAMES:
            return self._stop_and_hold(view, "unsupported frame (stopping)")
        pos_on, vel_on, acc_on = not (m & POS_BITS), not (m & VEL_BITS), not (m & ACC_BITS)
        if acc_on and m & FORCE_BIT:
            return self._stop_and_hold(view, "force setpoints unsupported (stopping)")
        if not ((pos_on and vel_on) or (vel_on and not pos_on) or (acc_on and not pos_on and not vel_on)
                or (pos_on and not vel_on and not acc_on)):
            return self._stop_and_hold(view, "unsupported type_mask combination (stopping)")
        pos, vel, acc = (np.asarray(x, float) for x in (sp.pos, sp.vel, sp.acc))
        if vel_on and (not np.isfinite(vel).all() or np.abs(vel).max() > 1000.0):
            return self._stop_and_hold(view, "bad velocity (stopping)")
        body = sp.frame in BODY_FRAMES
        if body:
            pos, vel, acc = rotate_yaw(pos, view.yaw_rad), rotate_yaw(vel, view.yaw_rad), rotate_yaw(acc, view.yaw_rad)
        if sp.frame in OFFSET_FRAMES:
            pos = pos + view.pos_ned_m
        nan = np.full(3, np.nan)
        pos, vel, acc = (x if on else nan for x, on in ((pos, pos_on), (vel, vel_on), (acc, acc_on)))
        self.sp_kind = ("posvel" if vel_on or acc_on else "pos") if pos_on else ("vel" if vel_on else "acc")
        self.last_sp_s = t_s
        if self.activity != "external":
            self.event("guided", f"guided {self.sp_kind} target")
        self.activity = "external"
        self.target = Target(tuple(pos.tolist()), tuple(vel.tolist()), tuple(acc.tolist()),
                             speed_cap_mps=self.v_max_mps, idle=False)
        if not (m & YAW_BIT):
            self.yaw_target_rad = sp.yaw_rad
        return None

    yaw_target_rad = math.nan

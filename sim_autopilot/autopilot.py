"""What every emulated flight stack shares: arming, auto-disarm, takeoff, land, hold, setpoint decoding.

Pure logic (no sockets, no clock): the emulator feeds each :class:`Autopilot` the time (simulated seconds)
and a :class:`VehicleView` of the vehicle in its own local NED frame (its EKF origin, z down), and reads
back a :class:`Target` for the physics plus an ``outbox`` of STATUSTEXTs and log events. The PX4 and
ArduPilot flavours (``px4.py``, ``ardupilot.py``) subclass it and decide modes and results.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as M

from .airframe import Airframe

NAN3 = (math.nan, math.nan, math.nan)

ACCEPTED, TEMPORARILY_REJECTED = M.MAV_RESULT_ACCEPTED, M.MAV_RESULT_TEMPORARILY_REJECTED
DENIED, UNSUPPORTED, FAILED = M.MAV_RESULT_DENIED, M.MAV_RESULT_UNSUPPORTED, M.MAV_RESULT_FAILED
SEV_CRITICAL, SEV_WARNING = M.MAV_SEVERITY_CRITICAL, M.MAV_SEVERITY_WARNING
SEV_NOTICE, SEV_INFO = M.MAV_SEVERITY_NOTICE, M.MAV_SEVERITY_INFO
LANDED_ON_GROUND, LANDED_IN_AIR = M.MAV_LANDED_STATE_ON_GROUND, M.MAV_LANDED_STATE_IN_AIR
LANDED_TAKEOFF, LANDED_LANDING = M.MAV_LANDED_STATE_TAKEOFF, M.MAV_LANDED_STATE_LANDING
# SET_POSITION_TARGET type_mask bits (set = ignore), POSITION_TARGET_TYPEMASK
POS_BITS = M.POSITION_TARGET_TYPEMASK_X_IGNORE | M.POSITION_TARGET_TYPEMASK_Y_IGNORE | M.POSITION_TARGET_TYPEMASK_Z_IGNORE
VEL_BITS = M.POSITION_TARGET_TYPEMASK_VX_IGNORE | M.POSITION_TARGET_TYPEMASK_VY_IGNORE | M.POSITION_TARGET_TYPEMASK_VZ_IGNORE
ACC_BITS = M.POSITION_TARGET_TYPEMASK_AX_IGNORE | M.POSITION_TARGET_TYPEMASK_AY_IGNORE | M.POSITION_TARGET_TYPEMASK_AZ_IGNORE
FORCE_BIT, YAW_BIT = M.POSITION_TARGET_TYPEMASK_FORCE_SET, M.POSITION_TARGET_TYPEMASK_YAW_IGNORE
YAW_RATE_BIT = M.POSITION_TARGET_TYPEMASK_YAW_RATE_IGNORE
FORCE_SET_MAGIC = 21196.0  # MAV_CMD_COMPONENT_ARM_DISARM param2 that forces the action


@dataclass(frozen=True)
class VehicleView:
    """The vehicle as its autopilot senses it: local NED about its EKF origin (z down)."""

    pos_ned_m: np.ndarray
    vel_ned_mps: np.ndarray
    yaw_rad: float
    on_ground: bool


@dataclass(frozen=True)
class Target:
    """What the physics should fly, local NED; NaN components are not commanded."""

    pos_ned_m: tuple[float, float, float] = NAN3
    vel_ned_mps: tuple[float, float, float] = NAN3
    acc_ned_mps2: tuple[float, float, float] = NAN3
    speed_cap_mps: float = math.inf
    idle: bool = True


IDLE = Target()


@dataclass(frozen=True)
class Setpoint:
    """A SET_POSITION_TARGET_LOCAL_NED as received (raw fields; frame and mask not yet applied)."""

    type_mask: int
    frame: int
    pos: tuple[float, float, float]
    vel: tuple[float, float, float]
    acc: tuple[float, float, float]
    yaw_rad: float
    yaw_rate_radps: float


def rotate_yaw(xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    """Body (forward, right) to (north, east) by heading ``yaw_rad``; z unchanged."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    out = np.array(xy, dtype=float)
    out[0], out[1] = c * xy[0] - s * xy[1], s * xy[0] + c * xy[1]
    return out


@functools.lru_cache(maxsize=1024)
def used_axes(type_mask: int, first_bit: int) -> tuple[bool, bool, bool]:
    """Which of the three fields starting at ``first_bit`` (1, 8 or 64) the mask uses (cached: a node sends
    the same few masks thousands of times a second)."""
    return tuple(not (type_mask & (first_bit << k)) for k in range(3))


BRAKE_SPEED_MPS = 0.5  # above this, holding starts with a braking phase (zero-velocity target)


REGISTRY: dict[int, type[Autopilot]] = {}


def register(cls: type[Autopilot]) -> type[Autopilot]:
    """Class decorator: make a flavour selectable by its MAV_AUTOPILOT id and its name (sim_autopilot.flavours)."""
    REGISTRY[cls.mav_autopilot] = cls
    return cls


class Autopilot:
    """Common state machine; flavours override the hooks named ``_*``, the mode tables and the protocol
    hooks below (class attributes and small methods the emulator asks instead of comparing names)."""

    flavor = "generic"  # the name the CLI and the config use
    default = False  # the flavour used when none is asked for
    reject = TEMPORARILY_REJECTED  # result for a refused command
    mav_autopilot = M.MAV_AUTOPILOT_GENERIC
    airframe: Airframe | None = None  # the stock airframe response (airframe.py) of ``response: airframe``
    set_mode_ack_command = M.MAVLINK_MSG_ID_SET_MODE  # the "command" a SET_MODE message is ACKed with
    broadcast_commands: frozenset[int] | None = None  # commands obeyed with target_system 0; None: all
    ack_misaddressed = False  # answer FAILED to a command for another component/system (else: ignore silently)
    unknown_message_result = FAILED  # REQUEST_MESSAGE of an id it cannot send
    unknown_interval_result = FAILED  # GET_MESSAGE_INTERVAL of an id it cannot stream
    has_protocol_version = False  # answers REQUEST_PROTOCOL_VERSION (PROTOCOL_VERSION #300)
    data_streams: dict[int, tuple[int, ...]] = {}  # REQUEST_DATA_STREAM ids it obeys -> the message ids they carry
    checks_setpoint_velocity = False  # the flavour reacts to a bad velocity itself (else: dropped and counted)
    param_encoding = M.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE  # AUTOPILOT_VERSION capability bit
    software_version = 0  # AUTOPILOT_VERSION flight_sw_version (major << 24 | minor << 16 | patch << 8 | type)
    home_position_local = True  # HOME_POSITION carries the local x/y/z of home (ArduPilot leaves them 0)

    @classmethod
    def stock_params(cls, sysid: int, failsafe_action: str) -> dict[str, float]:
        """The firmware's stock parameters this flavour reports and obeys (PARAM protocol)."""
        return {}

    def firmware_stream_hz(self, msgid: int) -> float | None:
        """The stock stream rate of ``msgid`` on every link with ``streams: firmware``; None: the configured rate."""
        return None

    def interval_refused(self, msgid: int, response_target: float) -> bool:
        """SET_MESSAGE_INTERVAL of a streamable id that the flavour still refuses (FAILED)."""
        return False

    def forwards_to_gcs(self, msgid: int, target_system: int, target_component: int,
                        gcs_seen: set[tuple[int, int]]) -> bool:
        """Whether the firmware's MAVLink routing passes a message that arrived on the companion (guidance)
        link on to the GCS link. ``target_*`` -1: the message has no such field; ``gcs_seen``: the (sysid,
        compid) heard on the GCS link so far. Generic: no forwarding (routing.py, px4.py, ardupilot.py)."""
        return False

    def offboard_timeout_s(self) -> float:
        """How long an external setpoint stays valid (COM_OF_LOSS_T, GUID_TIMEOUT): the emulator never
        applies one that waited longer than this since it was received."""
        return math.inf

    def __init__(self, sysid: int, *, a_max_mps2: float, v_max_mps: float, home_alt_msl_m: float,
                 failsafe_action: str = "hold") -> None:
        self.sysid = sysid
        self.a_max_mps2 = a_max_mps2
        self.v_max_mps = v_max_mps
        self.home_alt_msl_m = home_alt_msl_m
        self.failsafe_action = failsafe_action
        self.armed = False
        self.custom_mode = 0
        self.activity = "idle"  # idle | hold | takeoff | land | rtl | external (setpoints)
        self.target = IDLE
        self.takeoff_alt_m = 0.0
        self.home_ned_m = np.zeros(3)
        self.arm_time_s = 0.0
        self.landed_since_s: float | None = 0.0
        self.flew_since_arming = False
        self.failsafe = False
        self.outbox: list[tuple] = []  # ("text", severity, text) | ("event", kind, text)
        self.params: dict[str, float] = self.stock_params(sysid, failsafe_action)
        self._last_view: VehicleView | None = None

    # ------------------------------------------------------------------ outputs
    def text(self, severity: int, text: str) -> None:
        self.outbox.append(("text", severity, text))

    def event(self, kind: str, text: str) -> None:
        self.outbox.append(("event", kind, text))

    def landed_state(self) -> int:
        if self._last_view is None or self._last_view.on_ground:
            return LANDED_ON_GROUND
        if self.activity == "takeoff":
            return LANDED_TAKEOFF
        if self.activity == "land":
            return LANDED_LANDING
        return LANDED_IN_AIR

    def heartbeat(self) -> tuple[int, int, int, int, int]:
        """(type, autopilot, base_mode, custom_mode, system_status)."""
        raise NotImplementedError

    def mode_name(self) -> str:
        raise NotImplementedError

    # ------------------------------------------------------------------ flight activities
    def _hold_here(self, view: VehicleView) -> None:
        """Brake to a stop and hold position. Slow (<= BRAKE_SPEED_MPS): hold a point leading the position
        by v / kp. Faster: first a zero-velocity target (both stacks brake with their velocity loop), then
        hold where the vehicle stopped (``tick``): a far-ahead hold point overshoots on a jerk-limited airframe."""
        self.activity = "hold"
        if view.on_ground:
            p = (float(view.pos_ned_m[0]), float(view.pos_ned_m[1]), 0.0)
        elif float(np.linalg.norm(view.vel_ned_mps)) > BRAKE_SPEED_MPS:
            self.activity = "brake"
            self.target = Target(vel_ned_mps=(0.0, 0.0, 0.0), speed_cap_mps=self.v_max_mps, idle=not self.armed)
            return
        else:
            p = tuple(float(x) for x in view.pos_ned_m + view.vel_ned_mps)
        self.target = Target(pos_ned_m=p, speed_cap_mps=self.v_max_mps, idle=not self.armed)

    def _start_takeoff(self, view: VehicleView, alt_m: float, climb_mps: float) -> None:
        self.activity = "takeoff"
        self.takeoff_alt_m = alt_m
        self.target = Target(pos_ned_m=(float(view.pos_ned_m[0]), float(view.pos_ned_m[1]), -alt_m),
                             speed_cap_mps=min(climb_mps, self.v_max_mps), idle=False)
        self.event("takeoff", f"takeoff to {alt_m:.1f} m")

    def _start_land(self, view: VehicleView, descend_mps: float) -> None:
        self.activity = "land"
        self.target = Target(pos_ned_m=(float(view.pos_ned_m[0]), float(view.pos_ned_m[1]), math.nan),
                             vel_ned_mps=(math.nan, math.nan, descend_mps),
                             speed_cap_mps=self.v_max_mps, idle=not self.armed)
        self.event("land", "landing")

    def _start_rtl(self, view: VehicleView, alt_m: float) -> None:
        self.activity = "rtl"
        z = min(float(view.pos_ned_m[2]), -alt_m)
        self.target = Target(pos_ned_m=(float(self.home_ned_m[0]), float(self.home_ned_m[1]), z),
                             speed_cap_mps=self.v_max_mps, idle=not self.armed)
        self.event("rtl", "returning to launch")

    # ------------------------------------------------------------------ arming
    def arm_disarm(self, arm: bool, force: bool, t_s: float, view: VehicleView) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            why = self._arm_denied(view)
            if why:
                self.text(SEV_CRITICAL, f"Arming denied: {why}")
                return self.reject
            self.armed = True
            self.arm_time_s = t_s
            self.flew_since_arming = not view.on_ground
            self.landed_since_s = t_s if view.on_ground else None
            self.home_ned_m = np.array([view.pos_ned_m[0], view.pos_ned_m[1], view.pos_ned_m[2]])
            self.event("arm", "armed")
            self.text(SEV_INFO, "Armed")
            self._after_arm(t_s, view)
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if not view.on_ground and not force:
            self.text(SEV_CRITICAL, "Disarming denied: not landed")
            return self.reject
        self._disarm("commanded" + (" (forced)" if force else ""))
        return ACCEPTED

    def _disarm(self, why: str) -> None:
        self.armed = False
        self.activity = "idle"
        self.target = IDLE
        self.failsafe = False
        self.event("disarm", f"disarmed: {why}")
        self.text(SEV_INFO, f"Disarmed ({why})")

    def _arm_denied(self, view: VehicleView) -> str | None:
        return None

    def prearm_ok(self, t_s: float) -> bool | None:
        """Whether SYS_STATUS reports the pre-arm checks healthy; None: the flavour does not report it."""
        return None

    def _after_arm(self, t_s: float, view: VehicleView) -> None:
        self._hold_here(view)

    # ------------------------------------------------------------------ periodic
    def tick(self, t_s: float, view: VehicleView) -> None:
        """Advance timers and activities; call at a few tens of Hz of simulated time."""
        self._last_view = view
        if not self.armed:
            return
        if view.on_ground:
            if self.landed_since_s is None:
                self.landed_since_s = t_s
                if self.flew_since_arming:
                    self.event("landed", "landed")
            delay = self._disarm_delay_s(landed_after_flight=self.flew_since_arming)
            if self.activity not in ("takeoff",) and t_s - self.landed_since_s >= delay:
                self._disarm("auto-disarm after landing" if self.flew_since_arming else "auto preflight disarming")
                return
        else:
            self.landed_since_s = None
            self.flew_since_arming = True
        if self.activity == "brake" and float(np.linalg.norm(view.vel_ned_mps)) <= BRAKE_SPEED_MPS:
            self._hold_here(view)
        elif self.activity == "takeoff" and abs(-view.pos_ned_m[2] - self.takeoff_alt_m) < 0.2:
            self._takeoff_done(t_s, view)
        elif self.activity == "rtl" and np.hypot(*(view.pos_ned_m[:2] - self.home_ned_m[:2])) < 0.5:
            self._rtl_arrived(t_s, view)
        self._tick_flavor(t_s, view)

    def _disarm_delay_s(self, landed_after_flight: bool) -> float:
        return 10.0

    def _takeoff_done(self, t_s: float, view: VehicleView) -> None:
        self._hold_at_takeoff_target()

    def _hold_at_takeoff_target(self) -> None:
        self.activity = "hold"
        self.target = Target(pos_ned_m=self.target.pos_ned_m, speed_cap_mps=self.v_max_mps, idle=not self.armed)

    def _rtl_arrived(self, t_s: float, view: VehicleView) -> None:
        raise NotImplementedError

    def _tick_flavor(self, t_s: float, view: VehicleView) -> None:
        pass

    # ------------------------------------------------------------------ commands
    def command(self, cmd: int, p: tuple[float, ...], t_s: float, view: VehicleView) -> int | None:
        """A COMMAND_LONG/INT for this autopilot; the MAV_RESULT, or None if the emulator handles it."""
        self._last_view = view
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            arm = self._arm_action(p[0])
            if arm is None:
                return UNSUPPORTED
            return self.arm_disarm(arm, self._forced(arm, p[1]), t_s, view)
        if cmd == M.MAV_CMD_DO_SET_MODE:
            if not all(math.isfinite(x) for x in p[:3]):
                return DENIED
            return self.set_mode_command(int(p[0]) & 0xFF, p[1], p[2], t_s, view)
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self.takeoff(p[6], t_s, view, p[2])
        if cmd == M.MAV_CMD_NAV_LAND:
            return self.land(t_s, view)
        if cmd == M.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            return self.rtl(t_s, view)
        return None

    def _arm_action(self, p1: float) -> bool | None:
        """ARM_DISARM param1: True arm, False disarm, None unsupported (ArduPilot: exactly 1 or 0)."""
        return {1.0: True, 0.0: False}.get(p1) if math.isfinite(p1) else None

    def _forced(self, arm: bool, p2: float) -> bool:
        return p2 == FORCE_SET_MAGIC

    def set_mode_command(self, base_mode: int, p2: float, p3: float, t_s: float, view: VehicleView) -> int:
        raise NotImplementedError

    def set_mode_message(self, base_mode: int, custom_mode: int, t_s: float, view: VehicleView) -> int:
        raise NotImplementedError

    def takeoff(self, alt_param: float, t_s: float, view: VehicleView, p3: float = 0.0) -> int:
        raise NotImplementedError

    def land(self, t_s: float, view: VehicleView) -> int:
        raise NotImplementedError

    def rtl(self, t_s: float, view: VehicleView) -> int:
        raise NotImplementedError

    # ------------------------------------------------------------------ setpoints
    def setpoint(self, sp: Setpoint, t_s: float, view: VehicleView) -> str | None:
        """Handle a SET_POSITION_TARGET_LOCAL_NED; None if taken, else the reason it was dropped."""
        raise NotImplementedError

    def set_param(self, name: str, value: float) -> bool:
        """Accept a PARAM_SET of a known parameter (value already finite)."""
        if name not in self.params:
            return False
        self.params[name] = float(value)
        return True

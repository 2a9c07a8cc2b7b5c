"""SET_POSITION_TARGET_LOCAL_NED in: bad values dropped and counted, the loop delay measured, stale ones
refused, and the rest handed to the flavour's state machine (which decides frames, masks and modes)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from .autopilot import ACC_BITS, POS_BITS, VEL_BITS, YAW_BIT, Setpoint

if TYPE_CHECKING:
    from .emulator import Emulator, Vehicle

LIMITS = {"pos": 1e5, "vel": 1e3, "acc": 1e3}  # larger values are rejected as bad input
FIRST_BIT = {"pos": POS_BITS & -POS_BITS, "vel": VEL_BITS & -VEL_BITS, "acc": ACC_BITS & -ACC_BITS}
AGE_HIST_MS = 10000  # setpoint ages are histogrammed in 1 ms bins up to this


def _fields(m) -> dict:
    return {"pos": (m.x, m.y, m.z), "vel": (m.vx, m.vy, m.vz), "acc": (m.afx, m.afy, m.afz)}


def bad_value(v: Vehicle, m) -> bool:
    """A used field that is NaN, infinite or huge: bad input, dropped and counted (the velocity is left to
    a flavour that reacts to it itself: ArduPilot stops and holds)."""
    mask = m.type_mask
    for name, vals in _fields(m).items():
        if name == "vel" and v.ap.checks_setpoint_velocity:
            continue
        bit = FIRST_BIT[name]
        for k, x in enumerate(vals):
            if not mask & (bit << k) and not (math.isfinite(x) and abs(x) <= LIMITS[name]):
                return True
    return not mask & YAW_BIT and not math.isfinite(m.yaw)


def on_set_position_target_local_ned(emu: Emulator, v: Vehicle, m, peer: int, extra) -> None:
    mask = m.type_mask
    fields = _fields(m)
    if bad_value(v, m):
        emu.count(v, "setpoint_not_finite_or_huge")
        return
    # Never fly a setpoint that waited longer than the flavour's offboard timeout since it was received:
    # the autopilot itself would have timed out on it (COM_OF_LOSS_T, GUID_TIMEOUT).
    if emu.t_s - emu.intake.rx_t_s > v.ap.offboard_timeout_s():
        emu.realtime.setpoints_expired += 1
        return
    # Simulated time from the setpoint's time_boot_ms (the telemetry it was computed from, for clients that
    # stamp it so, like apf-guidance) to now: the whole loop delay as the vehicle sees it.
    age_ms = round(emu.t_s * 1000.0) - m.time_boot_ms
    if 0 <= age_ms <= AGE_HIST_MS:
        emu.setpoint_age_hist[age_ms] += 1
    sp = Setpoint(mask, m.coordinate_frame, fields["pos"], fields["vel"], fields["acc"], m.yaw, m.yaw_rate)
    why = v.ap.setpoint(sp, emu.t_s, emu.view(v))
    if why is not None:
        emu.count(v, "setpoint_" + why.split(" (")[0].replace(" ", "_").replace(":", ""))
    elif emu.writer is not None:
        v.last_setpoint = {"type_mask": mask, "frame": m.coordinate_frame, "pos": list(fields["pos"]),
                           "vel": list(fields["vel"]), "acc": list(fields["acc"]), "t_s": emu.t_s}


HANDLERS = {"SET_POSITION_TARGET_LOCAL_NED": on_set_position_target_local_ned}

"""What the autopilot lets the node do: its limits read from its parameters, the flight limits the node keeps
inside them, and the distance a vehicle travels after the node dies. Pure (no I/O).

Why: on ArduCopter SITL with stock parameters the APF's a_max 9.8 m/s^2 and an acceleration-only stream
became a +-11 m limit cycle at 10 m/s (the autopilot shapes accelerations at PSC_JERK_XY 5 m/s^3 and leans at
most ANGLE_MAX 30 deg), and after ``kill -9`` the vehicle kept the last acceleration for GUID_TIMEOUT (3 s):
62 m of travel. So the node reads those parameters, keeps its a_max/v_max inside them, and refuses to fly
where its worst-case stopping distance exceeds ``guidance.max_stop_distance_m``.

Parameters and units (ArduCopter 4.7 / PX4 1.15 names): ANGLE_MAX cdeg, WPNAV_ACCEL cm/s^2, WPNAV_SPEED cm/s,
GUID_TIMEOUT s, PSC_JERK_XY m/s^3; MPC_TILTMAX_AIR deg, MPC_ACC_HOR_MAX m/s^2, MPC_XY_VEL_MAX m/s,
COM_OF_LOSS_T s (read and converted by the flavours, ``flavours.py``). Where the autopilot does not answer,
the firmware's stock value is assumed (and said).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Literal

G_MPS2 = 9.80665
SetpointMode = Literal["velocity", "accel", "velaccel"]

@dataclass(frozen=True)
class AutopilotLimits:
    """The autopilot's limits in SI units (built by its flavour, ``flavours.Flavour.limits_from_params``)."""

    flavor: str
    lean_acc_mps2: float      # g tan(tilt limit): the most horizontal acceleration it can produce
    track_acc_mps2: float     # the acceleration it follows a velocity target with
    brake_acc_mps2: float     # the acceleration it brakes with once the target timed out
    speed_mps: float          # its horizontal speed limit
    timeout_s: float          # how long it keeps the last target after the stream stops
    jerk_mps3: float          # jerk of its acceleration shaping (inf: none)
    timeout_param: str = "timeout"   # the parameter that sets ``timeout_s`` (for the operator's fix)
    holds_feedforward: bool = True   # a held velocity target's acceleration feed-forward keeps acting

    def with_timeout(self, timeout_s: float) -> AutopilotLimits:
        return replace(self, timeout_s=timeout_s)


def safe_speed_mps(rho0_m: float, body_m: float, a_mps2: float, response_s: float) -> float:
    """The largest speed whose stopping distance ``s = v^2/(2a) + v t_r`` fits the paper's safety distance
    (Eq. 21 with d = 0): ``rho0 >= 2 s + c``. Two vehicles closing head-on must each stop within
    ``(rho0 - c)/2`` once inside rho0; with the autopilot's response time t_r the braking starts late."""
    s = max(0.0, 0.5 * (rho0_m - body_m))
    # v^2/(2a) + t_r v - s = 0
    return a_mps2 * (-response_s + math.sqrt(response_s * response_s + 2.0 * s / a_mps2))


def flight_limits(a_max_mps2: float, v_max_mps: float, lim: AutopilotLimits, mode: SetpointMode,
                  rho0_m: float = math.inf, body_m: float = 0.0,
                  response_s: float = 0.0) -> tuple[float, float]:
    """(a_max, v_max) the node flies with: the config's, kept inside what the autopilot can do and inside
    the speed the safety distance allows at that acceleration (``safe_speed_mps``). Velocity targets are
    followed at the autopilot's tracking acceleration; accelerations at most at its lean limit (with 20 %
    kept for its own corrections)."""
    a_cap = 0.8 * lim.lean_acc_mps2
    if mode != "accel":
        a_cap = min(a_cap, lim.track_acc_mps2)
    a = min(a_max_mps2, a_cap)
    v = min(v_max_mps, lim.speed_mps)
    if math.isfinite(rho0_m):
        v = min(v, safe_speed_mps(rho0_m, body_m, a, response_s))
    return a, v


def stop_distance_m(mode: SetpointMode, v_max_mps: float, a_max_mps2: float, lim: AutopilotLimits,
                    detect_s: float = 0.0, response_s: float = 0.0) -> float:
    """Worst-case horizontal travel after the node's last setpoint (it died or its telemetry stopped):
    the autopilot keeps the last target for ``timeout_s`` (+ ``detect_s``), then brakes at its braking
    acceleration with its jerk limit, the vehicle lagging its own velocity target by ``response_s``.

    velocity: the held target is a velocity <= v_max: ``v T + v^2/(2 a_b) + v a_b/(2 j)``.
    accel / velaccel: the held acceleration (ArduCopter also integrates a velocity target's feed-forward)
    keeps accelerating for T: ``v T + a T^2/2`` and then brakes from ``v + a T``."""
    t = lim.timeout_s + detect_s
    a_b = max(lim.brake_acc_mps2, 1e-3)
    ramp = 0.0 if math.isinf(lim.jerk_mps3) else 1.0 / (2.0 * lim.jerk_mps3)
    if mode == "velocity" or (mode == "velaccel" and not lim.holds_feedforward):
        v_end, run = v_max_mps, v_max_mps * t
    else:
        a = min(a_max_mps2, lim.lean_acc_mps2)
        v_end, run = v_max_mps + a * t, v_max_mps * t + 0.5 * a * t * t
    return run + v_end * v_end / (2.0 * a_b) + v_end * a_b * ramp + v_end * response_s


def timeout_fix(lim: AutopilotLimits, mode: SetpointMode, v_max_mps: float, a_max_mps2: float,
                max_m: float, detect_s: float = 0.0, response_s: float = 0.0) -> str:
    """One line telling the operator how to bring the stopping distance under ``max_m``."""
    name = lim.timeout_param
    # largest timeout that keeps the bound (bisection on the monotonic bound)
    lo, hi = 0.0, lim.timeout_s
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        ok = stop_distance_m(mode, v_max_mps, a_max_mps2, lim.with_timeout(mid), detect_s, response_s) <= max_m
        lo, hi = (mid, hi) if ok else (lo, mid)
    hint = "" if mode == "velocity" else "; or fly velocity targets (guidance.setpoint: velocity)"
    return (f"set {name} <= {lo:.1f} s on the autopilot (now {lim.timeout_s:g} s), or lower v_max_mps, or raise "
            f"guidance.max_stop_distance_m{hint}")

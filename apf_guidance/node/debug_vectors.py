"""The parts of each command, for the ground station: DEBUG_VECT (#250) ``APF_ATT``, ``APF_REP``, ``APF_SAF``.

x, y, z are north, east, down in m/s^2 (the swarm frame, NED, z down), ``time_usec`` the autopilot time of
the telemetry the command was computed from. They come from the tick that produced the setpoint (its
:class:`~.tick.TickResult`), never from a second field evaluation:

- ``APF_ATT``: the attraction towards the goal, F_att / psi;
- ``APF_REP``: the avoidance part of the field, (F_obstacles + F_threats + F_interaction) / psi (the
  neighbour interaction of Eq. 9 pulls beyond rho0 and pushes inside it);
- ``APF_SAF``: what the safety rules changed in the field's (limited) acceleration: the barrier layer of
  ``method: safe``, the geofence rule of acceleration setpoints. The stopping-distance barrier of
  ``method: paper`` with velocity targets acts on the velocity, so it is not in this vector.

Sent only with a setpoint that left, at most ``rate_hz`` per vehicle (autopilot time; the nodes of one
process are phased by sysid so that a batch does not send them all in one tick). The node sends them to its
own autopilot; the autopilot's MAVLink routing takes them to the ground station (ArduPilot forwards
broadcast messages from the companion link; PX4 only with MAV_x_FORWARD on both links: docs/live.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np

NAMES = (b"APF_ATT", b"APF_REP", b"APF_SAF")
DEFAULT_RATE_HZ = 5.0


def components_mps2(res: Any, row: int, mass_kg: float) -> np.ndarray:
    """(3,3) attraction, repulsion and safety of ``row`` of a tick result, m/s^2 NED (see the module doc)."""
    f = res.field
    out = np.empty((3, 3))
    out[0] = f.attraction[row] / mass_kg
    out[1] = (f.repulsion_obstacles[row] + f.repulsion_threats[row] + f.interaction[row]) / mass_kg
    out[2] = res.accel_ned_mps2[row] - f.accel_mps2[row]
    return out


class DebugVectors:
    """Rate-limited DEBUG_VECT of one node. ``after_tick(t_s, res, row)`` after its setpoint left; ``send``
    takes the three messages at once (``Link.send_many``: one datagram on UDP)."""

    __slots__ = ("mav", "send", "mass_kg", "period_s", "sent", "skipped_nonfinite", "_next_s", "_phase")

    def __init__(self, mav: Any, send: Callable[[Any], None], mass_kg: float, rate_hz: float = DEFAULT_RATE_HZ,
                 sysid: int = 0) -> None:
        if not rate_hz > 0:
            raise ValueError(f"debug vector rate must be > 0 Hz, got {rate_hz}")
        self.mav, self.send, self.mass_kg = mav, send, float(mass_kg)
        self.period_s = 1.0 / rate_hz
        self.sent = 0
        self.skipped_nonfinite = 0
        self._next_s: float | None = None
        self._phase = (sysid % 10) / 10.0

    def after_tick(self, t_s: float, res: Any, row: int) -> bool:
        """Send the three vectors of this tick if one is due; True if they left."""
        nxt = self._next_s
        if nxt is None:
            self._next_s = t_s + self._phase * self.period_s
            return False
        if t_s < nxt:
            return False
        # next slot on the grid; after a long pause, from now (no burst to catch up)
        self._next_s = nxt + self.period_s if t_s - nxt < self.period_s else t_s + self.period_s
        comp = components_mps2(res, row, self.mass_kg)
        if not np.isfinite(comp).all():
            self.skipped_nonfinite += 1
            return False
        usec = max(0, int(t_s * 1e6)) if math.isfinite(t_s) else 0
        enc = self.mav.debug_vect_encode
        self.send([enc(name, usec, x, y, z) for name, (x, y, z) in zip(NAMES, comp.tolist(), strict=True)])
        self.sent += 1
        return True

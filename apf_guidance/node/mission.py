"""Which goal a node flies to: take-off point, start gate, the formation schedule, formation commands.

Pure (times passed in, autopilot seconds). Phases:

1. ``takeoff``: the goal is the vehicle's take-off point (its start north/east at the take-off altitude).
2. Start gate: the mission clock starts (t = 0) once this vehicle is within ``start_tolerance_m`` of its
   take-off point and every other vehicle of the config is reported (GLOBAL_POSITION_INT) within the same
   tolerance of its own; or ``start_timeout_s`` after this vehicle arrived, whichever comes first.
   Nodes see the same swarm traffic, so they start within about one GLOBAL_POSITION_INT period.
3. ``mission``: the goal is this sysid's slot of the active schedule step. ``after_arrival`` steps are
   judged by each node on its own: every vehicle of the config (itself from LOCAL_POSITION_NED, the others
   from their fresh GLOBAL_POSITION_INT) within ``arrival_tolerance_m`` of its slot for ``hold_s``.
   ``at_s`` steps use the mission clock.

A formation command from a ground station jumps to the named formation and stops the automatic schedule.
A node started while its vehicle is already flying (a restart) resumes at the schedule step whose slots
best match where its neighbours are, with the mission clock set to that step's start.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping

import numpy as np

from ..scenario import Scenario
from ..schedule import next_step


def takeoff_slots(scenario: Scenario, takeoff_alt_m: float | None) -> np.ndarray:
    """Every vehicle's take-off point (N,3), local NED m: its start slot, at ``takeoff_alt_m`` (metres above
    the origin, z = -|alt|) when given, else at the scenario's start altitude."""
    starts = np.array(scenario.starts_ned_m, dtype=float)
    if takeoff_alt_m is not None:
        starts[:, 2] = -abs(takeoff_alt_m)
    return starts


class Mission:
    def __init__(self, scenario: Scenario, sysid: int, takeoff_alt_m: float | None,
                 start_tolerance_m: float, start_timeout_s: float) -> None:
        self.scenario = scenario
        self.sysid = sysid
        self.index = scenario.index_of(sysid)
        starts = takeoff_slots(scenario, takeoff_alt_m)
        self.takeoff_slots = starts
        self.takeoff_point = starts[self.index]
        self.start_tolerance_m = start_tolerance_m
        self.start_timeout_s = start_timeout_s
        self.phase = "takeoff"
        self.t0_s: float | None = None
        self.step = 0
        self.formation = scenario.schedule[0].formation
        self.manual = False              # a ground station chose the formation: schedule stopped
        self._own_at_start_since: float | None = None
        self._arrived_since: float | None = None
        self.events: list[str] = []      # drained by the node (log + STATUSTEXT)

    # ------------------------------------------------------------------------------------------ queries
    @property
    def goal_ned_m(self) -> np.ndarray:
        if self.phase == "takeoff":
            return self.takeoff_point
        return self.scenario.formations[self.formation][self.index]

    def mission_time_s(self, now_s: float) -> float | None:
        return None if self.t0_s is None else now_s - self.t0_s

    def _all_within(self, own_pos: np.ndarray, neighbours: Mapping[int, np.ndarray], slots: np.ndarray,
                    tol: float) -> bool:
        if np.sum((own_pos - slots[self.index]) ** 2) >= tol * tol:
            return False
        aligned = getattr(neighbours, "aligned", None)
        if aligned is not None:      # the node's view: every vehicle's position at once (NaN: not fresh)
            d = aligned(self.scenario.sysids) - slots
            d2 = np.einsum("ij,ij->i", d, d)
            d2[self.index] = 0.0
            return bool(np.all(d2 < tol * tol))
        for k, sid in enumerate(self.scenario.sysids):
            if sid == self.sysid:
                continue
            pos = neighbours.get(sid)
            if pos is None or np.sum((pos - slots[k]) ** 2) >= tol * tol:
                return False
        return True

    # ------------------------------------------------------------------------------------------ updates
    def start(self, now_s: float, why: str) -> None:
        self.phase, self.t0_s, self._arrived_since = "mission", now_s, None
        self.events.append(f"mission start ({why}); formation {self.formation}")

    def resume(self, now_s: float, neighbours: Mapping[int, np.ndarray]) -> None:
        """Started while flying: pick the step whose slots the neighbours are nearest to."""
        best, best_err = 0, np.inf
        for k, step in enumerate(self.scenario.schedule):
            slots = self.scenario.formations[step.formation]
            errs = [np.linalg.norm(neighbours[sid] - slots[i]) for i, sid in enumerate(self.scenario.sysids)
                    if sid != self.sysid and sid in neighbours]
            err = float(np.mean(errs)) if errs else np.inf
            if err < best_err - 1e-9:
                best, best_err = k, err
        self.step = best
        self.formation = self.scenario.schedule[best].formation
        self.phase, self._arrived_since = "mission", None
        self.t0_s = now_s - (self.scenario.schedule[best].at_s or 0.0)
        self.events.append(f"resumed in flight at step {best} ({self.formation})")

    def follow(self, step: int, sysid: int) -> bool:
        """Another node of the swarm reports (in its HEARTBEAT) a later schedule step: follow it. Each node
        judges ``after_arrival`` on its own, from neighbours' positions that jitter by a few decimetres on
        real vehicles; on ArduCopter SITL five nodes of nine moved on and four never saw the moment, and the
        swarm split between two formations for good. The step only ever moves forward (a maximum), so the
        swarm agrees within one heartbeat wherever the messages reach."""
        if self.manual or self.phase != "mission" or not self.step < step < len(self.scenario.schedule):
            return False
        self.step, self.formation, self._arrived_since = step, self.scenario.schedule[step].formation, None
        self.events.append(f"schedule step {step}: formation {self.formation} (following sysid {sysid})")
        return True

    def command_formation(self, name: str) -> bool:
        if name not in self.scenario.formations:
            return False
        self.formation, self.manual, self._arrived_since = name, True, None
        self.events.append(f"formation {name} commanded by ground station; schedule stopped")
        return True

    def command_by_index(self, index: float, crc: float, crc_of: Callable[[str], int]) -> bool:
        """A ground station's formation command (index in the config's ``formations``, CRC of its name);
        False if either does not match. A retry of the command in force changes nothing."""
        names = list(self.scenario.formations)
        idx = int(round(index)) if math.isfinite(index) else -1
        if not (0 <= idx < len(names) and math.isfinite(crc) and crc_of(names[idx]) == int(round(crc))):
            return False
        if not (self.manual and self.formation == names[idx]):
            self.command_formation(names[idx])
        return True

    def update(self, now_s: float, own_pos: np.ndarray, neighbours: Mapping[int, np.ndarray]) -> np.ndarray:
        """Advance the phase/schedule at autopilot time ``now_s``; returns the goal (3,)."""
        if self.phase == "takeoff":
            if np.sum((own_pos - self.takeoff_point) ** 2) < self.start_tolerance_m**2:
                if self._own_at_start_since is None:
                    self._own_at_start_since = now_s
                if self._all_within(own_pos, neighbours, self.takeoff_slots, self.start_tolerance_m):
                    self.start(now_s, "all at their take-off points")
                elif now_s - self._own_at_start_since >= self.start_timeout_s:
                    self.start(now_s, f"start gate timed out after {self.start_timeout_s:g} s")
            return self.goal_ned_m
        if self.manual:
            return self.goal_ned_m
        sc = self.scenario
        slots = sc.formations[self.formation]
        if self._all_within(own_pos, neighbours, slots, sc.arrival_tolerance_m):
            self._arrived_since = now_s if self._arrived_since is None else self._arrived_since
        else:
            self._arrived_since = None
        held = None if self._arrived_since is None else now_s - self._arrived_since
        new = next_step(sc.schedule, self.step, now_s - self.t0_s, held)
        if new != self.step:
            self.step, self.formation, self._arrived_since = new, sc.schedule[new].formation, None
            self.events.append(f"schedule step {new}: formation {self.formation}")
        return self.goal_ned_m

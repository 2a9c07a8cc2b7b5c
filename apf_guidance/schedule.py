"""The formation schedule: which formation is active, as a pure step function.

Step 0 is active from the start. Step k > 0 becomes active at its ``at_s`` (scenario time, seconds), or,
for ``after_arrival`` steps, once every vehicle has been within the arrival tolerance of step k-1's slots
for ``hold_s`` seconds. The offline roll-out and each guidance node call the same function.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ScheduleStep:
    formation: str
    at_s: float | None = None      # switch at this scenario time
    after_arrival: bool = False    # or once all vehicles have arrived at the previous step
    hold_s: float = 0.0            # ... and stayed there this long


def next_step(steps: tuple[ScheduleStep, ...], current: int, t_s: float, all_arrived_for_s: float | None) -> int:
    """Index of the active step after time ``t_s``.

    ``all_arrived_for_s``: how long every vehicle has been arrived at the current step's slots
    (None when not all are arrived). Advances at most one step per call, so each step is seen.
    """
    if current + 1 >= len(steps):
        return current
    step = steps[current + 1]
    if step.at_s is not None and t_s >= step.at_s:
        return current + 1
    if step.after_arrival and all_arrived_for_s is not None and all_arrived_for_s >= step.hold_s:
        return current + 1
    return current

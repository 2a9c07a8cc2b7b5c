"""The formation schedule step function (apf_guidance.schedule.next_step)."""

from __future__ import annotations

from apf_guidance.schedule import ScheduleStep, next_step

STEPS = (
    ScheduleStep("a"),
    ScheduleStep("b", at_s=5.0),
    ScheduleStep("c", after_arrival=True, hold_s=2.0),
    ScheduleStep("d", at_s=1.0),                      # already in the past once c is active
    ScheduleStep("e", after_arrival=True),            # hold 0
)


def test_timed_step_switches_at_at_s():
    assert next_step(STEPS, 0, 0.0, None) == 0
    assert next_step(STEPS, 0, 4.999, None) == 0
    assert next_step(STEPS, 0, 5.0, None) == 1
    assert next_step(STEPS, 0, 6.0, None) == 1


def test_timed_step_ignores_arrival():
    assert next_step(STEPS, 0, 1.0, 100.0) == 0


def test_after_arrival_step_waits_for_hold():
    assert next_step(STEPS, 1, 100.0, None) == 1, "not all arrived"
    assert next_step(STEPS, 1, 100.0, 0.0) == 1
    assert next_step(STEPS, 1, 100.0, 1.999) == 1
    assert next_step(STEPS, 1, 100.0, 2.0) == 2
    assert next_step(STEPS, 3, 100.0, 0.0) == 4, "hold 0: switch on arrival"
    assert next_step(STEPS, 3, 100.0, None) == 3


def test_one_step_per_call():
    # From the start, late, with everyone long arrived: only b, although c and d would follow too.
    assert next_step(STEPS, 0, 1e6, 1e6) == 1
    assert next_step(STEPS, 1, 1e6, 1e6) == 2
    assert next_step(STEPS, 2, 1e6, None) == 3  # d's at_s is long past
    visited, cur = [0], 0
    for _ in range(10):
        cur = next_step(STEPS, cur, 1e6, 1e6)
        visited.append(cur)
    assert visited[:5] == [0, 1, 2, 3, 4]


def test_stays_at_last_step():
    assert next_step(STEPS, 4, 1e9, 1e9) == 4
    assert next_step(STEPS[:1], 0, 1e9, 1e9) == 0


def test_after_arrival_without_flag_never_triggers_by_arrival():
    steps = (ScheduleStep("a"), ScheduleStep("b", at_s=None, after_arrival=False))
    assert next_step(steps, 0, 1e9, 1e9) == 0

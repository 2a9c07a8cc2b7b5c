"""NodeLog: what reaches the writer, and a failing writer counted, never raised."""

import numpy as np

from apf_guidance.field import FieldOutput
from apf_guidance.node.node_log import NodeLog
from apf_guidance.node.tick import TickResult
from apf_guidance.node.world import OwnState


class Writer:
    def __init__(self, fail=False):
        self.calls, self.fail = [], fail

    def __getattr__(self, name):
        def call(*a, **k):
            if self.fail:
                raise OSError("disk full")
            self.calls.append((name, a))
        return call


def _res(fence):
    z = np.zeros((1, 3))
    f = FieldOutput(*([z] * len(FieldOutput.__dataclass_fields__)))
    return TickResult(f, np.ones((1, 3)), np.array([fence]), None, np.array([False]))


def test_tick_writes_the_state_and_flags_only_when_held_or_fenced():
    w, drops = Writer(), []
    log = NodeLog(w, 3, drops.append)
    st = OwnState(1.0, np.zeros(3), np.zeros(3), np.zeros(3))
    log.tick(st, np.ones(3), _res(False), 0, True)
    assert [c[0] for c in w.calls] == ["vehicle_states"]
    log.tick(st, np.ones(3), _res(True), 0, True)
    assert [c[0] for c in w.calls][-1] == "json" and w.calls[-1][1][0] == "/node/setpoint_flags"
    log.event(-1.0, "mode", "x")
    assert w.calls[-1] == ("event", (0.0, 3, "mode", "x")) and drops == []


def test_a_failing_writer_is_counted():
    drops = []
    log = NodeLog(Writer(fail=True), 3, drops.append)
    log.tick(OwnState(1.0, np.zeros(3), np.zeros(3), np.zeros(3)), np.ones(3), _res(False), 0, True)
    log.event(1.0, "mode", "x")                       # events never raise either
    assert drops == ["log_error"]
    NodeLog(None, 3, drops.append).stats(1.0, None)   # no writer: nothing to do

"""What a node writes to its MCAP log: events, the (decimated) tick state, and the 1 Hz statistics.

A thin shell over ``logging_mcap.RunLogWriter`` (or None: nothing is written); a failing write is counted by
the caller's ``count_drop("log_error")``, never raised into the loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from .tick import TickResult
from .world import OwnState


class NodeLog:
    def __init__(self, writer: Any, sysid: int, count_drop: Callable[[str], None]) -> None:
        self.writer, self.sysid, self.count_drop = writer, sysid, count_drop

    def event(self, now_s: float, kind: str, text: str) -> None:
        if self.writer is not None:
            try:
                self.writer.event(max(0.0, now_s), self.sysid, kind, text)
            except Exception:
                pass

    def tick(self, st: OwnState, goal: np.ndarray, res: TickResult, row: int, sent: bool) -> None:
        """The vehicle state with the field's components; the setpoint flags when one was held or fenced."""
        f, now, fence = res.field, st.t_s, bool(res.geofence_active[row])
        try:
            self.writer.vehicle_states(now, [self.sysid], st.pos_ned_m, st.vel_ned_mps, goal, res.accel_ned_mps2[row], {
                "attraction": f.attraction[row], "repulsion": f.repulsion_obstacles[row] + f.repulsion_threats[row],
                "interaction": f.interaction[row], "friction": f.friction[row]})
            if not sent or fence:
                self.writer.json("/node/setpoint_flags", now, {"t_s": now, "sent": sent, "geofence_active": fence})
        except Exception:
            self.count_drop("log_error")

    def stats(self, now: float | None, node: Any) -> None:
        """/node/timing (loop statistics, superseded and stale-refused counts) and /node/link (counters)."""
        if self.writer is None or now is None or now < 0:
            return
        try:
            self.writer.json("/node/timing", now, {"t_s": now, **node.stats.summary(),
                                                   "clock_rate": node.own.clock.rate,
                                                   "batches": node.batcher.batches, "batch_rows": node.batcher.rows,
                                                   "process_cpu_s": time.process_time(),
                                                   "mission_t0_s": node.mission.t0_s})
            self.writer.json("/node/link", now, {"t_s": now, **node.link.stats.as_dict(),
                                                 "dropped": dict(node.dropped), "rejected_own": node.own.rejected,
                                                 "rejected_traffic": node.traffic.rejected,
                                                 "neighbours": len(node.traffic.neighbours),
                                                 "barrier_cuts": node.barrier_cuts,
                                                 "threats": len(node.traffic.threats)})
        except Exception:
            self.count_drop("log_error")

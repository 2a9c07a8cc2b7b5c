"""The node's loop statistics: tick compute time, telemetry-in -> setpoint-out latency, and the counts of
telemetry that was not answered (superseded by newer, refused as too old)."""

from __future__ import annotations

import numpy as np


class Samples:
    """The last ``keep`` samples in a numpy ring buffer: O(1) append, one partition for all percentiles
    (a deque converted for every summary cost the 100-node process ~7 % of its CPU)."""

    __slots__ = ("buf", "n", "i")

    def __init__(self, keep: int) -> None:
        self.buf = np.zeros(keep)
        self.n = 0
        self.i = 0

    def append(self, x: float) -> None:
        self.buf[self.i] = x
        self.i = (self.i + 1) % len(self.buf)
        self.n = min(self.n + 1, len(self.buf))

    def __len__(self) -> int:
        return self.n

    def values(self) -> np.ndarray:
        return self.buf[:self.n] if self.n < len(self.buf) else self.buf


def percentiles(a: np.ndarray, qs: tuple[float, ...]) -> list[float]:
    """``np.percentile(a, qs)`` (its default linear interpolation) from one ``np.partition``: a tenth of
    its cost on the 4,096 samples of a node (100 nodes' summaries once a second were ~8 % of the process)."""
    n = len(a)
    pos = [q / 100.0 * (n - 1) for q in qs]
    lo = [int(p) for p in pos]
    hi = [min(k + 1, n - 1) for k in lo]
    part = np.partition(a, sorted(set(lo + hi)))
    return [float(part[k] + (part[h] - part[k]) * (p - k)) for p, k, h in zip(pos, lo, hi, strict=True)]


class TickStats:
    """Loop timing (wall seconds) and counters. ``superseded``: own LOCAL_POSITION_NED replaced by a newer
    one before the node ticked (not answered); ``stale_refused``: ticks refused because the newest own state
    was older than the bound (no setpoint); ``safety_infeasible``: method: safe ticks where no acceleration met
    every barrier (the layer braked away at a_max)."""

    def __init__(self, keep: int = 4096) -> None:
        self.latency_s = Samples(keep)
        self.compute_s = Samples(keep)
        self.ticks = 0
        self.setpoints = 0
        self.superseded = 0
        self.stale_refused = 0
        self.safety_infeasible = 0
        self.neighbours_stale = 0    # formation members not heard within the neighbour timeout (last tick)
        self.stale_holds = 0         # times the node began to brake and hold for a stale neighbour
        self.hold_stale_s = 0.0      # autopilot seconds spent holding so
        self.max_gap_s = 0.0     # largest autopilot-time gap between successive setpoints

    def summary(self) -> dict[str, float]:
        out: dict[str, float] = {"ticks": self.ticks, "setpoints": self.setpoints, "max_gap_s": self.max_gap_s,
                                 "superseded": self.superseded, "stale_refused": self.stale_refused,
                                 "safety_infeasible": self.safety_infeasible, "neighbours_stale": self.neighbours_stale,
                                 "stale_holds": self.stale_holds, "hold_stale_s": self.hold_stale_s}
        for name, d in (("latency", self.latency_s), ("compute", self.compute_s)):
            if len(d):
                a = d.values()
                p50, p99 = percentiles(a, (50.0, 99.0))
                out[f"{name}_p50_us"], out[f"{name}_p99_us"] = p50 * 1e6, p99 * 1e6
                out[f"{name}_max_us"] = float(a.max()) * 1e6
        return out

    def line(self, sysid: int, extra: dict[str, int] | None = None) -> str:
        """One parseable line: ``node N stats key=value ...`` (integers, microseconds; hold_stale_s in s), then
        ``extra``'s counts (the link's ``signing_rejected`` on a signed link)."""
        s = self.summary()
        keys = ("ticks", "setpoints", "superseded", "stale_refused", "latency_p50_us", "latency_p99_us",
                "compute_p50_us", "compute_p99_us", "safety_infeasible", "neighbours_stale", "stale_holds")
        return (f"node {sysid} stats " + " ".join(f"{k}={round(s[k])}" for k in keys if k in s)
                + f" hold_stale_s={s['hold_stale_s']:.1f}"
                + "".join(f" {k}={v}" for k, v in (extra or {}).items()))

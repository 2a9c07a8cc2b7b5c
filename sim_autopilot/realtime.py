"""How honest a run was: the physics lag behind the wall clock, setpoint ages, and what newest-wins and
the duplicate filter threw away; written as a JSON stats file for tools (spawn_cluster's verdict).

Lag is in simulated seconds: ``wall_s x speedup - t_sim_s`` as the run loop sees it before it catches up
(whole physics steps). It is compared with ``lag_bound_s``, 2 guidance periods of the scenario (2 T,
``params.dt_s``) or 0.04 s without a scenario: a run is real time while at most 1 % of its flying wall time
(some vehicle armed) was spent further behind than that.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

DEFAULT_LAG_BOUND_S = 0.04
REAL_TIME_FRACTION = 0.01  # the share of wall time a run may spend beyond the bound and still be real time


def percentiles_ms(hist: np.ndarray, qs=(0.5, 0.99)) -> list[float] | None:
    """Percentiles of a 1 ms-bin histogram (bin k = k ms), or None when it is empty."""
    cum = np.cumsum(hist)
    if not cum.size or not cum[-1]:
        return None
    return [float(np.searchsorted(cum, q * cum[-1])) for q in qs]


@dataclass
class RealTime:
    """Counters of one run; ``sample`` is called by the run loop, ``report`` makes the stats-file object."""

    lag_bound_s: float = DEFAULT_LAG_BOUND_S
    lag_max_s: float = 0.0
    wall_s: float = 0.0
    over_bound_wall_s: float = 0.0
    setpoints_superseded: int = 0
    setpoints_expired: int = 0
    commands_deduplicated: int = 0

    counted_wall_s: float = 0.0      # wall time while some vehicle's motors ran (what the verdict is about)

    def sample(self, wall_s: float, lag_s: float, flying: bool = True) -> None:
        """The loop's view at ``wall_s`` since start: the physics is ``lag_s`` behind. The wall time since
        the previous sample counts (and counts as over the bound when this sample is) only while ``flying``:
        some vehicle is armed. Lag while every vehicle sits disarmed (processes starting, parameters being
        read) moves nothing and is not held against the run."""
        if wall_s > self.wall_s:
            if flying:
                self.counted_wall_s += wall_s - self.wall_s
                if lag_s > self.lag_bound_s:
                    self.over_bound_wall_s += wall_s - self.wall_s
            self.wall_s = wall_s
        if flying and lag_s > self.lag_max_s:
            self.lag_max_s = lag_s

    @property
    def over_bound_frac(self) -> float:
        return self.over_bound_wall_s / self.counted_wall_s if self.counted_wall_s > 0 else 0.0

    def report(self, t_sim_s: float, setpoint_age_hist: np.ndarray) -> dict:
        ages = percentiles_ms(setpoint_age_hist)
        frac = min(1.0, self.over_bound_frac)
        return {"t_sim_s": float(t_sim_s), "wall_s": float(self.wall_s), "lag_max_s": float(self.lag_max_s),
                "lag_bound_s": float(self.lag_bound_s), "lag_over_bound_frac": float(frac),
                "setpoint_age_ms_p50": None if ages is None else ages[0],
                "setpoint_age_ms_p99": None if ages is None else ages[1],
                "setpoints_superseded": int(self.setpoints_superseded),
                "setpoints_expired": int(self.setpoints_expired),
                "commands_deduplicated": int(self.commands_deduplicated),
                "real_time": bool(frac <= REAL_TIME_FRACTION)}


def write_json_atomic(path: str | Path, obj: dict) -> None:
    """Replace ``path`` with ``obj`` as JSON so that a reader never sees a half-written file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1) + "\n")
    os.replace(tmp, path)

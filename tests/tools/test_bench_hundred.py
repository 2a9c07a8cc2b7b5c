"""tools/bench_hundred.py: the N-vehicle scenario it writes is a valid scenario of N vehicles."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest

from apf_guidance.scenario import load_scenario

TOOL = Path(__file__).resolve().parents[2] / "tools" / "bench_hundred.py"


def _tool():
    spec = importlib.util.spec_from_file_location("bench_hundred", TOOL)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("n", [100, 250, 30])
def test_scenario_for_n_vehicles_loads(tmp_path, n):
    sc = load_scenario(_tool().scenario_for(n, tmp_path))
    assert len(sc.sysids) == n
    slots = sc.formations[sc.schedule[-1].formation]
    assert len(slots) == n

"""The one pydantic error formatter (apf_guidance.config_errors) as the three config sections use it: the
scenario, the node's ``guidance:`` and the emulator's ``emulator:``; every line names file, key and fix."""

from __future__ import annotations

import pytest

from apf_guidance.node.config import load_guidance
from apf_guidance.scenario import ScenarioError, parse_scenario
from sim_autopilot.config import EmulatorConfigError, build_config

BASE = {"name": "u", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -10]}],
        "formations": {"a": {"shape": "explicit", "slots_ned_m": [[5, 0, -10]]}}, "schedule": [{"formation": "a"}]}


def _guidance_error(section: dict) -> str:
    sc = parse_scenario({**BASE, "guidance": section}, "x.yaml")
    with pytest.raises(ScenarioError) as exc:
        load_guidance(sc)
    return str(exc.value)


def test_guidance_section_messages():
    assert _guidance_error({"telemetry_timeout_s": -1}) == \
        "x.yaml: guidance.telemetry_timeout_s: Input should be greater than 0 (got -1)"
    msg = _guidance_error({"telemetry_timout_s": 1.0})
    assert msg.startswith("x.yaml: guidance.telemetry_timout_s: unknown key; did you mean 'telemetry_timeout_s'?")
    assert "neighbour_timeout_s" in msg, "the known keys are listed"
    assert _guidance_error({"setpoint": "position"}).startswith(
        "x.yaml: guidance.setpoint: Input should be 'velocity', 'accel' or 'velaccel' (got 'position')")


def test_emulator_section_messages():
    with pytest.raises(EmulatorConfigError) as exc:
        build_config({"relay_rate_hzz": 1, "loss": 2}, {}, "x.yaml")
    lines = str(exc.value).splitlines()
    assert "x.yaml: emulator.loss: Input should be less than or equal to 1 (got 2)" in lines
    assert any(ln.startswith("x.yaml: emulator.relay_rate_hzz: unknown key; did you mean 'relay_rate_hz'?")
               for ln in lines), lines


def test_several_problems_one_line_each_with_no_pydantic_noise():
    data = {**BASE, "params": {"k_att": "strong", "beta": -1}, "run": {"duration_s": 0}}
    with pytest.raises(ScenarioError) as exc:
        parse_scenario(data, "x.yaml")
    lines = str(exc.value).splitlines()
    assert lines == ["x.yaml: params.k_att: Input should be a valid number, unable to parse string as a number "
                     "(got 'strong')",
                     "x.yaml: params.beta: Input should be greater than or equal to 0 (got -1)",
                     "x.yaml: run.duration_s: Input should be greater than 0 (got 0)"]

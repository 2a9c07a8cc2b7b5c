"""The node's ``guidance:`` section: defaults, and errors that name the file, the key and the fix."""

import pytest

from apf_guidance.node.config import load_guidance
from apf_guidance.scenario import ScenarioError, parse_scenario


def _scenario(guidance=None):
    data = {"name": "g", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -5]}],
            "formations": {"f": {"shape": "explicit", "slots_ned_m": [[5, 0, -5]]}},
            "schedule": [{"formation": "f"}]}
    if guidance is not None:
        data["guidance"] = guidance
    return parse_scenario(data, source="mission.yaml")


def test_defaults_are_the_safe_ones():
    cfg = load_guidance(_scenario())
    assert cfg.setpoint == "velocity" and cfg.velocity_barrier and cfg.read_autopilot_limits
    assert cfg.tracking_margin_m == 0.5 and cfg.reference_slack_mps == 0.5


@pytest.mark.parametrize("guidance, words", [
    ({"setpoint": "position"}, ["mission.yaml", "guidance.setpoint"]),
    ({"tracking_margin_m": -1}, ["mission.yaml", "guidance.tracking_margin_m"]),
    ({"traking_margin_m": 0.5}, ["guidance.traking_margin_m", "tracking_margin_m"]),
])
def test_bad_values_name_the_file_and_the_key(guidance, words):
    with pytest.raises(ScenarioError) as ex:
        load_guidance(_scenario(guidance))
    assert all(w in str(ex.value) for w in words), str(ex.value)

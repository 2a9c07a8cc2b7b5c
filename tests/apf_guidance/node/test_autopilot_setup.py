"""decide_limits (pure): the parameters read -> the flight limits, the stopping bound, a refusal with its fix."""

from apf_guidance.node.autopilot_setup import decide_limits
from apf_guidance.node.config import GuidanceSection
from apf_guidance.node.flavours import BY_NAME


def test_velocity_targets_on_stock_arducopter_fly_inside_its_limits():
    fl = decide_limits(BY_NAME["ardupilot"], {}, ["ANGLE_MAX"], GuidanceSection(), 9.8, 2.0, 2.0, 0.5)
    assert fl.refused is None and fl.a_max_mps2 == 2.5 and fl.v_max_mps <= 2.0
    assert "stock assumed for ANGLE_MAX" in fl.text and f"stops within {fl.stop_bound_m:.1f} m" in fl.text


def test_acceleration_targets_with_a_3_s_timeout_are_refused_with_the_fix():
    fl = decide_limits(BY_NAME["ardupilot"], {"GUID_TIMEOUT": 3.0}, [], GuidanceSection(setpoint="accel"),
                       9.8, 2.0, 2.0, 0.5)
    assert fl.refused is not None and "GUID_TIMEOUT <=" in fl.refused and fl.stop_bound_m > 10.0
    px4 = decide_limits(BY_NAME["px4"], {"COM_OF_LOSS_T": 1.0}, [], GuidanceSection(), 9.8, 2.0, 2.0, 0.5)
    assert px4.refused is None and px4.limits.timeout_param == "COM_OF_LOSS_T"

"""The flavour registry and each flavour's hooks (mode names from pymavlink, guided-mode command, limits)."""

import math

import pytest

from apf_guidance.node.flavours import BY_NAME, PX4, REGISTRY, ArduPilot, flavour_for, flavour_names
from apf_guidance.node.vehicle import decode_heartbeat


def test_registry_by_mav_autopilot_and_by_name():
    assert isinstance(REGISTRY[12], PX4) and isinstance(REGISTRY[3], ArduPilot)
    assert flavour_names() == ("px4", "ardupilot")
    assert flavour_for(12) is BY_NAME["px4"] and flavour_for(8) is None
    assert flavour_for(12, forced="ardupilot") is BY_NAME["ardupilot"]


def test_modes_read_from_the_heartbeat():
    px4, ap = BY_NAME["px4"], BY_NAME["ardupilot"]
    assert px4.mode_name(6 << 16) == "OFFBOARD" and px4.is_guided(6 << 16)
    assert px4.mode_name((4 << 16) | (3 << 24)) == "LOITER" and not px4.is_guided(3 << 16)
    assert px4.mode_name(99 << 16) == "MODE99.0"
    assert ap.mode_name(4) == "GUIDED" and ap.is_guided(4) and ap.mode_name(17) == "BRAKE" and not ap.is_guided(5)
    st = decode_heartbeat(3, 128 | 1, 4, 4)
    assert st.flavor is ap and st.armed and st.guided and st.mode == "GUIDED"
    assert decode_heartbeat(8, 0, 0, 0) is None


def test_guided_mode_commands_match_the_firmware():
    # PX4: DO_SET_MODE base CUSTOM, main mode 6 (px4_custom_mode.h); ArduCopter: custom_mode 4
    assert BY_NAME["px4"].guided_mode_params() == (1, 6, 0)
    assert BY_NAME["ardupilot"].guided_mode_params() == (1, 4)
    assert BY_NAME["px4"].needs_stream_before_mode and not BY_NAME["ardupilot"].needs_stream_before_mode


def test_limits_from_parameters_with_stock_fallback():
    ap = BY_NAME["ardupilot"].limits_from_params({"ANGLE_MAX": 4500.0, "GUID_TIMEOUT": math.nan})
    assert ap.lean_acc_mps2 == pytest.approx(9.80665) and ap.timeout_s == 3.0 and ap.timeout_param == "GUID_TIMEOUT"
    assert ap.holds_feedforward
    px4 = BY_NAME["px4"].limits_from_params({"COM_OF_LOSS_T": 0.5})
    assert px4.timeout_s == 0.5 and px4.brake_acc_mps2 == 3.0 and not px4.holds_feedforward
    assert math.isinf(px4.jerk_mps3)

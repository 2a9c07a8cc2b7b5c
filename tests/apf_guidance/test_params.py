"""ApfParams (apf_guidance.params): limits declared once and checked; k_fri derived from the k_att and mass
actually given (critical damping, Eq. 15 with Eq. 7 and 17) unless set; the schema agrees with the core."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apf_guidance import field
from apf_guidance.bounds import field_specs
from apf_guidance.navigation import NavigationParams
from apf_guidance.params import ApfParams, critical_friction
from apf_guidance.safety_params import SafetyParams
from apf_guidance.scenario import ScenarioError, parse_scenario
from apf_guidance.scenario_schema import NavigationModel, ParamsModel, SafetyModel

BASE = {"name": "u", "vehicles": [{"sysid": 1, "start_ned_m": [0, 0, -10]}],
        "formations": {"a": {"shape": "explicit", "slots_ned_m": [[5, 0, -10]]}}, "schedule": [{"formation": "a"}]}


def test_default_k_fri_is_the_critical_damping_of_the_defaults():
    p = ApfParams()
    assert p.k_fri == 2.0 * math.sqrt(10.0) == critical_friction(p.k_att, p.mass_kg)


@pytest.mark.parametrize("k_att,mass", [(40.0, 1.0), (2.5, 1.0), (10.0, 3.0), (0.0, 1.0)])
def test_k_fri_follows_the_given_k_att_and_mass(k_att, mass):
    p = ApfParams(k_att=k_att, mass_kg=mass)
    assert p.k_fri == pytest.approx(2.0 * math.sqrt(k_att * mass))


def test_a_given_k_fri_is_kept_and_with_derives_again_only_when_derived():
    assert ApfParams(k_att=40.0, k_fri=1.5).k_fri == 1.5
    p = ApfParams().with_(k_att=40.0)
    assert p.k_fri == pytest.approx(2.0 * math.sqrt(40.0))
    fixed = ApfParams(k_fri=3.0).with_(k_att=40.0)
    assert fixed.k_fri == 3.0
    assert ApfParams().with_(k_fri=0.5, k_att=40.0).k_fri == 0.5
    assert ApfParams() == ApfParams(k_fri=2.0 * math.sqrt(10.0)), "derived or given, the same value compares equal"


def test_k_fri_from_a_scenario_file():
    assert parse_scenario({**BASE, "params": {"k_att": 40.0}}).params.k_fri == pytest.approx(2 * math.sqrt(40))
    assert parse_scenario({**BASE, "params": {"k_att": 40.0, "k_fri": 2.0}}).params.k_fri == 2.0
    assert parse_scenario(BASE).with_params(k_att=40.0).params.k_fri == pytest.approx(2 * math.sqrt(40))


def _overshoot_m(params: ApfParams, step_m: float = 1.0, steps: int = 2000) -> float:
    """One vehicle released at rest ``step_m`` south of its goal under the field alone (Eq. 1, 5)."""
    pos, vel, goal = np.array([[-step_m, 0.0, -10.0]]), np.zeros((1, 3)), np.array([[0.0, 0.0, -10.0]])
    most = -np.inf
    for _ in range(steps):
        a = field.accelerations(pos, vel, goal, params).accel_mps2
        pos, vel = pos + vel * params.dt_s, vel + a * params.dt_s
        most = max(most, float(pos[0, 0]))
    return most


def test_overriding_k_att_keeps_the_step_response_critically_damped():
    """The behaviour the derivation is for: with k_att = 40 and the old literal k_fri (2 sqrt 10, damping ratio
    0.5) the vehicle overshoots its goal by ~16 %; with the derived k_fri it does not overshoot."""
    fast = dict(k_att=40.0, a_max_mps2=1e3, v_max_mps=1e3, dt_s=0.002)
    assert _overshoot_m(ApfParams(**fast)) < 1e-3
    underdamped = _overshoot_m(ApfParams(**fast, k_fri=2.0 * math.sqrt(10.0)))
    assert 0.10 < underdamped < 0.20


@pytest.mark.parametrize("bad,fragment", [
    ({"k_att": -1.0}, "ApfParams.k_att must be greater than or equal to 0"),
    ({"dt_s": 0.0}, "ApfParams.dt_s must be greater than 0"),
    ({"rho0_m": math.nan}, "ApfParams.rho0_m must be a finite number"),
    ({"k_fri": math.inf}, "ApfParams.k_fri must be a finite number"),
    ({"variant": "magic"}, "ApfParams.variant must be one of"),
    ({"method": "safest"}, "ApfParams.method must be one of"),
    ({"interaction_range_m": -1.0}, "ApfParams.interaction_range_m must be greater than 0"),
    ({"goal_factor_on_threats": 1}, "must be true or false"),
])
def test_core_rejects_values_outside_the_declared_limits(bad, fragment):
    with pytest.raises(ValueError, match=fragment):
        ApfParams(**bad)


def _probe_values(spec) -> list:
    if spec.base is bool:
        return [True, False, 1]
    if spec.base is str:
        return [spec.default, "no-such-name"]
    values = [0, 1, -1, 0.5, 1e-9, 1e6, math.inf, math.nan]
    b = spec.bounds
    if b is not None:
        for edge in (b.gt, b.ge, b.lt, b.le):
            if edge is not None:
                values += [edge, edge - 1e-6, edge + 1e-6]
    if spec.base is int:
        values = [int(v) for v in values if math.isfinite(v)] + [2.5]
    return values


@pytest.mark.parametrize("cls,model", [(ApfParams, ParamsModel), (SafetyParams, SafetyModel),
                                       (NavigationParams, NavigationModel)], ids=["params", "safety", "navigation"])
def test_the_yaml_schema_is_the_dataclass(cls, model):
    """Generated, not repeated: the same keys and defaults, and a value passes the schema exactly when it
    passes the core's check."""
    specs = field_specs(cls)
    assert set(model.model_fields) == {s.name for s in specs}
    for spec in specs:
        if not (cls is ApfParams and spec.name == "method"):   # a scenario's default method is 'safe'
            assert model.model_fields[spec.name].default == spec.default, spec.name
        for value in _probe_values(spec):
            try:
                cls(**{spec.name: value})
                core_ok = True
            except ValueError:
                core_ok = False
            try:
                model.model_validate({spec.name: value})
                schema_ok = True
            except Exception:
                schema_ok = False
            # pydantic's lax conversions of YAML scalars (1 -> true, 2.5 -> not an int) are type questions, not limits
            lax = ((spec.base is bool and not isinstance(value, bool))
                   or (spec.base is int and isinstance(value, float)))
            if not lax:
                assert core_ok == schema_ok, (spec.name, value, core_ok, schema_ok)


def test_schema_messages_name_key_and_limit():
    with pytest.raises(ScenarioError, match=r"x.yaml: params.k_fri: Input should be greater than or equal to 0"):
        parse_scenario({**BASE, "params": {"k_fri": -2.0}}, "x.yaml")
    with pytest.raises(ScenarioError, match=r"x.yaml: safety.stuck_turn_deg: Input should be less than or equal to 180"):
        parse_scenario({**BASE, "safety": {"stuck_turn_deg": 200}}, "x.yaml")

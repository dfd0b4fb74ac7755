"""Scenario files: they load, errors name the key and what is allowed, bounds match the notes."""

import pytest

from bridge.config.scenario import CONTROLLER_KINDS, conditions_summary, load_scenario, make_controller, scenario_names
from smc_hil.errors import ConfigError, UserError

NAMES = ("cartesian", "cartesian-adaptive", "friction-1dof", "mass")


def test_the_four_scenarios_exist():
    assert set(NAMES) <= set(scenario_names())


@pytest.mark.parametrize("name", NAMES)
@pytest.mark.parametrize("kind", CONTROLLER_KINDS)
def test_every_scenario_builds_every_controller_kind(name, kind):
    ctl = make_controller(load_scenario(name), kind)
    cmd = ctl.initial_command()
    assert tuple(cmd) == ctl.command_names


def test_cartesian_bounds_and_conditions_match_the_notes():
    m = conditions_summary(load_scenario("cartesian"))
    assert m["ch1_G1"] == pytest.approx(0.656, abs=1e-3) and m["ch1_G2"] == pytest.approx(0.668, abs=1e-3)
    assert m["ch1_F"] == pytest.approx(15.5, abs=0.05) and m["ch1_vm_min"] == pytest.approx(47.3, abs=0.1)
    assert m["ch2_F"] == pytest.approx(1.3, abs=0.05) and m["ch2_vm_min"] == pytest.approx(2.6, abs=0.1)
    assert m["vm_conditions_ok"] is True


def test_too_small_vm_is_reported():
    m = conditions_summary(load_scenario("cartesian", ["suboptimal.V_M1=40"]))
    assert m["vm_conditions_ok"] is False and m["ch1_conditions"].startswith("V_M=40.0 <=")


def test_adaptive_scenario_gives_the_controller_masses_30_percent_wrong():
    d = load_scenario("cartesian-adaptive").data
    assert d["model"]["m1"] == pytest.approx(1.3 * d["plant"]["m1"])
    assert d["model"]["m2"] == pytest.approx(0.7 * d["plant"]["m2"])
    assert d["surfaces"]["adaptive"] is True


def test_initial_u1_is_gravity_compensation():
    cmd = make_controller(load_scenario("cartesian")).initial_command()
    assert cmd["u1"] == pytest.approx(0.2 * 9.81 / (1.04 ** 0.5))


@pytest.mark.parametrize("item, message", [
    ("suboptimal.V_M3=1", "--set: suboptimal.V_M3: unknown key at suboptimal (allowed: V_M1, V_M2,"),
    ("suboptimal.V_M1=-1", "--set: suboptimal.V_M1: value -1.0 is below 0.0 (allowed: float > 0.0 [N/s])"),
    ("surfaces.decoupling=maybe", "--set: surfaces.decoupling: value 'maybe' is not a bool"),
    ("reference.kind=zigzag", "--set: reference.kind: value 'zigzag' is not allowed "
                              "(allowed: point-to-point, reversing)"),
    ("limits.u1_max=-200", "limits.u1_max: value -200.0 is not above limits.u1_min = -100.0"),
])
def test_bad_overrides_name_the_key_and_what_is_allowed(item, message):
    with pytest.raises(ConfigError) as err:
        load_scenario("cartesian", [item])
    assert message in str(err.value)


def test_unknown_scenario_lists_the_names():
    with pytest.raises(UserError, match="unknown scenario 'cartsian' .allowed: cartesian, "):
        load_scenario("cartsian")


def test_unknown_controller_lists_the_kinds():
    with pytest.raises(UserError, match="allowed: suboptimal, super-twisting, smc1, pid"):
        make_controller(load_scenario("cartesian"), "lqr")


def test_missing_family_is_a_config_error(tmp_path):
    bad = tmp_path / "x.toml"
    bad.write_text("[scenario]\nfamily = 'boat'\n")
    with pytest.raises(ConfigError, match="x.toml: scenario.family: value 'boat' is not allowed"):
        load_scenario(bad)

"""patch_scenario: a sweep point's scenario patched from a template of the same override keys
equals load_scenario of that point -- data, schema order of the tables and errors alike."""

import pytest

from bridge.config.scenario import load_scenario, override_keys, patch_scenario
from smc_hil.errors import ConfigError

CARTESIAN = ["scenario.duration_s=2.0", "scenario.rate_hz=5000.0", "suboptimal.V_M1=40.0"]


def _point(items: list[str], **values) -> list[str]:
    """``items`` with the values of the keys in ``values`` (dots as double underscores)."""
    new = {k.replace("__", "."): v for k, v in values.items()}
    return [f"{k}={new.get(k, v)}" for k, v in (i.split("=", 1) for i in items)]


def _same(a, b) -> None:
    assert a == b
    # the tables in schema order, as load_scenario checks them (the FMU's parameter order)
    assert {k: list(v) for k, v in a.data.items()} == {k: list(v) for k, v in b.data.items()}


@pytest.mark.parametrize("values", [
    {"suboptimal__V_M1": "87.5"},
    {"scenario__rate_hz": "2000", "suboptimal__V_M1": "120.0"},    # an int becomes a float
    {"scenario__duration_s": "0.25"},
])
def test_a_patched_point_equals_its_load(values):
    template = load_scenario("cartesian", CARTESIAN)
    items = _point(CARTESIAN, **values)
    _same(patch_scenario(template, items), load_scenario("cartesian", items))


def test_the_template_is_not_changed():
    template = load_scenario("cartesian", CARTESIAN)
    before = {k: dict(v) for k, v in template.data.items()}
    patch_scenario(template, _point(CARTESIAN, suboptimal__V_M1="99.0"))
    assert template.data == before


def test_keys_of_several_tables_and_a_bool():
    items = ["plant.m1=1.5", "plant.mu=0.1", "plant.mu_s=0.1", "surfaces.adaptive=true",
             "model.m2=0.9"]
    template = load_scenario("cartesian", items)
    point = ["plant.m1=1.2", "plant.mu=0.2", "plant.mu_s=0.2", "surfaces.adaptive=false",
             "model.m2=1.1"]
    _same(patch_scenario(template, point), load_scenario("cartesian", point))


def test_optional_keys_the_file_lacks():
    items = ["force_reference.kind=\"step\"", "force_reference.t_change=1.0",
             "force_reference.lambda_end=8.0"]
    template = load_scenario("cartesian", items)
    point = ["force_reference.kind=\"step\"", "force_reference.t_change=0.5",
             "force_reference.lambda_end=6.0"]
    _same(patch_scenario(template, point), load_scenario("cartesian", point))


def test_a_drive_scenario_patches_too():
    items = ["suboptimal.V_M=30.0", "plant.Cc=0.5"]
    template = load_scenario("friction-1dof", items)
    point = ["suboptimal.V_M=45.0", "plant.Cc=0.7"]
    _same(patch_scenario(template, point), load_scenario("friction-1dof", point))


def _error(call) -> str:
    with pytest.raises(ConfigError) as exc:
        call()
    return str(exc.value)


@pytest.mark.parametrize("point", [
    ["scenario.duration_s=2.0", "scenario.rate_hz=5000.0", "suboptimal.V_M1=-1.0"],  # a range
    ["scenario.duration_s=2.0", "scenario.rate_hz=fast", "suboptimal.V_M1=40.0"],    # a type
    ["scenario.duration_s=2.0", "scenario.rate_hz=5000.0", "suboptimal.V_M9=40.0"],  # a key
])
def test_a_bad_value_is_the_same_error(point):
    template = load_scenario("cartesian", CARTESIAN)
    assert _error(lambda: patch_scenario(template, point)) == \
        _error(lambda: load_scenario("cartesian", point))


def test_a_cross_key_rule_is_checked_again():
    items = ["limits.u1_min=-50.0", "limits.u1_max=50.0"]
    template = load_scenario("cartesian", items)
    point = ["limits.u1_min=60.0", "limits.u1_max=50.0"]          # min above max
    message = _error(lambda: patch_scenario(template, point))
    assert message == _error(lambda: load_scenario("cartesian", point))
    assert "limits.u1_max" in message


def test_override_keys_are_the_dotted_keys_in_order():
    assert override_keys(CARTESIAN + [("--rate", "scenario.rate_hz=1000")]) == (
        "scenario.duration_s", "scenario.rate_hz", "suboptimal.V_M1", "scenario.rate_hz")


def test_the_family_is_not_patched():
    template = load_scenario("cartesian")
    with pytest.raises(ValueError, match="scenario.family"):
        patch_scenario(template, ["scenario.family=\"drive\""])

"""The config mechanism: every error names the source, the key, the value and what is allowed."""

import pytest

from smc_hil.cli import COMMANDS, main
from smc_hil.config import Field, apply_overrides, check, describe, load_toml
from smc_hil.errors import ConfigError

SCHEMA = {
    "plant": {
        "m1": Field(float, lo=0.0, lo_open=True, unit="kg"),
        "steps": Field(int, lo=1),
        "model": Field(str, choices=("ConstrainedRobot", "FrictionDrive1D")),
        "verbose": Field(bool, optional=True),
    },
    "ref": {"points": Field(list, lo=0.0, optional=True)},
}
GOOD = {"plant": {"m1": 1.5, "steps": 3, "model": "ConstrainedRobot"}}


def test_check_accepts_and_converts_int_to_float():
    out = check({"plant": {"m1": 2, "steps": 3, "model": "FrictionDrive1D"}}, SCHEMA, "f.toml")
    assert out == {"plant": {"m1": 2.0, "steps": 3, "model": "FrictionDrive1D"}, "ref": {}}
    assert isinstance(out["plant"]["m1"], float)


@pytest.mark.parametrize(
    "patch, message",
    [
        ({"m1": 0.0}, "f.toml: plant.m1: value 0.0 is not above 0.0 (allowed: float > 0.0 [kg])"),
        ({"m1": "heavy"}, "f.toml: plant.m1: value 'heavy' is not a float (allowed: float > 0.0 [kg])"),
        ({"m1": float("nan")}, "f.toml: plant.m1: value nan is not finite"),
        ({"steps": 1.5}, "f.toml: plant.steps: value 1.5 is not an int (allowed: int >= 1)"),
        ({"steps": True}, "f.toml: plant.steps: value True is not an int"),
        ({"model": "Robot"}, "f.toml: plant.model: value 'Robot' is not allowed "
                             "(allowed: ConstrainedRobot, FrictionDrive1D)"),
        ({"mass": 1.0}, "f.toml: plant.mass: unknown key (allowed: m1, model, steps, verbose)"),
    ],
)
def test_check_errors_name_file_key_value_and_allowed(patch, message):
    data = {"plant": {**GOOD["plant"], **patch}}
    with pytest.raises(ConfigError) as err:
        check(data, SCHEMA, "f.toml")
    assert str(err.value).startswith(message)


def test_missing_key_is_named():
    with pytest.raises(ConfigError, match=r"^f.toml: plant.steps: missing key \(allowed: int >= 1\)$"):
        check({"plant": {"m1": 1.0, "model": "FrictionDrive1D"}}, SCHEMA, "f.toml")


def test_list_items_are_range_checked():
    with pytest.raises(ConfigError, match=r"ref.points: value -1.0 is below 0.0"):
        check({**GOOD, "ref": {"points": [1, -1]}}, SCHEMA, "f.toml")


def test_overrides_are_typed_and_checked():
    out = apply_overrides(GOOD, ["plant.m1=2.5", "plant.model=FrictionDrive1D", "ref.points=[1, 2]"],
                          SCHEMA)
    assert out["plant"]["m1"] == 2.5 and out["plant"]["model"] == "FrictionDrive1D"
    assert out["ref"]["points"] == [1.0, 2.0]
    assert GOOD["plant"]["m1"] == 1.5  # the input is not mutated


@pytest.mark.parametrize(
    "item, message",
    [
        ("plant.m2=1", r"^--set: plant.m2: unknown key at plant \(allowed: m1, model, steps, verbose\)$"),
        ("plant.m1=abc", r"^--set: plant.m1: value 'abc' is not a float"),
        ("plant.m1=-3", r"^--set: plant.m1: value -3.0 is below 0.0"),
        ("plant", r"^--set: plant: expected key=value"),
        ("plant=1", r"^--set: plant: is a table, not a value"),
    ],
)
def test_override_errors(item, message):
    with pytest.raises(ConfigError, match=message):
        apply_overrides(GOOD, [item], SCHEMA)


def test_load_toml_errors_name_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[plant\nm1 = 1\n")
    with pytest.raises(ConfigError, match=r"bad.toml: \(syntax\): "):
        load_toml(bad)
    with pytest.raises(ConfigError, match=r"nope.toml: \(file\): no such file"):
        load_toml(tmp_path / "nope.toml")


def test_describe_lists_units():
    assert "plant.m1 = 1.5  # kg" in describe(check(GOOD, SCHEMA, "f"), SCHEMA)


def test_cli_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for name in COMMANDS:
        assert name in text


def test_cli_without_subcommand_exits_2(capsys):
    assert main([]) == 2

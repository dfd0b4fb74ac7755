"""The resolved run config (bridge/config/run_config.py): resolved once, written once as run.toml,
handed to every child as that one file, and a run reproducible from it."""

from __future__ import annotations

import pytest

from bridge.config.hil_config import (
    child_args,
    controller_interface,
    derive_interface,
    load_hil_config,
    load_run_scenario,
)
from bridge.config.run_config import RUN_CONFIG, ControllerInterface, RunConfig, Timing, write_run_files
from smc_hil.errors import ConfigError

GOOD = {"measurement_names": ["q1", "q1_dot", "lambda"], "command_names": ["u1", "u2"],
        "initial_command": {"u1": 1.5, "u2": 0.0}}


def test_interface_round_trips_through_its_table():
    iface = ControllerInterface.from_table(GOOD, "run.toml")
    assert iface.measurement_names == ("q1", "q1_dot", "lambda")
    assert iface.to_table() == GOOD


@pytest.mark.parametrize("key, value, says", [
    ("measurement_names", [], "interface.measurement_names"),
    ("command_names", ["u1", 3], "interface.command_names"),
    ("initial_command", {"u1": 1.0}, "interface.initial_command"),
    ("initial_command", {"u1": float("nan"), "u2": 0.0}, "interface.initial_command"),
    ("speed", 1, "interface.speed: unknown key"),
])
def test_a_malformed_interface_is_one_line_naming_the_key(key, value, says):
    with pytest.raises(ConfigError, match=says.replace(".", r"\.")) as err:
        ControllerInterface.from_table({**GOOD, key: value}, "runs/x/run.toml")
    assert "runs/x/run.toml" in str(err.value) and "\n" not in str(err.value)


def test_timing_gives_the_period_once():
    t = Timing.from_table({"mode": "lockstep", "rate_hz": 2000.0, "lockstep_timeout_s": 1.0,
                           "spin_s": 0.0})
    assert t.period_s == 1.0 / 2000.0 and not t.realtime and t.max_miss_fraction == 0.001


def _resolved(tmp_path, *overrides):
    cfg = load_hil_config(None, ["suboptimal.V_M1=70", "timing.rate_hz=500", *overrides], 0.3)
    scenario = load_run_scenario(cfg)
    iface = derive_interface(cfg, scenario)
    return cfg, scenario, iface, write_run_files(cfg, scenario, iface, tmp_path)


def test_run_toml_resolves_to_the_same_config_and_scenario(tmp_path):
    cfg, scenario, iface, path = _resolved(tmp_path)
    assert path == tmp_path / RUN_CONFIG and (tmp_path / "scenario" / "cartesian.toml").is_file()
    again = load_hil_config(path)
    public = {k: v for k, v in cfg.items() if not k.startswith("_") and k != "run"}
    assert {k: again[k] for k in public} == public
    assert again["run"]["duration_s"] == 0.3
    # the child gets the interface from the file: no controller is built to learn it
    assert controller_interface(again) == iface
    s2 = load_run_scenario(again)
    assert s2.name == "cartesian"  # its own name, not the file's folder
    assert s2.data == scenario.data
    assert s2.data["suboptimal"]["V_M1"] == 70 and s2.run["rate_hz"] == 500
    assert RunConfig.of(again).n_cycles == 150


def test_an_edited_interface_in_run_toml_is_refused(tmp_path):
    _, _, _, path = _resolved(tmp_path)
    text = path.read_text().replace('"q1_dot",', '"q2",')
    path.write_text(text)
    cfg = load_hil_config(path)
    with pytest.raises(ConfigError, match="interface: .* does not match the scenario"):
        derive_interface(cfg, load_run_scenario(cfg))


def test_a_child_is_handed_the_one_file(tmp_path):
    assert child_args(tmp_path / RUN_CONFIG) == ["--config", str(tmp_path / RUN_CONFIG)]

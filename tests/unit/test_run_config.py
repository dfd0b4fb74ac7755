"""The resolved run config (bridge/config/run_config.py): resolved once, written once as run.toml,
handed to every child as that one file, and a run reproducible from it."""

from __future__ import annotations

from dataclasses import replace

import pytest

from bridge.can.bus_config import BusConfig
from bridge.config.hil_config import (
    SCHEMA,
    child_args,
    controller_interface,
    derive_interface,
    load_hil_config,
    load_run_scenario,
)
from bridge.config.run_config import (
    RUN_CONFIG,
    ControllerInterface,
    MonitorSettings,
    RunConfig,
    SafetyLimits,
    Timing,
    TraceConfig,
    write_run_files,
)
from bridge.core.cycle_engine import RealtimeSettings
from bridge.protocols.cia402.schema import CIA402, AxisSettings, Cia402Settings, SensorSettings, SimSettings
from smc_hil import CONFIG_DIR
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
    return cfg, scenario, iface, write_run_files(RunConfig.of(cfg), scenario, iface, tmp_path)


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


# -- the typed views: every key of the schema, its default when absent ---------------------------

CIA402_SIM = str(CONFIG_DIR / "cia402-sim.toml")


@pytest.mark.parametrize("table, view", [
    ("bus", BusConfig), ("timing", Timing), ("trace", TraceConfig), ("monitor", MonitorSettings),
    ("safety", SafetyLimits)])
def test_every_key_of_a_table_is_a_field_of_its_view(table, view):
    keys = set(SCHEMA[table].fields if hasattr(SCHEMA[table], "fields") else SCHEMA[table])
    assert keys == {f for f in view.__dataclass_fields__}


@pytest.mark.parametrize("table, view", [
    (CIA402["drives"]["x"], AxisSettings), (CIA402["sensor"], SensorSettings),
    (CIA402["sim"], SimSettings)])
def test_every_cia402_key_is_a_field_of_its_view(table, view):
    assert set(table) == set(view.__dataclass_fields__)


def test_every_cia402_scalar_is_a_field_and_the_tables_are_typed():
    scalars = {k for k, v in CIA402.items() if not isinstance(v, dict)}
    fields = set(Cia402Settings.__dataclass_fields__)
    assert scalars <= fields
    assert fields - scalars == {"gamma", "drives", "sensor", "measurements", "sim"}


def test_the_bus_view_reads_the_table_and_resolves_the_dbc():
    cfg = load_hil_config(None, ["bus.bitrate=500000", "bus.fd=true"])
    run = RunConfig.of(cfg)
    assert run.bus == BusConfig(transport="embedded", channel="", protocol="smc-dbc",
                                host="127.0.0.1", port=0, bitrate=500_000, data_bitrate=2_000_000,
                                fd=True, dbc="smc_hil.dbc", embedded_server="unix",
                                remote_port=0, send_timeout_s=1.0)
    assert run.dbc_path == cfg["_dbc_path"] and run.protocol == "smc-dbc"


def test_absent_optional_keys_take_the_schemas_defaults():
    # no embedded_server, send_timeout_s, ...
    run = RunConfig.of(load_hil_config(CONFIG_DIR / "examples" / "cia402-two-drives.toml"))
    assert (run.bus.embedded_server, run.bus.server_kind) == (None, "hub")
    assert (run.bus.send_timeout_s, run.bus.emulate_timing, run.bus.remote_port) == (0.0, False, 0)
    assert run.trace.flush_s == 0.5 and run.monitor == MonitorSettings(20.0, 10.0, 0.1, 10)
    assert run.timing.late_after_s is None and run.timing.cpu_affinity == ()
    assert run.protocol_settings.sim.torque_timing == "cyclic_synchronous"


@pytest.mark.parametrize(("mode", "send_timeout_s"), [("lockstep", 1.0), ("realtime", 0.0)])
def test_the_send_timeout_holds_in_lockstep_only(mode, send_timeout_s):
    """default.toml's 1 s: lockstep senders wait for a slow listener (the trace keeps every
    frame); a realtime cycle never waits, whatever the file says (issue 16, item 6)."""
    run = RunConfig.of(load_hil_config(None, [f"timing.mode={mode}"]))
    assert (run.bus.server_kind, run.bus.send_timeout_s) == ("unix", send_timeout_s)


def test_set_items_reach_the_typed_views():
    run = RunConfig.of(load_hil_config(CIA402_SIM, [
        "monitor.window_s=2", "trace.flush_s=0.25", "timing.cpu_affinity=[1]",
        "cia402.drives.y.node_id=5", "cia402.sim.torque_timing=zero_delay", "suboptimal.V_M1=80"]))
    c = run.protocol_settings
    assert isinstance(c, Cia402Settings) and c.node_ids == (1, 5)
    assert c.sim.torque_timing == "zero_delay" and c.gamma == run.tables["cia402"]["allocation"]["gamma"]
    assert run.monitor.window_s == 2.0 and run.trace.flush_s == 0.25
    assert run.timing.realtime_settings() == RealtimeSettings(priority=10, cpu_affinity=(1,), lock_memory=False)
    assert run.scenario_overrides == ("suboptimal.V_M1=80",) and run.overrides[-1] == "suboptimal.V_M1=80"
    assert run.safety is not None and run.safety.limits() == run.tables["safety"]


def test_smc_dbc_has_no_protocol_settings_and_a_fault_plan_when_asked():
    assert RunConfig.of(load_hil_config(None)).protocol_settings is None
    run = RunConfig.of(load_hil_config(None, ["faults.seed=3", "faults.sides=plant",
                                             "faults.drop_rate=0.5"]))
    assert run.faults is not None and run.faults.sides == ("plant",) and run.faults.seed == 3


def test_of_is_idempotent_and_joined_leaves_the_original_alone():
    cfg = load_hil_config(None)
    run = RunConfig.of(cfg)
    assert RunConfig.of(run) is run
    joined = run.joined(4242, "/tmp/bus-dir")
    assert (joined.bus.port, joined.bus.channel) == (4242, "/tmp/bus-dir")
    assert joined.tables["bus"]["port"] == 4242 and list(joined.tables["bus"]) == list(cfg["bus"])
    assert (run.bus.port, cfg["bus"]["port"], cfg["bus"]["channel"]) == (0, 0, "")


def test_a_bus_built_in_code_has_default_toml_values_but_the_unix_server_and_its_send_timeout():
    table = load_hil_config(None, ["bus.transport=virtual", "bus.channel=ch"])["bus"]
    from_toml = BusConfig.from_table(table)
    assert (from_toml.embedded_server, from_toml.send_timeout_s) == ("unix", 1.0)
    assert replace(from_toml, embedded_server=None, send_timeout_s=0.0) == BusConfig("virtual", "ch")


@pytest.mark.parametrize("items, late_ns", [((), 250_000),  # absent: half the 500 us period
                                            (("timing.late_after_s=0.0003",), 300_000)])
def test_the_timing_builds_the_cycle_engine(items, late_ns):
    run = RunConfig.of(load_hil_config(None, ["timing.rate_hz=2000", *items]))
    engine = run.timing.cycle_engine(7)
    # spin_s 0.2 ms (default) at most a quarter of the period (cycle_engine.MAX_SPIN_FRACTION)
    assert (engine.period_ns, engine.spin_ns, engine.late_after_ns) == (500_000, 125_000, late_ns)
    assert len(engine.lateness) == 7

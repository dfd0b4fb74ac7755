"""Any plant FMU (issue 11): a scenario's [plant_fmu] table maps a co-simulation FMU made by
another tool (pythonfmu, built here from hil_configs/examples/plants/compliant_robot.py) onto
the controller's variables; simulate, lockstep hil and a sweep run it unchanged, and a wrong
map is one line naming the scenario file and key (exit 2, nothing written)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from fixtures_bridge import assert_equals_simulate, rows

from bridge.analysis.export import read_series
from bridge.analysis.results import compute_metrics
from bridge.config.scenario import load_scenario
from bridge.core.goals import evaluate
from bridge.plant.fmu_plant import FmuPlant
from bridge.plant.plant_map import plant_spec
from bridge.sim.simulate import ClosedLoop
from bridge.sweep.engine import read_results
from bridge.sweep.runner import flatten
from fmu_src.build import ensure_fmu
from smc_hil import CONFIG_DIR, REPO_ROOT, exit_codes
from smc_hil.cli import main
from smc_hil.errors import ConfigError

EXAMPLE = CONFIG_DIR / "examples" / "plants" / "cartesian-lag.toml"
SOURCE = CONFIG_DIR / "examples" / "plants" / "compliant_robot.py"
SMC_HIL = [sys.executable, "-m", "smc_hil.cli"]


@pytest.fixture(scope="session")
def compliant_fmu(tmp_path_factory) -> Path:
    """CompliantRobot.fmu built by pythonfmu (offline: it ships its binary) into tmp."""
    out = tmp_path_factory.mktemp("pythonfmu")
    subprocess.run([sys.executable, "-m", "pythonfmu", "build", "-f", str(SOURCE), "-d", str(out)],
                   check=True, capture_output=True, cwd=out, timeout=120)
    return out / "CompliantRobot.fmu"


def scenario_file(tmp_path: Path, fmu: Path, *edits: tuple[str, str], name="lag.toml") -> Path:
    """The example scenario with its FMU at ``fmu`` and each (old, new) text edit applied."""
    text = EXAMPLE.read_text().replace('path = "CompliantRobot.fmu"', f'path = "{fmu}"')
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return path


def doctored(tmp_path: Path, fmu: Path, name: str, *edits: tuple[str, str]) -> Path:
    """A copy of ``fmu`` whose modelDescription.xml has each (old, new) edit applied."""
    path = tmp_path / name
    with zipfile.ZipFile(fmu) as src, zipfile.ZipFile(path, "w") as dst:
        for item in src.infolist():
            data = src.read(item)
            if item.filename == "modelDescription.xml":
                text = data.decode()
                for old, new in edits:
                    assert old in text, old
                    text = text.replace(old, new)
                data = text.encode()
            dst.writestr(item, data)
    return path


# ---------------------------------------------------------------------------------------------
# A wrong map: one line naming the scenario file and the key, exit 2, nothing written

def _me_only(tmp_path: Path, fmu: Path) -> Path:
    """The description of a model-exchange-only FMU (a valid one: FMPy validates it)."""
    text = zipfile.ZipFile(fmu).read("modelDescription.xml").decode()
    cosim = re.search(r"<CoSimulation .*?/>", text).group(0)
    return doctored(tmp_path, fmu, "MeOnly.fmu", (cosim, '<ModelExchange modelIdentifier="CompliantRobot"/>'))


def _no_unit(tmp_path: Path, fmu: Path) -> Path:
    """The output x without a unit (as many exporters write it)."""
    text = zipfile.ZipFile(fmu).read("modelDescription.xml").decode()
    block = re.search(r'<ScalarVariable name="x" .*?</ScalarVariable>', text, re.S).group(0)
    return doctored(tmp_path, fmu, "NoUnit.fmu", (block, block.replace(' unit="m"', "")))


def _not_an_fmu(tmp_path: Path, fmu: Path) -> Path:
    path = tmp_path / "text.fmu"
    path.write_text("not a zip file")
    return path


MAP_ERRORS = {
    "missing variable": (None, [('q1 = "x"', 'q1 = "x_pos"')], "plant_fmu.outputs.q1",
                         "CompliantRobot.fmu has no variable 'x_pos' (allowed: its outputs: F_f, "),
    "input mapped on an output": (None, [('u1 = "F_t_cmd"', 'u1 = "F_f"')], "plant_fmu.inputs.u1",
                                  "variable 'F_f' has causality 'output' (allowed: an FMU "
                                  "variable of causality 'input')"),
    "output mapped on a parameter": (None, [('lambda = "F_n"', 'lambda = "k_n"')],
                                     "plant_fmu.outputs.lambda", "has causality 'parameter'"),
    "parameter that is an output": (None, [("x_start = 0.0", "x = 0.0")],
                                    "plant_fmu.parameters.x", "causality 'output'"),
    "unit mismatch": (None, [('q1 = "x"', 'q1 = "v_x"')], "plant_fmu.outputs.q1",
                      "FMU variable 'v_x' has unit 'm/s', q1 is in 'm' (allowed: an FMU variable in m)"),
    "no unit in the FMU": (_no_unit, [], "plant_fmu.outputs.q1",
                           "FMU variable 'x' has no unit, q1 is in 'm'"),
    "model exchange only": (_me_only, [], "plant_fmu.path",
                            "MeOnly.fmu is an FMI 2.0 model-exchange FMU without co-simulation"),
    "file missing": (lambda tmp, fmu: tmp / "nowhere.fmu", [], "plant_fmu.path",
                     "no such file"),
    "not an FMU": (_not_an_fmu, [], "plant_fmu.path", "text.fmu is not a readable FMU"),
    "FMI version": (None, [('fmi_version = "2.0"', 'fmi_version = "3.0"')], "scenario.fmi_version",
                    "does not match the plant FMU"),
    "required output not mapped": (None, [(', lambda = "F_n"', "")], "plant_fmu.outputs.lambda",
                                   "missing key"),
    "[plant] next to [plant_fmu]": (None, [("[model]", "[plant]\nm1 = 1.5\n\n[model]")], "plant",
                                    "not used with [plant_fmu]"),
    "parameter the FMU refuses": (None, [("mu_s = 0.15", "mu_s = 0.01")], "plant_fmu.parameters",
                                  "rejected by the CompliantRobot FMU: Fatal py exception "
                                  "encountered: [exitInitializationMode] PyObject_CallMethod "
                                  "ValueError('parameter mu_s = 0.01 must be >= mu = 0.15')"),
}


@pytest.mark.parametrize("make_fmu, edits, key, message", MAP_ERRORS.values(), ids=MAP_ERRORS.keys())
@pytest.mark.parametrize("command", ["simulate", "hil"])
def test_a_wrong_map_is_one_line_exit_2_and_writes_nothing(command, make_fmu, edits, key, message,
                                                           compliant_fmu, tmp_path, capsys):
    fmu = make_fmu(tmp_path, compliant_fmu) if make_fmu else compliant_fmu
    scenario = scenario_file(tmp_path, fmu, *edits)
    out = tmp_path / "out"
    argv = (["simulate", "--scenario", str(scenario)] if command == "simulate"
            else ["hil", "--set", f"run.scenario={scenario}"])
    status = main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert status == exit_codes.USER_ERROR
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"smc-hil: {scenario}: {key}: "), err
    assert message in err, err
    assert not out.exists()


def test_a_unit_of_another_name_is_accepted_by_its_si_definition(compliant_fmu, tmp_path):
    """kg.m/s2 defined as N is N; mm (factor 1e-3) is not m: no conversion is made."""
    newton = doctored(tmp_path, compliant_fmu, "N.fmu", ('<Unit name="N">', '<Unit name="kg.m/s2">'),
                      ('unit="N"', 'unit="kg.m/s2"'))
    assert plant_spec(load_scenario(scenario_file(tmp_path, newton))).names["lambda"] == "F_n"
    mm = doctored(tmp_path, compliant_fmu, "mm.fmu",
                  ('<Unit name="m">\n\t\t\t<BaseUnit m="1"/>',
                   '<Unit name="mm">\n\t\t\t<BaseUnit m="1" factor="0.001"/>'),
                  ('unit="m"', 'unit="mm"'))
    with pytest.raises(ConfigError, match=r"plant_fmu.outputs.q1: FMU variable 'x' has unit 'mm', "
                                          r"q1 is in 'm'"):
        plant_spec(load_scenario(scenario_file(tmp_path, mm)))


def test_parameters_by_fmu_name_can_be_set_and_unknown_ones_are_refused(compliant_fmu, tmp_path):
    sc = load_scenario(scenario_file(tmp_path, compliant_fmu), ["plant_fmu.parameters.tau_u=0.004"])
    assert plant_spec(sc).params["tau_u"] == 0.004
    sc = load_scenario(scenario_file(tmp_path, compliant_fmu), ["plant_fmu.parameters.tau=0.004"])
    with pytest.raises(ConfigError, match=r"plant_fmu.parameters.tau: CompliantRobot.fmu has no "
                                          r"variable 'tau' \(allowed: its parameters: b, c_n, "):
        plant_spec(sc)


FATAL_AGAIN = """
import gc, sys
from bridge.plant.plant_map import check_plant, open_plant
from bridge.config.scenario import load_scenario
from smc_hil.errors import ConfigError
bad = load_scenario(sys.argv[1], ["plant_fmu.parameters.mu_s=0.01"])
for _ in range(10):
    try:
        check_plant(bad)
    except ConfigError:
        gc.collect()
with open_plant(load_scenario(sys.argv[1])) as plant:
    plant.initialize()
    for k in range(100):
        plant.step(k * 1e-3, 1e-3, {"u1": 1.0, "u2": 0.0})
gc.collect()
print("alive")
"""


def test_an_fmu_that_returned_fatal_is_never_called_again(compliant_fmu, tmp_path):
    """FMI: after Fatal no call may follow, not even fmi2FreeInstance; freeing a pythonfmu
    instance whose Python model raised corrupts the interpreter (a segfault a few FMUs later),
    so this runs in its own process."""
    proc = subprocess.run([sys.executable, "-c", FATAL_AGAIN, str(scenario_file(tmp_path, compliant_fmu))],
                          capture_output=True, text=True, timeout=300, cwd=REPO_ROOT)
    assert (proc.returncode, proc.stdout) == (0, "alive\n"), proc.stderr[-2000:]


# ---------------------------------------------------------------------------------------------
# simulate: the controller's names in result.csv, the FMU's values behind them


def test_simulate_writes_the_controllers_names_with_the_fmus_values(compliant_fmu, tmp_path):
    scenario = scenario_file(tmp_path, compliant_fmu)
    out = tmp_path / "run"
    status = main(["simulate", "--scenario", str(scenario), "--duration", "0.3", "--out", str(out),
                   "--no-progress"])
    assert status == exit_codes.NOT_CONVERGED      # 0.3 s is all transient
    series = read_series(out / "result.csv")
    assert np.isnan(series["stuck"]).all()         # the FMU has no stuck output: NaN, not 0
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["plant_model"] == "CompliantRobot" and metrics["plant_fmu"] == str(compliant_fmu)
    # replay the commands into the bare FMU (its own names): the columns are its outputs
    with FmuPlant("CompliantRobot", "2.0", load_scenario(scenario).fmu_params(), compliant_fmu) as fmu:
        fmu.initialize()
        y = [fmu.outputs()]
        for k in range(len(series["time"]) - 1):
            y.append(fmu.step(k * 1e-3, 1e-3, {"F_t_cmd": series["u1"][k], "F_n_cmd": series["u2"][k]}))
    for column, variable in (("q1", "x"), ("q1_dot", "v_x"), ("lambda", "F_n"), ("friction", "F_f")):
        np.testing.assert_array_equal(series[column][1:], [r[variable] for r in y[1:]], column)


@pytest.mark.parametrize("version", ["2.0", "3.0"])
def test_the_built_in_fmu_behind_plant_fmu_runs_bit_for_bit_as_built_in(version, tmp_path):
    """The map layer is transparent: ConstrainedRobot named by [plant_fmu] (identity map, its
    parameters by name) gives the built-in scenario's run exactly, FMI 2.0 and 3.0."""
    text = (CONFIG_DIR / "scenarios" / "cartesian.toml").read_text()
    table = (f'[plant_fmu]\npath = "{ensure_fmu("ConstrainedRobot", version)}"\n'
             'inputs = {u1 = "u1", u2 = "u2"}\n'
             'outputs = {q1 = "q1", q1_dot = "q1_dot", lambda = "lambda", friction = "friction", '
             'stuck = "stuck"}\n[plant_fmu.parameters]')
    mapped = tmp_path / "mapped.toml"
    mapped.write_text(text.replace("[plant] ", table + " ", 1))
    overrides = ["scenario.duration_s=0.2", f"scenario.fmi_version={version!r}".replace("'", '"')]
    series = []
    for scenario in ("cartesian", mapped):
        loop = ClosedLoop(load_scenario(scenario, overrides))
        loop.run()
        series.append(loop.valid_series())
    assert load_scenario(mapped, overrides).plant_fmu is not None
    for name in series[0]:
        np.testing.assert_array_equal(series[1][name], series[0][name], name)


def lag_run(scenario: Path, tau_u: float) -> dict:
    sc = load_scenario(scenario, [f"plant_fmu.parameters.tau_u={tau_u}"])
    loop = ClosedLoop(sc)
    loop.run()
    series = loop.valid_series()
    last = series["time"] >= series["time"][-1] - 1.0
    return {"converged": evaluate(series, sc).converged,
            "q1_err": np.abs(series["q1"] - series["q1_ref"])[last].max(),
            "lambda_err": np.abs(series["lambda"] - series["lambda_ref"])[last].max()}


@pytest.mark.slow
def test_the_controller_copes_with_unmodeled_lag_up_to_a_point(compliant_fmu, tmp_path):
    """The sub-optimal algorithm tolerates the compliant contact and a 1 ms actuator lag (the
    scenario's goals hold); with 5 ms the force goal is lost, position is still held."""
    scenario = scenario_file(tmp_path, compliant_fmu)
    runs = {tau: lag_run(scenario, tau) for tau in (0.0, 0.001, 0.005)}
    assert runs[0.0]["converged"] and runs[0.001]["converged"]
    assert not runs[0.005]["converged"]
    assert runs[0.005]["q1_err"] < 1e-4                         # goals.q1_tol
    errs = [runs[tau]["lambda_err"] for tau in (0.0, 0.001, 0.005)]
    assert errs == sorted(errs) and errs[2] > 2 * errs[0]     # the lag degrades the force loop


# ---------------------------------------------------------------------------------------------
# hil (smc-dbc, lockstep over the embedded bus) and a sweep use it unchanged


@pytest.mark.slow
def test_lockstep_hil_with_the_pythonfmu_plant_equals_simulate(compliant_fmu, tmp_path):
    scenario = scenario_file(tmp_path, compliant_fmu)
    config = tmp_path / "hil.toml"
    config.write_text((CONFIG_DIR / "default.toml").read_text().replace(
        'scenario = "cartesian"', f'scenario = "{scenario}"'))
    out = tmp_path / "hil"
    proc = subprocess.run([*SMC_HIL, "hil", "--config", str(config), "--duration", "0.3",
                           "--out", str(out)], capture_output=True, text=True, timeout=600,
                          cwd=REPO_ROOT)
    assert proc.returncode in (exit_codes.OK, exit_codes.NOT_CONVERGED), proc.stderr[-2000:]
    assert_equals_simulate(out, str(config), 0.3)
    plant = rows(out / "plant.csv")
    assert {"q1", "q1_dot", "lambda", "friction"} <= set(plant[0]) and "x" not in plant[0]


@pytest.mark.slow
def test_a_sweep_over_the_lag_runs_the_pythonfmu_plant_on_dask_workers(compliant_fmu, tmp_path):
    scenario = scenario_file(tmp_path, compliant_fmu)
    spec = tmp_path / "spec.toml"
    spec.write_text(f"""
[sweep]
scenario = "{scenario}"
seed = 1
draws = 1
[fixed.scenario]
duration_s = 0.5
[axes."plant_fmu.parameters.tau_u"]
values = [0.0, 0.005]
[engine]
runs_per_task = 1
[criteria]
position_tol_m = 1e-3
force_tol_N = 0.1
reach_tol = [1e-2, 1e-2]
divergence_abs = 100.0
""")
    out = tmp_path / "sweep"
    assert main(["sweep", "--spec", str(spec), "--out", str(out), "--workers", "2",
                 "--no-progress"]) == 0
    got = {r["plant_fmu.parameters.tau_u"]: r for r in read_results(out).to_pylist()}
    assert sorted(got) == [0.0, 0.005] and all(r["error"] is None for r in got.values())
    sc = load_scenario(scenario, ["scenario.duration_s=0.5", "plant_fmu.parameters.tau_u=0.005"])
    loop = ClosedLoop(sc)
    loop.run()
    expected = flatten({**compute_metrics(loop.valid_series()), **loop.metadata()})
    figures = {k: v for k, v in expected.items() if k != "wall_time_s"}
    assert {k: got[0.005][k] for k in figures} == figures

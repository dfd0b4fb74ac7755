"""``smc-hil export-container``: plant and controller FMU in one FMU (FMPy's container FMU), run
by FMPy's ``simulate_fmu``, against ``simulate --coupling parallel`` (bridge/sim/container.py).

Tolerance TOL = 1e-9 (the issue's bound) on q1 [m], lambda [N], u1, u2 [N] (drive x1, x2, u);
measured here: 0 (bit for bit) -- the container steps the FMUs at the same times as simulate.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.cross_check.validate_vendor_repo import validate_test_fmu
from fmpy.util import read_csv, read_ref_opt_file
from fmpy.validation import validate_fmu

from bridge.config.scenario import load_scenario
from bridge.sim import container
from bridge.sim import fmu_export as export
from bridge.sim.simulate import ClosedLoop
from bridge.sim.ssp import system_of
from smc_hil.cli import main

TOL = 1e-9
COMPARED = {"robot": ("q1", "lambda", "u1", "u2"), "drive": ("x1", "x2", "u")}


def build(tmp: Path, name: str, rate: float, duration: float, fmi: str = "3.0",
          overrides: tuple[str, ...] = ()):
    sc = load_scenario(name, [f"scenario.rate_hz={rate}", f"scenario.duration_s={duration}",
                              *overrides])
    system = system_of(sc, None, fmi)
    path = container.write_container(system, tmp / f"{name}.fmu")
    return path, system, sc


def max_diff(rows: dict, series: dict, family: str) -> dict[str, float]:
    n = len(series["time"])
    assert len(rows["time"]) == n
    return {c: float(np.max(np.abs(rows[c] - series[c]))) for c in COMPARED[family]}


@pytest.fixture(scope="module")
def cartesian(tmp_path_factory):
    return build(tmp_path_factory.mktemp("container"), "cartesian", 1000.0, 0.3)


def test_container_validates_and_has_no_stray_zip(cartesian) -> None:
    path, _, _ = cartesian
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path))
    assert md.fmiVersion == "3.0" and float(md.coSimulation.fixedInternalStepSize) == 1e-3
    names = {v.name: v for v in md.modelVariables}
    assert names["time"].valueReference == 0 and names["time"].causality == "independent"
    assert {"plant.q1", "plant.lambda", "controller.u1", "controller.lambda",
            "controller.V_M1", "plant.m1", "plant.u1_initial"} <= set(names)
    assert names["controller.V_M1"].start == "60.0"
    assert "Container.zip" not in zipfile.ZipFile(path).namelist()


@pytest.mark.parametrize("fmi", ["2.0", "3.0"])
@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "mass", "friction-1dof"])
def test_container_equals_simulate_parallel(tmp_path, name: str, fmi: str) -> None:
    path, system, sc = build(tmp_path, name, 1000.0, 0.5, fmi)
    rows = container.aligned(container.run_fmpy(path, system), sc.family)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


def test_container_at_10khz(tmp_path) -> None:
    path, system, sc = build(tmp_path, "cartesian-adaptive", 10000.0, 0.2)
    rows = container.aligned(container.run_fmpy(path, system), sc.family)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


def test_start_values_reach_the_nested_controller(tmp_path) -> None:
    """A parameter set on the container (simulate_fmu start_values) is the nested FMU's:
    the run equals simulate with the same scenario value."""
    path, system, _ = build(tmp_path, "cartesian", 1000.0, 0.3)
    result = simulate_fmu(str(path), start_time=0.0, stop_time=0.3, output_interval=1e-3,
                          start_values={"controller.V_M1": 80.0},
                          output=["plant.q1", "controller.u1"])
    sc = load_scenario("cartesian", ["scenario.rate_hz=1000", "scenario.duration_s=0.3",
                                     "suboptimal.V_M1=80"])
    series = ClosedLoop(sc, coupling="parallel").run()
    assert np.max(np.abs(result["controller.u1"] - series["u1"])) <= TOL
    default = ClosedLoop(load_scenario("cartesian", ["scenario.rate_hz=1000",
                                                     "scenario.duration_s=0.3"]),
                         coupling="parallel").run()
    assert np.max(np.abs(result["controller.u1"] - default["u1"])) > 1e-3


def test_plant_lambda_output_is_read_after_the_exchange(cartesian) -> None:
    """Documented: the container's plant.lambda is read after the new command is set
    (lambda depends on u2 directly); the controller's input is lambda before it."""
    path, system, sc = cartesian
    rows = container.run_fmpy(path, system)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert np.max(np.abs(rows["controller.lambda"][1:] - series["lambda"][1:])) <= TOL
    assert np.max(np.abs(rows["plant.lambda"] - series["lambda"])) > 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("rate", [1000.0, 10000.0])
@pytest.mark.parametrize("name", ["cartesian", "cartesian-adaptive", "mass", "friction-1dof"])
def test_full_scenario_equals_simulate_parallel(tmp_path, name: str, rate: float) -> None:
    path, system, sc = build(tmp_path, name, rate, load_scenario(name).run["duration_s"])
    rows = container.aligned(container.run_fmpy(path, system), sc.family)
    series = ClosedLoop(sc, coupling="parallel").run()
    assert max(max_diff(rows, series, sc.family).values()) <= TOL


def test_cli_export_container(tmp_path, capsys) -> None:
    out = tmp_path / "c.fmu"
    assert main(["export-container", "--scenario", "friction-1dof", "--rate", "1000",
                 "--duration", "0.1", "--out", str(out)]) == 0
    assert out.is_file()
    capsys.readouterr()
    assert main(["export-container", "--scenario", "cartesian", "--out", str(tmp_path / "c.ssp")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "allowed: FILE.fmu" in err[0]


def test_cross_check_entry(tmp_path) -> None:
    """export-fmus's container folder passes FMPy's per-folder check, and its _ref.csv is the
    closed loop of simulate --coupling parallel at the experiment's step."""
    cfg = export.load_config()
    cfg["experiment"] = {**cfg["experiment"], "stop_time_s": 0.3}   # short: the claim is the same
    folder = export.export_container(tmp_path, cfg)
    name = folder.name
    assert folder.relative_to(tmp_path).parts[:4] == ("fmus", "3.0", "cs", "x86_64-linux")
    assert validate_test_fmu(str(folder)) == []
    assert read_ref_opt_file(str(folder / f"{name}_ref.opt"))["StopTime"] == 0.3
    ref = read_csv(str(folder / f"{name}_ref.csv"))
    sc = load_scenario(export.CONTAINER_SCENARIO, ["scenario.rate_hz=1000.0",
                                                   "scenario.duration_s=0.3"])
    series = ClosedLoop(sc, coupling="parallel").run()
    for col, sim in (("controller.u1", "u1"), ("controller.u2", "u2"), ("plant.q1", "q1"),
                     ("controller.lambda", "lambda")):
        values = ref[col][1:] if col == "controller.lambda" else ref[col]
        target = series[sim][1:] if col == "controller.lambda" else series[sim]
        assert np.max(np.abs(values - target)) <= TOL, col

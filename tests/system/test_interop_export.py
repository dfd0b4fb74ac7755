"""``smc-hil export-fmus``: the FMI cross-check layout, its validation and its reference results."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from fmpy import read_model_description, simulate_fmu
from fmpy.cross_check import validate_result
from fmpy.cross_check.validate_vendor_repo import validate_repo, validate_test_fmu
from fmpy.util import read_csv, read_ref_opt_file

from bridge.plant.fmu_plant import FmuPlant
from bridge.sim import fmu_export as export
from fmu_src.variables import ALL_MODELS, FMI_VERSIONS, MODELS
from smc_hil.cli import main
from smc_hil.errors import ConfigError

# FMPy's validator imports a deprecated SciPy namespace; not ours to fix.
pytestmark = pytest.mark.filterwarnings("ignore:Please import .*scipy.ndimage:DeprecationWarning")

CASES = [(m, v) for m in ALL_MODELS for v in FMI_VERSIONS]   # plants and the controller
#: States need no input at t0, so even row 0 of an independent stepping loop must agree [SI].
STATE_ATOL = 1e-9


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("xc")
    assert main(["export-fmus", "--out", str(out)]) == 0
    return out


def files_of(out: Path, model: str, fmi_version: str) -> dict[str, Path]:
    folder = export.model_dir(out, model, fmi_version)
    return {suffix: folder / f"{model}{suffix}" for suffix in (".fmu", "_in.csv", "_ref.csv", "_ref.opt")}


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_layout_has_every_file(exported, model, fmi_version) -> None:
    platform = {"2.0": "linux64", "3.0": "x86_64-linux"}[fmi_version]
    folder = export.model_dir(exported, model, fmi_version)
    assert folder.relative_to(exported).parts[:5] == ("fmus", fmi_version, "cs", platform, "smc-hil")
    assert all(p.is_file() for p in files_of(exported, model, fmi_version).values())


def test_fmi2_tree_passes_fmpy_vendor_repo_validator(exported) -> None:
    fmu_count, result_count, problems = validate_repo(str(exported))
    assert (fmu_count, problems) == (len(ALL_MODELS) * 2 + 1, [])  # validate_repo walks both
    # versions (+1: the closed-loop container, FMI 3.0) but checks only FMI 1/2 folders; FMI 3
    # gets the same per-folder check below (the container's: tests/system/test_container_fmu.py)


@pytest.mark.parametrize("model", list(ALL_MODELS))
def test_fmi3_folder_passes_the_same_checks(exported, model) -> None:
    assert validate_test_fmu(str(export.model_dir(exported, model, "3.0"))) == []


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_resimulating_from_in_csv_reproduces_ref_csv(exported, model, fmi_version) -> None:
    f = files_of(exported, model, fmi_version)
    opt, inputs, ref = read_ref_opt_file(str(f["_ref.opt"])), read_csv(str(f["_in.csv"])), read_csv(str(f["_ref.csv"]))
    result = simulate_fmu(str(f[".fmu"]), start_time=opt["StartTime"], stop_time=opt["StopTime"],
                          output_interval=opt["StepSize"], input=inputs, output=list(ref.dtype.names[1:]))
    assert validate_result(result, ref, opt["StartTime"], opt["StopTime"]) is None
    for name in ref.dtype.names:  # the CSVs carry full precision: the re-run is bit for bit
        np.testing.assert_array_equal(result[name], ref[name], err_msg=name)


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_ref_csv_agrees_with_independent_stepping(exported, model, fmi_version) -> None:
    f = files_of(exported, model, fmi_version)
    inputs, ref = read_csv(str(f["_in.csv"])), read_csv(str(f["_ref.csv"]))
    in_names, out_names = inputs.dtype.names[1:], ref.dtype.names[1:]
    got = []
    with FmuPlant(model, fmi_version, fmu_path=f[".fmu"]) as plant:
        plant.initialize(start_time=float(inputs["time"][0]))
        first = plant.outputs()
        for k in range(len(inputs) - 1):
            t, h = float(inputs["time"][k]), float(inputs["time"][k + 1] - inputs["time"][k])
            y = plant.step(t, h, {n: float(inputs[n][k]) for n in in_names})
            got.append([y[n] for n in out_names])
    expected = np.array([[row[n] for n in out_names] for row in ref[1:]])
    np.testing.assert_allclose(np.array(got), expected, rtol=0, atol=STATE_ATOL)
    states = {"ConstrainedRobot": ("q1", "q2", "q1_dot"), "FrictionDrive1D": ("x1", "x2"),
              "SmcController": ("u1", "u2")}[model]   # the controller: u(0) before its first step
    for name in states:
        assert first[name] == pytest.approx(float(ref[name][0]), abs=STATE_ATOL)


@pytest.mark.parametrize("model,fmi_version", CASES)
def test_ref_csv_has_quoted_header_of_model_variables(exported, model, fmi_version) -> None:
    f = files_of(exported, model, fmi_version)
    header = f["_ref.csv"].read_text().splitlines()[0].split(",")
    md = read_model_description(str(f[".fmu"]))
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    assert header == [f'"{n}"' for n in ["time", *outputs]]


def test_reference_exercises_stick_and_slip(exported) -> None:
    for model in MODELS:
        stuck = read_csv(str(files_of(exported, model, "2.0")["_ref.csv"]))["stuck"]
        assert 0 < stuck.sum() < len(stuck), model


def test_bad_config_value_is_a_config_error(tmp_path) -> None:
    bad = tmp_path / "x.toml"
    text = export.DEFAULT_CONFIG.read_text().replace("step_size_s = 1e-3", "step_size_s = -1e-3")
    bad.write_text(text)
    with pytest.raises(ConfigError, match=r"x\.toml: experiment\.step_size_s: value -0\.001"):
        export.load_config(bad)


def test_cli_reports_config_error_in_one_line(tmp_path, capsys) -> None:
    bad = tmp_path / "x.toml"
    bad.write_text(export.DEFAULT_CONFIG.read_text() + "\n[extra]\nkey = 1\n")
    assert main(["export-fmus", "--out", str(tmp_path / "o"), "--config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("smc-hil: ") and "extra: unknown key" in err and err.count("\n") == 1


def test_controller_reference_moves_both_channels(exported) -> None:
    """The controller's reference is no flat line: both commands and both sliding outputs vary."""
    ref = read_csv(str(files_of(exported, "SmcController", "2.0")["_ref.csv"]))
    for name in ("u1", "u2", "s1", "s2"):
        assert np.ptp(ref[name]) > 0.1, name

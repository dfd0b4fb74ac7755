"""What another tool reads from the model descriptions: the FMI 2 and FMI 3 FMUs of a model
must describe the same variables the same way, and pass FMPy's validation."""

from __future__ import annotations

from pathlib import Path

import pytest
from fmpy import read_model_description
from fmpy.util import fmu_info
from fmpy.validation import validate_fmu

from fmu_src import describe
from fmu_src.build import build_fmu, ensure_fmu
from fmu_src.variables import FMI_VERSIONS, MODELS
from smc_hil.errors import UserError

#: The attributes an importer shows or uses, compared between the two FMI versions.
COMPARED = ("valueReference", "causality", "variability", "initial", "description", "start",
            "nominal", "displayUnit")
EPOCH, EPOCH_ISO = 1700000000, "2023-11-14T22:13:20Z"   # an arbitrary SOURCE_DATE_EPOCH


def variables(model: str, fmi_version: str) -> dict[str, dict]:
    md = read_model_description(str(ensure_fmu(model, fmi_version)))
    out = {}
    for v in md.modelVariables:
        if v.causality == "independent":  # FMI 3 lists time; FMI 2 does not
            continue
        row = {a: getattr(v, a) for a in COMPARED}
        row["start"] = None if v.start is None else float(v.start)
        row["nominal"] = None if v.nominal is None else float(v.nominal)
        row["unit"] = v.declaredType.unit if v.declaredType is not None else v.unit
        out[v.name] = row
    return out


@pytest.mark.parametrize("model", list(MODELS))
def test_fmi2_and_fmi3_describe_the_same_variables(model) -> None:
    assert variables(model, "2.0") == variables(model, "3.0")


@pytest.mark.parametrize("model", list(MODELS))
def test_every_variable_has_a_description_and_physical_ones_a_unit(model) -> None:
    for name, row in variables(model, "2.0").items():
        assert row["description"], name
        assert row["unit"] == MODELS[model].by_name()[name].unit, name


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
def test_units_display_units_and_nominals(model, fmi_version) -> None:
    md = read_model_description(str(ensure_fmu(model, fmi_version)))
    units = {u.name: u for u in md.unitDefinitions}
    assert set(units) == {v.unit for v in MODELS[model].variables}   # every used one, no other
    for name, u in units.items():
        base, display = describe.UNITS[name]
        assert {k: getattr(u.baseUnit, k) for k in ("kg", "m", "s") if getattr(u.baseUnit, k)} == base
        assert {d.name: d.factor for d in u.displayUnits} == display
    assert {"m", "m/s"} <= {n for n, u in units.items() if u.displayUnits}   # mm, mm/s exist
    for v in md.modelVariables:
        if v.causality == "independent":
            continue
        assert v.displayUnit is None or v.displayUnit in {d.name for d in units[v.unit].displayUnits}
        if v.variability == "continuous" or v.causality == "parameter":
            assert v.nominal is not None and float(v.nominal) > 0, v.name


@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
def test_builds_are_reproducible_and_dated_by_source_date_epoch(fmi_version, tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(EPOCH))
    a = build_fmu("FrictionDrive1D", fmi_version, tmp_path / "a")
    b = build_fmu("FrictionDrive1D", fmi_version, tmp_path / "b")
    assert a.read_bytes() == b.read_bytes()   # other directory, same bytes
    md = read_model_description(str(a))
    assert md.generationDateAndTime == EPOCH_ISO and md.generationTool.startswith("smc-hil")
    monkeypatch.setenv("SOURCE_DATE_EPOCH", str(EPOCH + 60))
    c = build_fmu("FrictionDrive1D", fmi_version, tmp_path / "c")
    assert read_model_description(str(c)).generationDateAndTime == "2023-11-14T22:14:20Z"


def test_bad_source_date_epoch_is_a_user_error(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("SOURCE_DATE_EPOCH", "yesterday")
    with pytest.raises(UserError, match="SOURCE_DATE_EPOCH='yesterday'"):
        build_fmu("FrictionDrive1D", "2.0", tmp_path)


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
def test_fmpy_info_reads_like_a_datasheet(model, fmi_version) -> None:
    text = fmu_info(str(ensure_fmu(model, fmi_version)), causalities=["input", "output", "parameter"])
    assert "Bartolini" in text and "section" in text and "Generation Date    None" not in text
    rows = text.split("Description\n", 1)[1].strip().splitlines()
    assert len(rows) == len(MODELS[model].variables)
    for row, v in zip(rows, MODELS[model].variables):
        assert row.split()[0] == v.name and f" {v.unit} " in row and v.description in row


@pytest.mark.parametrize("model", list(MODELS))
@pytest.mark.parametrize("fmi_version", FMI_VERSIONS)
def test_fmpy_validation_and_default_experiment(model, fmi_version) -> None:
    fmu = str(ensure_fmu(model, fmi_version))
    assert validate_fmu(fmu) == []
    md = read_model_description(fmu)
    assert md.defaultExperiment is not None and float(md.defaultExperiment.stepSize) > 0
    if fmi_version == "3.0":
        h = MODELS[model].by_name()["h_internal"].start
        assert float(md.coSimulation.fixedInternalStepSize) == h


@pytest.mark.parametrize("model", list(MODELS))
def test_docs_variable_table_matches_the_model(model) -> None:
    text = (Path(__file__).resolve().parents[2] / "docs" / "using-fmus.md").read_text()
    section = text.split(f"### {model}\n", 1)[1].strip().split("\n\n", 1)[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()[2:]]
    expected = [[f"`{v.name}`", str(v.vr), v.kind, v.unit, v.display or "",
                 "" if v.kind == "output" else repr(v.start), v.description]
                for v in MODELS[model].variables]
    assert rows == expected

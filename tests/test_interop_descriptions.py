"""What another tool reads from the model descriptions: the FMI 2 and FMI 3 FMUs of a model
must describe the same variables the same way, and pass FMPy's validation."""

from __future__ import annotations

import pytest
from fmpy import read_model_description
from fmpy.validation import validate_fmu

from fmu_src.build import ensure_fmu
from fmu_src.variables import FMI_VERSIONS, MODELS

#: The attributes an importer shows or uses, compared between the two FMI versions.
COMPARED = ("valueReference", "causality", "variability", "description", "start", "nominal")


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
        declared = MODELS[model].by_name()[name].unit
        assert row["unit"] == (declared or None), name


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
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "using-fmus.md").read_text()
    section = text.split(f"### {model}\n", 1)[1].strip().split("\n\n", 1)[0]
    rows = [[c.strip() for c in line.strip("|").split("|")] for line in section.splitlines()[2:]]
    expected = [[f"`{v.name}`", str(v.vr), v.kind, v.unit or "-",
                 "" if v.kind == "output" else repr(v.start), v.description]
                for v in MODELS[model].variables]
    assert rows == expected

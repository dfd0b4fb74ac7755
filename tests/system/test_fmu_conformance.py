"""FMI conformance of the built FMUs: validation, exports, source rebuild, one variable table."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
import zipfile
from pathlib import Path

import pytest
from fixtures_fmu import MODELS, VERSIONS
from fmpy import extract
from fmpy.build import build_platform_binary
from fmpy.validation import validate_fmu

from bridge.plant.fmu_plant import FmuPlant
from fmu_src import build
from fmu_src.variables import ALL_MODELS
from fmu_src.variables import MODELS as TABLE
from smc_hil.errors import UserError

ALL = pytest.mark.parametrize("model,version", [(m, v) for m in MODELS for v in VERSIONS])
HEADER = Path(build.FMI_HEADERS) / "fmi3Functions.h"


@ALL
def test_fmpy_validate_reports_no_problems(model, version, built_fmus):
    assert validate_fmu(str(built_fmus[model, version])) == []


@pytest.mark.parametrize("model", MODELS)
def test_fmi3_binary_exports_every_header_function(model, built_fmus, tmp_path):
    wanted = set(re.findall(r"#define (fmi3\w+)\s+fmi3FullName", HEADER.read_text()))
    extract(str(built_fmus[model, "3.0"]), str(tmp_path))
    so = tmp_path / "binaries" / "x86_64-linux" / f"{model}.so"
    nm = subprocess.run(["nm", "-D", "--defined-only", str(so)], capture_output=True, text=True, check=True)
    exported = set(re.findall(r" T (fmi3\w+)", nm.stdout))
    assert len(wanted) > 70
    assert wanted - exported == set()
    assert exported - wanted == set()   # nothing internal leaks out (-fvisibility=hidden)


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_fmpy_compile_rebuilds_from_shipped_sources(version, built_fmus, tmp_path):
    """Delete the binary, rebuild it from sources/ with FMPy (cmake), and step it."""
    model = "ConstrainedRobot"
    unzip = tmp_path / "fmu"
    extract(str(built_fmus[model, version]), str(unzip))
    shutil.rmtree(unzip / "binaries")
    (tmp_path / "cmake").mkdir()
    build_platform_binary(str(unzip), build_dir=str(tmp_path / "cmake"))
    rebuilt = tmp_path / f"rebuilt_{version}.fmu"
    with zipfile.ZipFile(rebuilt, "w") as zf:
        for p in sorted(unzip.rglob("*")):
            if p.is_file():
                zf.write(p, p.relative_to(unzip).as_posix())
    results = []
    for path in (rebuilt, built_fmus[model, version]):
        with FmuPlant(model, version, fmu_path=path) as plant:
            plant.initialize()
            results.append([plant.step(k * 1e-3, 1e-3, {"u1": 5.0}) for k in range(200)])
    assert results[0] == results[1]


@ALL
def test_value_references_agree_between_c_and_both_xmls(model, version, built_fmus):
    with zipfile.ZipFile(built_fmus[model, version]) as zf:
        enum = dict(re.findall(r"vr_(\w+) = (\d+),", zf.read("sources/vars.h").decode()))
        xml = ET.fromstring(zf.read("modelDescription.xml"))
    tag = "ScalarVariable" if version == "2.0" else "Float64"
    declared = {e.get("name"): e.get("valueReference") for e in xml.iter(tag)}
    declared.pop("time", None)
    enum.pop("time")
    assert declared == enum
    assert declared == {v.name: str(v.vr) for v in TABLE[model].variables}


@pytest.mark.parametrize("model", MODELS)
def test_start_values_consistent_between_versions(model, built_fmus):
    starts = []
    for version in VERSIONS:
        with zipfile.ZipFile(built_fmus[model, version]) as zf:
            xml = ET.fromstring(zf.read("modelDescription.xml"))
        starts.append({(e.get("name") or ""): (e.find("Real").get("start") if version == "2.0" else e.get("start"))
                       for e in xml.iter("ScalarVariable" if version == "2.0" else "Float64")
                       if e.get("name") != "time"})
    assert starts[0] == starts[1]
    assert starts[0]["h_internal"] == "1e-05"


def test_ensure_fmu_rebuilds_when_a_source_is_newer(tmp_path, monkeypatch):
    monkeypatch.setattr(build, "CACHE_DIR", tmp_path)
    first = build.ensure_fmu("FrictionDrive1D", "2.0")
    stamp = first.stat().st_mtime_ns
    assert build.ensure_fmu("FrictionDrive1D", "2.0").stat().st_mtime_ns == stamp   # cached
    monkeypatch.setattr(build, "_newest_source_mtime", lambda: first.stat().st_mtime + 10)
    assert build.ensure_fmu("FrictionDrive1D", "2.0").stat().st_mtime_ns != stamp   # rebuilt
    assert not list(tmp_path.glob(".build-*"))   # no temp dirs left behind


def test_build_fmu_command_prints_six_paths(tmp_path):
    # the interpreter running the tests, wherever its venv is (not the checkout's .venv)
    res = subprocess.run([sys.executable, "-m", "smc_hil.cli", "build-fmu", "--out", str(tmp_path)],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    paths = [Path(p) for p in res.stdout.split()]
    assert sorted(p.name for p in paths) == sorted(build.fmu_name(m, v) for m in ALL_MODELS for v in VERSIONS)
    assert all(p.is_file() for p in paths)


def test_unknown_model_is_a_user_error():
    with pytest.raises(UserError, match="unknown model 'Pendulum'"):
        build.ensure_fmu("Pendulum", "2.0")

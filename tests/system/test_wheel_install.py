"""A wheel built from the checkout, installed into a fresh venv and run from a folder outside the
checkout, runs ``simulate``, ``hil`` and ``build-fmu``: the configs are package data, nothing is
looked up relative to the repository and no build output goes into the installed package.

Offline and quick: the wheel is built without build isolation from a copy of the sources (so the
checkout gets no ``build/`` or ``*.egg-info``), and the fresh venv sees this interpreter's
site-packages (the dependencies) through a ``.pth`` line, as ``--system-site-packages`` would;
pip still checks the wheel's dependencies against them (no ``--no-deps`` on install).
"""

from __future__ import annotations

import json
import os
import shutil
import site
import subprocess
import sys
import tomllib
import zipfile
from dataclasses import dataclass
from pathlib import Path

import pytest
from fixtures_fmu import MODELS, VERSIONS

from fmu_src.build import fmu_name
from fmu_src.variables import ALL_MODELS

pytestmark = pytest.mark.slow   # about 25 s: one wheel build, three runs

CHECKOUT = Path(__file__).resolve().parents[2]
TIMEOUT_S = 300
# A 0.2 s run is too short for the scenario's [goals] (0.5 s window: exit 6, not converged);
# these loose goals let it be judged, so exit 0 means every part of the run worked.
SMOKE_GOALS = ["--set", "goals.window_s=0.1", "--set", "goals.q1_tol=0.1",
               "--set", "goals.lambda_tol=5.0"]


@dataclass(frozen=True)
class Installed:
    wheel: Path
    venv: Path       # the fresh venv
    purelib: Path    # its site-packages, where the wheel went
    cwd: Path        # a folder outside the checkout
    cache: Path      # XDG_CACHE_HOME of the runs
    env: dict

    def smc_hil(self, *args: str) -> subprocess.CompletedProcess:
        return _run([str(self.venv / "bin" / "smc-hil"), *args], cwd=self.cwd, env=self.env)


def _run(cmd: list, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=TIMEOUT_S, **kw)


def _copy_sources(dest: Path) -> Path:
    """The packages named in pyproject's find.include, pyproject.toml and the readme."""
    project = tomllib.loads((CHECKOUT / "pyproject.toml").read_text())
    packages = [p.rstrip("*") for p in project["tool"]["setuptools"]["packages"]["find"]["include"]]
    skip = shutil.ignore_patterns("__pycache__", "*.pyc")
    for name in packages:
        shutil.copytree(CHECKOUT / name, dest / name, ignore=skip)
    for name in ("pyproject.toml", project["project"]["readme"]):
        shutil.copy2(CHECKOUT / name, dest / name)
    return dest


@pytest.fixture(scope="module")
def installed(tmp_path_factory) -> Installed:
    root = tmp_path_factory.mktemp("wheel")
    src = _copy_sources(root / "src")
    built = _run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                  "--no-index", "-q", "-w", root / "dist", src])
    assert built.returncode == 0, built.stderr
    (wheel,) = (root / "dist").glob("smc_hil-*.whl")
    venv = root / "venv"
    assert _run([sys.executable, "-m", "venv", "--without-pip", venv]).returncode == 0
    purelib = Path(_run([venv / "bin" / "python", "-c",
                         "import sysconfig; print(sysconfig.get_paths()['purelib'])"]).stdout.strip())
    (purelib / "_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")
    done = _run([sys.executable, "-m", "pip", "--python", venv / "bin" / "python", "install",
                 "--no-index", "-q", wheel])
    assert done.returncode == 0, done.stderr
    cwd, cache = root / "elsewhere", root / "cache"
    cwd.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    env["XDG_CACHE_HOME"] = str(cache)
    return Installed(wheel, venv, purelib, cwd, cache, env)


def _shipped(folder: Path) -> set[str]:
    return {p.relative_to(folder.parent).as_posix() for p in folder.rglob("*")
            if p.is_file() and "__pycache__" not in p.parts}


def test_wheel_ships_every_file_of_hil_configs(installed):
    with zipfile.ZipFile(installed.wheel) as zf:
        names = set(zf.namelist())
    wanted = _shipped(CHECKOUT / "hil_configs")   # scenarios/, examples/, sweeps/, the DBC, ...
    assert {"hil_configs/scenarios/cartesian.toml", "hil_configs/smc_hil.dbc"} <= wanted
    assert wanted - names == set()


def test_installed_code_and_configs_come_from_the_venv(installed):
    probe = ("import bridge, controller, fmu_src, hil_configs, smc_hil; from fmu_src import build;"
             "print(*[m.__file__ for m in (bridge, controller, fmu_src, hil_configs, smc_hil)],"
             " smc_hil.CONFIG_DIR, build.CACHE_DIR, sep='\\n')")
    res = _run([installed.venv / "bin" / "python", "-c", probe], cwd=installed.cwd, env=installed.env)
    assert res.returncode == 0, res.stderr
    *modules, config_dir, cache_dir = res.stdout.split()
    assert all(Path(m).is_relative_to(installed.purelib) for m in modules), modules
    assert Path(config_dir) == installed.purelib / "hil_configs"
    assert Path(cache_dir).is_relative_to(installed.cache)   # not inside the installed package


def test_simulate_cartesian_runs_from_the_wheel(installed):
    res = installed.smc_hil("simulate", "--scenario", "cartesian", "--duration", "0.2", "--out", "sim",
                            *SMOKE_GOALS)
    assert res.returncode == 0, res.stderr
    metrics = json.loads((installed.cwd / "sim" / "metrics.json").read_text())
    assert Path(metrics["scenario_file"]) == installed.purelib / "hil_configs/scenarios/cartesian.toml"
    assert metrics["completed_rows"] == 2001   # 0.2 s at the scenario's 10 kHz, both ends
    assert metrics["vm_conditions_ok"] is True
    cached = sorted(p.name for p in installed.cache.rglob("*.fmu"))
    assert cached == [fmu_name("ConstrainedRobot", "2.0")]
    assert not (installed.purelib / "build").exists()


def test_hil_runs_from_the_wheel(installed):
    res = installed.smc_hil("hil", "--duration", "0.2", "--out", "hil", *SMOKE_GOALS)
    assert res.returncode == 0, res.stderr
    out = installed.cwd / "hil"
    metrics = json.loads((out / "metrics.json").read_text())
    assert Path(metrics["config"]) == installed.purelib / "hil_configs/default.toml"
    assert len((out / "result.csv").read_text().splitlines()) == 1 + 201   # 0.2 s at 1 kHz, both ends
    assert (out / "trace.blf").stat().st_size > 0


def test_build_fmu_runs_from_the_wheel(installed):
    res = installed.smc_hil("build-fmu", "--out", "fmus")
    assert res.returncode == 0, res.stderr
    paths = [installed.cwd / p for p in res.stdout.split()]
    assert sorted(p.name for p in paths) == sorted(fmu_name(m, v) for m in ALL_MODELS for v in VERSIONS)
    assert all(zipfile.is_zipfile(p) for p in paths)


def test_documented_config_paths_work_outside_the_checkout(installed):
    res = installed.smc_hil("check-config", "hil_configs/vcan.toml")
    assert res.returncode == 0, res.stderr
    assert "bus.transport = 'socketcan'" in res.stdout

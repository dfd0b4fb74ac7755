"""``smc-hil export-fmus --out DIR``: the plant and controller FMUs in the FMI cross-check layout.

For each model and FMI version it writes::

    DIR/fmus/<fmi>/cs/<platform>/smc-hil/<version>/<Model>/
        <Model>.fmu       the FMU (with Windows binaries when mingw-w64 is installed)
        <Model>_in.csv    the input signals, sampled at every communication point
        <Model>_ref.csv   every output, produced by stepping the FMU with those inputs
        <Model>_ref.opt   StartTime, StopTime, StepSize, RelTol

The inputs and the experiment come from ``hil_configs/export-fmus.toml``. The reference is
produced by running the exported FMU itself with ``fmpy.simulate_fmu``; the tests check it
against an independent stepping loop (``bridge.plant.fmu_plant.FmuPlant``) and a re-simulation
from the written ``_in.csv``.
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
from importlib.metadata import version as package_version
from pathlib import Path

from bridge.config.scenario import load_scenario
from bridge.sim.container import CONTAINER_FMI, run_fmpy, write_container
from bridge.sim.ssp import system_of
from fmu_src import build_windows
from fmu_src.build import build_fmu
from fmu_src.variables import ALL_MODELS, FMI_VERSIONS
from smc_hil import CONFIG_DIR
from smc_hil.config import Field, check, load_toml
from smc_hil.errors import ConfigError
from smc_hil.paths import prepare_out_dir

DEFAULT_CONFIG = CONFIG_DIR / "export-fmus.toml"
TOOL = "smc-hil"
PLATFORM = {"2.0": "linux64", "3.0": "x86_64-linux"}  # cross-check platform folder names

_SINE = {"offset": Field(float, unit="N"), "amplitude": Field(float, unit="N"),
         "frequency_hz": Field(float, lo=0.0, unit="Hz")}
SCHEMA = {
    "experiment": {
        "start_time_s": Field(float, unit="s"),
        "stop_time_s": Field(float, unit="s"),
        "step_size_s": Field(float, lo=0.0, lo_open=True, unit="s"),
        "rel_tol": Field(float, lo=0.0, lo_open=True, hi=1.0),
    },
    "inputs": {m.name: {v.name: _SINE for v in m.variables if v.kind == "input"}
               for m in ALL_MODELS.values()},
}


def load_config(path: str | Path = DEFAULT_CONFIG) -> dict:
    """Read and check the export configuration (see ``hil_configs/export-fmus.toml``)."""
    cfg = check(load_toml(path), SCHEMA, str(path))
    exp = cfg["experiment"]
    if exp["stop_time_s"] <= exp["start_time_s"]:
        raise ConfigError(str(path), "experiment.stop_time_s", f"value {exp['stop_time_s']!r} "
                          "is not after start_time_s", f"float > {exp['start_time_s']}")
    return cfg


def sample_times(exp: dict) -> list[float]:
    """Communication points t0 + n h [s] (computed, never accumulated)."""
    t0, h = exp["start_time_s"], exp["step_size_s"]
    n = round((exp["stop_time_s"] - t0) / h)
    return [t0 + k * h for k in range(n + 1)]


def input_table(cfg: dict, model: str) -> tuple[list[str], list[list[float]]]:
    """Input names and rows ``[t, u...]`` sampled at every communication point."""
    sines = cfg["inputs"][model]
    names = list(sines)
    rows = []
    for t in sample_times(cfg["experiment"]):
        rows.append([t] + [s["offset"] + s["amplitude"] * math.sin(2 * math.pi * s["frequency_hz"] * t)
                           for s in sines.values()])
    return names, rows


def reference_table(fmu: Path, names: list[str],
                    rows: list[list[float]]) -> tuple[list[str], list[list[float]]]:
    """Simulate ``fmu`` with FMPy, the inputs of ``rows`` applied at each communication point.

    Returns every output's name and rows ``[t, y...]`` at the same points, in FMPy's
    recording convention: row 0 after the inputs at t0 were set, row k + 1 after the step
    from t_k that held the inputs of row k.
    """
    import numpy as np
    from fmpy import read_model_description, simulate_fmu

    md = read_model_description(str(fmu))
    outputs = [v.name for v in md.modelVariables if v.causality == "output"]
    signal = np.array([tuple(r) for r in rows], dtype=[(n, np.float64) for n in ["time", *names]])
    t0, t1 = rows[0][0], rows[-1][0]
    result = simulate_fmu(str(fmu), start_time=t0, stop_time=t1, output_interval=rows[1][0] - t0,
                          input=signal, output=outputs)
    return outputs, [list(map(float, r)) for r in result]


def write_csv(path: Path, names: list[str], rows: list[list[float]]) -> None:
    """Cross-check CSV: quoted header with time first, full float precision."""
    lines = [",".join(f'"{n}"' for n in ["time", *names])]
    lines += [",".join(repr(float(x)) for x in row) for row in rows]
    path.write_text("\n".join(lines) + "\n")


def write_opt(path: Path, exp: dict) -> None:
    path.write_text(f"StartTime, {exp['start_time_s']!r}\nStopTime, {exp['stop_time_s']!r}\n"
                    f"StepSize, {exp['step_size_s']!r}\nRelTol, {exp['rel_tol']!r}\n")


def model_dir(out: Path, model: str, fmi_version: str) -> Path:
    """``out/fmus/<fmi>/cs/<platform>/smc-hil/<version>/<Model>``."""
    return out / "fmus" / fmi_version / "cs" / PLATFORM[fmi_version] / TOOL / package_version("smc-hil") / model


def export_model(out: Path, model: str, fmi_version: str, cfg: dict, build_dir: Path) -> Path:
    """Build one FMU and write its cross-check folder; return the folder."""

    fmu = build_fmu(model, fmi_version, build_dir)
    build_windows.add_windows_binaries(fmu, model, fmi_version)  # no-op without mingw-w64
    folder = model_dir(out, model, fmi_version)
    folder.mkdir(parents=True, exist_ok=True)
    shutil.copy2(fmu, folder / f"{model}.fmu")
    names, rows = input_table(cfg, model)
    write_csv(folder / f"{model}_in.csv", names, rows)
    outputs, ref = reference_table(folder / f"{model}.fmu", names, rows)
    write_csv(folder / f"{model}_ref.csv", outputs, ref)
    write_opt(folder / f"{model}_ref.opt", cfg["experiment"])
    return folder


#: The scenario whose closed loop is exported as one container FMU (its law: the scenario's).
CONTAINER_SCENARIO = "cartesian"


def export_container(out: Path, cfg: dict) -> Path:
    """The closed loop of ``CONTAINER_SCENARIO`` as one container FMU (``bridge.sim.container``:
    plant and controller FMU inside, FMI 3.0) at the experiment's step, from t = 0 over the
    experiment's length, with its reference results (FMPy's ``simulate_fmu`` of the written
    FMU; no ``_in.csv``: it has no inputs); return its folder."""
    exp = cfg["experiment"]
    length = exp["stop_time_s"] - exp["start_time_s"]
    scenario = load_scenario(CONTAINER_SCENARIO, [f"scenario.rate_hz={1.0 / exp['step_size_s']!r}",
                                                  f"scenario.duration_s={length!r}"])
    system = system_of(scenario, None, CONTAINER_FMI)
    name = f"SmcClosedLoop_{scenario.name}"
    folder = model_dir(out, name, CONTAINER_FMI)
    folder.mkdir(parents=True, exist_ok=True)
    fmu = write_container(system, folder / f"{name}.fmu")
    rows = run_fmpy(fmu, system)
    names = [n for n in rows if n != "time"]
    write_csv(folder / f"{name}_ref.csv", names,
              [[float(rows[n][i]) for n in ["time", *names]] for i in range(len(rows["time"]))])
    write_opt(folder / f"{name}_ref.opt", {**exp, "start_time_s": 0.0, "stop_time_s": length})
    return folder


def export_all(out: str | Path, config: str | Path = DEFAULT_CONFIG) -> list[Path]:
    """Export every model in both FMI versions, and the closed-loop container, under ``out``;
    return the model folders."""
    cfg = load_config(config)
    with tempfile.TemporaryDirectory(prefix="smc_export_") as tmp:
        folders = [export_model(Path(out), m, v, cfg, Path(tmp)) for m in ALL_MODELS for v in FMI_VERSIONS]
    return folders + [export_container(Path(out), cfg)]


EPILOG = """\
writes, for ConstrainedRobot, FrictionDrive1D (plants) and SmcController (the controller, its
start values: the cartesian scenario's sub-optimal law), FMI 2.0 and 3.0:
  DIR/fmus/2.0/cs/linux64/smc-hil/<version>/<Model>/       <Model>.fmu, _in.csv, _ref.csv, _ref.opt
  DIR/fmus/3.0/cs/x86_64-linux/smc-hil/<version>/<Model>/  (the same for FMI 3.0)
  DIR/fmus/3.0/cs/x86_64-linux/smc-hil/<version>/SmcClosedLoop_cartesian/   the closed loop
      (plant + controller FMU) as one container FMU, _ref.csv, _ref.opt (no inputs, no _in.csv)
the reference results come from running each FMU with FMPy on the inputs of _in.csv; Windows
DLLs are added to the FMUs when x86_64-w64-mingw32-gcc is installed.
example:
  smc-hil export-fmus --out xc && python -m fmpy.cross_check.validate_vendor_repo xc
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="root of the cross-check tree (fmus/... below)")
    parser.add_argument("--config", default=str(DEFAULT_CONFIG), metavar="FILE",
                        help="experiment and input signals (default: hil_configs/export-fmus.toml)")


def run(args: argparse.Namespace) -> int:
    for folder in export_all(prepare_out_dir(args.out), args.config):
        print(folder)
    return 0

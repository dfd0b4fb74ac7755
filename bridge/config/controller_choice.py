"""Which controller a HIL run steps: the Python law of ``controller/`` or the C law of the
SmcController FMU (``[controller] fmu = ...`` of a HIL config).

    [controller]
    fmu = "SmcController"     # the FMU built from fmu_src/ (fmu_src.build.ensure_fmu)
    fmi_version = "3.0"       # of the built one (absent: 2.0)
    # fmu = "my/SmcController.fmu"   # or an SmcController .fmu, relative to the config file

Without the table the controller process runs ``bridge.config.scenario.make_controller``. With it
the process steps :class:`bridge.plant.fmu_controller.FmuController` (same interface, same
numbers: tests/system/test_controller_fmu.py), parameterized from the scenario; so the C law runs over
CAN against the plant, and a lockstep run equals ``simulate``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from bridge.config.scenario import make_controller
from bridge.plant.fmu_controller import FmuController
from smc_hil.config import Field, OptionalTable
from smc_hil.errors import ConfigError

BUILT = "SmcController"
SCHEMA = OptionalTable({
    "fmu": Field(str, doc=f"{BUILT!r}: the built controller FMU; else the path of an SmcController "
                          ".fmu (relative to the config file)"),
    "fmi_version": Field(str, choices=("2.0", "3.0"), optional=True,
                         doc="FMI version of the built controller FMU (absent: 2.0)"),
})


def resolve(cfg: dict, source: str) -> None:
    """Check ``cfg["controller"]`` (if any) and make its FMU path absolute (run.toml is read from
    the run folder); ConfigError naming ``controller.fmu`` when the file is not an SmcController
    FMU."""
    table = cfg.get("controller")
    if table is None or table["fmu"] == BUILT:
        return
    if "fmi_version" in table:
        raise ConfigError(source, "controller.fmi_version", "only for fmu = "
                          f"{BUILT!r} (an .fmu file states its own version)")
    path = Path(table["fmu"])
    if not path.is_absolute():
        path = Path(source).parent / path
    if not path.is_file():
        raise ConfigError(source, "controller.fmu", f"value {table['fmu']!r}: no such file",
                          f"{BUILT!r} or the path of an SmcController .fmu")
    from fmpy import read_model_description
    try:
        ident = read_model_description(str(path)).coSimulation.modelIdentifier
    except Exception as exc:  # not a zip, no modelDescription.xml, ...
        raise ConfigError(source, "controller.fmu", f"value {table['fmu']!r} is not a readable "
                          f"co-simulation FMU ({exc})") from None
    if ident != BUILT:
        raise ConfigError(source, "controller.fmu", f"value {table['fmu']!r} is the FMU "
                          f"{ident!r}", f"an {BUILT} FMU")
    table["fmu"] = str(path.resolve())


def make_run_controller(cfg: dict, scenario: Any):
    """The controller object of the run: an FmuController with ``[controller]``, else Python's.
    Close it with :func:`close_controller`."""
    table = cfg.get("controller")
    if table is None:
        return make_controller(scenario)
    if table["fmu"] == BUILT:
        return FmuController(scenario, None, table.get("fmi_version", "2.0"))
    from fmpy import read_model_description
    version = read_model_description(table["fmu"]).fmiVersion
    return FmuController(scenario, None, version, fmu_path=table["fmu"])


def close_controller(ctrl: Any) -> None:
    """Free an FMU controller (a Python one holds nothing)."""
    close = getattr(ctrl, "close", None)
    if close is not None:
        close()

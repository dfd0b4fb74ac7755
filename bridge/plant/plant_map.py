"""The plant FMU of a scenario, resolved in one place: the built-in model of its family
(``fmu_src.build.ensure_fmu``) or the co-simulation FMU its ``[plant_fmu]`` table names, with
the map of the controller's variable names onto the FMU's.

Every caller (``simulate``, the smc-dbc plant process, ``hil``, the sweep workers) opens its
plant with :func:`open_plant` and validates it with :func:`check_plant`, so a user's FMU runs
everywhere the built-in one does; the plant's outputs keep the controller's names (q1, q1_dot,
lambda, ...), so result.csv does too.

A map is checked against the FMU's modelDescription before anything runs: the file exists and
is an FMI 2.0/3.0 co-simulation FMU of the scenario's ``fmi_version``; each mapped variable
exists, has the causality of its role (input, output, parameter) and a Real/Float64 type; the
inputs' and outputs' units are the controller's (``bridge.core.channels``: u1, u2, lambda N; q1 m;
q1_dot m/s; ...), compared by name or, for another name, by its SI base units with factor 1
and offset 0. Any mistake is one :class:`ConfigError` naming the scenario file and the key.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

from bridge.core.channels import channel
from bridge.plant.fmu_plant import FmuPlant, check_initializes
from fmu_src.build import ensure_fmu
from fmu_src.describe import UNITS
from smc_hil.errors import ConfigError

#: The causality each part of a [plant_fmu] map needs of its FMU variables.
CAUSALITY = {"inputs": "input", "outputs": "output", "parameters": "parameter"}
REAL_TYPES = ("Real", "Float64")


@dataclass(frozen=True)
class PlantSpec:
    """What :class:`bridge.plant.fmu_plant.FmuPlant` needs: the FMU file, its FMI version, the
    parameters by FMU name and the name map (``None``: the built-in FMU, its own names)."""

    model: str
    fmi_version: str
    fmu_path: Path
    params: dict[str, float]
    names: dict[str, str | None] | None

    def open(self):
        """A new, not yet initialized FmuPlant of this spec."""
        return FmuPlant(self.model, self.fmi_version, self.params, self.fmu_path, self.names,
                        logging_on=self.names is not None)


def plant_spec(scenario, fmu_path: str | Path | None = None) -> PlantSpec:
    """The plant of ``scenario``; ``fmu_path`` replaces the file (a sweep worker's copy).

    Raises ConfigError (scenario file, key) for a [plant_fmu] map that does not fit its FMU.
    """
    version = scenario.run["fmi_version"]
    if scenario.plant_fmu is None:
        if fmu_path is None:
            fmu_path = ensure_fmu(scenario.model, version)
        return PlantSpec(scenario.model, version, Path(fmu_path), scenario.fmu_params(), None)
    path = Path(fmu_path) if fmu_path is not None else scenario.plant_fmu_file()
    names = check_map(scenario, path)
    return PlantSpec(scenario.model, version, path, scenario.fmu_params(), names)


def open_plant(scenario, fmu_path: str | Path | None = None):
    """A new, not yet initialized FmuPlant of ``scenario`` (a context manager)."""
    return plant_spec(scenario, fmu_path).open()


def check_plant(scenario, fmu_path: str | Path | None = None) -> None:
    """Check the map and the parameters (a throw-away instance is initialized with them: the
    FMU is the one authority on their ranges); raise ConfigError before anything is written."""
    key = "plant_fmu.parameters" if scenario.plant_fmu is not None else "plant"
    check_initializes(plant_spec(scenario, fmu_path).open(), scenario.source, key)


def fmu_key(scenario) -> str:
    """``"Model/fmi_version"``: names the FMU a run of ``scenario`` loads (sweep payloads)."""
    return f"{scenario.model}/{scenario.run['fmi_version']}"


def fmu_files(scenario, versions) -> dict[str, Path]:
    """:func:`fmu_key` -> .fmu file for each FMI version in ``versions`` (built-in FMUs are
    built if needed); a [plant_fmu] has one file, of its own version, and its map is checked."""
    if scenario.plant_fmu is not None:
        return {fmu_key(scenario): plant_spec(scenario).fmu_path}
    return {f"{scenario.model}/{v}": ensure_fmu(scenario.model, v) for v in sorted(versions)}


# ---------------------------------------------------------------------------------------------
# Checking a map against the model description


def check_map(scenario, path: Path) -> dict[str, str | None]:
    """The name map (controller name -> FMU variable, None: absent optional output) of the
    scenario's [plant_fmu] table, checked against the FMU at ``path``."""
    src, pf = scenario.source, scenario.plant_fmu
    md = read_description(path, src)
    if md.fmiVersion != scenario.run["fmi_version"]:
        raise ConfigError(src, "scenario.fmi_version", f"value {scenario.run['fmi_version']!r} "
                          f"does not match the plant FMU {path} (FMI {md.fmiVersion})",
                          md.fmiVersion)
    variables = {v.name: v for v in md.modelVariables}
    units = {u.name: u for u in md.unitDefinitions}
    optional = {n for n, f in scenario.schema["plant_fmu"]["outputs"].items() if f.optional}
    names: dict[str, str | None] = {}
    for part in ("inputs", "outputs"):
        for ctrl, fmu_name in pf[part].items():
            var = _variable(variables, fmu_name, part, f"plant_fmu.{part}.{ctrl}", src, path)
            _check_unit(var, ctrl, units, f"plant_fmu.{part}.{ctrl}", src)
            names[ctrl] = fmu_name
    names.update({n: None for n in sorted(optional - set(names))})
    for fmu_name in pf["parameters"]:
        _variable(variables, fmu_name, "parameters", f"plant_fmu.parameters.{fmu_name}", src, path)
    return names


def read_description(path: Path, source: str):
    """FMPy's model description of ``path`` (a .fmu or an unzipped FMU directory); a missing
    file, a file that is no FMU or a model-exchange-only FMU is a ConfigError at
    ``plant_fmu.path``."""
    from fmpy import read_model_description
    key = "plant_fmu.path"
    if not (path.is_file() or (path / "modelDescription.xml").is_file()):
        raise ConfigError(source, key, f"no such file {path}", "an FMI 2.0/3.0 co-simulation .fmu")
    try:
        md = read_model_description(str(path))
    except Exception as exc:   # FMPy raises plain Exception, zip and XML errors alike
        why = " ".join(str(exc).split()) or type(exc).__name__
        raise ConfigError(source, key, f"{path} is not a readable FMU: {why}") from None
    if md.coSimulation is None:
        raise ConfigError(source, key, f"{path} is an FMI {md.fmiVersion} model-exchange FMU "
                          "without co-simulation", "an FMI 2.0/3.0 co-simulation .fmu")
    return md


def _variable(variables: Mapping, name: str, part: str, key: str, source: str, path: Path):
    """The FMU variable ``name`` mapped at ``key``, with the causality and type of its role."""
    want = CAUSALITY[part]
    var = variables.get(name)
    if var is None:
        fitting = sorted(v.name for v in variables.values() if v.causality == want)
        raise ConfigError(source, key, f"{path.name} has no variable {name!r}",
                          f"its {want}s: {', '.join(fitting) or 'none'}")
    if var.causality != want:
        raise ConfigError(source, key, f"{path.name} variable {name!r} has causality "
                          f"{var.causality!r}", f"an FMU variable of causality {want!r}")
    if var.type not in REAL_TYPES:
        raise ConfigError(source, key, f"{path.name} variable {name!r} is {var.type}",
                          "a Real (FMI 2.0) or Float64 (FMI 3.0) variable")
    return var


def _check_unit(var, ctrl: str, units: Mapping, key: str, source: str) -> None:
    """The FMU variable's unit must be the controller's unit of ``ctrl`` (no conversion)."""
    expected = channel(ctrl).unit
    unit = var.unit or (var.declaredType.unit if var.declaredType is not None else None)
    if unit == expected or _same_si(units.get(unit), expected):
        return
    got = f"unit {unit!r}" if unit else "no unit"
    raise ConfigError(source, key, f"FMU variable {var.name!r} has {got}, {ctrl} is in "
                      f"{expected!r}", f"an FMU variable in {expected}")


def _same_si(unit, expected: str) -> bool:
    """True if the FMU's unit definition ``unit`` is exactly the SI unit ``expected``."""
    base = getattr(unit, "baseUnit", None)
    if base is None or expected not in UNITS:
        return False
    exponents = UNITS[expected][0]
    return (all(getattr(base, b, 0) == exponents.get(b, 0)
                for b in ("kg", "m", "s", "A", "K", "mol", "cd", "rad"))
            and getattr(base, "factor", 1.0) == 1.0 and getattr(base, "offset", 0.0) == 0.0)


def make_plant(scenario):
    """The plant FMU of ``scenario`` (built-in or its [plant_fmu]), initialized (a context
    manager)."""
    plant = open_plant(scenario)
    plant.initialize(0.0)
    return plant

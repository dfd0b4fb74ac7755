"""``smc-hil export-container``: the closed loop as one FMU -- FMPy's container FMU holding the
plant FMU and the controller FMU with their connections -- for single-FMU importers.

The container (``fmpy.container_fmu``: a prebuilt binary reading ``resources/container.json``)
is an FMI 3.0 co-simulation FMU whose fixed internal step is the control period. Each internal
step calls doStep on both nested FMUs, then copies outputs to inputs (a parallel, Jacobi-type
step); at the end of initialization it copies them once. It copies in the wiring's order,
measurements first, so the controller reads lambda (which depends directly on u2) before the
next command is set. The plant starts with u(0): the parameters ``plant.<u>_initial`` (start
value: the controller's initial command) set the plant's inputs when the container is
instantiated, before the plant's initial outputs are read. Its closed loop is therefore
``smc-hil simulate --coupling parallel`` (the default first exchange). Its variables:
``time`` (value reference 0, the binary's convention), every nested output as
``plant.<name>`` / ``controller.<name>``, every nested parameter as ``plant.<name>`` /
``controller.<name>`` with the scenario's value as start value (an importer may change them
before initialization) and ``plant.<u>_initial``.

Recording with ``fmpy.simulate_fmu(..., output_interval = control period)``: row k holds the
controller's command acting over [t_k, t_k+1) (computed from y(t_k-1)), the measurements as
the controller received them at t_k (``controller.q1``, ``controller.lambda``, ...: the
controller's inputs, exposed as outputs) and the plant's outputs read after the exchange at
t_k -- for those that depend directly on the inputs (lambda, friction, stuck) that is the
value under the new command, lambda(t_k+), while the controller got lambda(t_k-); the
controller's signals of row k are computed from y(t_k-1) (:func:`aligned` shifts them onto
simulate's rows and takes the measurements from the controller's side).

Conventions of FMPy 0.3.32's container this module follows: value reference 0 is ``time`` and
is not mapped; connection types are FMI 3 names (Float64); InitialUnknowns list the outputs;
the stray ``Container.zip`` that ``create_container_fmu`` zips into the FMU is left out.
"""

from __future__ import annotations

import argparse
import tempfile
import zipfile
from pathlib import Path

from bridge.config.scenario import add_scenario_arguments
from bridge.sim.ssp import CONTROLLER, PLANT, RECORDED, System, _scenario, system_of
from smc_hil.errors import UserError

CONTAINER_FMI = "3.0"   # FMI 2 containers turn a nested Discard into Error (FMPy 0.3.32)
TOKEN = "{5d1c3c1e-17a2-4b8e-9c61-0c0a17a1e5d1}"


def _float64(var):
    """The nested variable as the container's JSON names its type (FMI 3: Float64)."""
    import attrs
    return attrs.evolve(var, type="Float64") if var.type == "Real" else var


def configuration(system: System):
    """FMPy's container ``Configuration`` of ``system`` (nested FMUs, wiring, variables)."""
    from fmpy import read_model_description
    from fmpy.container_fmu.config import Component, Configuration, Connection
    from fmpy.model_description import CoSimulation, DefaultExperiment, ModelDescription, ModelVariable, Unknown
    comps, nested, units = {}, {}, {}
    for c in system.components:
        md = read_model_description(str(c.fmu), validate=False)
        comps[c.name] = Component(name=c.name, filename=c.fmu, modelDescription=md)
        nested[c.name] = {v.name: v for v in md.modelVariables}
        units.update({u.name: u for u in md.unitDefinitions})
    time = ModelVariable(name="time", type="Float64", causality="independent",
                         variability="continuous", description="simulation time")
    time.unit = "s"
    variables, mappings = [time], {}
    for c in system.components:
        for v in nested[c.name].values():
            if v.causality not in ("output", "parameter"):
                continue
            own = ModelVariable(name=f"{c.name}.{v.name}", type="Float64", causality=v.causality,
                                variability=v.variability, description=v.description)
            own.unit, own.min, own.max, own.initial = v.unit, v.min, v.max, v.initial
            if v.causality == "parameter":
                own.start = repr(float(c.parameters.get(v.name, float(v.start))))
            variables.append(own)
            mappings[own] = [(comps[c.name], _float64(v))]
    for a, ac, b, bc in system.wires:   # what the controller received (lambda: before u_k is set)
        if b == CONTROLLER:
            v = nested[b][bc]
            own = ModelVariable(name=f"{b}.{bc}", type="Float64", causality="output",
                                variability="continuous", description=f"{bc} as the controller "
                                "received it at the last exchange (its input)")
            own.unit, own.initial = v.unit, "calculated"
            variables.append(own)
            mappings[own] = [(comps[b], _float64(v))]
    for name, value in system.initial_command.items():   # the plant's u before the first exchange
        v = nested[PLANT][name]
        own = ModelVariable(name=f"{PLANT}.{name}_initial", type="Float64", causality="parameter",
                            variability="fixed", description=f"{name} the plant holds before "
                            "the first exchange (the controller's initial command)")
        own.unit, own.min, own.max, own.initial, own.start = v.unit, v.min, v.max, "exact", repr(value)
        variables.append(own)
        mappings[own] = [(comps[PLANT], _float64(v))]
    md = ModelDescription(
        fmiVersion=CONTAINER_FMI, modelName=f"SmcClosedLoop_{system.name}",
        instantiationToken=TOKEN, generationTool="smc-hil export-container",
        description=f"closed loop of scenario {system.name}: plant and controller FMU, "
        "parallel (Jacobi) step of one control period",
        coSimulation=CoSimulation(modelIdentifier="container_fmu",
                                  fixedInternalStepSize=system.step_s,
                                  canHandleVariableCommunicationStepSize=True),
        modelVariables=variables, unitDefinitions=list(units.values()))
    md.defaultExperiment = DefaultExperiment(startTime=repr(system.start_s),
                                             stopTime=repr(system.stop_s),
                                             stepSize=repr(system.step_s))
    for v in variables:
        if v.causality == "output":
            md.outputs.append(Unknown(variable=v))
            md.initialUnknowns.append(Unknown(variable=v))
    connections = [Connection(comps[a], [_float64(nested[a][ac])], comps[b], [_float64(nested[b][bc])])
                   for a, ac, b, bc in system.wires]
    return Configuration(parallelDoStep=False, modelDescription=md,
                         components=list(comps.values()), connections=connections,
                         variableMappings=mappings)


def write_container(system: System, out: str | Path) -> Path:
    """Write the container FMU of ``system`` to ``out``; return its path."""
    from fmpy.container_fmu.cli import create_container_fmu
    out = Path(out)
    with tempfile.TemporaryDirectory(prefix="smc_container_") as tmp:
        build = Path(tmp) / "fmu"
        build.mkdir()                 # create_container_fmu removes and recreates it
        raw = Path(tmp) / "raw.fmu"
        create_container_fmu(configuration(system), build, raw)
        with zipfile.ZipFile(raw) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
            for item in src.infolist():
                if item.filename != "Container.zip":
                    dst.writestr(item, src.read(item.filename))
    return out


def run_fmpy(path: str | Path, system: System) -> dict:
    """Run the container with ``fmpy.simulate_fmu`` over the system's experiment; rows k =
    0..n at t_k (the module text says what each holds)."""
    import numpy as np
    from fmpy import simulate_fmu
    outputs = [f"{c.name}.{n}" for c in system.components for n in _outputs(system, c.name)]
    outputs += [f"{b}.{bc}" for a, ac, b, bc in system.wires if b == CONTROLLER]
    result = simulate_fmu(str(path), start_time=system.start_s, stop_time=system.stop_s,
                          output_interval=system.step_s, output=outputs)
    rows = {name: np.asarray(result[name], dtype=float) for name in result.dtype.names}
    return rows


def _outputs(system: System, element: str) -> list[str]:
    wired = [ac for a, ac, b, bc in system.wires if a == element]
    return list(dict.fromkeys(wired + list(system.recorded.get(element, ()))))


def aligned(rows: dict, family: str) -> dict:
    """Container rows in simulate's layout (rows k = 0..n): outputs and commands as they are,
    the controller's signals shifted back by one row (the last NaN)."""
    import numpy as np
    out = {"time": rows["time"]}
    signals = RECORDED[family][CONTROLLER]
    measured = [k for k in rows if k.startswith(f"{CONTROLLER}.")]
    for key, values in rows.items():
        element, _, con = key.partition(".")
        if not con or (element == PLANT and f"{CONTROLLER}.{con}" in measured):
            continue   # a measured output: the controller's view (module text)
        out[con] = np.append(values[1:], np.nan) if element == CONTROLLER and con in signals else values
    return out


# ---------------------------------------------------------------------------------------------
# Command line


EPILOG = """\
writes FILE.fmu: one FMI 3.0 co-simulation FMU (FMPy's container FMU) holding the plant FMU
and the controller FMU (FMI 3.0 inside by default, --fmi 2.0 for FMI 2 ones), wired as in
`smc-hil export-ssp`; its fixed internal step is the control period and each step is parallel
(both FMUs step, then exchange): the closed loop equals `smc-hil simulate --coupling parallel`.
Its outputs are plant.<output> and controller.<output>, its parameters plant.<name> and
controller.<name> with the scenario's values as start values.
  smc-hil export-container --scenario cartesian --rate 1000 --out cartesian.fmu
  fmpy simulate cartesian.fmu --output-interval 1e-3 --output-variables plant.q1 plant.lambda \\
      controller.u1 controller.u2
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    add_scenario_arguments(parser)
    parser.add_argument("--fmi", default="3.0", choices=("2.0", "3.0"),
                        help="FMI version of the nested FMUs (the container is FMI 3.0)")
    parser.add_argument("--rate", metavar="HZ", help="control rate = the container's fixed step 1/HZ")
    parser.add_argument("--duration", metavar="S", help="DefaultExperiment stopTime [s]")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value (repeatable)")
    parser.add_argument("--out", required=True, metavar="FILE.fmu", help="the FMU to write")


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".fmu":
        raise UserError(f"--out: {args.out!r} does not end in .fmu (allowed: FILE.fmu)")
    scenario, kind = _scenario(args)
    system = system_of(scenario, kind, args.fmi)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_container(system, out)
    print(f"wrote {out} ({scenario.name}, {kind}, container FMI {CONTAINER_FMI} with FMI "
          f"{args.fmi} FMUs, fixed step {system.step_s:g} s)")
    return 0


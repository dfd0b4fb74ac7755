"""``smc-hil export-ssp``: the closed loop -- plant FMU and controller FMU -- as an SSP 1.0 archive.

SSP (System Structure and Parameterization, Modelica Association) is the standard for
connected FMUs with parameter sets. The archive written here::

    SystemStructure.ssd                       components, connectors, connections, experiment
    resources/<Plant>.fmu                     the plant FMU (FMI 2.0 by default: libcosim)
    resources/SmcController.fmu               the controller FMU (the scenario's law in C)
    resources/<scenario>.<Plant>.ssv          the scenario's plant parameters
    resources/<scenario>.SmcController.ssv    the scenario's controller parameters

Each component binds its own parameter set (names relative to the component, as libcosim
reads them). The DefaultExperiment carries start and stop time and, as an OSP annotation, the
fixed communication step (SSP 1.0 has no element for it; libcosim reads this one). The XML uses the
literal ``ssd:``/``ssc:``/``ssv:`` prefixes
(libcosim's parser looks elements up by prefixed name) and is validated against the SSP 1.0
schemas FMPy ships (``fmpy/ssp/schema``) before it is written.

Masters (both parallel, Jacobi-type: every FMU steps from the values of the last exchange):
libcosim (``run_libcosim``: ``CosimExecution.from_ssp_file``) passes the FMUs' initial
outputs at initialization, so its closed loop is ``simulate --coupling parallel``. FMPy's
``simulate_ssp`` (``run_fmpy``) starts every connected input at 0.0, does not apply the SSD's
parameter bindings (the sets are handed to it as ``parameter_set``) and stamps each row at the
start of its step: its loop is ``simulate --coupling parallel --first-exchange zero``.
:func:`aligned` maps both onto simulate's rows.

:func:`check_ssp` / :func:`check_ssv` are the project's reader: schema, wiring (every
connection from an output to an input of the same type and unit, every controller and plant
input driven exactly once), parameter sets (file present, every name a parameter of its FMU,
every parameter given, finite and within the FMU's declared min/max). Each mistake is one
:class:`~smc_hil.errors.ConfigError` naming the file, the element and what is allowed
(``smc-hil check-config X.ssp`` and ``X.ssv`` use them).
"""

from __future__ import annotations

import argparse
import math
import tempfile
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

from bridge.config.scenario import CONTROLLER_KINDS, add_scenario_arguments, load_scenario, make_controller
from fmu_src import controller_params
from fmu_src.build import ensure_fmu
from fmu_src.controller_map import controller_wiring
from fmu_src.variables import ALL_MODELS, CONTROLLER_ENUMS
from smc_hil.errors import ConfigError, UserError

NS = {"ssd": "http://ssp-standard.org/SSP1/SystemStructureDescription",
      "ssc": "http://ssp-standard.org/SSP1/SystemStructureCommon",
      "ssv": "http://ssp-standard.org/SSP1/SystemStructureParameterValues"}
SSD_FILE = "SystemStructure.ssd"
SSD_XSD, SSV_XSD = "SystemStructureDescription.xsd", "SystemStructureParameterValues.xsd"
OSP_NS = "http://opensimulationplatform.com/SSP/OSPAnnotations"
PLANT, CONTROLLER = "plant", "controller"
CONTROLLER_MODEL = "SmcController"
#: Parameters a parameter set may leave at the FMU's default (a guard, not a model value).
OPTIONAL_PARAMETERS = frozenset({"max_internal_steps"})
REAL_TYPES = ("Real", "Float64")

#: Outputs declared as connectors besides the wired ones (FMPy records connectors only).
RECORDED: dict[str, dict[str, tuple[str, ...]]] = {
    "robot": {PLANT: ("friction", "stuck"), CONTROLLER: ("s1", "s2", "q1_ref", "lambda_ref")},
    "drive": {PLANT: ("friction", "stuck"), CONTROLLER: ("s", "x1_ref")},
}
#: Shipped scenario per family whose controller parameters name the ones a set must give.
_FAMILY_SCENARIO = {"robot": "cartesian", "drive": "friction-1dof"}
#: Controller parameters a set may leave out: references of the kinds a scenario does not use.
_OPTIONAL_CONTROLLER = frozenset({"q_f", "w", "q_0", "amplitude", "frequency", "lambda_end",
                                  "t_change", "rate"})


def wiring(family: str) -> tuple[tuple[str, str, str, str], ...]:
    """Connections of a family: (start element, connector, end element, connector).

    From the controller FMU's own table (``fmu_src.controller_map.controller_wiring``): its
    commands drive the plant's inputs of the same name, the plant's outputs its measurement
    inputs, and a measured command (the adaptive law's u2) comes from the controller's own
    output (the plant FMU has no output of what it applied). Measurements come first: a
    master that copies in list order (FMPy's container FMU) then reads lambda, which depends
    on u2 directly, before it sets the next command -- lambda(t_k) under the command that
    acted over [t_k-1, t_k), as simulate measures it.
    """
    meas, commands, _ = controller_wiring(family)
    source_of = {cmd: out for out, cmd in commands.items()}
    wires = [(PLANT, m, CONTROLLER, fmu_in) for m, fmu_in in meas.items() if m not in source_of]
    wires += [(CONTROLLER, out, PLANT, cmd) for out, cmd in commands.items()]
    wires += [(CONTROLLER, source_of[m], CONTROLLER, fmu_in) for m, fmu_in in meas.items()
              if m in source_of]
    return tuple(wires)


@dataclass(frozen=True)
class Component:
    """One FMU of the system: its element name, the .fmu file and its parameters by name."""

    name: str
    fmu: Path
    parameters: dict[str, float]

    @property
    def model(self) -> str:
        """The FMU's model identifier (its file stem without the ``_fmiN`` suffix)."""
        return self.fmu.stem.split("_fmi")[0]


@dataclass(frozen=True)
class System:
    """What an archive holds: the scenario's name and family, the components, the wiring and
    the experiment (start, stop, communication step [s])."""

    name: str
    family: str
    components: tuple[Component, ...]
    wires: tuple[tuple[str, str, str, str], ...]
    start_s: float
    stop_s: float
    step_s: float
    recorded: dict[str, tuple[str, ...]] = field(default_factory=dict)
    initial_command: dict[str, float] = field(default_factory=dict)   # u(0) [N], plant names

    def component(self, name: str) -> Component:
        return next(c for c in self.components if c.name == name)

    @property
    def steps(self) -> int:
        return int(round((self.stop_s - self.start_s) / self.step_s))


# ---------------------------------------------------------------------------------------------
# From a scenario


def system_of(scenario, kind: str | None = None, fmi_version: str = "2.0") -> System:
    """The closed loop of ``scenario`` with the controller ``kind`` as a :class:`System`."""
    if scenario.plant_fmu is not None:
        raise UserError(f"{scenario.source}: [plant_fmu]: export-ssp packs the built-in plant "
                        "FMUs only (allowed: a scenario with a [plant] table)")
    kind = kind or scenario.run["controller"]
    plant = Component(PLANT, ensure_fmu(scenario.model, fmi_version), scenario.fmu_params())
    ctl = Component(CONTROLLER, ensure_fmu(CONTROLLER_MODEL, fmi_version),
                    controller_parameters(scenario, kind))
    rate = scenario.run["rate_hz"]
    u0 = make_controller(scenario, kind).initial_command()
    return System(scenario.name, scenario.family, (plant, ctl), wiring(scenario.family),
                  0.0, scenario.run["duration_s"], 1.0 / rate, RECORDED[scenario.family], u0)


def controller_parameters(scenario, kind: str) -> dict[str, float]:
    """The controller FMU's parameters for ``scenario`` and ``kind`` (the controller FMU's own
    mapping, one place: ``fmu_src.controller_map``)."""
    return dict(controller_params(scenario, kind))


# ---------------------------------------------------------------------------------------------
# Writing


def _md(fmu: Path):
    from fmpy import read_model_description
    return read_model_description(str(fmu), validate=False)


def _units_element(parent, tag: str, md, used: set[str]):
    """``<tag>`` (ssd:Units / ssv:Units) with the FMU's definitions of the units in ``used``."""
    from lxml import etree
    defs = [u for u in md.unitDefinitions if u.name in used and u.baseUnit is not None]
    if not defs:
        return None
    units = etree.SubElement(parent, tag)
    for u in defs:
        el = etree.SubElement(units, f"{{{NS['ssc']}}}Unit", name=u.name)
        base = etree.SubElement(el, f"{{{NS['ssc']}}}BaseUnit")
        for exp in ("kg", "m", "s", "A", "K", "mol", "cd", "rad"):
            if getattr(u.baseUnit, exp, 0):
                base.set(exp, str(getattr(u.baseUnit, exp)))
        for attr in ("factor", "offset"):
            value = getattr(u.baseUnit, attr, None)
            if value not in (None, 0.0) and not (attr == "factor" and value == 1.0):
                base.set(attr, repr(float(value)))
    return units


def ssv_xml(name: str, component: Component, md) -> bytes:
    """The parameter set of one component: ``ssv:ParameterSet`` named after the scenario."""
    from lxml import etree
    variables = {v.name: v for v in md.modelVariables}
    root = etree.Element(f"{{{NS['ssv']}}}ParameterSet", nsmap=NS, version="1.0", name=name,
                         generationTool="smc-hil export-ssp")
    params = etree.SubElement(root, f"{{{NS['ssv']}}}Parameters")
    used = set()
    for pname, value in component.parameters.items():
        p = etree.SubElement(params, f"{{{NS['ssv']}}}Parameter", name=pname)
        real = etree.SubElement(p, f"{{{NS['ssv']}}}Real", value=repr(float(value)))
        unit = getattr(variables.get(pname), "unit", None)
        if unit and any(u.name == unit and u.baseUnit is not None for u in md.unitDefinitions):
            real.set("unit", unit)
            used.add(unit)
    _units_element(root, f"{{{NS['ssv']}}}Units", md, used)
    return _serialize(root, SSV_XSD, f"{name}.{component.model}.ssv")


def ssv_name(system: System, component: Component) -> str:
    return f"resources/{system.name}.{component.model}.ssv"


def ssd_xml(system: System) -> bytes:
    """SystemStructure.ssd of ``system`` (validated against the SSP 1.0 schema)."""
    from lxml import etree
    q = lambda ns, tag: f"{{{NS[ns]}}}{tag}"  # noqa: E731 -- a qualified tag
    root = etree.Element(q("ssd", "SystemStructureDescription"), nsmap={**NS, "osp": OSP_NS},
                         version="1.0", name=f"smc-hil {system.name}",
                         generationTool="smc-hil export-ssp")
    sys_el = etree.SubElement(root, q("ssd", "System"), name=system.name,
                              description=f"closed loop of scenario {system.name}")
    elements = etree.SubElement(sys_el, q("ssd", "Elements"))
    used_units: dict[str, tuple] = {}
    for comp in system.components:
        md = _md(comp.fmu)
        variables = {v.name: v for v in md.modelVariables}
        el = etree.SubElement(elements, q("ssd", "Component"), name=comp.name,
                              type="application/x-fmu-sharedlibrary",
                              source=f"resources/{comp.fmu.name}", implementation="CoSimulation")
        conns = etree.SubElement(el, q("ssd", "Connectors"))
        for cname in _connectors(system, comp.name):
            var = variables[cname]
            c = etree.SubElement(conns, q("ssd", "Connector"), name=cname, kind=var.causality)
            real = etree.SubElement(c, q("ssc", "Real"))
            if var.unit:
                real.set("unit", var.unit)
                used_units[var.unit] = md
        binds = etree.SubElement(el, q("ssd", "ParameterBindings"))
        etree.SubElement(binds, q("ssd", "ParameterBinding"), source=ssv_name(system, comp))
    connections = etree.SubElement(sys_el, q("ssd", "Connections"))
    for a, ac, b, bc in system.wires:
        etree.SubElement(connections, q("ssd", "Connection"), startElement=a, startConnector=ac,
                         endElement=b, endConnector=bc)
    units = etree.SubElement(root, q("ssd", "Units"))
    for unit, md in used_units.items():
        u = _units_element(etree.Element("tmp"), q("ssd", "Units"), md, {unit})
        if u is not None:
            units.extend(list(u))
    if not len(units):
        root.remove(units)
    exp = etree.SubElement(root, q("ssd", "DefaultExperiment"), startTime=repr(system.start_s),
                           stopTime=repr(system.stop_s))
    ann = etree.SubElement(etree.SubElement(exp, q("ssd", "Annotations")), q("ssc", "Annotation"),
                           type="com.opensimulationplatform")
    algo = etree.SubElement(ann, f"{{{OSP_NS}}}Algorithm")
    etree.SubElement(algo, f"{{{OSP_NS}}}FixedStepAlgorithm", baseStepSize=repr(system.step_s))
    return _serialize(root, SSD_XSD, SSD_FILE)


def _connectors(system: System, element: str) -> list[str]:
    """The connectors of ``element``: wired ones in wiring order, then the recorded ones."""
    names = [c for a, ac, b, bc in system.wires for e, c in ((a, ac), (b, bc)) if e == element]
    names += list(system.recorded.get(element, ()))
    return list(dict.fromkeys(names))


def _serialize(root, xsd: str, name: str) -> bytes:
    from lxml import etree
    data = etree.tostring(root, xml_declaration=True, encoding="UTF-8", pretty_print=True)
    validate_xml(data, xsd, name)
    return data


def write_ssp(system: System, out: str | Path) -> Path:
    """Write ``system`` as an SSP archive ``out``; return its path."""
    out = Path(out)
    entries = {SSD_FILE: ssd_xml(system)}
    for comp in system.components:
        entries[ssv_name(system, comp)] = ssv_xml(system.name, comp, _md(comp.fmu))
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for name, data in entries.items():
            zf.writestr(name, data)
        for comp in system.components:
            zf.write(comp.fmu, f"resources/{comp.fmu.name}")
    return out


# ---------------------------------------------------------------------------------------------
# Reading and checking


def _schema(xsd: str):
    import fmpy.ssp
    from lxml import etree
    return etree.XMLSchema(file=str(Path(fmpy.ssp.__file__).parent / "schema" / xsd))


def validate_xml(data: bytes, xsd: str, source: str):
    """Parse ``data`` and validate it against the SSP schema ``xsd``; return the root element.

    Raises ConfigError (source, line and element, the schema's message) on the first problem.
    """
    from lxml import etree
    try:
        root = etree.fromstring(data)
    except etree.XMLSyntaxError as exc:
        raise ConfigError(source, f"line {exc.lineno}", f"not well-formed XML: {exc.msg}",
                          "an SSP 1.0 XML file") from None
    schema = _schema(xsd)
    if not schema.validate(root):
        err = schema.error_log[0]
        raise ConfigError(source, f"line {err.line}", err.message.replace("{" + NS["ssd"] + "}", "ssd:")
                          .replace("{" + NS["ssc"] + "}", "ssc:").replace("{" + NS["ssv"] + "}", "ssv:"),
                          f"what {xsd} (SSP 1.0) allows")
    return root


@dataclass(frozen=True)
class Checked:
    """A checked archive: the components (name -> (fmu entry, model description, parameters)),
    the wiring and the experiment, as read from the files."""

    path: Path
    components: dict[str, tuple[str, object, dict[str, float]]]
    wires: tuple[tuple[str, str, str, str], ...]
    connectors: dict[str, dict[str, str]]        # element -> connector -> kind
    start_s: float
    stop_s: float
    step_s: float


def check_ssp(path: str | Path) -> Checked:
    """Read and check an .ssp archive (module text); raise ConfigError on the first mistake."""
    path = Path(path)
    src = str(path)
    if not zipfile.is_zipfile(path):
        raise ConfigError(src, "archive", "not a zip archive", "an SSP archive (.ssp, a zip file)")
    with zipfile.ZipFile(path) as zf, tempfile.TemporaryDirectory(prefix="smc_ssp_") as tmp:
        names = set(zf.namelist())
        if SSD_FILE not in names:
            raise ConfigError(src, SSD_FILE, "missing", "an SSP with SystemStructure.ssd at its root")
        ssd_src = f"{src}!{SSD_FILE}"
        root = validate_xml(zf.read(SSD_FILE), SSD_XSD, ssd_src)
        components, connectors = {}, {}
        for el in root.findall("ssd:System/ssd:Elements/ssd:Component", NS):
            name, source = el.get("name"), el.get("source")
            where = f"ssd:Component {name!r}"
            if source not in names:
                raise ConfigError(ssd_src, f"{where} source", f"{source!r} is not in the archive",
                                  ", ".join(sorted(n for n in names if n.endswith('.fmu'))))
            fmu = Path(tmp) / Path(source).name
            fmu.write_bytes(zf.read(source))
            md = _fmu_description(fmu, ssd_src, where)
            connectors[name] = _check_connectors(el, md, ssd_src, where)
            params = {}
            for b in el.findall("ssd:ParameterBindings/ssd:ParameterBinding", NS):
                ssv = b.get("source")
                if ssv is None or ssv not in names:
                    raise ConfigError(ssd_src, f"{where} ssd:ParameterBinding source",
                                      f"{ssv!r} is not in the archive",
                                      ", ".join(sorted(n for n in names if n.endswith('.ssv'))))
                params.update(read_ssv(zf.read(ssv), f"{src}!{ssv}", md))
            components[name] = (source, md, params)
        for name, (_, md, params) in components.items():
            _check_complete(params, md, f"{src}!ssd:Component {name!r}")
        wires = _check_wiring(root, connectors, components, ssd_src)
        start, stop, step = _experiment(root, ssd_src)
    return Checked(path, components, wires, connectors, start, stop, step)


def _fmu_description(fmu: Path, source: str, where: str):
    from fmpy import read_model_description
    try:
        md = read_model_description(str(fmu), validate=False)
    except Exception as exc:  # noqa: BLE001 -- any unreadable FMU is the user's file
        raise ConfigError(source, f"{where} source", f"not a readable FMU ({exc})",
                          "an FMI 2.0/3.0 co-simulation FMU") from None
    if md.coSimulation is None:
        raise ConfigError(source, f"{where} source", "the FMU has no co-simulation interface",
                          "an FMI 2.0/3.0 co-simulation FMU")
    return md


def _check_connectors(el, md, source: str, where: str) -> dict[str, str]:
    variables = {v.name: v for v in md.modelVariables}
    out = {}
    for c in el.findall("ssd:Connectors/ssd:Connector", NS):
        name, kind = c.get("name"), c.get("kind")
        var = variables.get(name)
        key = f"{where} ssd:Connector {name!r}"
        if var is None:
            raise ConfigError(source, key, f"no such variable in {md.modelName}", ", ".join(
                v.name for v in md.modelVariables if v.causality in ("input", "output")))
        if var.causality != kind:
            raise ConfigError(source, key, f"kind {kind!r}, but the FMU's variable is {var.causality!r}",
                              var.causality)
        if var.type not in REAL_TYPES or c.find("ssc:Real", NS) is None:
            raise ConfigError(source, key, f"type {var.type}", "Real connectors of Real variables")
        out[name] = kind
    return out


def read_ssv(data: bytes, source: str, md=None) -> dict[str, float]:
    """Parameters of an .ssv file (name -> value); with ``md`` (an FMU's model description)
    each is checked: a parameter of that FMU, a finite Real within its declared min/max."""
    root = validate_xml(data, SSV_XSD, source)
    variables = {v.name: v for v in md.modelVariables} if md is not None else None
    out = {}
    for p in root.findall("ssv:Parameters/ssv:Parameter", NS):
        name = p.get("name")
        key = f"ssv:Parameter {name!r}"
        real = p.find("ssv:Real", NS)
        if real is None:
            raise ConfigError(source, key, "not a Real parameter", "ssv:Real values")
        value = float(real.get("value"))
        if not math.isfinite(value):
            raise ConfigError(source, key, f"value {real.get('value')} is not finite", "a finite number")
        if variables is not None:
            _check_parameter(name, value, variables, md, source, key)
        out[name] = value
    return out


def _check_parameter(name, value, variables, md, source, key) -> None:
    var = variables.get(name)
    if var is None or var.causality != "parameter":
        names = [v.name for v in md.modelVariables if v.causality == "parameter"]
        raise ConfigError(source, key, f"not a parameter of {md.modelName}", ", ".join(names))
    lo = float(var.min) if var.min is not None else -math.inf
    hi = float(var.max) if var.max is not None else math.inf
    if not lo <= value <= hi:
        unit = f" {var.unit}" if var.unit else ""
        raise ConfigError(source, key, f"value {value!r} is out of range",
                          f"{lo:g} <= {name} <= {hi:g}{unit}")


def _check_complete(params: dict, md, where: str) -> None:
    """Every parameter the model reads is given: the plant's all (but max_internal_steps), the
    controller's those its family and kind read (as the project's own mapping writes them)."""
    need = required_parameters(md, params)
    for name in need:
        if name not in params:
            raise ConfigError(where, f"ssv:Parameter {name!r}", "missing from the component's "
                              "parameter sets", f"sets giving every one of {', '.join(need)}")


def _controller_family(params: dict) -> str:
    by_value = {v: k for k, v in CONTROLLER_ENUMS["family"].items()}
    return by_value.get(params.get("family"), "robot")


def required_parameters(md, params: dict) -> list[str]:
    """The parameters a set for ``md`` must give (``params``: the set, for the controller's
    family and kind)."""
    if md.coSimulation.modelIdentifier != CONTROLLER_MODEL:
        return [v.name for v in md.modelVariables
                if v.causality == "parameter" and v.name not in OPTIONAL_PARAMETERS]
    kinds = {v: k for k, v in CONTROLLER_ENUMS["controller_kind"].items()}
    family = _controller_family(params)
    base = controller_params(load_scenario(_FAMILY_SCENARIO[family]),
                             kinds.get(params.get("controller_kind"), "suboptimal"))
    return [n for n in base if n not in _OPTIONAL_CONTROLLER]


def _check_wiring(root, connectors, components, source: str):
    wires, driven = [], {}
    for i, c in enumerate(root.findall("ssd:System/ssd:Connections/ssd:Connection", NS), 1):
        a, ac, b, bc = (c.get(k) for k in ("startElement", "startConnector", "endElement", "endConnector"))
        key = f"ssd:Connection {i} ({a}.{ac} -> {b}.{bc})"
        for el, con, role, need in ((a, ac, "start", "output"), (b, bc, "end", "input")):
            if el not in connectors:
                raise ConfigError(source, key, f"{role}Element {el!r} is not a component",
                                  ", ".join(connectors))
            kind = connectors[el].get(con)
            if kind != need:
                allowed = ", ".join(n for n, k in connectors[el].items() if k == need)
                raise ConfigError(source, key, f"{role}Connector {con!r} of {el!r} is "
                                  f"{'not a connector' if kind is None else 'an ' + kind}",
                                  f"an {need} of {el}: {allowed}")
        units = [_unit(components, el, con) for el, con in ((a, ac), (b, bc))]
        if units[0] != units[1]:
            raise ConfigError(source, key, f"unit {units[0]!r} drives unit {units[1]!r}", "equal units")
        if (b, bc) in driven:
            raise ConfigError(source, key, f"{b}.{bc} is already driven by connection {driven[(b, bc)]}",
                              "one connection per input")
        driven[(b, bc)] = i
        wires.append((a, ac, b, bc))
    for name, (_, md, params) in components.items():
        for v in md.modelVariables:
            if v.name in _required_inputs(md, params) and (name, v.name) not in driven:
                raise ConfigError(source, f"ssd:Component {name!r} input {v.name!r}", "not connected "
                                  "(a master would hold its start value for ever)",
                                  "one ssd:Connection ending at every input")
    return tuple(wires)


def _required_inputs(md, params: dict) -> tuple[str, ...]:
    """Inputs that must be driven: the plant's all, the controller's those of its family."""
    if md.coSimulation.modelIdentifier != CONTROLLER_MODEL:
        return tuple(v.name for v in md.modelVariables if v.causality == "input")
    return tuple(controller_wiring(_controller_family(params))[0].values())


def _unit(components, element: str, connector: str) -> str | None:
    md = components[element][1]
    return next(v.unit for v in md.modelVariables if v.name == connector)


def _experiment(root, source: str) -> tuple[float, float, float]:
    exp = root.find("ssd:DefaultExperiment", NS)
    if exp is None or exp.get("stopTime") is None:
        raise ConfigError(source, "ssd:DefaultExperiment", "missing or without stopTime",
                          "startTime and stopTime [s]")
    start, stop = float(exp.get("startTime", "0")), float(exp.get("stopTime"))
    if not stop > start:
        raise ConfigError(source, "ssd:DefaultExperiment stopTime", f"value {stop!r} is not after "
                          f"startTime {start!r}", f"> {start!r}")
    algo = exp.find("ssd:Annotations/ssc:Annotation/osp:Algorithm/osp:FixedStepAlgorithm",
                    {**NS, "osp": OSP_NS})
    if algo is None or algo.get("baseStepSize") is None:
        raise ConfigError(source, "ssd:DefaultExperiment", "no fixed communication step",
                          "an ssc:Annotation type=\"com.opensimulationplatform\" with "
                          "osp:Algorithm/osp:FixedStepAlgorithm baseStepSize [s]")
    step = float(algo.get("baseStepSize"))
    if not (math.isfinite(step) and 0.0 < step <= stop - start):
        raise ConfigError(source, "osp:FixedStepAlgorithm baseStepSize", f"value {step!r} is "
                          "out of range", f"0 < baseStepSize <= stopTime - startTime = {stop - start!r}")
    return start, stop, step


def check_ssv_file(path: str | Path) -> dict[str, float]:
    """Check a parameter set on its own: schema, and, when its name is ``<scenario>.<Model>.ssv``
    of a model this project builds, each value against that FMU's declared ranges."""
    path = Path(path)
    model = path.stem.rpartition(".")[2]
    md = None
    if model in ALL_MODELS:
        md = _md(ensure_fmu(model, "2.0"))
    return read_ssv(path.read_bytes(), str(path), md)


# ---------------------------------------------------------------------------------------------
# Running (the masters) and aligning to simulate's rows


def run_libcosim(path: str | Path, names: dict[str, tuple[str, ...]] | None = None) -> dict:
    """Run the archive in libcosim (``CosimExecution.from_ssp_file``) over its experiment.

    Returns ``{"element.connector": array}`` of the values after each step j = 0..n-1 (plant
    outputs at t_j+1, controller outputs computed from y(t_j)) and ``"time"`` = t_j+1.
    """
    import numpy as np
    from libcosimpy.CosimExecution import CosimExecution
    from libcosimpy.CosimLogging import CosimLogLevel, log_output_level
    from libcosimpy.CosimObserver import CosimObserver
    checked = check_ssp(path)
    log_output_level(CosimLogLevel.WARNING)
    step_ns = round(checked.step_s * 1e9)
    ex = CosimExecution.from_ssp_file(str(Path(path).resolve()), step_ns)
    observer = CosimObserver.create_last_value()
    assert ex.add_observer(observer)
    wanted = names or {e: tuple(c) for e, c in checked.connectors.items()}
    refs = {}
    for el, cons in wanted.items():
        index = ex.slave_index_from_instance_name(el)
        by_name = {v.name.decode(): v.reference for v in ex.slave_variables(index)}
        refs[el] = (index, [by_name[c] for c in cons])
    n = int(round((checked.stop_s - checked.start_s) / checked.step_s))
    rows = {f"{el}.{c}": np.empty(n) for el, cons in wanted.items() for c in cons}
    for j in range(n):
        if not ex.step(1):
            raise RuntimeError(f"libcosim: step {j} failed")
        for el, (index, vrs) in refs.items():
            for c, value in zip(wanted[el], observer.last_real_values(index, vrs)):
                rows[f"{el}.{c}"][j] = value
    rows["time"] = checked.start_s + checked.step_s * np.arange(1, n + 1)
    return rows


def run_fmpy(path: str | Path) -> dict:
    """Run the archive in FMPy's ``simulate_ssp`` over its experiment, the parameter sets of
    its components handed over as ``parameter_set`` (FMPy does not apply SSD bindings).

    Returns the same layout as :func:`run_libcosim`: values after step j, ``"time"`` = t_j+1
    (FMPy stamps each row with t_j).
    """
    import numpy as np
    from fmpy.ssp.simulation import simulate_ssp
    from fmpy.ssp.ssd import Parameter, ParameterSet
    checked = check_ssp(path)
    pset = ParameterSet(name="smc-hil", parameters=[
        Parameter(name=f"{el}.{p}", type="Real", value=repr(v))
        for el, (_, _, params) in checked.components.items() for p, v in params.items()])
    result = simulate_ssp(str(path), start_time=checked.start_s, stop_time=checked.stop_s,
                          step_size=checked.step_s, parameter_set=pset)
    n = int(round((checked.stop_s - checked.start_s) / checked.step_s))
    rows = {name: np.asarray(result[name][:n], dtype=float) for name in result.dtype.names
            if name != "time"}
    rows["time"] = checked.start_s + checked.step_s * np.arange(1, n + 1)
    return rows


def aligned(rows: dict, family: str) -> dict:
    """A master's rows in ``simulate``'s layout, rows k = 1..n: t_k, y(t_k) (the plant's
    outputs after step k-1), the command acting over [t_k, t_k+1) (the controller's outputs
    after step k-1: in a parallel step the plant applies them next) and the controller's
    signals computed from y(t_k) (its outputs after step k: shifted by one, the last NaN).
    Commands and signals are read from the controller's outputs, the rest from the plant's
    (a master's view of an input connector is its own business: libcosim shows the value it
    set for the step just done, FMPy the value of the next exchange)."""
    import numpy as np
    out = {"time": rows["time"]}
    signals = RECORDED[family][CONTROLLER]
    for key, values in rows.items():
        element, _, con = key.partition(".")
        if element == CONTROLLER and con in signals:
            out[con] = np.append(values[1:], np.nan)
        elif (element == CONTROLLER) == (con in _commands_of(family)):
            out[con] = values      # the controller's commands, the plant's outputs
    return out


def _commands_of(family: str) -> set[str]:
    return {ac for a, ac, el, b in wiring(family) if a == CONTROLLER and el == PLANT}


# ---------------------------------------------------------------------------------------------
# Command line


EPILOG = """\
writes FILE.ssp (SSP 1.0): SystemStructure.ssd (plant and controller FMUs, their connections,
the scenario's duration and rate as DefaultExperiment and fixed step), resources/<Plant>.fmu,
resources/SmcController.fmu and the scenario's parameters as one parameter set (.ssv) per
component. Every XML file is validated against the SSP 1.0 schemas before it is written.
run it in libcosim or FMPy (both step plant and controller in parallel: the closed loop equals
`smc-hil simulate --coupling parallel`; FMPy starts the connected inputs at 0.0:
--coupling parallel --first-exchange zero):
  smc-hil export-ssp --scenario cartesian --rate 1000 --out cartesian.ssp
  python -c "from libcosimpy.CosimExecution import CosimExecution as E; \\
      E.from_ssp_file('cartesian.ssp', 1000000).simulate_until(5e9)"     # step, stop in ns
  python -c "from bridge.sim.ssp import run_libcosim, run_fmpy; \\
      print(run_libcosim('cartesian.ssp')['plant.q1'][-1], run_fmpy('cartesian.ssp')['plant.q1'][-1])"
  smc-hil check-config cartesian.ssp      # the archive's wiring and parameter sets checked
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    add_scenario_arguments(parser)
    parser.add_argument("--fmi", default="2.0", choices=("2.0", "3.0"),
                        help="FMI version of both FMUs (default 2.0: libcosim runs FMI 2 only)")
    parser.add_argument("--rate", metavar="HZ", help="control rate = communication step 1/HZ")
    parser.add_argument("--duration", metavar="S", help="DefaultExperiment stopTime [s]")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value (repeatable)")
    parser.add_argument("--out", required=True, metavar="FILE.ssp", help="the archive to write")


def _scenario(args: argparse.Namespace):
    items: list = list(args.set)
    for flag, key, value in (("--rate", "scenario.rate_hz", args.rate),
                             ("--duration", "scenario.duration_s", args.duration)):
        if value is not None:
            items.append((flag, f"{key}={value}"))
    scenario = load_scenario(args.scenario, items)
    kind = args.controller or scenario.run["controller"]
    if kind not in CONTROLLER_KINDS:
        raise UserError(f"--controller: unknown controller {kind!r} "
                        f"(allowed: {', '.join(CONTROLLER_KINDS)})")
    return scenario, kind


def check_cli(path: str) -> int:
    """``smc-hil check-config FILE.ssp|FILE.ssv``: check it and print what it holds."""
    if not Path(path).is_file():
        raise UserError(f"{path}: no such file (allowed: an .ssp archive or an .ssv parameter set)")
    if path.endswith(".ssv"):
        params = check_ssv_file(path)
        print(f"# {path} (SSP parameter set, checked: {len(params)} parameters)")
        for name, value in params.items():
            print(f"{name} = {value!r}")
        return 0
    c = check_ssp(path)
    print(f"# {path} (SSP 1.0, checked): {c.start_s:g} .. {c.stop_s:g} s in steps of {c.step_s:g} s")
    for name, (source, md, params) in c.components.items():
        print(f"component {name}: {source} ({md.coSimulation.modelIdentifier}, FMI "
              f"{md.fmiVersion}), {len(params)} parameters set")
    for a, ac, b, bc in c.wires:
        print(f"connection {a}.{ac} -> {b}.{bc}")
    return 0


def run(args: argparse.Namespace) -> int:
    out = Path(args.out)
    if out.suffix != ".ssp":
        raise UserError(f"--out: {args.out!r} does not end in .ssp (allowed: FILE.ssp)")
    scenario, kind = _scenario(args)
    system = system_of(scenario, kind, args.fmi)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_ssp(system, out)
    check_ssp(out)
    print(f"wrote {out} ({scenario.name}, {kind}, FMI {args.fmi}, {system.steps} steps of "
          f"{system.step_s:g} s)")
    return 0


"""Scenarios: ``hil_configs/scenarios/<name>.toml`` checked against a schema, then built into a
controller object.

The schema carries types, ranges and units only; the values live in the TOML files. Two
families share the machinery: ``robot`` (ConstrainedRobot: mass, cartesian, cartesian-adaptive)
and ``drive`` (FrictionDrive1D: friction-1dof); ``scenario.family`` selects the schema.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from controller import bounds as _bounds
from controller.cartesian import Adaptation, CartesianController, RobotModel
from controller.conditions import ConditionReport, check_conditions
from controller.friction1d import FrictionController
from controller.laws import FirstOrderSMC, Limits, PIDLaw, SubOptimalLaw, SuperTwisting
from controller.references import LambdaRef, PointToPoint, Reversing, Setpoint
from controller.suboptimal import SubOptimalParams
from smc_hil import CONFIG_DIR
from smc_hil.config import (
    Field,
    OptionalTable,
    Schema,
    apply_overrides,
    check,
    load_toml,
    lookup_field,
    parse_override,
    parse_raw,
)
from smc_hil.errors import ConfigError, UserError
from smc_hil.limits import SAFETY
from smc_hil.paths import shipped_path

SCENARIO_DIR = CONFIG_DIR / "scenarios"
CONTROLLER_KINDS = ("suboptimal", "super-twisting", "smc1", "pid")
FMU_MODEL = {"robot": "ConstrainedRobot", "drive": "FrictionDrive1D"}

POS: dict[str, Any] = dict(lo=0.0, lo_open=True)
NONNEG: dict[str, Any] = dict(lo=0.0)
FRACTION: dict[str, Any] = dict(lo=0.0, hi=1.0, lo_open=True)
BETA: dict[str, Any] = dict(lo=0.0, hi=1.0, hi_open=True)

RUN = {
    "family": Field(str, choices=tuple(FMU_MODEL), doc="which schema and FMU model"),
    "description": Field(str, doc="one line shown in metrics"),
    "duration_s": Field(float, **POS, unit="s"),
    "rate_hz": Field(float, lo=1.0, hi=1e6, unit="Hz", doc="control rate = FMU communication rate"),
    "fmi_version": Field(str, choices=("2.0", "3.0")),
    "controller": Field(str, choices=CONTROLLER_KINDS, doc="default controller kind"),
}


def _subopt(suffix: str, unit: str) -> Schema:
    return {f"V_M{suffix}": Field(float, **POS, unit=unit),
            f"alpha_star{suffix}": Field(float, **FRACTION),
            f"beta{suffix}": Field(float, **BETA)}


ROBOT_SCHEMA: Schema = {
    "scenario": RUN,
    "plant": {  # handed to the FMU as parameters
        "m1": Field(float, **POS, unit="kg"), "m2": Field(float, **POS, unit="kg"),
        "gamma": Field(float, lo=-10.0, hi=10.0), "mu": Field(float, **NONNEG),
        "mu_s": Field(float, **NONNEG), "v_s": Field(float, **POS, unit="m/s"),
        "b": Field(float, **NONNEG, unit="N.s/m"), "g": Field(float, **NONNEG, unit="m/s2"),
        "q1_start": Field(float, unit="m"), "q1_dot_start": Field(float, unit="m/s"),
        "h_internal": Field(float, lo=1e-8, hi=1e-2, unit="s"),
    },
    "model": {  # what the controller believes (wrong masses for the adaptive scenario)
        "m1": Field(float, **POS, unit="kg"), "m2": Field(float, **POS, unit="kg"),
        "gamma": Field(float, lo=-10.0, hi=10.0), "mu": Field(float, **NONNEG),
        "g": Field(float, **NONNEG, unit="m/s2"),
    },
    "reference": {
        "kind": Field(str, choices=("point-to-point", "reversing")),
        "q_f": Field(float, unit="m", optional=True, doc="point-to-point target"),
        "w": Field(float, **POS, unit="1/s", optional=True, doc="point-to-point rate"),
        "q_0": Field(float, unit="m", optional=True, doc="reversing offset"),
        "amplitude": Field(float, unit="m", optional=True, doc="reversing amplitude"),
        "frequency": Field(float, **POS, unit="Hz", optional=True, doc="reversing frequency"),
    },
    "force_reference": {
        "kind": Field(str, choices=("constant", "step", "ramp")),
        "lambda_d": Field(float, unit="N"),
        "lambda_end": Field(float, unit="N", optional=True),
        "t_change": Field(float, **NONNEG, unit="s", optional=True),
        "rate": Field(float, **POS, unit="N/s", optional=True),
    },
    "surfaces": {
        "c": Field(float, **POS, unit="1/s", doc="s1 = e' + c e"),
        "decoupling": Field(bool, doc="keep the -mbar (q1' - q1d') term of s2 (15)"),
        "adaptive": Field(bool, doc="sliding outputs (16) with the adaptation law"),
    },
    "adaptation": {"gamma_m": Field(float, **NONNEG, unit="s3/m2"),
                   "gamma_g": Field(float, **NONNEG, unit="1/s")},
    "initial": {"u2": Field(float, unit="N", doc="u2(0); u1(0) is gravity compensation g*/k")},
    "suboptimal": {**_subopt("1", "N/s"), **_subopt("2", "N/s")},
    "smc1": {"K1": Field(float, **POS, unit="N"), "K2": Field(float, **POS, unit="N")},
    "super_twisting": {"k1_1": Field(float, **POS, unit="N/(m/s)^0.5"),
                       "k2_1": Field(float, **POS, unit="N/s"),
                       "k1_2": Field(float, **POS, unit="N/(N.s)^0.5"),
                       "k2_2": Field(float, **POS, unit="N/s")},
    "pid": {"kp1": Field(float, **NONNEG, unit="N/m"), "ki1": Field(float, **NONNEG, unit="N/(m.s)"),
            "kd1": Field(float, **NONNEG, unit="N.s/m"), "kp2": Field(float, **NONNEG, unit="1"),
            "ki2": Field(float, **NONNEG, unit="1/s")},
    "limits": {"u1_min": Field(float, unit="N"), "u1_max": Field(float, unit="N"),
               "u2_min": Field(float, unit="N"), "u2_max": Field(float, unit="N")},
    "bounds": {
        "accel_error": Field(float, **NONNEG, unit="m/s2", doc="bound of |q1'' - q1d''| for F1"),
        "mass_uncertainty": Field(float, lo=0.0, hi=0.9, doc="relative, for G1, G2"),
        "lambda_error": Field(float, **NONNEG, unit="N", doc="bound of |lambda - lambda_d| (adaptive F2)"),
    },
    "goals": {  # convergence of a run: bridge/core/goals.py evaluate()
        "window_s": Field(float, **POS, unit="s", doc="the goals must hold over the run's last window_s"),
        "q1_tol": Field(float, **POS, unit="m", doc="max |q1 - q1d| over the window"),
        "lambda_tol": Field(float, **POS, unit="N", doc="max |lambda - lambda_d| over the window"),
    },
    # the machine's limits for the in-process loop (optional; bridge/core/safety.py): a violation ends
    # the run at that cycle (exit 4), as a HIL run's [safety] table does on the bus
    "safety": OptionalTable(SAFETY),
}

DRIVE_SCHEMA: Schema = {
    "scenario": RUN,
    "plant": {
        "m": Field(float, **POS, unit="kg"), "k_s": Field(float, **NONNEG, unit="N/m"),
        "b": Field(float, **NONNEG, unit="N.s/m"), "Cc": Field(float, **NONNEG, unit="N"),
        "Cs": Field(float, **NONNEG, unit="N"), "v_s": Field(float, **POS, unit="m/s"),
        "x1_start": Field(float, unit="m"), "x2_start": Field(float, unit="m/s"),
        "h_internal": Field(float, lo=1e-8, hi=1e-2, unit="s"),
    },
    "model": {
        "m": Field(float, **POS, unit="kg"), "k_s": Field(float, **NONNEG, unit="N/m"),
        "b": Field(float, **NONNEG, unit="N.s/m"), "Cc": Field(float, **NONNEG, unit="N"),
        "Cs": Field(float, **NONNEG, unit="N"), "v_s": Field(float, **POS, unit="m/s"),
    },
    "reference": {"x_ref": Field(float, unit="m", doc="set point of x1")},
    "surfaces": {"c": Field(float, **POS, unit="1/s", doc="s = x2 + c (x1 - x_ref)")},
    "initial": {"u": Field(float, unit="N")},
    "suboptimal": _subopt("", "N/s"),
    "smc1": {"K": Field(float, **POS, unit="N")},
    "super_twisting": {"k1": Field(float, **POS, unit="N/(m/s)^0.5"), "k2": Field(float, **POS, unit="N/s")},
    "pid": {"kp": Field(float, **NONNEG, unit="N/m"), "ki": Field(float, **NONNEG, unit="N/(m.s)"),
            "kd": Field(float, **NONNEG, unit="N.s/m")},
    "limits": {"u_min": Field(float, unit="N"), "u_max": Field(float, unit="N")},
    "bounds": {"x2_max": Field(float, **NONNEG, unit="m/s"), "x3_max": Field(float, **NONNEG, unit="m/s2")},
    "goals": {  # convergence of a run: bridge/core/goals.py evaluate()
        "window_s": Field(float, **POS, unit="s", doc="the goals must hold over the run's last window_s"),
        "x1_tol": Field(float, **POS, unit="m", doc="max |x1 - x_ref| over the window"),
        "x2_tol": Field(float, **POS, unit="m/s", doc="max |x2| over the window (at rest)"),
    },
}

SCHEMAS = {"robot": ROBOT_SCHEMA, "drive": DRIVE_SCHEMA}

#: The controller's side of a [plant_fmu] map per family: (inputs, outputs, optional outputs).
#: Each names an FMU variable; the optional ones (result.csv's friction and stuck) are NaN
#: when the FMU has no such output.
PLANT_FMU_SIGNALS = {"robot": (("u1", "u2"), ("q1", "q1_dot", "lambda"), ("friction", "stuck")),
                     "drive": (("u",), ("x1", "x2"), ("friction", "stuck"))}


def plant_fmu_schema(family: str, parameters: Iterable[str]) -> Schema:
    """Schema of a [plant_fmu] table: a user's co-simulation FMU in place of the built-in one,
    its variables mapped onto the controller's (``inputs``, ``outputs``: controller name ->
    FMU variable name) and its ``parameters`` by FMU variable name (the ones given)."""
    ins, outs, optional = PLANT_FMU_SIGNALS[family]
    var = "FMU variable name"
    return {
        "path": Field(str, doc="the .fmu file (FMI 2.0/3.0 co-simulation), relative to the scenario file"),
        "inputs": {n: Field(str, doc=f"{var} of input {n}") for n in ins},
        "outputs": {**{n: Field(str, doc=f"{var} of output {n}") for n in outs},
                    **{n: Field(str, optional=True, doc=f"{var} of output {n}") for n in optional}},
        "parameters": {n: Field(float, doc="FMU parameter (SI)") for n in sorted(parameters)},
    }


def scenario_schema(family: str, raw: dict, overrides: Iterable = ()) -> Schema:
    """The schema a scenario file is checked against: its family's, or with a [plant_fmu]
    table that one in place of [plant] (FMU parameters: those in the file and in ``--set
    plant_fmu.parameters.NAME=...``; the FMU itself checks they exist)."""
    if "plant_fmu" not in raw:
        return SCHEMAS[family]
    table = raw["plant_fmu"].get("parameters", {}) if isinstance(raw["plant_fmu"], dict) else {}
    names = set(table) if isinstance(table, dict) else set()
    prefix = "plant_fmu.parameters."
    for item in overrides:
        key = (item[1] if isinstance(item, tuple) else item).partition("=")[0].strip()
        if key.startswith(prefix):
            names.add(key[len(prefix):])
    schema = {k: v for k, v in SCHEMAS[family].items() if k != "plant"}
    return {**schema, "plant_fmu": plant_fmu_schema(family, names)}


@dataclass(frozen=True)
class Scenario:
    """A checked scenario: ``name``, its ``source`` file, ``family``, the checked ``data`` and
    the ``schema`` it was checked against."""

    name: str
    source: str
    family: str
    data: dict
    schema: Schema = field(default_factory=dict, compare=False, repr=False)

    @property
    def model(self) -> str:
        """FMU model name: the built-in model of the family, or the [plant_fmu] file's stem."""
        pf = self.plant_fmu
        return Path(pf["path"]).stem if pf else FMU_MODEL[self.family]

    @property
    def plant_fmu(self) -> dict | None:
        """The [plant_fmu] table (a user's FMU and its variable map); None: the built-in FMU."""
        return self.data.get("plant_fmu")

    def plant_fmu_file(self) -> Path | None:
        """The [plant_fmu] FMU file (``path`` relative to the scenario file), None if none."""
        pf = self.plant_fmu
        if pf is None:
            return None
        path = Path(pf["path"])
        return path if path.is_absolute() else shipped_path(self.source).parent / path

    @property
    def run(self) -> dict:
        """The [scenario] table: duration_s, rate_hz, fmi_version, controller, ..."""
        return self.data["scenario"]

    def fmu_params(self) -> dict[str, float]:
        """The plant parameters handed to the FMU (by FMU variable name)."""
        pf = self.plant_fmu
        return dict(pf["parameters"]) if pf else dict(self.data["plant"])


def scenario_names() -> list[str]:
    """Names of the scenario files under hil_configs/scenarios/."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def _resolve(name_or_path: str | Path) -> Path:
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.parent != Path("."):
        return path
    candidate = SCENARIO_DIR / f"{name_or_path}.toml"
    if not candidate.is_file():
        raise UserError(f"unknown scenario {str(name_or_path)!r} "
                        f"(allowed: {', '.join(scenario_names())}, or a path to a .toml file)")
    return candidate


def load_scenario(name_or_path: str | Path, overrides: Iterable[str] = (),
                  raw: dict | None = None) -> Scenario:
    """Load, override and check a scenario.

    ``overrides`` are ``"key=value"`` items (reported as ``--set``) or ``(flag, "key=value")``
    pairs reported under their own flag (``--rate`` etc.). ``raw``: the file's parsed TOML if
    the caller has it already (a sweep worker parses its base scenario once, not per run: 0.7
    of the 1.4 ms a load takes); it is read, never changed.

    Raises ``ConfigError`` naming the file, key, value and what is allowed.
    """
    path = _resolve(name_or_path)
    raw = load_toml(path) if raw is None else raw
    family = raw.get("scenario", {}).get("family") if isinstance(raw.get("scenario"), dict) else None
    if not isinstance(family, str) or family not in SCHEMAS:
        raise ConfigError(str(path), "scenario.family", f"value {family!r} is not allowed",
                          ", ".join(SCHEMAS))
    if "plant_fmu" in raw and "plant" in raw:
        raise ConfigError(str(path), "plant", "not used with [plant_fmu] (give the FMU's "
                          "parameters by name in plant_fmu.parameters)")
    overrides = list(overrides)
    schema = scenario_schema(family, raw, overrides)
    for item in overrides:
        source, text = item if isinstance(item, tuple) else ("--set", item)
        raw = apply_overrides(raw, [text], schema, source)
    data = check(raw, schema, str(path))
    _check_consistency(data, family, str(path))
    return Scenario(path.stem, str(path), family, data, schema)


def override_keys(overrides: Iterable[str | tuple[str, str]]) -> tuple[str, ...]:
    """The dotted keys of ``load_scenario`` override items, in order (a template's identity
    for :func:`patch_scenario`)."""
    return tuple(parse_override(i[1] if isinstance(i, tuple) else i)[0] for i in overrides)


def patch_scenario(template: Scenario, overrides: Iterable[str | tuple[str, str]]) -> Scenario:
    """``load_scenario(template.source, overrides)`` without parsing and checking the whole
    file again. ``template`` is that file loaded with overrides of the same keys in the same
    order (:func:`override_keys`; only their values differ), so every other value is checked
    already: each new value is checked against its field, then the cross-key rules. Equal to
    ``load_scenario``, errors included (a sweep's points: 0.7 ms a load, tens of microseconds
    a patch). Not for ``scenario.family``, which picks the schema: load that."""
    overrides = list(overrides)
    if "scenario.family" in override_keys(overrides):
        raise ValueError("patch_scenario: scenario.family picks the schema; use load_scenario")
    data = dict(template.data)
    copied: set[str] = set()
    for item in overrides:
        source, text = item if isinstance(item, tuple) else ("--set", item)
        key, raw = parse_override(text)
        field = lookup_field(template.schema, key, source)
        top, *parents, leaf = key.split(".")
        if top not in copied:       # copied once; the template's tables are never changed
            data[top] = copy.deepcopy(data.get(top, {}))
            copied.add(top)
        node = data[top]
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = parse_raw(raw, field, source, key)   # the template has the key: same place
    _check_consistency(data, template.family, template.source)
    return Scenario(template.name, template.source, template.family, data, template.schema)


def _need(table: dict, keys: tuple[str, ...], source: str, where: str, why: str) -> None:
    for key in keys:
        if key not in table:
            raise ConfigError(source, f"{where}.{key}", f"missing key ({why})")


def _check_consistency(d: dict, family: str, source: str) -> None:
    """Cross-key rules a per-field schema cannot express."""
    lim = d["limits"]
    for u in (("u1", "u2") if family == "robot" else ("u",)):
        if not lim[f"{u}_min"] < lim[f"{u}_max"]:
            raise ConfigError(source, f"limits.{u}_max", f"value {lim[f'{u}_max']} is not above "
                              f"limits.{u}_min = {lim[f'{u}_min']}")
    if family != "robot":
        return
    ref = d["reference"]
    need: tuple[str, ...] = (("q_f", "w") if ref["kind"] == "point-to-point"
                             else ("q_0", "amplitude", "frequency"))
    _need(ref, need, source, "reference", f"reference.kind = {ref['kind']!r}")
    fr = d["force_reference"]
    need = {"constant": (), "step": ("lambda_end", "t_change"),
            "ramp": ("lambda_end", "t_change", "rate")}[fr["kind"]]
    _need(fr, need, source, "force_reference", f"force_reference.kind = {fr['kind']!r}")


# ---------------------------------------------------------------------------------------------
# Building controllers


def make_controller(scenario: Scenario, kind: str | None = None):
    """The controller object of ``scenario`` with the law ``kind`` (default: the scenario's)."""
    kind = kind or scenario.run["controller"]
    if kind not in CONTROLLER_KINDS:
        raise UserError(f"unknown controller {kind!r} (allowed: {', '.join(CONTROLLER_KINDS)})")
    if scenario.family == "robot":
        return _robot_controller(scenario.data, kind)
    return _drive_controller(scenario.data, kind)


def _law(d: dict, kind: str, suffix: str, direction: float, limits: Limits):
    if kind == "suboptimal":
        p = d["suboptimal"]
        params = SubOptimalParams(p[f"V_M{suffix}"], p[f"alpha_star{suffix}"], p[f"beta{suffix}"])
        return SubOptimalLaw(params, direction, limits)
    if kind == "smc1":
        return FirstOrderSMC(d["smc1"][f"K{suffix}"], direction, limits)
    if kind == "super-twisting":
        p, sep = d["super_twisting"], "_" if suffix else ""
        return SuperTwisting(p[f"k1{sep}{suffix}"], p[f"k2{sep}{suffix}"], direction, limits)
    p = d["pid"]
    return PIDLaw(p[f"kp{suffix}"], p[f"ki{suffix}"], p.get(f"kd{suffix}", 0.0), direction, limits)


def robot_model(d: dict) -> RobotModel:
    """The controller's model of the robot (the [model] table)."""
    m = d["model"]
    return RobotModel(m["m1"], m["m2"], m["gamma"], m["mu"], m["g"])


def robot_adaptation(d: dict) -> Adaptation | None:
    """The adaptation gains of a robot scenario with ``surfaces.adaptive``, else None."""
    return Adaptation(**d["adaptation"]) if d["surfaces"]["adaptive"] else None


def robot_references(d: dict):
    """(q1d generator, lambda_d generator) of a robot scenario."""
    r, f = d["reference"], d["force_reference"]
    q_ref = (PointToPoint(r["q_f"], r["w"]) if r["kind"] == "point-to-point"
             else Reversing(r["q_0"], r["amplitude"], r["frequency"]))
    lam_ref = LambdaRef(f["kind"], f["lambda_d"], f.get("lambda_end", 0.0),
                        f.get("t_change", 0.0), f.get("rate", 1.0))
    return q_ref, lam_ref


def _robot_controller(d: dict, kind: str) -> CartesianController:
    model = robot_model(d)
    q_ref, lam_ref = robot_references(d)
    lim = d["limits"]
    law1 = _law(d, kind, "1", 1.0, Limits(lim["u1_min"], lim["u1_max"]))
    law2 = _law(d, kind, "2", -1.0, Limits(lim["u2_min"], lim["u2_max"]))
    surf = d["surfaces"]
    u0 = (model.g_star / model.k, d["initial"]["u2"])
    return CartesianController(model, q_ref, lam_ref, surf["c"], law1, law2, u0,
                               surf["decoupling"], robot_adaptation(d))


def _drive_controller(d: dict, kind: str) -> FrictionController:
    lim = d["limits"]
    law = _law(d, kind, "", 1.0, Limits(lim["u_min"], lim["u_max"]))
    return FrictionController(Setpoint(d["reference"]["x_ref"]), d["surfaces"]["c"], law,
                              d["initial"]["u"])


# ---------------------------------------------------------------------------------------------
# Convergence conditions of the sub-optimal channels


def channel_conditions(scenario: Scenario) -> dict[str, tuple[_bounds.ChannelBounds, ConditionReport]]:
    """Per channel (``"1"``, ``"2"`` or ``""``): its bounds and the checker's verdict on the
    scenario's sub-optimal parameters."""
    d = scenario.data
    sub = d["suboptimal"]
    if scenario.family == "robot":
        surf, b = d["surfaces"], d["bounds"]
        q_ref, lam_ref = robot_references(d)
        chans = dict(zip(("1", "2"), _bounds.robot_bounds(
            robot_model(d), q_ref, lam_ref, scenario.run["duration_s"], surf["c"], sub["V_M2"],
            b["accel_error"], b["mass_uncertainty"], robot_adaptation(d), b["lambda_error"])))
    else:
        m, b = d["model"], d["bounds"]
        chans = {"": _bounds.drive_bounds(m["m"], m["k_s"], m["b"], m["Cc"], m["Cs"], m["v_s"],
                                          d["surfaces"]["c"], b["x2_max"], b["x3_max"])}
    for name, cb in chans.items():
        if not (cb.F >= 0 and 0 < cb.G1 <= cb.G2):  # the scenario's assumptions contradict
            raise ConfigError(scenario.source, "bounds", f"channel {name or 's'}: the model, "
                              f"references and bounds give F = {cb.F:.4g}, G1 = {cb.G1:.4g}, "
                              f"G2 = {cb.G2:.4g}, not valid bounds of the sliding dynamics",
                              "F >= 0 and 0 < G1 <= G2 (e.g. a smaller bounds.mass_uncertainty)")
    return {name: (cb, check_conditions(cb.F, cb.G1, cb.G2, sub[f"V_M{name}"],
                                        sub[f"alpha_star{name}"], sub[f"beta{name}"]))
            for name, cb in chans.items()}


def conditions_summary(scenario: Scenario) -> dict:
    """Flat dict for metrics: vm_conditions_ok and per channel F, G1, G2, vm_min."""
    out: dict = {}
    ok = True
    for name, (cb, rep) in channel_conditions(scenario).items():
        tag = f"ch{name}" if name else "ch"
        out.update({f"{tag}_F": cb.F, f"{tag}_G1": cb.G1, f"{tag}_G2": cb.G2,
                    f"{tag}_vm_min": rep.vm_min if math.isfinite(rep.vm_min) else None,
                    f"{tag}_conditions": rep.reason or "ok"})
        ok = ok and rep.ok
    out["vm_conditions_ok"] = ok
    return out


def linear_summary(scenario: Scenario, kind: str) -> dict:
    """Metrics entries: manifold time constant, and the PID's margins for kind ``"pid"``."""
    # Imported here, not at the top: python-control (and scipy.signal behind it) is seconds of
    # start-up and tens of MB in every process that loads a scenario -- the plant and the
    # controller of each hil run among them -- and only the metrics need it (issue 21).
    from controller.linear import manifold_time_constant, pid_margins

    d = scenario.data
    out: dict = {"manifold_time_constant_s": manifold_time_constant(d["surfaces"]["c"])}
    if kind != "pid":
        return out
    if scenario.family == "robot":
        model = robot_model(d)
        num, den = [model.k / model.m_star], [1.0, 0.0, 0.0]
        p = d["pid"]
        gains = (p["kp1"], p["ki1"], p["kd1"])
    else:
        m, p = d["model"], d["pid"]
        num, den = [1.0 / m["m"]], [1.0, m["b"] / m["m"], m["k_s"] / m["m"]]
        gains = (p["kp"], p["ki"], p["kd"])
    out.update({f"pid_{key}": val for key, val in pid_margins(*gains, num, den).items()})
    return out


def add_scenario_arguments(parser) -> None:
    """``--scenario NAME`` and ``--controller KIND``: the options every subcommand that builds a
    closed loop from a scenario takes (simulate, export-ssp, export-container)."""
    parser.add_argument("--scenario", required=True, metavar="NAME",
                        help="scenario name under hil_configs/scenarios/ or a .toml path")
    parser.add_argument("--controller", metavar="KIND",
                        help=f"{' | '.join(CONTROLLER_KINDS)} (default: the scenario's)")

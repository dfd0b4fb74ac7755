"""A scenario and a controller kind as the SmcController FMU's parameters, and its wiring.

>>> from bridge.config.scenario import load_scenario
>>> from fmu_src import controller_params
>>> p = controller_params(load_scenario("cartesian"), "suboptimal")   # doctest: +SKIP
>>> p["V_M1"], p["controller_kind"]                                    # doctest: +SKIP
(60.0, 0.0)

Every value comes from the scenario's checked tables, by the same keys
``bridge.config.scenario.make_controller`` reads, so the FMU runs the law the Python controller
runs. The drive's one channel is the FMU's channel 1 (``suboptimal.V_M`` -> ``V_M1``, ...).
"""

from __future__ import annotations

from fmu_src.variables import CONTROLLER_ENUMS, SMC_CONTROLLER
from smc_hil.errors import UserError

MODEL = SMC_CONTROLLER.name

#: Per family: (measurement name of the Python controller -> FMU input,
#: FMU output -> command name, FMU output -> signal name).
WIRING = {
    "robot": ({"q1": "q1", "q1_dot": "q1_dot", "lambda": "lambda", "u2": "u2_applied"},
              {"u1": "u1", "u2": "u2"},
              {"s1": "s1", "s2": "s2", "q1_ref": "q1_ref", "lambda_ref": "lambda_ref",
               "mbar_hat": "mbar_hat", "gbar_hat": "gbar_hat"}),
    "drive": ({"x1": "x1", "x2": "x2"}, {"u": "u"}, {"s": "s", "x1_ref": "x1_ref"}),
}


def _channel(d: dict, kind: str, suffix: str, n: int, limits: tuple[str, str]) -> dict[str, float]:
    """One channel's gains and limits, FMU names of channel n, scenario keys with ``suffix``."""
    sub, smc1, st, pid = d["suboptimal"], d["smc1"], d["super_twisting"], d["pid"]
    sep = "_" if suffix else ""
    out = {f"V_M{n}": sub[f"V_M{suffix}"], f"alpha_star{n}": sub[f"alpha_star{suffix}"],
           f"beta{n}": sub[f"beta{suffix}"], f"K{n}": smc1[f"K{suffix}"],
           f"k1_{n}": st[f"k1{sep}{suffix}"], f"k2_{n}": st[f"k2{sep}{suffix}"],
           f"kp{n}": pid[f"kp{suffix}"], f"ki{n}": pid[f"ki{suffix}"],
           f"kd{n}": pid.get(f"kd{suffix}", 0.0),   # as bridge.config.scenario._law: no kd2 -> 0
           f"u{n}_min": d["limits"][limits[0]], f"u{n}_max": d["limits"][limits[1]]}
    return out


def _robot(d: dict) -> dict[str, float]:
    m, r, f, s = d["model"], d["reference"], d["force_reference"], d["surfaces"]
    out = {"family": CONTROLLER_ENUMS["family"]["robot"],
           "m1": m["m1"], "m2": m["m2"], "gamma": m["gamma"], "g": m["g"], "c": s["c"],
           "decoupling": float(s["decoupling"]), "adaptive": float(s["adaptive"]),
           "gamma_m": d["adaptation"]["gamma_m"], "gamma_g": d["adaptation"]["gamma_g"],
           "ref_kind": CONTROLLER_ENUMS["ref_kind"][r["kind"]],
           "lambda_kind": CONTROLLER_ENUMS["lambda_kind"][f["kind"]], "lambda_d": f["lambda_d"],
           "u2_start": d["initial"]["u2"]}
    # the optional reference keys: only those the scenario gives (the FMU's start values else,
    # which the chosen kind does not read)
    out.update({k: r[k] for k in ("q_f", "w", "q_0", "amplitude", "frequency") if k in r})
    out.update({k: f[k] for k in ("lambda_end", "t_change", "rate") if k in f})
    out.update(_channel(d, "", "1", 1, ("u1_min", "u1_max")))
    out.update(_channel(d, "", "2", 2, ("u2_min", "u2_max")))
    return out


def _drive(d: dict) -> dict[str, float]:
    out = {"family": CONTROLLER_ENUMS["family"]["drive"], "c": d["surfaces"]["c"],
           "x_ref": d["reference"]["x_ref"], "u_start": d["initial"]["u"]}
    out.update(_channel(d, "", "", 1, ("u_min", "u_max")))
    return out


def controller_params(scenario, kind: str | None = None) -> dict[str, float]:
    """The SmcController parameters (FMU variable name -> value) that make the FMU run the
    controller ``bridge.config.scenario.make_controller(scenario, kind)`` builds.

    scenario : a loaded ``bridge.config.scenario.Scenario``; kind : controller kind (``None``: the
    scenario's). Raises ``UserError`` for an unknown kind.
    """
    kind = kind or scenario.run["controller"]
    kinds = CONTROLLER_ENUMS["controller_kind"]
    if kind not in kinds:
        raise UserError(f"unknown controller {kind!r} (allowed: {', '.join(kinds)})")
    d = scenario.data
    out = _robot(d) if scenario.family == "robot" else _drive(d)
    out["controller_kind"] = kinds[kind]
    return {name: float(value) for name, value in out.items()}


def controller_wiring(family: str) -> tuple[dict[str, str], dict[str, str], dict[str, str]]:
    """(measurement -> FMU input, FMU output -> command, FMU output -> signal) of a family:
    the plant's outputs of the same name feed the inputs, the commands the plant's inputs;
    the robot's ``u2_applied`` is the u2 that acted over the last period (in a direct loop the
    controller's own ``u2`` output of the previous step)."""
    return WIRING[family]

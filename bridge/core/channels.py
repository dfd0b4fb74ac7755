"""Unit and meaning of every column a run writes to ``result.csv`` (one table, for MF4/parquet
export and the run report).

Plant columns take the unit and description of the FMU variable of the same name
(``fmu_src/variables.py``, the table the model descriptions are generated from); the
controller's signals and the HIL bridge's extra columns are declared here, next to each other.
"""

from __future__ import annotations

from typing import NamedTuple

from fmu_src.variables import MODELS


class Channel(NamedTuple):
    """Unit (SI, ``"1"`` dimensionless, ``""`` unknown) and one-line meaning of a column."""

    unit: str
    comment: str


#: What the controllers log (``signals()``) and what ``simulate``/``hil`` add to the plant's
#: outputs and inputs.
CONTROLLER_AND_BRIDGE: dict[str, Channel] = {
    "time": Channel("s", "t_k = k dt, sample time of row k"),
    "q1_ref": Channel("m", "position reference q1d(t_k)"),
    "lambda_ref": Channel("N", "normal force reference lambda_d(t_k)"),
    "s1": Channel("m/s", "sliding output s1 = e' + c e, e = q1 - q1d (paper (15)/(16))"),
    "s2": Channel("N.s", "sliding output s2 = integral(lambda - lambda_d) - mbar (q1' - q1d') "
                  "(paper (15); (16) when adaptive)"),
    "mbar_hat": Channel("kg", "adaptive estimate of mbar = gamma (m2 - m1)/k"),
    "gbar_hat": Channel("N", "adaptive estimate of gbar = m2 g/k"),
    "x1_ref": Channel("m", "set point of x1"),
    "s": Channel("m/s", "sliding output s = x2 + c (x1 - x1_ref) (paper section 2)"),
    "u1_applied": Channel("N", "u1 the plant applied over [t_k, t_k+1) (after watchdog/safety)"),
    "u2_applied": Channel("N", "u2 the plant applied over [t_k, t_k+1) (after watchdog/safety)"),
    "u_applied": Channel("N", "u the plant applied over [t_k, t_k+1) (after watchdog/safety)"),
    "safe": Channel("1", "1 while the plant's command watchdog applies its safe action"),
    "cmd_k": Channel("cycle", "realtime: cycle index of the command that acted (-1: initial)"),
}


def _fmu_channels() -> dict[str, Channel]:
    table: dict[str, Channel] = {}
    for model in MODELS.values():
        for var in model.variables:
            if var.kind != "parameter":
                table.setdefault(var.name, Channel(var.unit, var.description))
    return table


CHANNELS: dict[str, Channel] = {**_fmu_channels(), **CONTROLLER_AND_BRIDGE}
UNKNOWN = Channel("", "no unit declared (bridge/core/channels.py)")


#: Column suffixes of the HIL logs: the same quantity as seen by one side.
SUFFIXES = {"_meas": "as the controller measured it", "_cmd": "as the controller commanded it"}


def channel(name: str) -> Channel:
    """Unit and meaning of the column ``name`` (``UNKNOWN`` if no table declares it)."""
    if name in CHANNELS:
        return CHANNELS[name]
    for suffix, how in SUFFIXES.items():
        base = CHANNELS.get(name.removesuffix(suffix)) if name.endswith(suffix) else None
        if base is not None:
            return Channel(base.unit, f"{base.comment}, {how}")
    return UNKNOWN


#: Name and unit of every key a figure or a table shows that is not a result.csv column: the
#: swept config keys (``--set`` keys) and the metrics (``metrics.json``, sweep columns). Sweep
#: maps, the report's metrics table and their axes take labels from here, and only from here.
QUANTITIES: dict[str, Channel] = {
    # swept scenario keys
    "suboptimal.V_M1": Channel("N/s", "V_M1, sub-optimal gain of channel 1"),
    "suboptimal.V_M2": Channel("N/s", "V_M2, sub-optimal gain of channel 2"),
    "scenario.rate_hz": Channel("Hz", "control rate 1/tau"),
    "plant.m1": Channel("kg", "true mass m1 (along x)"),
    "plant.m2": Channel("kg", "true mass m2 (along y)"),
    "plant.mu": Channel("1", "Coulomb friction coefficient mu"),
    "plant.mu_s": Channel("1", "static friction coefficient mu_s"),
    "plant_fmu.parameters.tau_u": Channel("s", "actuator lag tau_u"),
    "surfaces.adaptive": Channel("", "adaptive sliding outputs (16)"),
    "faults.drop_rate": Channel("1", "frame loss probability"),
    "faults.latency_cycles": Channel("cycles", "measurement transport delay"),
    # metrics
    "converged": Channel("1", "P(converged)"),
    "reaching_time_s": Channel("s", "reaching time of s1, s2"),
    "chattering_N_per_s": Channel("N/s", "chattering: total variation of the command per second"),
    "max_abs_s1_after_1s": Channel("m/s", "max |s1| after 1 s"),
    "max_abs_s2_after_1s": Channel("N.s", "max |s2| after 1 s"),
    "max_abs_q1_err_last_1s": Channel("m", "max |q1 - q1d| over the last 1 s"),
    "max_abs_lambda_err_last_1s": Channel("N", "max |lambda - lambda_d| over the last 1 s"),
    "max_abs_du1_per_step": Channel("N", "max |u1(k) - u1(k-1)|"),
    "max_abs_du2_per_step": Channel("N", "max |u2(k) - u2(k-1)|"),
    "final_q1": Channel("m", "q1 at the end"),
    "final_q1_ref": Channel("m", "q1d at the end"),
    "final_lambda": Channel("N", "lambda at the end"),
    "final_lambda_ref": Channel("N", "lambda_d at the end"),
    "final_x1": Channel("m", "x1 at the end"),
    "final_x1_ref": Channel("m", "x1 set point"),
    "duration_s": Channel("s", "simulated time"),
    "rate_hz": Channel("Hz", "control rate"),
    "wall_time_s": Channel("s", "wall time of the run"),
    "wall_s": Channel("s", "wall time of the run"),
    "vm_conditions_ok": Channel("", "checker: the V_M conditions hold (sub-optimal law)"),
}


def label(key: str) -> str:
    """Axis label of ``key``: ``"name [unit]"`` from QUANTITIES or CHANNELS, else the key itself
    (with the table named, so a missing entry is seen on the figure)."""
    known = QUANTITIES.get(key) or CHANNELS.get(key)
    if known is None:
        return f"{key} (no unit in bridge/core/channels.py)"
    return f"{known.comment} [{known.unit}]" if known.unit else known.comment

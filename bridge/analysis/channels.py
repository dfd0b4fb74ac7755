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
UNKNOWN = Channel("", "no unit declared (bridge/analysis/channels.py)")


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

"""Did a run converge? The one decision, against the scenario's ``[goals]`` table.

A run converged when, over its last ``goals.window_s`` seconds, every tracked quantity stays
within its tolerance of its reference (robot: |q1 - q1d| <= ``q1_tol`` [m] and |lambda -
lambda_d| <= ``lambda_tol`` [N]; one-DOF drive: |x1 - x_ref| <= ``x1_tol`` [m] and |x2| <=
``x2_tol`` [m/s], at rest), the run lasted at least the window, and no sample of the window is
missing (NaN: a HIL cycle the controller skipped). Pure: series and scenario in, verdict out
(used by ``smc-hil report``; meant for run outcomes and exit codes too).

>>> import numpy as np
>>> from bridge.config.scenario import load_scenario
>>> sc = load_scenario("friction-1dof")
>>> t = np.linspace(0.0, 2.0, 2001)
>>> out = evaluate({"time": t, "x1": np.ones_like(t), "x1_ref": np.ones_like(t),
...                 "x2": np.zeros_like(t)}, sc)
>>> out.converged, out.reasons[0]
(True, 'x1: max |x1 - x1_ref| over the last 0.5 s is 0 m <= x1_tol 0.0001 m')
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

#: Per family: (goal key, column, reference column or None for |column|, unit).
GOALS = {
    "robot": (("q1_tol", "q1", "q1_ref", "m"), ("lambda_tol", "lambda", "lambda_ref", "N")),
    "drive": (("x1_tol", "x1", "x1_ref", "m"), ("x2_tol", "x2", None, "m/s")),
}


@dataclass(frozen=True)
class Check:
    """One goal: the worst value over the window [unit] against its tolerance."""

    name: str
    value: float
    limit: float
    unit: str
    ok: bool
    text: str


@dataclass(frozen=True)
class Outcome:
    """``converged`` and why: one sentence per goal in ``reasons`` (failed ones first)."""

    converged: bool
    reasons: list[str]
    checks: list[Check] = field(default_factory=list)


def evaluate(series: Mapping[str, np.ndarray], scenario) -> Outcome:
    """The verdict on ``series`` (result.csv columns, ``time`` [s]) against ``scenario``'s goals."""
    goals = scenario.data["goals"]
    window = goals["window_s"]
    t = np.asarray(series["time"], dtype=float)
    span = float(t[-1] - t[0]) if t.size else 0.0
    if span < window:
        text = (f"run: {span:g} s long, shorter than goals.window_s {window:g} s "
                "(convergence cannot be judged)")
        return Outcome(False, [text], [Check("duration", span, window, "s", False, text)])
    last = t >= t[-1] - window
    checks = [_check(series, last, window, key, col, ref, goals[key], unit)
              for key, col, ref, unit in GOALS[scenario.family]]
    reasons = [c.text for c in checks if not c.ok] + [c.text for c in checks if c.ok]
    return Outcome(all(c.ok for c in checks), reasons, checks)


def _check(series, last, window: float, key: str, col: str, ref: str | None, tol: float,
           unit: str) -> Check:
    err = np.asarray(series[col], dtype=float)[last]
    if ref is not None:
        err = err - np.asarray(series[ref], dtype=float)[last]
    what = f"|{col} - {ref}|" if ref else f"|{col}|"
    missing = int(np.count_nonzero(~np.isfinite(err)))
    if missing:
        return Check(key, float("nan"), tol, unit, False,
                     f"{col}: {missing} of {err.size} samples missing in the last {window:g} s")
    worst = float(np.max(np.abs(err)))
    ok = worst <= tol
    return Check(key, worst, tol, unit, ok, f"{col}: max {what} over the last {window:g} s is "
                 f"{worst:.3g} {unit} {'<=' if ok else '>'} {key} {tol:g} {unit}")

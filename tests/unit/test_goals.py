"""bridge.core.goals.evaluate: the convergence decision against a scenario's [goals]."""

import numpy as np
import pytest

from bridge.config.scenario import load_scenario
from bridge.core.goals import evaluate

ROBOT = load_scenario("cartesian")  # goals: window_s 0.5, q1_tol 1e-4 m, lambda_tol 0.1 N


def series(t_end=2.0, q1_err=0.0, lam_err=0.0, at=1.9):
    t = np.linspace(0.0, t_end, round(t_end * 1000) + 1)
    ref = 0.5 * t
    return {"time": t, "q1": ref + q1_err * (t >= at), "q1_ref": ref,
            "lambda": 6.0 + lam_err * (t >= at), "lambda_ref": np.full_like(t, 6.0)}


def test_within_tolerances_converges():
    out = evaluate(series(q1_err=0.9e-4, lam_err=-0.099), ROBOT)
    assert out.converged and [c.ok for c in out.checks] == [True, True]


@pytest.mark.parametrize("kw, failed", [({"q1_err": 1.1e-4}, "q1_tol"),
                                        ({"lam_err": -0.11}, "lambda_tol")])
def test_one_goal_missed_is_not_converged_and_named_first(kw, failed):
    out = evaluate(series(**kw), ROBOT)
    assert not out.converged
    assert out.reasons[0].startswith(failed.split("_")[0]) and f"> {failed}" in out.reasons[0]


def test_error_before_the_window_does_not_count():
    assert evaluate(series(q1_err=1.0, at=0.0) | {"q1": series()["q1"]}, ROBOT).converged
    s = series()
    s["lambda"] = s["lambda"] + 5.0 * (s["time"] < 1.4)  # transient ends before the last 0.5 s
    assert evaluate(s, ROBOT).converged


def test_run_shorter_than_the_window_cannot_converge():
    out = evaluate(series(t_end=0.3), ROBOT)
    assert (out.converged, out.reasons) == (False, [
        "run: 0.3 s long, shorter than goals.window_s 0.5 s (convergence cannot be judged)"])


def test_missing_samples_in_the_window_fail():
    s = series()
    s["q1"][-3] = np.nan
    out = evaluate(s, ROBOT)
    assert not out.converged and out.reasons[0] == "q1: 1 of 501 samples missing in the last 0.5 s"


def test_drive_must_be_at_rest():
    sc = load_scenario("friction-1dof")
    t = np.linspace(0.0, 2.0, 2001)
    s = {"time": t, "x1": np.ones_like(t), "x1_ref": np.ones_like(t), "x2": np.full_like(t, 2e-3)}
    out = evaluate(s, sc)
    assert not out.converged and out.reasons[0].startswith("x2: max |x2|")

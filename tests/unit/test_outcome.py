"""The one decision of a run's outcome (bridge/core/outcome.py): precedence of the statuses, the
deadline allowance, and the reasons that the summary line and metrics.json share."""

from __future__ import annotations

import numpy as np
import pytest

from bridge.config.scenario import load_scenario
from bridge.core.outcome import Deadlines, judge
from smc_hil import exit_codes

SCENARIO = load_scenario("cartesian")


def series(lambda_err: float = 0.0, q1_err: float = 0.0, duration_s: float = 2.0) -> dict:
    t = np.linspace(0.0, duration_s, int(duration_s * 1000) + 1)
    ref = np.full_like(t, 6.0)
    return {"time": t, "q1": t + q1_err, "q1_ref": t, "lambda": ref + lambda_err,
            "lambda_ref": ref}


def test_converged_run_is_ok():
    out = judge(series(), SCENARIO)
    assert (out.code, out.reasons, out.converged) == (exit_codes.OK, [], True)


def test_not_converged_names_each_failed_goal():
    out = judge(series(lambda_err=0.2), SCENARIO)
    assert out.code == exit_codes.NOT_CONVERGED and out.converged is False
    assert out.reasons == ["lambda: max |lambda - lambda_ref| over the last 0.5 s is 0.2 N > "
                           "lambda_tol 0.1 N"]
    assert out.line("hil") == "smc-hil: hil: did not converge: " + out.reasons[0]


@pytest.mark.parametrize("misses,code", [(2, exit_codes.OK), (3, exit_codes.DEADLINES)])
def test_deadline_allowance_is_the_configured_fraction(misses, code):
    out = judge(series(), SCENARIO, deadlines=[Deadlines("plant", misses, 2000)],
                max_miss_fraction=0.001)
    assert out.code == code
    if code == exit_codes.DEADLINES:
        assert out.reasons == ["plant: 3 of 2000 cycles missed their deadline (allowed 0.001 = 2)"]


def test_precedence_safe_over_incomplete_over_deadlines_over_convergence():
    kw = dict(went_safe=["controller: safety: |u1| = 9 N > max_abs_u1_N = 5"],
              incomplete=["plant ran 10 of 2000 cycles"],
              deadlines=[Deadlines("controller", 50, 2000)])
    out = judge(series(lambda_err=1.0), SCENARIO, **kw)
    assert out.code == exit_codes.WENT_SAFE
    assert out.reasons[:3] == [kw["went_safe"][0], kw["incomplete"][0],
                               "controller: 50 of 2000 cycles missed their deadline (allowed 0.001 = 2)"]
    assert judge(series(lambda_err=1.0), SCENARIO, incomplete=kw["incomplete"]).code == \
        exit_codes.INCOMPLETE
    assert judge(series(lambda_err=1.0), SCENARIO, deadlines=kw["deadlines"]).code == \
        exit_codes.DEADLINES


def test_worst_of_several_exit_codes():
    assert exit_codes.worst(0, 6, 4) == exit_codes.WENT_SAFE
    assert exit_codes.worst(0, -9) == exit_codes.FAILED
    assert exit_codes.worst(0, 0) == exit_codes.OK

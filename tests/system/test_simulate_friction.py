"""One-DOF drive with stick-slip friction on the real FrictionDrive1D FMU (paper section 2)."""

import numpy as np
import pytest

from bridge.analysis.results import compute_metrics, trapping_points
from bridge.config.scenario import load_scenario
from bridge.sim.simulate import simulate


@pytest.fixture(scope="module")
def runs():
    sc = load_scenario("friction-1dof")
    return {kind: compute_metrics(simulate(sc, kind)[0]) for kind in ("suboptimal", "pid")}


def test_suboptimal_has_at_most_one_trapping_point_and_reaches_the_goal(runs):
    m = runs["suboptimal"]
    assert m["trapping_points"] <= 1
    assert abs(m["final_x1"] - 1.0) < 1e-3 and m["max_abs_s_after_1s"] < 1e-4


def test_pid_shows_stick_slip_hunting_on_the_same_task(runs):
    m = runs["pid"]
    assert m["trapping_points"] >= 3
    assert m["max_abs_x1_err_last_1s"] > 10 * runs["suboptimal"]["max_abs_x1_err_last_1s"]


@pytest.mark.parametrize("stuck, expected", [
    ([1, 1, 0, 0, 1, 1, 0, 1], 2),     # initial stick does not count, two later ones do
    ([1, 1, 1], 0),                    # never moved
    ([0, 0, 0], 0),
    ([0, 1, 0, 1, 0], 2),
])
def test_trapping_points_count_stick_phases_after_motion_started(stuck, expected):
    assert trapping_points(np.array(stuck, dtype=float)) == expected

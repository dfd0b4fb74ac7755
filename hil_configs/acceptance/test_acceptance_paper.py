"""Acceptance: the paper's criteria per scenario, over CAN (``smc-hil test``; README
"Acceptance tests").

Each robot scenario runs once as a HIL job (``--hil-config`` / ``--hil-bus`` aim it at another
bus or rig) and is judged criterion by criterion: convergence (and its time), force and position
tracking, chattering bounded by V_M and tau, no safety stop; the force loop's independence of
the friction level (decoupling); the one-DOF drive of section 2 in ``simulate`` (its family has
no frames on smc-dbc) with at most one trapping point.
"""

import pytest

from smc_hil.acceptance import (
    assert_chattering_below,
    assert_converged,
    assert_no_safety_stop,
    assert_tracking,
    assert_trapping_points_at_most,
)

#: Robot scenarios of the paper (section 3.1, 3.2 and 3.2 adaptive) and how long each runs [s]:
#: they converge within ~0.4 s at 1 kHz; goals.window_s (0.5 s) is judged after 1.0 s.
SCENARIOS = {"cartesian": 1.5, "cartesian-adaptive": 1.5, "mass": 1.5}
#: Convergence time required [s]: every goal held from then on (measured at 1 kHz in
#: simulate: cartesian-adaptive 0.37 s). The paper's figures show the transient over by ~1 s.
CONVERGED_WITHIN_S = 1.0
#: The friction of the decoupling run: twice the scenarios' mu = mu_s = 0.15.
MU_HIGH = 0.3
#: How much the force error may change with that friction [N] (20 % of lambda_tol 0.1 N);
#: measured in simulate at 1 kHz: 0.0272 N at mu 0, 0.0278 N at mu 0.3.
DECOUPLING_LAMBDA_N = 0.02


#: Under ``-n N`` (smc-hil test: --dist loadgroup) a scenario's tests share one worker, so its
#: run is made once there.
PARAMS = [pytest.param(name, marks=pytest.mark.xdist_group(name)) for name in sorted(SCENARIOS)]


@pytest.fixture(params=PARAMS)
def scenario_run(request, hil):
    name = request.param
    return hil.run(set={"run.scenario": name}, duration=SCENARIOS[name])


def test_converges(scenario_run):
    assert_converged(scenario_run, within_s=CONVERGED_WITHIN_S)


def test_tracks_force_and_position(scenario_run):
    assert_tracking(scenario_run)   # the scenario's [goals]: q1_tol, lambda_tol over window_s


def test_chattering_bounded_by_VM_and_tau(scenario_run):
    assert_chattering_below(scenario_run)   # max |s1|, |s2| after 1 s <= 4 (F + G2 V_M) tau^2


def test_no_safety_stop(scenario_run):
    assert_no_safety_stop(scenario_run)


@pytest.mark.xdist_group("cartesian")   # its nominal run is test_*[cartesian]'s
def test_force_tracking_does_not_depend_on_friction(hil):
    """Decoupling (sliding output (15)): s2's dynamics contain no friction, so doubling the
    plant's friction leaves the force error where it was."""
    nominal = hil.run(set={"run.scenario": "cartesian"}, duration=SCENARIOS["cartesian"])
    rough = hil.run(set={"run.scenario": "cartesian", "plant.mu": MU_HIGH, "plant.mu_s": MU_HIGH},
                    duration=SCENARIOS["cartesian"])
    assert_tracking(rough)
    e_nominal = nominal.tracking_errors()["lambda"]
    e_rough = rough.tracking_errors()["lambda"]
    assert abs(e_rough - e_nominal) <= DECOUPLING_LAMBDA_N, (
        f"max |lambda - lambda_ref| over the last {rough.window_s:g} s: {e_nominal:.3g} N at "
        f"mu 0.15, {e_rough:.3g} N at mu {MU_HIGH:g}: differs by more than "
        f"{DECOUPLING_LAMBDA_N:g} N")


def test_one_dof_drive_converges_with_at_most_one_trapping_point(sim):
    """Section 2: point-to-point with Stribeck friction, at most one stuck phase on the way."""
    run = sim.run(scenario="friction-1dof", rate=1000)
    assert_converged(run)
    assert_chattering_below(run)
    assert_trapping_points_at_most(run, 1)

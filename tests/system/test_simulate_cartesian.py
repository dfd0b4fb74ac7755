"""Closed loop on the real ConstrainedRobot FMU: the paper's results (issue 3 thresholds)."""

import math

import numpy as np
import pytest

from bridge.analysis.results import compute_metrics
from bridge.config.scenario import load_scenario, robot_model
from bridge.sim.simulate import ClosedLoop, simulate
from controller.cartesian import RobotModel
from controller.references import PointToPoint, Reversing


@pytest.fixture(scope="module")
def cartesian():
    series, meta = simulate(load_scenario("cartesian"))
    return series, {**compute_metrics(series), **meta}


def test_cartesian_position_converges_to_the_reference(cartesian):
    _, m = cartesian
    assert abs(m["final_q1"] - PointToPoint(4.0, 1.5).at(5.0)[0]) < 1e-3
    assert m["final_q1_ref"] == pytest.approx(3.9189, abs=1e-4)


def test_cartesian_force_converges_to_lambda_d(cartesian):
    assert abs(cartesian[1]["final_lambda"] - 6.0) < 1e-2


def test_cartesian_sliding_outputs_after_1s_are_below_1e_4(cartesian):
    _, m = cartesian
    assert m["max_abs_s1_after_1s"] < 1e-4 and m["max_abs_s2_after_1s"] < 1e-4


def test_cartesian_controls_are_continuous(cartesian):
    series, m = cartesian
    dt = m["dt_s"]
    # |du| per step <= V_M alpha tau with alpha <= 1
    assert np.abs(np.diff(series["u1"])).max() <= 60.0 * dt * (1 + 1e-9)
    assert np.abs(np.diff(series["u2"])).max() <= 15.0 * dt * (1 + 1e-9)


def test_cartesian_reports_its_convergence_conditions(cartesian):
    _, m = cartesian
    assert m["vm_conditions_ok"] is True and m["ch1_vm_min"] < 60.0 < 1.5 * m["ch1_vm_min"]


def test_cartesian_sample_timing_row_k_is_t_k(cartesian):
    series, m = cartesian
    assert series["time"][0] == 0.0 and series["time"][-1] == pytest.approx(5.0, abs=1e-12)
    assert len(series["time"]) == m["steps"] + 1 == 50001
    # starts at rest, held by u(0) = g*/k (gravity compensation), which the FMU sees before
    # row 0 is read: stuck from row 0, and lambda(t0) = gbar - u2(0) = m2 g / k
    assert series["q1"][0] == 0.0 and series["q1_dot"][0] == 0.0 and series["stuck"][0] == 1.0
    assert series["lambda"][0] == pytest.approx(1.0 * 9.81 / (1 + 0.2 ** 2) ** 0.5, rel=1e-12)


def test_adaptive_with_masses_30_percent_wrong_converges():
    sc = load_scenario("cartesian-adaptive")
    series, _ = simulate(sc)
    m = compute_metrics(series)
    assert abs(m["final_q1"] - PointToPoint(4.0, 1.5).at(5.0)[0]) < 1e-3
    assert abs(m["final_lambda"] - 6.0) < 1e-2
    # gbar_hat learned the true m2 g / k from the controller's 30 % low m2
    plant = sc.data["plant"]
    true = RobotModel(*(plant[k] for k in ("m1", "m2", "gamma", "mu", "g")))
    assert series["gbar_hat"][0] == pytest.approx(0.7 * true.gbar, abs=0.01)
    assert series["gbar_hat"][-1] == pytest.approx(true.gbar, abs=0.05)


def u2_deviation_after(decoupling: bool, t_from: float = 1.5) -> float:
    """max |u2 - u2_free| on a reversing reference, u2_free = gbar - lambda_d + mbar q1d'' being
    the force command of a loop that does not see the friction."""
    sc = load_scenario("cartesian", ["reference.kind=reversing", "scenario.duration_s=3.5",
                                     f"surfaces.decoupling={str(decoupling).lower()}"])
    series, _ = simulate(sc)
    model, r = robot_model(sc.data), sc.data["reference"]
    ref = Reversing(r["q_0"], r["amplitude"], r["frequency"])
    t = series["time"]
    qd2 = np.array([ref.at(x)[2] for x in t])
    free = model.gbar - series["lambda_ref"] + model.mbar * qd2
    assert np.count_nonzero(np.diff(np.sign(series["q1_dot"][t > t_from]))) >= 2  # reversals
    return float(np.abs(series["u2"] - free)[t > t_from].max())


def test_without_the_mbar_term_friction_reversals_couple_into_the_force_loop():
    coupled, decoupled = u2_deviation_after(False), u2_deviation_after(True)
    assert decoupled < 0.02 and coupled > 0.1 and coupled > 10 * decoupled


def test_fmi3_plant_gives_the_same_loop_as_fmi2():
    runs = [simulate(load_scenario("cartesian", [f"scenario.fmi_version={v}",
                                                 "scenario.duration_s=0.5"]))[0]
            for v in ("2.0", "3.0")]
    for col in ("q1", "lambda", "u1", "u2"):
        np.testing.assert_allclose(runs[0][col], runs[1][col], rtol=0, atol=1e-12)


def test_quantization_hooks_see_every_sample_and_set_what_is_applied():
    seen = []

    def q_meas(meas):
        seen.append(dict(meas))
        return {k: round(v, 4) for k, v in meas.items()}

    def q_cmd(cmd):
        return {k: round(v / 0.01) * 0.01 for k, v in cmd.items()}

    loop = ClosedLoop(load_scenario("cartesian", ["scenario.duration_s=0.05"]), None, q_meas, q_cmd)
    series = loop.run()
    assert len(seen) == loop.steps + 1 == 501
    assert set(seen[0]) == {"q1", "q1_dot", "lambda"}
    steps = series["u1"] / 0.01
    assert np.allclose(steps, np.round(steps), atol=1e-9)


def test_a_crash_keeps_the_completed_rows():
    def explode(meas):
        if meas["q1"] > 1e-4:
            raise RuntimeError("boom")
        return meas

    loop = ClosedLoop(load_scenario("cartesian", ["scenario.duration_s=1.0"]), None, explode)
    with pytest.raises(RuntimeError):
        loop.run()
    valid = loop.valid_series()
    assert 0 < loop.n < loop.steps and len(valid["time"]) == loop.n
    assert not math.isnan(valid["u1"][-1])


def test_mass_on_a_line_section_3_1_converges():
    m = compute_metrics(simulate(load_scenario("mass"))[0])
    assert abs(m["final_q1"] - PointToPoint(4.0, 1.5).at(5.0)[0]) < 1e-3
    assert abs(m["final_lambda"] - 6.0) < 1e-2
    assert m["max_abs_s1_after_1s"] < 1e-4 and m["max_abs_s2_after_1s"] < 1e-4

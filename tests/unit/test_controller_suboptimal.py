"""The sub-optimal algorithm on simple plants written here (no FMU)."""

import math

import pytest

from controller.laws import SubOptimalLaw
from controller.suboptimal import ExtremumDetector, SubOptimal, SubOptimalParams


def feed(samples):
    det = ExtremumDetector()
    return [det.update(y) for y in samples]


def test_extremum_starts_at_first_sample():
    assert feed([2.0]) == [2.0]


def test_extremum_is_the_sample_before_the_reversal():
    # rises to 3 at sample 2, falls from sample 3: y1M becomes 3 when sample 3 arrives
    assert feed([1.0, 2.0, 3.0, 2.5, 2.0]) == [1.0, 1.0, 1.0, 3.0, 3.0]


def test_flat_stretch_between_moves_in_one_direction_is_not_an_extremum():
    assert feed([0.0, 1.0, 1.0, 1.0, 2.0]) == [0.0] * 5


def test_flat_stretch_before_a_reversal_keeps_the_plateau_value():
    # plateau at 1.0, then a reversal: the extremum is the last plateau sample
    assert feed([0.0, 1.0, 1.0, 0.5]) == [0.0, 0.0, 0.0, 1.0]


@pytest.mark.parametrize("bad", [dict(V_M=0.0, alpha_star=0.5), dict(V_M=1.0, alpha_star=1.5),
                                 dict(V_M=1.0, alpha_star=0.5, beta=1.0)])
def test_params_are_validated(bad):
    with pytest.raises(ValueError):
        SubOptimalParams(**bad)


def test_alpha_star_while_moving_from_extremum_towards_beta_y1M():
    algo = SubOptimal(SubOptimalParams(V_M=10.0, alpha_star=0.5, beta=0.5))
    algo.step(1.0)              # y1M = 1, sigma = 0.5 > 0, (sigma)(y1M - y1) = 0 -> alpha = 1
    assert algo.last_alpha == 1.0 and algo.last_v == -10.0
    algo.step(2.0)
    algo.step(1.5)              # extremum 2 detected; y1 in (1, 2): alpha*
    assert algo.y1M == 2.0 and algo.last_alpha == 0.5 and algo.last_v == -5.0
    algo.step(0.5)              # below beta y1M = 1: brake with full V_M
    assert algo.last_alpha == 1.0 and algo.last_v == 10.0


def run_double_integrator(params, F, G, T=4.0, dt=1e-4, y0=1.0):
    """y1' = G u + d(t), u' = v, d(t) = (F/3) sin(3 t): so y1'' = phi + G v with |phi| <= F (the
    chain of two integrators the algorithm is designed for). Returns ((max |y1|, max |y1'|)
    over the last second, max per-step |du|)."""
    law = SubOptimalLaw(params)
    law.reset(0.0)
    y, u, du_max, tail = y0, 0.0, 0.0, [0.0, 0.0]
    for k in range(int(round(T / dt))):
        t = k * dt
        u_new = law.step(y, 0.0, 0.0, dt)
        du_max, u = max(du_max, abs(u_new - u)), u_new
        # exact over the period: u held, d integrated analytically
        y += G * u * dt + (F / 9.0) * (math.cos(3.0 * t) - math.cos(3.0 * (t + dt)))
        if t > T - 1.0:
            yd = G * u + (F / 3.0) * math.sin(3.0 * t)
            tail = [max(tail[0], abs(y)), max(tail[1], abs(yd))]
    return tail, du_max


@pytest.mark.parametrize("beta", [0.5, 0.3, 0.0])
def test_double_integrator_with_bounded_drift_converges(beta):
    params = SubOptimalParams(V_M=20.0, alpha_star=0.5, beta=beta)
    (y_tail, yd_tail), du_max = run_double_integrator(params, F=2.0, G=1.0)
    assert y_tail < 1e-4 and yd_tail < 1e-2
    assert du_max <= params.V_M * 1e-4 * (1 + 1e-12)


def test_too_small_gain_does_not_converge():
    params = SubOptimalParams(V_M=1.0, alpha_star=0.5)
    (y_tail, _), _ = run_double_integrator(params, F=2.0, G=1.0)
    assert y_tail > 1e-2


def test_accuracy_is_second_order_in_the_sampling_period():
    params = SubOptimalParams(V_M=20.0, alpha_star=0.5)
    tails = [run_double_integrator(params, 2.0, 1.0, T=3.0, dt=dt)[0][0] for dt in (4e-4, 1e-4)]
    order = math.log(tails[0] / tails[1]) / math.log(4.0)
    assert order > 1.7

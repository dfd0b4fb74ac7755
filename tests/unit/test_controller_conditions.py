"""The convergence-condition checker: published beta = 1/2 form, general beta, worst case."""

import math

import pytest

from controller.conditions import check_conditions, smallest_vm
from controller.suboptimal import SubOptimal, SubOptimalParams


@pytest.mark.parametrize("F, G1, G2, alpha", [(15.5, 0.656, 0.668, 0.5), (1.3, 1.0, 1.0, 0.5),
                                              (2.0, 1.0, 2.0, 1.0), (3.0, 0.5, 1.2, 0.3)])
def test_beta_half_is_the_published_form(F, G1, G2, alpha):
    published = max(F / (alpha * G1), 4 * F / (3 * G1 - alpha * G2))
    assert smallest_vm(F, G1, G2, alpha, 0.5) == pytest.approx(published, rel=1e-12)


def test_notes_parameter_set_needs_vm1_above_47_and_vm2_above_2_6():
    assert smallest_vm(15.5, 0.656, 0.668, 0.5) == pytest.approx(47.26, abs=0.01)
    assert smallest_vm(1.3, 1.0, 1.0, 0.5) == pytest.approx(2.6, abs=1e-9)
    assert check_conditions(15.5, 0.656, 0.668, V_M=60.0, alpha_star=0.5).ok


@pytest.mark.parametrize("V_M, alpha, beta, reason", [
    (40.0, 0.5, 0.5, "V_M=40.0 <= 47.2"),
    (60.0, 1.5, 0.5, "alpha_star=1.5 not in (0, 1]"),
])
def test_failures_say_which_condition(V_M, alpha, beta, reason):
    rep = check_conditions(15.5, 0.656, 0.668, V_M, alpha, beta)
    assert not rep.ok and rep.reason.startswith(reason)


def test_alpha_too_large_for_gain_ratio_has_no_valid_vm():
    # (1 + beta) G1 / ((1 - beta) G2) = 1.5 * 1 / (0.5 * 4) = 0.75 < alpha* = 0.9
    rep = check_conditions(1.0, 1.0, 4.0, V_M=1e9, alpha_star=0.9, beta=0.5)
    assert not rep.ok and math.isinf(rep.vm_min) and rep.alpha_max == pytest.approx(0.75)


@pytest.mark.parametrize("bad", [(-1.0, 1.0, 1.0), (1.0, 0.0, 1.0), (1.0, 2.0, 1.0)])
def test_invalid_bounds_raise(bad):
    with pytest.raises(ValueError):
        check_conditions(*bad, V_M=1.0, alpha_star=0.5)


def worst_case_extrema(V_M, alpha, beta, F, G1, G2, dt=5e-6, T=3.0):
    """y1'' = phi + G v with the adversary of the derivation: phi = F along the motion, G = G2
    when v pushes along the motion and G1 when it brakes. Returns the successive |y1M|, starting with |y1(0)| = 1."""
    algo = SubOptimal(SubOptimalParams(V_M, alpha, beta))
    y, yd, extrema = 1.0, 0.0, [1.0]
    for _ in range(int(T / dt)):
        y1M_before = algo.y1M
        v = algo.step(y)
        if algo.y1M != y1M_before and not math.isnan(y1M_before):
            extrema.append(abs(algo.y1M))
        along = math.copysign(1.0, yd) if yd != 0 else -math.copysign(1.0, y)
        G = G2 if v * along > 0 else G1
        yd += (F * along + G * v) * dt
        y += yd * dt
        if len(extrema) >= 3:
            break
    return extrema


@pytest.mark.parametrize("beta, alpha", [(0.5, 1.0), (0.25, 0.5)])
def test_worst_case_contracts_just_above_vm_min_and_grows_just_below(beta, alpha):
    F, G1, G2 = 1.0, 1.0, 2.0
    vm_min = smallest_vm(F, G1, G2, alpha, beta)
    assert F / (alpha * G1) < vm_min < math.inf     # the second (overshoot) condition binds
    above = worst_case_extrema(1.05 * vm_min, alpha, beta, F, G1, G2)
    below = worst_case_extrema(0.95 * vm_min, alpha, beta, F, G1, G2)
    assert len(above) >= 2 and all(b < a for a, b in zip(above, above[1:]))
    assert len(below) >= 2 and all(b > a for a, b in zip(below, below[1:]))

"""Controller behaviour that the older tests let any mutant through (found with ``make mutation``).

Every expected value is computed by hand from the laws' equations (docstrings of
controller/laws.py and controller/suboptimal.py, the paper's sub-optimal algorithm in
/work/shared/notes/control-design.md), never read back from the code.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from controller.laws import FirstOrderSMC, Limits, PIDLaw, SubOptimalLaw, SuperTwisting
from controller.suboptimal import ExtremumDetector, SubOptimal, SubOptimalParams

DT = 1e-3


# --- super-twisting: u = -k1 |s|^(1/2) sign(s) + w,  w' = -k2 sign(s) ---------------------------

@pytest.mark.parametrize("s_hold, s_back, w_frozen, u_back", [
    # s < 0 held: u = w + k1 wants to grow past hi = 1. Sample 0: w = 0, u = 0 + 1 = 1.0 is not
    # beyond the limit, so w integrates by k2 dt = 0.1. Sample 1: u would be 1.1 > hi, and
    # w' = +k2 pushes further out: w stays 0.1 however long s < 0 lasts.
    # s reverses to 0.25: u = w - k1 sqrt(0.25) = 0.1 - 0.5 = -0.4 at once
    # (a wound-up w = hi would give 1 - 0.5 = +0.5 and need 9 more samples to unwind).
    (-1.0, +0.25, +0.1, -0.4),
    (+1.0, -0.25, -0.1, +0.4),   # the mirror image at lo = -1
])
def test_super_twisting_w_freezes_at_the_first_saturated_sample(s_hold, s_back, w_frozen, u_back):
    law = SuperTwisting(k1=1.0, k2=100.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(1000):
        law.step(s_hold, 0.0, 0.0, DT)
    assert law.u == math.copysign(1.0, -s_hold)
    assert law.w == pytest.approx(w_frozen, abs=1e-12)
    assert law.step(s_back, 0.0, 0.0, DT) == pytest.approx(u_back, abs=1e-12)


def test_super_twisting_integrates_w_while_not_saturated():
    # no limits: w(k) = -k2 k dt sign(s), u = w - k1 sqrt|s| sign(s); s = -4 held for 3 samples:
    # u(0) = 0 + 2*2 = 4 (w is updated after u), then 4.5, 5.0; w = 1.5 afterwards
    law = SuperTwisting(k1=2.0, k2=500.0)
    law.reset(0.0)
    assert [law.step(-4.0, 0.0, 0.0, DT) for _ in range(3)] == pytest.approx([4.0, 4.5, 5.0])
    assert law.w == pytest.approx(1.5)


def test_super_twisting_direction_flips_both_terms():
    # direction -1 (force channel): u = +k1 sqrt|s| sign(s) + w, w' = +k2 sign(s)
    law = SuperTwisting(k1=2.0, k2=500.0, direction=-1.0)
    law.reset(1.0)
    assert law.step(4.0, 0.0, 0.0, DT) == pytest.approx(1.0 + 2.0 * 2.0)
    assert law.w == pytest.approx(1.0 + 500.0 * DT)


def test_super_twisting_reset_clips_w_and_u_to_the_limits():
    law = SuperTwisting(k1=1.0, k2=1.0, limits=Limits(-2.0, 2.0))
    law.reset(5.0)
    assert (law.w, law.u) == (2.0, 2.0)
    assert law.step(0.0, 0.0, 0.0, DT) == 2.0   # s = 0: neither term acts


def test_limits_and_parameters_are_frozen():
    # shared by several laws and channels: nobody may retune one in place
    with pytest.raises(dataclasses.FrozenInstanceError):
        Limits(-1.0, 1.0).hi = 2.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        SubOptimalParams(V_M=1.0, alpha_star=0.5).V_M = 2.0


# --- sub-optimal law: u = integral of v, |v| = alpha V_M -----------------------------------------

def test_suboptimal_law_reset_restarts_the_extremum_detector():
    law = SubOptimalLaw(SubOptimalParams(V_M=10.0, alpha_star=0.5))
    law.reset(0.0)
    for s in (1.0, 2.0, 3.0):
        law.step(s, 0.0, 0.0, DT)
    law.reset(2.0)
    # a fresh detector takes y1M = y1(0) = -1 (a kept one would see the reversal 3 -> -1 and
    # take y1M = 3); sigma = -1 + 0.5 = -0.5 < 0 and alpha = 1, so v = +V_M
    assert law.step(-1.0, 0.0, 0.0, DT) == pytest.approx(2.0 + 10.0 * DT)
    assert law.algo.y1M == -1.0


def test_suboptimal_law_starts_from_zero_before_any_reset():
    law = SubOptimalLaw(SubOptimalParams(V_M=10.0, alpha_star=0.5))
    assert (law.u, law.v) == (0.0, 0.0)
    assert law.step(-1.0, 0.0, 0.0, DT) == pytest.approx(10.0 * DT)   # 0 + V_M dt


def test_suboptimal_law_reset_clears_v():
    law = SubOptimalLaw(SubOptimalParams(V_M=10.0, alpha_star=0.5))
    law.reset(0.0)
    law.step(-1.0, 0.0, 0.0, DT)
    law.reset(0.5)
    assert (law.u, law.v) == (0.5, 0.0)


# --- first-order SMC and PID ----------------------------------------------------------------------

def test_first_order_smc_direction_and_limits():
    law = FirstOrderSMC(K=2.0, direction=-1.0, limits=Limits(-10.0, 4.0))
    law.reset(3.0)
    # u = u0 - direction K sign(s) = 3 + 2 sign(s), clipped to hi = 4
    assert [law.step(s, 0, 0, DT) for s in (1.0, -1.0)] == [4.0, 1.0]


def test_pid_terms_and_direction():
    # u = u0 - direction (kp e + ki I + kd e'), I = sum of e dt over the samples before this one
    law = PIDLaw(kp=2.0, ki=3.0, kd=0.5, direction=-1.0)
    law.reset(1.0)
    assert law.step(0.0, 0.5, 0.2, 0.1) == pytest.approx(1.0 + (1.0 + 0.0 + 0.1))
    assert law.step(0.0, 0.5, 0.0, 0.1) == pytest.approx(1.0 + (1.0 + 3.0 * 0.05))
    assert law.integral == pytest.approx(0.1)


def test_pid_freezes_the_integral_at_the_low_limit_and_not_when_e_pulls_back():
    law = PIDLaw(kp=1.0, ki=1.0, kd=0.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(10):
        law.step(0.0, 5.0, 0.0, 0.1)       # u = -5 - I: saturated low, e pushes further out
    assert law.u == -1.0 and law.integral == 0.0
    law.step(0.0, -0.5, 0.0, 0.1)          # e < 0 pulls u back in: integrates
    assert law.integral == pytest.approx(-0.05)


def test_pid_integrates_while_saturated_if_e_pulls_back():
    # saturated high by the kd term while e = 0.2 > 0 asks for less u: the integral goes on
    # (only an e that pushes u further out freezes it)
    law = PIDLaw(kp=1.0, ki=1.0, kd=10.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    assert law.step(0.0, 0.2, -1.0, 0.1) == 1.0   # raw = -(0.2 - 10) = 9.8: saturated high
    assert law.integral == pytest.approx(0.02)


def test_pid_reset_clears_the_integral():
    law = PIDLaw(kp=1.0, ki=1.0, kd=0.0)
    law.reset(0.0)
    law.step(0.0, 1.0, 0.0, 0.1)
    law.reset(2.0)
    assert (law.u, law.integral) == (2.0, 0.0)
    assert law.step(0.0, 0.0, 0.0, 0.1) == 2.0


# --- the sub-optimal algorithm: v = -alpha V_M sign(y1 - beta y1M) ------------------------------

def test_v_is_zero_exactly_on_beta_y1M():
    algo = SubOptimal(SubOptimalParams(V_M=10.0, alpha_star=0.5, beta=0.5))
    algo.step(1.0)
    algo.step(2.0)
    assert algo.step(1.0) == 0.0    # y1M = 2 detected, sigma = 1 - 0.5 * 2 = 0


def test_alpha_star_on_the_way_down_from_a_negative_extremum():
    algo = SubOptimal(SubOptimalParams(V_M=10.0, alpha_star=0.25, beta=0.5))
    algo.step(-1.0)
    algo.step(-2.0)
    # y1M = -2; y1 = -1.5: sigma = -1.5 + 1 = -0.5 < 0, (sigma)(y1M - y1) = (-0.5)(-0.5) > 0
    assert algo.step(-1.5) == pytest.approx(+0.25 * 10.0)
    assert algo.last_alpha == 0.25


@pytest.mark.parametrize("ok", [dict(V_M=1e-9, alpha_star=1.0), dict(V_M=1.0, alpha_star=1e-9),
                                dict(V_M=1.0, alpha_star=0.5, beta=0.0)])
def test_params_at_the_edges_of_their_ranges_are_accepted(ok):
    assert SubOptimalParams(**ok).V_M == ok["V_M"]


@pytest.mark.parametrize("bad", [dict(V_M=-1.0, alpha_star=0.5), dict(V_M=1.0, alpha_star=0.0),
                                 dict(V_M=1.0, alpha_star=0.5, beta=-0.1)])
def test_params_out_of_range_are_refused(bad):
    with pytest.raises(ValueError, match="invalid sub-optimal parameters"):
        SubOptimalParams(**bad)


def test_extremum_detector_after_a_fall():
    det = ExtremumDetector()
    # falls to -1, rises: y1M = -1 once the rise is seen; a flat step, then a fall: the plateau
    assert [det.update(y) for y in (0.0, -1.0, 0.5, 0.5, 0.0)] == [0.0, 0.0, -1.0, -1.0, 0.5]


@pytest.mark.parametrize("law, u_first", [
    (SubOptimalLaw(SubOptimalParams(V_M=10.0, alpha_star=0.5)), 10.0 * DT),   # 0 + V_M dt
    (FirstOrderSMC(K=2.0), 2.0),                                             # 0 - K sign(-1)
    (SuperTwisting(k1=2.0, k2=500.0), 2.0 * 2.0),                            # 0 + k1 sqrt(4)
    (PIDLaw(kp=2.0, ki=3.0, kd=0.0), -2.0 * 0.5),                            # 0 - kp e - ki 0
])
def test_a_law_stepped_before_any_reset_starts_from_u_0_and_direction_1(law, u_first):
    # s = -4 (sliding laws) and e = 0.5 (PID): u from u0 = w = I = 0 with direction +1
    s = -1.0 if isinstance(law, (SubOptimalLaw, FirstOrderSMC)) else -4.0
    assert law.step(s, 0.5, 0.0, DT) == pytest.approx(u_first)


def test_pid_a_small_error_pushing_into_the_limit_still_freezes_the_integral():
    # u = -(10 e) = 2 > hi for e = -0.2: saturated high and e pushes further: no integration
    law = PIDLaw(kp=10.0, ki=1.0, kd=0.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    assert law.step(0.0, -0.2, 0.0, 0.1) == 1.0 and law.integral == 0.0


def test_pid_a_small_error_pulling_back_from_the_low_limit_integrates():
    # saturated low by the kd term (u = -(e + 10 e') = -9.8), e = -0.2 asks for more u: integrate
    law = PIDLaw(kp=1.0, ki=1.0, kd=10.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    assert law.step(0.0, -0.2, 1.0, 0.1) == -1.0
    assert law.integral == pytest.approx(-0.02)

"""Channel laws: saturation, anti-windup, the baselines on a first-order plant."""

import math

import pytest

from controller.laws import FirstOrderSMC, Limits, PIDLaw, SubOptimalLaw, SuperTwisting
from controller.suboptimal import SubOptimalParams


def test_suboptimal_clamps_u_and_does_not_wind_up():
    law = SubOptimalLaw(SubOptimalParams(V_M=100.0, alpha_star=0.5), limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(1000):                 # s < 0 for a long time: u wants to grow
        law.step(-1.0, 0.0, 0.0, 1e-3)
    assert law.u == 1.0
    law.step(1.0, 0.0, 0.0, 1e-3)         # s crossed zero: v < 0
    assert law.u == pytest.approx(1.0 - 100.0 * 1e-3)  # leaves the limit at once: no wind-up


def test_direction_flips_the_sign_of_v():
    law = SubOptimalLaw(SubOptimalParams(V_M=10.0, alpha_star=0.5), direction=-1.0)
    law.reset(0.0)
    assert law.step(1.0, 0.0, 0.0, 0.1) == pytest.approx(+1.0)


def test_first_order_smc_switches_around_u0():
    law = FirstOrderSMC(K=2.0, limits=Limits(-10, 10))
    law.reset(3.0)
    assert [law.step(s, 0, 0, 1e-3) for s in (1.0, -1.0, 0.0)] == [1.0, 5.0, 3.0]


def first_order_plant(law, d=lambda t: 0.5 * math.sin(t), s0=1.0, dt=1e-3, T=5.0):
    """s' = u + d(t): every law should drive s to zero; returns max |s| over the last second."""
    law.reset(0.0)
    s, tail = s0, 0.0
    for k in range(int(T / dt)):
        u = law.step(s, s, 0.0, dt)
        s += (u + d(k * dt)) * dt
        if k * dt > T - 1.0:
            tail = max(tail, abs(s))
    return tail


@pytest.mark.parametrize("law, tol", [
    (SuperTwisting(k1=3.0, k2=5.0), 1e-4),
    (FirstOrderSMC(K=2.0), 5e-3),
    (PIDLaw(kp=20.0, ki=50.0, kd=0.0), 5e-2),
])
def test_baselines_regulate_a_first_order_plant(law, tol):
    assert first_order_plant(law) < tol


def test_super_twisting_stops_integrating_into_the_limit():
    law = SuperTwisting(k1=1.0, k2=100.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(1000):
        law.step(-1.0, 0.0, 0.0, 1e-3)
    assert law.u == 1.0 and law.w <= 1.0


def test_pid_conditional_integration_under_saturation():
    law = PIDLaw(kp=1.0, ki=1.0, kd=0.0, limits=Limits(-1.0, 1.0))
    law.reset(0.0)
    for _ in range(100):
        law.step(0.0, -5.0, 0.0, 0.1)      # e = -5: u = +5 + ... saturated high
    assert law.u == 1.0 and law.integral == 0.0
    law.step(0.0, 0.5, 0.0, 0.1)           # error reverses: integrates again
    assert law.integral == pytest.approx(0.05)

"""python-control views: manifold time constant, PID margins against independent checks."""

import numpy as np
import pytest

from bridge.config.scenario import linear_summary, load_scenario
from controller.linear import manifold_time_constant, pid_margins


@pytest.mark.parametrize("c", [0.5, 5.0, 20.0])
def test_manifold_time_constant_is_one_over_c(c):
    assert manifold_time_constant(c) == pytest.approx(1.0 / c)


def test_pid_margins_agree_with_the_characteristic_polynomial():
    # plant G/s^2, PID kd s^2 + kp s + ki over s: closed loop s^3 + G kd s^2 + G kp s + G ki
    G, kp, ki, kd = 0.66, 400.0, 400.0, 40.0
    m = pid_margins(kp, ki, kd, [G], [1.0, 0.0, 0.0])
    roots = np.roots([1.0, G * kd, G * kp, G * ki])
    assert m["closed_loop_stable"] == bool(np.all(roots.real < 0)) is True
    assert 0 < m["phase_margin_deg"] < 180


def test_unstable_pid_is_reported_unstable():
    # Routh: s^3 + a2 s^2 + a1 s + a0 stable iff a2 a1 > a0; here 0.1 * 1 < 10
    assert pid_margins(1.0, 10.0, 0.1, [1.0], [1.0, 0.0, 0.0])["closed_loop_stable"] is False


def test_friction_pid_is_linearly_stable_so_its_hunting_is_the_friction():
    m = linear_summary(load_scenario("friction-1dof"), "pid")
    assert m["pid_closed_loop_stable"] is True and m["pid_phase_margin_deg"] > 30

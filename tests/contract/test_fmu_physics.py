"""Plant physics of the FMUs against the independent references in tests/reference_models.py."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fixtures_fmu import VERSIONS
from reference_models import Robot, drive_switch, robot_kkt, robot_slip, robot_switch, simulate_switch
from scipy.optimize import brentq

from bridge.plant.fmu_plant import FmuPlant

H = 1e-3   # communication step [s]


def run(plant: FmuPlant, inputs, n: int, h: float = H) -> list[dict]:
    plant.initialize()
    return [plant.step(k * h, h, inputs(k * h)) for k in range(n)]


@pytest.mark.parametrize("sigma", [1, -1])
@pytest.mark.parametrize("case", [
    Robot(), Robot(m1=1.0, m2=1.0), Robot(mu_s=0.3, v_s=0.05, b=0.4),
    Robot(gamma=-0.7, m1=0.5, m2=3.0, mu=0.3, mu_s=0.3),
])
def test_reduced_model_equals_cartesian_kkt(case, sigma):
    """The reduction (14) used as reference agrees with the Cartesian equations (tolerance 1e-12)."""
    for u1, u2, v in [(4.0, 1.0, 0.3), (-2.0, 20.0, -0.05), (1.0, -3.0, 1e-3)]:
        a_r, l_r = robot_slip(case, u1, u2, v, sigma)
        a_k, l_k = robot_kkt(case, u1, u2, v, sigma)
        assert a_r == pytest.approx(a_k, rel=1e-12, abs=1e-12)
        assert l_r == pytest.approx(l_k, rel=1e-12, abs=1e-12)


SLIP_CASES = {
    "mass": (Robot(m1=1.0, m2=1.0), {}),
    "cartesian": (Robot(), {}),
    "cartesian-stribeck-viscous": (Robot(mu_s=0.25, v_s=0.05, b=0.3), {"mu_s": 0.25, "v_s": 0.05, "b": 0.3}),
}


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("case", SLIP_CASES)
def test_robot_slip_matches_reduced_model(case, version):
    """Sliding all the way (q1_dot > 0), the FMU follows (14) integrated by scipy: |err| < 1e-9."""
    p, extra = SLIP_CASES[case]
    params = {"m1": p.m1, "m2": p.m2, "q1_dot_start": 0.5, **extra}
    u = lambda t: (4.0 + 1.5 * math.sin(6.0 * t), 2.0 * math.cos(3.0 * t))
    n = 500
    ref = simulate_switch(robot_switch(p), 0.0, 0.5, u, H, n)
    with FmuPlant("ConstrainedRobot", version, params) as plant:
        out = run(plant, lambda t: dict(zip(("u1", "u2"), u(t))), n)
    q1 = np.array([o["q1"] for o in out])
    v = np.array([o["q1_dot"] for o in out])
    assert v.min() > 0.1 and ref[1:, 3].max() == 0.0   # really in slip throughout
    np.testing.assert_allclose(q1, ref[1:, 1], rtol=0, atol=1e-9)
    np.testing.assert_allclose(v, ref[1:, 2], rtol=0, atol=1e-9)
    last = n - 1
    a, lam = robot_slip(p, *u(last * H), v[-1], 1)
    assert out[-1]["lambda"] == pytest.approx(lam, abs=1e-9)
    assert out[-1]["friction"] == pytest.approx(-p.coefficient(v[-1]) * abs(lam) - p.b * p.k * v[-1], abs=1e-9)
    assert out[-1]["q2"] == pytest.approx(p.gamma * q1[-1], abs=1e-15)


@pytest.mark.parametrize("version", VERSIONS)
def test_robot_stays_exactly_stuck_below_breakaway(version):
    p = Robot(mu_s=0.2)
    limit = p.mu_s * (p.g_bar - 1.0)
    u1 = p.g_star / p.k + 0.999 * limit         # applied tangential force just below mu_s |lambda|
    with FmuPlant("ConstrainedRobot", version, {"mu_s": 0.2, "q1_start": 0.25}) as plant:
        out = run(plant, lambda t: {"u1": u1 * (1 - 0.5 * math.sin(40 * t) ** 2), "u2": 1.0}, 5000)
    assert all(o["q1"] == 0.25 and o["q1_dot"] == 0.0 and o["stuck"] == 1.0 for o in out)
    assert out[-1]["lambda"] == pytest.approx(p.g_bar - 1.0, abs=1e-12)


@pytest.mark.parametrize("version", VERSIONS)
def test_robot_breaks_away_with_analytic_acceleration(version):
    p = Robot()
    u1 = p.g_star / p.k + 1.01 * p.mu_s * p.g_bar   # just above the static limit
    a, _ = robot_slip(p, u1, 0.0, 0.0, 1)
    with FmuPlant("ConstrainedRobot", version) as plant:
        out = run(plant, lambda t: {"u1": u1, "u2": 0.0}, 100)
    t = 100 * H
    assert a > 0
    assert out[-1]["stuck"] == 0.0
    assert out[-1]["q1_dot"] == pytest.approx(a * t, rel=1e-12)
    assert out[-1]["q1"] == pytest.approx(0.5 * a * t * t, rel=1e-12)


@pytest.mark.parametrize("version", VERSIONS)
@pytest.mark.parametrize("model", ["ConstrainedRobot", "FrictionDrive1D"])
def test_velocity_reversals_under_periodic_force(model, version):
    """Sign changes of the velocity equal those of the event-driven reference (no chatter)."""
    omega, n = 2 * math.pi * 2.0, 2000     # 2 Hz over 2 s
    if model == "ConstrainedRobot":
        p = Robot(mu_s=0.2)
        u = lambda t: (p.g_star / p.k + 6.0 * math.cos(omega * t), 0.0)
        sys, params, vname, names = robot_switch(p), {"mu_s": 0.2}, "q1_dot", ("u1", "u2")
    else:
        u = lambda t: (4.0 * math.cos(omega * t),)
        sys, params, vname, names = drive_switch(), {}, "x2", ("u",)
    ref = simulate_switch(sys, 0.0, 0.0, u, H, n)
    with FmuPlant(model, version, params) as plant:
        out = run(plant, lambda t: dict(zip(names, u(t))), n)
    v = np.array([o[vname] for o in out])

    def sign_changes(x):
        s = np.sign(x[x != 0.0])
        return int(np.count_nonzero(s[1:] != s[:-1]))

    assert sign_changes(ref[1:, 2]) >= 6
    assert sign_changes(v) == sign_changes(ref[1:, 2])
    np.testing.assert_allclose(v, ref[1:, 2], atol=1e-8)


@pytest.mark.parametrize("version", VERSIONS)
def test_drive_friction_follows_stribeck_curve(version):
    """Coasting from 0.5 m/s with u = 0: friction == -C(x2) at every sample until it sticks."""
    Cc, Cs, v_s = 1.0, 1.5, 0.1
    with FmuPlant("FrictionDrive1D", version, {"x2_start": 0.5}) as plant:
        out = run(plant, lambda t: {"u": 0.0}, 600)
    slip = [o for o in out if o["stuck"] == 0.0]
    assert len(slip) > 100 and out[-1]["stuck"] == 1.0 and out[-1]["x2"] == 0.0
    for o in slip:
        assert o["friction"] == pytest.approx(-(Cc + (Cs - Cc) * math.exp(-(o["x2"] / v_s) ** 2)), rel=1e-13)


@pytest.mark.parametrize("version", VERSIONS)
def test_drive_steady_state_velocity(version):
    """With viscous damping the velocity settles where u = C(v) + b v (root by scipy)."""
    u, b = 2.0, 1.0
    C = lambda v: 1.0 + 0.5 * math.exp(-(v / 0.1) ** 2)
    v_ss = brentq(lambda v: C(v) + b * v - u, 0.2, 2.0)
    with FmuPlant("FrictionDrive1D", version, {"b": b}) as plant:
        out = run(plant, lambda t: {"u": u}, 20000)
    assert out[-1]["x2"] == pytest.approx(v_ss, rel=1e-7)   # settles as exp(-t b/m): 2e-9 at 20 s
    assert out[-1]["friction"] == pytest.approx(-C(v_ss), rel=1e-7)

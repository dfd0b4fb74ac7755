"""Independent Python references for the plant FMUs (never a transcription of the C code).

* :func:`robot_slip` — the reduced model (12)/(14) of Bartolini & Punta in the coordinate
  q1, solved as two candidate 2x2 linear systems with numpy (one per sign of lambda);
* :func:`robot_kkt` — the same instant from the Cartesian equations M q'' = tau + G + f + f_f
  with the constraint J q'' = 0 as a 3x3 KKT system (checks the reduction itself);
* :func:`simulate_switch` — an event-driven stick/slip simulation with scipy's ``solve_ivp``
  (DOP853, velocity-zero events) under zero-order-hold inputs.

Convention (the one the FMU implements, see fmu_src/c/model_constrained_robot.c): J is the unit
normal [-gamma, 1]/k, so lambda is the normal force in N and
    mbar = gamma (m2 - m1)/k,  gbar = m2 g/k,  k = sqrt(1 + gamma^2).
The paper prints 1 + gamma^2 instead of k in the denominators of mbar and gbar; with its own
normalized J (and the friction magnitude mu |lambda|) that is inconsistent, and
:func:`robot_kkt` confirms the k form.  Friction acts on the tangential speed v_t = k q1'.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.integrate import solve_ivp


@dataclass(frozen=True)
class Robot:
    """ConstrainedRobot parameters (SI units); defaults as in fmu_src/variables.py."""

    m1: float = 1.5
    m2: float = 1.0
    gamma: float = 0.2
    mu: float = 0.15
    mu_s: float = 0.15
    v_s: float = 0.1
    b: float = 0.0
    g: float = 9.81

    @property
    def k(self) -> float:
        return math.sqrt(1.0 + self.gamma ** 2)

    @property
    def m_star(self) -> float:
        return self.m1 + self.gamma ** 2 * self.m2

    @property
    def g_star(self) -> float:
        return self.gamma * self.m2 * self.g

    @property
    def m_bar(self) -> float:
        return self.gamma * (self.m2 - self.m1) / self.k

    @property
    def g_bar(self) -> float:
        return self.m2 * self.g / self.k

    def coefficient(self, q1_dot: float) -> float:
        """Friction coefficient C(v_t), Stribeck form, v_t = k q1_dot [m/s]."""
        return self.mu + (self.mu_s - self.mu) * math.exp(-(self.k * q1_dot / self.v_s) ** 2)


def robot_slip(p: Robot, u1: float, u2: float, q1_dot: float, sigma: int) -> tuple[float, float]:
    """(q1'' [m/s2], lambda [N]) in slip with direction sigma, from (14).

    m* q1'' + k sigma C s lambda = -g* + k u1 - k b v_t   and   -mbar q1'' + lambda = gbar - u2,
    for s = sign(lambda) = +1 or -1; the candidate whose lambda has sign s is returned.
    """
    C, vt = p.coefficient(q1_dot), p.k * q1_dot
    rhs = np.array([-p.g_star + p.k * u1 - p.k * p.b * vt, p.g_bar - u2])
    found = []
    for s in (1.0, -1.0):
        A = np.array([[p.m_star, p.k * sigma * C * s], [-p.m_bar, 1.0]])
        a, lam = np.linalg.solve(A, rhs)
        if s * lam >= 0.0:
            found.append((float(a), float(lam)))
    assert len(found) >= 1, "no consistent candidate"
    return found[0]


def robot_kkt(p: Robot, u1: float, u2: float, q1_dot: float, sigma: int) -> tuple[float, float]:
    """(q1'', lambda) from the Cartesian KKT system, with |lambda| resolved by fixed point."""
    k = p.k
    M = np.diag([p.m1, p.m2])
    J = np.array([-p.gamma, 1.0]) / k
    t = np.array([1.0, p.gamma]) / k
    tau = np.array([1.0, p.gamma]) * u1 / k + J * u2
    G = np.array([0.0, -p.m2 * p.g])
    lam = p.g_bar - u2
    for _ in range(200):
        f_t = -sigma * p.coefficient(q1_dot) * abs(lam) - p.b * k * q1_dot
        K = np.block([[M, -J[:, None]], [J[None, :], np.zeros((1, 1))]])
        sol = np.linalg.solve(K, np.concatenate([tau + G + t * f_t, [0.0]]))
        lam_new = sol[2]
        if abs(lam_new - lam) < 1e-15 * max(1.0, abs(lam)):
            break
        lam = lam_new
    return float(sol[0]), float(sol[2])   # x'' = q1''


@dataclass(frozen=True)
class Switch1D:
    """A one-DOF stick/slip system: accel(x, v, sigma, u), applied(x, u), limit(x, u)."""

    accel: Callable[[float, float, int, tuple], float]
    applied: Callable[[float, tuple], float]
    limit: Callable[[float, tuple], float]


def robot_switch(p: Robot) -> Switch1D:
    return Switch1D(
        accel=lambda x, v, s, u: robot_slip(p, u[0], u[1], v, s)[0],
        applied=lambda x, u: u[0] - p.g_star / p.k,
        limit=lambda x, u: p.mu_s * abs(p.g_bar - u[1]),
    )


def drive_switch(m=1.0, k_s=0.0, b=0.0, Cc=1.0, Cs=1.5, v_s=0.1) -> Switch1D:
    """FrictionDrive1D: x2' = (-k_s x1 - b x2 + u - C(x2) sign x2)/m."""
    C = lambda v: Cc + (Cs - Cc) * math.exp(-(v / v_s) ** 2)
    return Switch1D(
        accel=lambda x, v, s, u: (-k_s * x - b * v + u[0] - s * C(v)) / m,
        applied=lambda x, u: u[0] - k_s * x,
        limit=lambda x, u: Cs,
    )


def simulate_switch(sys: Switch1D, x0: float, v0: float, inputs: Callable[[float], tuple],
                    h: float, n: int) -> np.ndarray:
    """Event-driven reference: rows (t, x, v, stuck) at t = k h, inputs held over each step."""
    x, v = x0, v0
    mode = 0 if v == 0.0 else (1 if v > 0 else -1)
    rows = [(0.0, x, v, float(mode == 0))]
    for i in range(n):
        t, t_end, u = i * h, (i + 1) * h, inputs(i * h)
        for _ in range(10):
            if mode == 0:
                if abs(sys.applied(x, u)) <= sys.limit(x, u):
                    break
                mode = 1 if sys.applied(x, u) > 0 else -1
            sigma = mode
            event = lambda tt, y: y[1] if abs(tt - t) > 1e-15 else sigma   # ignore t0 root
            event.terminal, event.direction = True, -sigma
            sol = solve_ivp(lambda tt, y: [y[1], sys.accel(y[0], y[1], sigma, u)], (t, t_end),
                            [x, v], method="DOP853", rtol=1e-12, atol=1e-14, events=event)
            x, v = sol.y[0, -1], sol.y[1, -1]
            if sol.status == 1:
                t, x, v, mode = sol.t_events[0][0], sol.y_events[0][0][0], 0.0, 0
                if t_end - t <= 1e-15:
                    break
                continue
            break
        rows.append((t_end, x, v, float(mode == 0)))
    return np.array(rows)

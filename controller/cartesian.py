"""Force/position controller of the constrained mechanism (paper sections 3.1 and 3.2).

Reduced model (14):  m* q1'' = -g* + k (u1 - mu |lambda| sign q1'),  lambda = mbar q1'' + gbar - u2,
with m* = m1 + gamma^2 m2, g* = gamma g2, k = sqrt(1 + gamma^2), g2 = m2 g (gravity along -y) and
mbar = gamma (m2 - m1) / k, gbar = g2 / k. The paper prints (1 + gamma^2) in these two
denominators, which holds for the unnormalized normal [-gamma, 1]; with its unit-norm
J = [-gamma, 1] / k (so that lambda is the normal force and the friction is mu |lambda|) the
projection on J' gives the denominator k. The plant FMU uses the exact form, so does the
controller.

Sliding outputs (15), known masses::

    s1 = (q1' - q1d') + c (q1 - q1d)
    s2 = integral(lambda - lambda_d) - mbar (q1' - q1d')        [N s]

The -mbar (q1' - q1d') term removes q1'' (and with it the friction) from s2' (the decoupling);
``decoupling=False`` drops it to show the coupling. Sliding outputs (16), masses unknown, u2
measured::

    u2_hat = -lambda_d + mbar_hat q1d'' + gbar_hat,   s2 = integral(u2_hat - u2)
    Theta_hat' = -Gamma X (lambda - lambda_d),  Theta = [mbar, gbar],  X = [-q1d'', -1]

The paper adapts mbar only (X = -q1d''); gbar = m2 g / (1 + gamma^2) depends on the unknown m2
as well, so without its own regressor entry lambda would settle at lambda_d + (gbar - gbar_hat).
Gamma_g = 0 recovers the paper's law.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

from controller.references import LambdaRef


@dataclass(frozen=True)
class RobotModel:
    """What the controller believes about the plant: masses m1, m2 [kg], slope gamma [1],
    friction coefficient mu [1], gravity g [m/s^2]."""

    m1: float
    m2: float
    gamma: float
    mu: float
    g: float

    @property
    def k(self) -> float:
        """sqrt(1 + gamma^2) [1]."""
        return math.sqrt(1.0 + self.gamma ** 2)

    @property
    def m_star(self) -> float:
        """m* = m1 + gamma^2 m2 [kg]."""
        return self.m1 + self.gamma ** 2 * self.m2

    @property
    def g_star(self) -> float:
        """g* = g1 + gamma g2 = gamma m2 g [N]."""
        return self.gamma * self.m2 * self.g

    @property
    def mbar(self) -> float:
        """mbar = gamma (m2 - m1) / k [kg] (see the module text for the denominator)."""
        return self.gamma * (self.m2 - self.m1) / self.k

    @property
    def gbar(self) -> float:
        """gbar = (g2 - gamma g1) / k = m2 g / k [N]."""
        return self.m2 * self.g / self.k


@dataclass(frozen=True)
class Adaptation:
    """Adaptation gains of Theta_hat' = -Gamma X (lambda - lambda_d).

    gamma_m : float  gain on mbar_hat [s^3/m^2] (regressor -q1d'');
    gamma_g : float  gain on gbar_hat [1/s] (regressor -1; 0 gives the paper's law).
    """

    gamma_m: float
    gamma_g: float


class CartesianController:
    """Two channels (u1 position, u2 force) on the sliding outputs (15) or (16).

    law1, law2 are channel laws (``controller.laws``); direction +1 for u1, -1 for u2.
    """

    command_names = ("u1", "u2")

    def __init__(self, model: RobotModel, q_ref, lam_ref: LambdaRef, c: float, law1, law2,
                 u0: tuple[float, float], decoupling: bool = True,
                 adaptation: Adaptation | None = None) -> None:
        self.model, self.q_ref, self.lam_ref, self.c = model, q_ref, lam_ref, c
        self.law1, self.law2, self.u0 = law1, law2, u0
        self.decoupling, self.adaptation = decoupling, adaptation
        self.measurement_names = ("q1", "q1_dot", "lambda") + (("u2",) if adaptation else ())
        self.reset()

    def reset(self) -> None:
        """Back to t = 0: integrators empty, commands u(0)."""
        self.law1.reset(self.u0[0])
        self.law2.reset(self.u0[1])
        self.mbar_hat, self.gbar_hat = self.model.mbar, self.model.gbar
        self._integral = 0.0
        self._prev: float | None = None  # integrand of s2 at the previous sample (None first)
        self._sig = {"s1": 0.0, "s2": 0.0, "q1_ref": 0.0, "lambda_ref": 0.0}

    def initial_command(self) -> dict[str, float]:
        """u(0): gravity compensation on u1 and the configured u2(0) [N]."""
        return {"u1": self.law1.u, "u2": self.law2.u}

    def step(self, t: float, meas: Mapping[str, float], dt: float) -> dict[str, float]:
        """One control period: sample at t [s], command held over [t, t + dt)."""
        qd, qd1, qd2, _ = self.q_ref.at(t)
        lam_d, _ = self.lam_ref.at(t)
        lam = meas["lambda"]
        e, e_dot = meas["q1"] - qd, meas["q1_dot"] - qd1
        s1 = e_dot + self.c * e
        if self.adaptation is None:
            s2 = self._integrate(lam - lam_d, 0.0, dt)
            if self.decoupling:
                s2 -= self.model.mbar * e_dot
        else:
            u2_hat = -lam_d + self.mbar_hat * qd2 + self.gbar_hat
            s2 = self._integrate(u2_hat, meas["u2"], dt)
            self._adapt(qd2, lam - lam_d, dt)
        u1 = self.law1.step(s1, e, e_dot, dt)
        u2 = self.law2.step(s2, lam - lam_d, 0.0, dt)
        sig = self._sig
        sig["s1"], sig["s2"], sig["q1_ref"], sig["lambda_ref"] = s1, s2, qd, lam_d
        return {"u1": u1, "u2": u2}

    def _integrate(self, smooth: float, held: float, dt: float) -> float:
        """Integral of (smooth - held) up to now: trapezoid on the smooth part, exact on the
        held part (``held`` is the input applied over the last period, zero-order hold)."""
        if self._prev is not None:
            self._integral += (0.5 * (smooth + self._prev) - held) * dt
        self._prev = smooth
        return self._integral

    def _adapt(self, qd2: float, lam_err: float, dt: float) -> None:
        """Theta_hat' = -Gamma X (lambda - lambda_d) with X = [-q1d'', -1] (explicit Euler)."""
        a = self.adaptation
        assert a is not None  # called only by the adaptive variant
        self.mbar_hat += a.gamma_m * qd2 * lam_err * dt
        self.gbar_hat += a.gamma_g * lam_err * dt

    def signals(self) -> dict[str, float]:
        """Sliding outputs s1 [m/s], s2 [N s], references q1_ref [m], lambda_ref [N] (and the
        estimates mbar_hat [kg], gbar_hat [N] when adaptive) after the last step."""
        out = dict(self._sig)
        if self.adaptation is not None:
            out["mbar_hat"], out["gbar_hat"] = self.mbar_hat, self.gbar_hat
        return out

    def hold(self) -> None:
        """Measurements lost: keep the last command, integrate nothing."""

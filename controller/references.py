"""Reference generators: q1d(t) with derivatives up to the third, lambda_d(t) with its first.

All are small frozen dataclasses with ``at(t)`` returning plain floats (called once per control
period in the hot path, so no arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class PointToPoint:
    """q1d(t) = q_f [1 - (1 + w t + (w t)^2 / 2) e^(-w t)] [m], t >= 0.

    Zero initial velocity and acceleration; the derivatives follow from
    q1d' = q_f w^3 t^2 e^(-w t) / 2.

    q_f : float  final position [m];  w : float  rate [1/s], > 0.
    """

    q_f: float
    w: float

    def at(self, t: float) -> tuple[float, float, float, float]:
        """(q1d [m], q1d' [m/s], q1d'' [m/s^2], q1d''' [m/s^3]) at time t [s]."""
        w, x = self.w, self.w * t
        e = math.exp(-x)
        k = 0.5 * self.q_f * w * w * w  # q1d' = k t^2 e^(-w t)
        q = self.q_f * (1.0 - (1.0 + x + 0.5 * x * x) * e)
        qd = k * t * t * e
        qdd = k * t * (2.0 - x) * e
        qddd = k * (2.0 - 4.0 * x + x * x) * e
        return q, qd, qdd, qddd


@dataclass(frozen=True)
class Reversing:
    """A back-and-forth reference q1d(t) = q_0 + A (1 - cos(2 pi f t)) [m].

    Starts at rest (q1d'(0) = 0) and reverses direction twice per period 1/f, so the mass
    slides through every friction reversal at a nonzero acceleration.

    q_0 : float  offset [m];  amplitude : float  A [m];  frequency : float  f [Hz].
    """

    q_0: float
    amplitude: float
    frequency: float

    def at(self, t: float) -> tuple[float, float, float, float]:
        """(q1d [m], q1d' [m/s], q1d'' [m/s^2], q1d''' [m/s^3]) at time t [s]."""
        om = 2.0 * math.pi * self.frequency
        a, c, s = self.amplitude, math.cos(om * t), math.sin(om * t)
        return self.q_0 + a * (1.0 - c), a * om * s, a * om * om * c, -a * om ** 3 * s


@dataclass(frozen=True)
class LambdaRef:
    """lambda_d(t) [N]: constant ``lambda_d``, optionally a ramp from ``t_change`` [s] at
    ``rate`` [N/s] up to ``lambda_end``, or a step to ``lambda_end`` at ``t_change``.

    kind : "constant", "step" or "ramp".
    """

    kind: str
    lambda_d: float
    lambda_end: float = 0.0
    t_change: float = 0.0
    rate: float = 1.0

    def at(self, t: float) -> tuple[float, float]:
        """(lambda_d [N], lambda_d' [N/s]) at time t [s]."""
        if self.kind == "constant" or t < self.t_change:
            return self.lambda_d, 0.0
        if self.kind == "step":
            return self.lambda_end, 0.0
        span = self.lambda_end - self.lambda_d
        done = abs(self.rate) * (t - self.t_change)
        if done >= abs(span):
            return self.lambda_end, 0.0
        return self.lambda_d + math.copysign(done, span), math.copysign(abs(self.rate), span)


@dataclass(frozen=True)
class Setpoint:
    """A constant set point x_ref [m] for point-to-point regulation (1-DOF scenario)."""

    x_ref: float

    def at(self, t: float) -> tuple[float, float, float, float]:
        """(x_ref, 0, 0, 0): position [m] and its first three derivatives."""
        return self.x_ref, 0.0, 0.0, 0.0

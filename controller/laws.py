"""Channel laws: map a sliding output (or a tracking error) to one continuous plant input.

Every law has the same small interface, so a controller combines any of them per channel:

    law.reset(u0)                    # u(0), applied before the first sample
    u = law.step(s, e, e_dot, dt)    # s: sliding output, e: tracking error, dt [s]

``direction`` is the sign of the control gain of the channel: +1 when increasing u increases
s'' (position channel), -1 when it decreases it (force channel, s2'' = -v2 + ...). Saturation
``Limits`` bound u; integrators stop integrating into a saturated limit (anti-windup by
clamping). Sliding-mode laws use s; PID uses e and e_dot.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from controller.suboptimal import SubOptimal, SubOptimalParams


@dataclass(frozen=True)
class Limits:
    """Actuator limits lo <= u <= hi [unit of u] (use +-inf for none)."""

    lo: float = -math.inf
    hi: float = math.inf

    def clip(self, u: float) -> float:
        """u limited to [lo, hi]."""
        return self.lo if u < self.lo else (self.hi if u > self.hi else u)


NO_LIMITS = Limits()


def _sign(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


class SubOptimalLaw:
    """u = integral of v, v from the sub-optimal algorithm on s (second-order sliding).

    The per-step change of u is bounded by V_M dt; u is clamped to the limits, which is the
    anti-windup (u itself is the only integrator).
    """

    def __init__(self, params: SubOptimalParams, direction: float = 1.0,
                 limits: Limits = NO_LIMITS) -> None:
        self.algo = SubOptimal(params)
        self.direction, self.limits = direction, limits
        self.u = 0.0
        self.v = 0.0

    def reset(self, u0: float) -> None:
        """Restart from u(0) = u0 with a fresh extremum detector."""
        self.algo = SubOptimal(self.algo.params)
        self.u, self.v = self.limits.clip(u0), 0.0

    def step(self, s: float, e: float, e_dot: float, dt: float) -> float:
        """Advance u by v dt for the sample s [unit of s]; return the new u."""
        self.v = self.direction * self.algo.step(s)
        self.u = self.limits.clip(self.u + self.v * dt)
        return self.u


class FirstOrderSMC:
    """First-order sliding mode: u = u0 - direction K sign(s). Discontinuous; chatters."""

    def __init__(self, K: float, direction: float = 1.0, limits: Limits = NO_LIMITS) -> None:
        self.K, self.direction, self.limits = K, direction, limits
        self.u0 = self.u = 0.0

    def reset(self, u0: float) -> None:
        """u0 is the nominal input (e.g. gravity compensation) the switching acts around."""
        self.u0 = self.u = self.limits.clip(u0)

    def step(self, s: float, e: float, e_dot: float, dt: float) -> float:
        """Return u for the sample s."""
        self.u = self.limits.clip(self.u0 - self.direction * self.K * _sign(s))
        return self.u


class SuperTwisting:
    """Super-twisting: u = -direction k1 |s|^(1/2) sign(s) + w,  w' = -direction k2 sign(s).

    w starts at u0; it is not integrated further into a saturated limit.
    """

    def __init__(self, k1: float, k2: float, direction: float = 1.0,
                 limits: Limits = NO_LIMITS) -> None:
        self.k1, self.k2, self.direction, self.limits = k1, k2, direction, limits
        self.w = self.u = 0.0

    def reset(self, u0: float) -> None:
        """Restart with w = u = u0."""
        self.w = self.u = self.limits.clip(u0)

    def step(self, s: float, e: float, e_dot: float, dt: float) -> float:
        """Return u for the sample s."""
        sg = self.direction * _sign(s)
        raw = self.w - self.k1 * math.sqrt(abs(s)) * sg
        self.u = self.limits.clip(raw)
        dw = -self.k2 * sg * dt
        if self.u == raw or (raw > self.u) != (dw > 0):
            self.w = self.limits.clip(self.w + dw)
        return self.u


class PIDLaw:
    """PID on the tracking error e = y - y_d: u = u0 - direction (kp e + ki integral(e) + kd e').

    Conditional integration: the integral is frozen while u is saturated and e would push it
    further out.
    """

    def __init__(self, kp: float, ki: float, kd: float, direction: float = 1.0,
                 limits: Limits = NO_LIMITS) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.direction, self.limits = direction, limits
        self.u0 = self.u = self.integral = 0.0

    def reset(self, u0: float) -> None:
        """u0 is the nominal input around which the PID acts."""
        self.u0 = self.u = self.limits.clip(u0)
        self.integral = 0.0

    def step(self, s: float, e: float, e_dot: float, dt: float) -> float:
        """Return u for the error sample e [unit of y] and its derivative e_dot."""
        d = self.direction
        raw = self.u0 - d * (self.kp * e + self.ki * self.integral + self.kd * e_dot)
        self.u = self.limits.clip(raw)
        pushes_out = (raw > self.u and -d * e > 0) or (raw < self.u and -d * e < 0)
        if not pushes_out:
            self.integral += e * dt
        return self.u

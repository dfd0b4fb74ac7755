"""The sub-optimal second-order sliding-mode algorithm (Bartolini, Ferrara, Usai).

For a sliding output y1 = s with y2 = s' and y2' = phi + G v (|phi| <= F, G1 <= G <= G2), the
discontinuous signal

    v = -alpha V_M sign(y1 - beta y1M),
    alpha = alpha_star  if (y1 - beta y1M)(y1M - y1) > 0,  else 1,

steers y1 and y2 to zero in finite time; the plant input u = integral of v is continuous.
y1M is the value of y1 at the latest instant where y2 = 0. Here y2 is not measured: y1M is
detected from the sampled y1 only (see ``ExtremumDetector``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class SubOptimalParams:
    """Parameters of one channel.

    V_M : float
        Maximal modulus of v [unit of u per s], > 0.
    alpha_star : float
        Modulation factor in (0, 1] used while y1 moves from y1M towards beta y1M.
    beta : float
        Anticipation factor in [0, 1) (the published algorithm uses 1/2).
    """

    V_M: float
    alpha_star: float
    beta: float = 0.5

    def __post_init__(self) -> None:
        if not (self.V_M > 0 and 0 < self.alpha_star <= 1 and 0 <= self.beta < 1):
            raise ValueError(f"invalid sub-optimal parameters {self}")


class ExtremumDetector:
    """Discrete-time detection of the last extremal value y1M of a sampled y1.

    Keeps the last nonzero increment d(k-1) = y1(k-1) - y1(k-2); when the new increment has the
    opposite sign (d(k) d(k-1) < 0), y1 had an extremum at sample k-1, so y1M <- y1(k-1).
    Zero increments (a stuck mass holds y1 constant) are skipped: they neither update y1M nor
    replace the remembered increment, so a flat stretch between two moves in the same direction
    is not mistaken for an extremum. At start y1M = y1(0).
    """

    __slots__ = ("y1M", "_prev", "_d_last")

    def __init__(self) -> None:
        self.y1M = math.nan
        self._prev = math.nan
        self._d_last = 0.0

    def update(self, y1: float) -> float:
        """Feed the sample y1(k); return the current y1M."""
        prev = self._prev
        if prev != prev:  # first sample (NaN test without a function call)
            self.y1M = y1
        else:
            d = y1 - prev
            if d != 0.0:
                if d * self._d_last < 0.0:
                    self.y1M = prev
                self._d_last = d
        self._prev = y1
        return self.y1M


class SubOptimal:
    """One channel of the sub-optimal algorithm: ``step(y1) -> v`` [unit of u per s].

    The caller integrates v into u (see ``controller.laws.SubOptimalLaw``).
    """

    __slots__ = ("params", "detector", "last_alpha", "last_v")

    def __init__(self, params: SubOptimalParams) -> None:
        self.params = params
        self.detector = ExtremumDetector()
        self.last_alpha = 1.0
        self.last_v = 0.0

    @property
    def y1M(self) -> float:
        """The current extremal value y1M (NaN before the first sample)."""
        return self.detector.y1M

    def step(self, y1: float) -> float:
        """Return v(k) for the sample y1(k)."""
        p = self.params
        y1M = self.detector.update(y1)
        sigma = y1 - p.beta * y1M
        alpha = p.alpha_star if sigma * (y1M - y1) > 0.0 else 1.0
        v = -alpha * p.V_M if sigma > 0.0 else (alpha * p.V_M if sigma < 0.0 else 0.0)
        self.last_alpha, self.last_v = alpha, v
        return v

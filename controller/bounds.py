"""Bounds F, G1, G2 of each sliding channel, derived from a scenario's model and references.

Every channel is written as y1'' = phi + G v (y1 = s, v = u'), |phi| <= F, G1 <= |G| <= G2.

Constrained robot, channel 1 (s1 = e' + c e). In slip with direction sigma and lambda > 0 the
reduced model gives q1'' = (-g* + k u1 - k mu sigma (gbar - u2)) / D, D = m* + k mu sigma mbar,
so q1''' = (k v1 + k mu sigma v2) / D and

    s1'' = G v1 + G mu sigma v2 - q1d''' + c (q1'' - q1d''),   G = k / D.

G1, G2: k / D over sigma = +-1 and the corners of the mass box m_i (1 +- mass_uncertainty)
(D is linear in m1, m2). F1 = max|q1d'''| + c a_err + G2 mu V_M2, with a_err = bounds.accel_error
the assumed bound of |q1'' - q1d''| near the manifold and |v2| <= V_M2.

Channel 2, (15): s2'' = -v2 - lambda_d' + mbar q1d''', so G = 1 and
F2 = max|lambda_d'| + max|mbar| max|q1d'''|. With (16) and adaptation the estimates move too:
s2'' = -v2 - lambda_d' + mbar_hat q1d''' + mbar_hat' q1d'' + gbar_hat', and with
|lambda - lambda_d| <= bounds.lambda_error the rates are bounded by the adaptation gains.

One-DOF drive, s = x2 + c e: s'' = (v - k_s x2 - (b + C'(x2) sign x2) x2') / m + c x2', so
G = 1/m and F = (k_s X2 + (b + C'max) X3) / m + c X3 with X2, X3 the bounds.x2_max, x3_max of the
domain of interest and C'max = (Cs - Cc) sqrt(2/e) / v_s (steepest slope of the Stribeck curve).

Reference maxima are taken on a fine grid over [0, duration].
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

from controller.cartesian import RobotModel

#: Grid points for reference maxima: fine enough for the smooth references used here.
_GRID = 20001


@dataclass(frozen=True)
class ChannelBounds:
    """F [unit of s per s^2] and G1 <= G2 [unit of s per s^2 per unit of v] of one channel."""

    F: float
    G1: float
    G2: float


@functools.lru_cache(maxsize=256)
def ref_maxima(ref, duration: float) -> tuple[float, float]:
    """(max|q1d''| [m/s^2], max|q1d'''| [m/s^3]) over [0, duration] [s] on a grid.

    Cached (the references are frozen dataclasses): the grid costs more than a compiled run,
    and every run of a sweep over masses, friction or gains has the same reference."""
    n2 = n3 = 0.0
    for i in range(_GRID):
        _, _, d2, d3 = ref.at(duration * i / (_GRID - 1))
        n2, n3 = max(n2, abs(d2)), max(n3, abs(d3))
    return n2, n3


def lambda_rate_max(lam_ref) -> float:
    """max|lambda_d'| [N/s] (a step has none between its instants; a ramp has its rate)."""
    return abs(lam_ref.rate) if lam_ref.kind == "ramp" else 0.0


def robot_gains(model: RobotModel, mass_uncertainty: float) -> tuple[float, float, float]:
    """(G1, G2, max|mbar|) over sigma = +-1 and the corners of the mass box."""
    gains, mbars = [], []
    for f1, f2 in itertools.product((1 - mass_uncertainty, 1 + mass_uncertainty), repeat=2):
        m = RobotModel(model.m1 * f1, model.m2 * f2, model.gamma, model.mu, model.g)
        mbars.append(abs(m.mbar))
        for sigma in (1.0, -1.0):
            gains.append(m.k / (m.m_star + m.k * m.mu * sigma * m.mbar))
    return min(gains), max(gains), max(mbars)


def robot_bounds(model: RobotModel, ref, lam_ref, duration: float, c: float, V_M2: float,
                 accel_error: float, mass_uncertainty: float,
                 adaptation=None, lambda_error: float = 0.0) -> tuple[ChannelBounds, ChannelBounds]:
    """Bounds of channels 1 (s1) and 2 (s2) of the constrained robot; see the module text."""
    d2, d3 = ref_maxima(ref, duration)
    G1, G2, mbar_max = robot_gains(model, mass_uncertainty)
    F1 = d3 + c * accel_error + G2 * model.mu * V_M2
    F2 = lambda_rate_max(lam_ref) + mbar_max * d3
    if adaptation is not None:
        F2 += (adaptation.gamma_m * d2 * d2 + adaptation.gamma_g) * lambda_error
    return ChannelBounds(F1, G1, G2), ChannelBounds(F2, 1.0, 1.0)


def drive_bounds(m: float, k_s: float, b: float, Cc: float, Cs: float, v_s: float, c: float,
                 x2_max: float, x3_max: float) -> ChannelBounds:
    """Bounds of the one-DOF drive's channel; see the module text."""
    slope = (Cs - Cc) * math.sqrt(2.0 / math.e) / v_s
    F = (k_s * x2_max + (b + slope) * x3_max) / m + c * x3_max
    return ChannelBounds(F, 1.0 / m, 1.0 / m)

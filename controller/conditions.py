"""Convergence conditions of the sub-optimal algorithm from the bounds F, G1, G2 of a channel.

Channel model: y1'' = phi + G v with |phi| <= F and 0 < G1 <= G <= G2.

Published form (beta = 1/2, Bartolini-Ferrara-Usai 1998)::

    alpha* in (0, 1],  alpha* < 3 G1 / G2,
    V_M > max{ F / (alpha* G1),  4 F / (3 G1 - alpha* G2) }.

General beta in [0, 1) (derived in the project notes; verified here by the same worst-case
argument). Start at an extremum y1M > 0 with y2 = 0. Phase 1 (y1 from y1M to beta y1M) uses
v = -alpha* V_M: y1 must move at all, so alpha* V_M G1 > F (first bound), and the speed is
largest with acceleration a1 = alpha* V_M G2 + F, giving y2^2 = 2 a1 (1 - beta) y1M. Phase 2
brakes with v = +V_M, deceleration at least a2 = V_M G1 - F, so the next extremum is
y1M' = beta y1M - a1 (1 - beta) y1M / a2. Contraction |y1M'| < |y1M| on the overshooting side
needs a1 (1 - beta) < (1 + beta) a2, i.e.

    V_M [(1 + beta) G1 - (1 - beta) alpha* G2] > 2 F,

possible only if alpha* < (1 + beta) G1 / ((1 - beta) G2). For beta = 1/2 this is exactly
4F / (3 G1 - alpha* G2) and alpha* < 3 G1 / G2: the published inequalities.
"""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class ConditionReport:
    """Outcome of :func:`check_conditions`.

    ok : bool
        True when (V_M, alpha_star, beta) satisfy every sufficient condition.
    vm_min : float
        Smallest valid V_M for this alpha_star and beta (the condition is strict: V_M > vm_min);
        ``inf`` when alpha_star is too large for the gain ratio G2 / G1.
    alpha_max : float
        Upper bound on alpha_star (strict), min(1, (1 + beta) G1 / ((1 - beta) G2)).
    reason : str
        Empty when ok, otherwise which condition fails.
    """

    ok: bool
    vm_min: float
    alpha_max: float
    reason: str = ""


def check_conditions(F: float, G1: float, G2: float, V_M: float, alpha_star: float,
                     beta: float = 0.5) -> ConditionReport:
    """Check the sufficient convergence conditions of one channel.

    Parameters
    ----------
    F : float
        Bound of the drift |phi| [unit of y1 per s^2], >= 0.
    G1, G2 : float
        Bounds of the control gain, 0 < G1 <= G2 [unit of y1 per s^2 per unit of v].
    V_M, alpha_star, beta : float
        The algorithm's parameters (see :class:`controller.suboptimal.SubOptimalParams`).
    """
    if not (F >= 0 and 0 < G1 <= G2 and 0 <= beta < 1):
        raise ValueError(f"invalid bounds F={F}, G1={G1}, G2={G2}, beta={beta}")
    alpha_max = min(1.0, (1 + beta) * G1 / ((1 - beta) * G2))
    vm_min = smallest_vm(F, G1, G2, alpha_star, beta)
    if not 0 < alpha_star <= 1:
        return ConditionReport(False, vm_min, alpha_max, f"alpha_star={alpha_star} not in (0, 1]")
    if not math.isfinite(vm_min):
        return ConditionReport(False, vm_min, alpha_max,
                               f"alpha_star={alpha_star} >= (1+beta) G1/((1-beta) G2)")
    if not V_M > vm_min:
        return ConditionReport(False, vm_min, alpha_max, f"V_M={V_M} <= {vm_min:.6g}")
    return ConditionReport(True, vm_min, alpha_max)


def smallest_vm(F: float, G1: float, G2: float, alpha_star: float, beta: float = 0.5) -> float:
    """The bound V_M must exceed: max{F/(alpha* G1), 2F/[(1+beta) G1 - (1-beta) alpha* G2]}."""
    denom = (1 + beta) * G1 - (1 - beta) * alpha_star * G2
    if denom <= 0 or alpha_star <= 0:
        return math.inf
    return max(F / (alpha_star * G1), 2 * F / denom)

"""Configured maps between the controller's quantities and the drives' CiA 402 units.

Allocation (11) of the paper: tau = H u1 / k + J' u2 with H = [1, gamma]', J = [-gamma, 1] / k
and k = sqrt(1 + gamma^2); H/k and J' are the unit tangent and normal of the constraint line, so
the inverse is u1 = (H/k)' tau, u2 = J tau. A linear axis turns motor torque into force through
the gear and the screw/belt lead: F = T * gear * 2 pi / lead. Pure functions, no bus.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

PERMILLE = 1000.0  # 0x6071/0x6077 are in per mille of the rated torque 0x6076
INT16_MAX = 32767


@dataclass(frozen=True)
class AxisScaling:
    """Units of one linear axis driven by a CiA 402 drive.

    rated_torque_Nm: motor rated torque (0x6076) [N m]; gear_ratio: motor revolutions per
    output revolution [1]; lead_m: travel per output revolution [m]; counts_per_rev: position
    increments per motor revolution; velocity_factor: 0x606C units per increment/s;
    direction: +1 or -1 (motor sense vs. the axis).
    """

    rated_torque_Nm: float
    gear_ratio: float
    lead_m: float
    counts_per_rev: float
    velocity_factor: float = 1.0
    direction: int = 1

    @classmethod
    def from_config(cls, axis: Any) -> AxisScaling:
        """Build from a checked ``cia402.drives.<axis>`` table, or its typed view
        (:class:`bridge.protocols.cia402.schema.AxisSettings`)."""
        axis = axis if isinstance(axis, Mapping) else vars(axis)
        return cls(axis["rated_torque_Nm"], axis["gear_ratio"], axis["lead_m"],
                   axis["counts_per_rev"], axis["velocity_factor"], axis["direction"])

    @cached_property  # per SYNC several times: computed once (the dataclass is frozen)
    def rated_force_N(self) -> float:
        """Axis force at the rated motor torque [N]."""
        return self.rated_torque_Nm * self.gear_ratio * 2.0 * math.pi / self.lead_m

    @cached_property
    def m_per_count(self) -> float:
        """Axis travel per position increment [m]."""
        return self.lead_m / (self.counts_per_rev * self.gear_ratio)

    def force_to_permille(self, force_N: float) -> tuple[int, bool]:
        """Target torque 0x6071 for an axis force; returns (value, clamped)."""
        raw = round(self.direction * force_N / self.rated_force_N * PERMILLE)
        value = max(-INT16_MAX, min(INT16_MAX, raw))
        return value, value != raw

    def permille_to_force(self, permille: int) -> float:
        """Axis force [N] of a torque value in per mille (0x6071 or 0x6077)."""
        return self.direction * permille / PERMILLE * self.rated_force_N

    def counts_to_position(self, counts: int) -> float:
        """Axis position [m] of 0x6064."""
        return self.direction * counts * self.m_per_count

    def position_to_counts(self, position_m: float) -> int:
        """0x6064 for an axis position [m] (used by the simulated drive)."""
        return round(self.direction * position_m / self.m_per_count)

    def units_to_velocity(self, units: int) -> float:
        """Axis velocity [m/s] of 0x606C."""
        return self.direction * units / self.velocity_factor * self.m_per_count

    def velocity_to_units(self, velocity_m_s: float) -> int:
        """0x606C for an axis velocity [m/s] (used by the simulated drive)."""
        return round(self.direction * velocity_m_s * self.velocity_factor / self.m_per_count)


@dataclass(frozen=True)
class Allocation:
    """Allocation (11) for the constraint line q2 = gamma q1."""

    gamma: float

    @cached_property  # twice per SYNC (command and measurement): computed once (frozen)
    def tangent(self) -> tuple[float, float]:
        """H / k: unit vector along the line."""
        k = math.hypot(1.0, self.gamma)
        return 1.0 / k, self.gamma / k

    @cached_property
    def normal(self) -> tuple[float, float]:
        """J': unit normal of the line."""
        k = math.hypot(1.0, self.gamma)
        return -self.gamma / k, 1.0 / k

    def forces(self, u1_N: float, u2_N: float) -> dict[str, float]:
        """Cartesian axis forces tau_x, tau_y [N] for the controller's u1, u2 [N]."""
        (tx, ty), (nx, ny) = self.tangent, self.normal
        return {"x": tx * u1_N + nx * u2_N, "y": ty * u1_N + ny * u2_N}

    def inputs(self, tau: Mapping[str, float]) -> dict[str, float]:
        """u1, u2 [N] that produce the axis forces ``tau`` (the inverse of :meth:`forces`)."""
        (tx, ty), (nx, ny) = self.tangent, self.normal
        return {"u1": tx * tau["x"] + ty * tau["y"], "u2": nx * tau["x"] + ny * tau["y"]}

    def input_weights(self, name: str) -> tuple[float, float]:
        """(w_x, w_y) of :meth:`inputs`' ``name`` (u1 or u2) = w_x tau_x + w_y tau_y, the same
        products in the same order (for a reader that forms one input without the dicts)."""
        return self.tangent if name == "u1" else self.normal


@dataclass(frozen=True)
class SensorScaling:
    """Force sensor counts to lambda [N]: lambda = direction * counts / counts_per_N."""

    counts_per_N: float
    direction: int = 1

    def counts_to_force(self, counts: int) -> float:
        """lambda [N] of a sensor reading in counts."""
        return self.direction * counts / self.counts_per_N

    def force_to_counts(self, force_N: float) -> int:
        """Sensor counts for lambda [N], rounded (used by the simulated sensor)."""
        return round(self.direction * force_N * self.counts_per_N)

"""Moved from bridge.analysis.monitor (issue 16 layout)."""

from __future__ import annotations

import math
from collections.abc import Mapping

from bridge.config.scenario import make_controller
from bridge.core.cycle import cycle_time_s

#: One row per cycle, in this order (JSON lists; null = not known).
CYCLE_COLUMNS = ("k", "t", "q1", "q1_ref", "lambda", "lambda_ref", "u1", "u2", "s1", "s2",
                 "late_us", "resp_us")


# -- signals not on the bus ---------------------------------------------------------------------
class Shadow:
    """A copy of the scenario's controller stepped on the decoded measurements: the signals
    the bus does not carry (s1, s2, q1_ref, lambda_ref); its commands are discarded."""

    def __init__(self, scenario) -> None:
        self.ctrl = make_controller(scenario)
        self.names = tuple(self.ctrl.measurement_names)
        self.initial = self.ctrl.initial_command()

    def step(self, t: float, meas: Mapping[str, float], dt: float) -> dict[str, float]:
        self.ctrl.step(t, meas, dt)
        return self.ctrl.signals()


def _cycle_row(k: int, t: float, meas: Mapping, sig: Mapping, cmd: Mapping | None,
               late_us: float | None, resp_us: float | None) -> list:
    cmd = cmd or {}
    return [k, t, meas.get("q1"), sig.get("q1_ref"), meas.get("lambda"), sig.get("lambda_ref"),
            cmd.get("u1"), cmd.get("u2"), sig.get("s1"), sig.get("s2"), late_us, resp_us]


class Lateness:
    """Bus time stamp of cycle k against the ideal grid k * period, anchored at the earliest
    phase seen (so the figure is >= 0 once the anchor settled) [us]; None in lockstep."""

    def __init__(self, period_s: float, realtime: bool) -> None:
        self.period_s, self.realtime = period_s, realtime
        self.anchor = math.inf

    def of(self, k: int, stamp: float) -> float | None:
        if not self.realtime:
            return None
        phase = stamp - cycle_time_s(k, self.period_s)
        self.anchor = min(self.anchor, phase)
        return (phase - self.anchor) * 1e6

"""Realtime command policy of the plant: what synchronous CAN drives do (CiA 402 cyclic
synchronous modes), pure and clock-free so it is tested without a bus.

What acts when is the realtime schedule of :mod:`bridge.core.cycle` (CMD(k) acts from boundary
t_k+1 on: one cycle of transport delay, a whole period of controller budget); at boundary t_k
the plant therefore wants CMD(k-1), and a command's age is :func:`bridge.core.cycle.
command_age_cycles`:

- ``on_time`` -- CMD(k-1) arrived before t_k: applied;
- ``late_applied`` -- only an older CMD(j) arrived (it missed its boundary t_j+1), it is the newest
  one and its age k-1-j is at most ``max_age_cycles``: applied now;
- ``dropped_stale`` -- a command never applied: superseded by a newer one before a boundary, or
  older than ``max_age_cycles`` when its boundary came. The previous command is held and the
  cycle counts for the plant's command watchdog (hold / safe action);
- ``ignored_safe`` -- arrived while the plant is latched safe (never applied).

With an actuation phase below 1 (:mod:`bridge.core.cycle`, "Actuation phase") the instants
are a_k = t_k + phase * period and CMD(k) is wanted at a_k itself (``delay_cycles`` = 0): the
same rules, one instant earlier. Whatever the phase, a command that arrives after the instant
it was meant for has passed is counted in :attr:`SyncCommandPolicy.late_arrivals` (it then ends
as ``late_applied`` or ``dropped_stale`` like any other).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping

from bridge.core.cycle import TRANSPORT_DELAY_CYCLES, command_age_cycles

#: Every way a received command ends (keys of :attr:`SyncCommandPolicy.counts`).
OUTCOMES = ("on_time", "late_applied", "dropped_stale", "ignored_safe")


class SyncCommandPolicy:
    """Picks, at each boundary, the command to apply; counts each command's outcome.

    Parameters
    ----------
    max_age_cycles : oldest a late command may be when applied [cycles]; 0 = never apply late
    delay_cycles : instant k wants CMD(k - delay_cycles): 1 at the boundaries (phase 1), 0 at
        the instants t_k + phase * period of a phase below 1
    """

    def __init__(self, max_age_cycles: int, delay_cycles: int = TRANSPORT_DELAY_CYCLES) -> None:
        self.max_age_cycles = max_age_cycles
        self.delay_cycles = delay_cycles
        self.pending: tuple[int, dict[str, float]] | None = None
        self.counts: Counter[str] = Counter({o: 0 for o in OUTCOMES})
        self.late_arrivals = 0  # commands that came after the instant meant for them
        self.last_instant = -1  # the last instant k selected at

    def offer(self, j: int, cmd: Mapping[str, float]) -> None:
        """A valid command computed from y(t_j) arrived (E2E-checked: newer than any before)."""
        if j + self.delay_cycles <= self.last_instant:
            self.late_arrivals += 1  # its instant has passed: it can act from a later one only
        if self.pending is not None:
            self.counts["dropped_stale"] += 1  # superseded before its boundary
        self.pending = (j, dict(cmd))

    def select(self, k: int) -> tuple[int, dict[str, float]] | None:
        """At instant k (boundary t_k, or a_k below phase 1): (j, command) to apply from now
        on, or None (hold / watchdog)."""
        self.last_instant = max(self.last_instant, k)
        if self.pending is None:
            return None
        (j, cmd), self.pending = self.pending, None
        age = command_age_cycles(k, j, self.delay_cycles)
        if age <= 0:
            self.counts["on_time"] += 1
            return j, cmd
        if age <= self.max_age_cycles:
            self.counts["late_applied"] += 1
            return j, cmd
        self.counts["dropped_stale"] += 1
        return None

    def discard(self, k: int = -1) -> None:
        """At instant k while latched safe: the pending command is not applied."""
        self.last_instant = max(self.last_instant, k)
        if self.pending is not None:
            self.counts["ignored_safe"] += 1
            self.pending = None

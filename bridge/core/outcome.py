"""The outcome of a run, decided once for ``simulate`` and ``hil`` alike: its exit status
(:mod:`smc_hil.exit_codes`) and one line saying why, from plain data (the series, the scenario,
what each side reported). metrics.json's ``outcome`` block, the summary line and the exit
status all come from :func:`judge`, so they never contradict each other.

Order of precedence (the first that applies is the status, every reason is listed):
went safe (a ``[safety]`` limit, a watchdog, a drive fault or quick stop) > incomplete (fewer
cycles than planned) > missed deadlines (realtime: more than ``timing.max_miss_fraction`` of the
cycles late or skipped, on any side) > did not converge (:func:`bridge.core.goals.evaluate` on the
scenario's ``[goals]``) > ok.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from bridge.core.goals import evaluate
from smc_hil import exit_codes

#: Deadline misses allowed per cycle when ``timing.max_miss_fraction`` is absent.
DEFAULT_MAX_MISS_FRACTION = 0.001


@dataclass(frozen=True)
class Deadlines:
    """One side's realtime accounting: ``misses`` of ``cycles`` (late + skipped)."""

    side: str
    misses: int
    cycles: int


@dataclass(frozen=True)
class RunOutcome:
    """Exit status ``code`` and the reasons behind it (empty when ok)."""

    code: int
    reasons: list[str] = field(default_factory=list)
    converged: bool | None = None
    goals: list[str] = field(default_factory=list)

    @property
    def status(self) -> str:
        return exit_codes.NAMES[self.code]

    def line(self, command: str) -> str:
        """``smc-hil <command>: <status>: <reasons>`` (the one line on stderr)."""
        return f"smc-hil: {command}: {self.status}: {'; '.join(self.reasons)}"

    def as_dict(self) -> dict:
        return {"status": self.status, "exit_code": self.code, "reasons": self.reasons,
                "converged": self.converged, "goals": self.goals}


def judge(series: Mapping[str, np.ndarray], scenario, *, went_safe: Sequence[str] = (),
          incomplete: Sequence[str] = (), deadlines: Sequence[Deadlines] = (),
          max_miss_fraction: float = DEFAULT_MAX_MISS_FRACTION) -> RunOutcome:
    """The outcome of one run (see the module text); ``series`` as result.csv, ``time`` [s]."""

    verdict = evaluate(series, scenario) if len(series.get("time", ())) else None
    converged = verdict.converged if verdict is not None else False
    late = [f"{d.side}: {d.misses} of {d.cycles} cycles missed their deadline "
            f"(allowed {max_miss_fraction:g} = {int(max_miss_fraction * d.cycles)})"
            for d in deadlines if d.misses > max_miss_fraction * d.cycles]
    not_converged = ([] if converged else ["no samples"] if verdict is None
                     else [c.text for c in verdict.checks if not c.ok])
    ranked = ((exit_codes.WENT_SAFE, list(went_safe)), (exit_codes.INCOMPLETE, list(incomplete)),
              (exit_codes.DEADLINES, late), (exit_codes.NOT_CONVERGED, not_converged))
    code = next((c for c, why in ranked if why), exit_codes.OK)
    reasons = [r for _c, why in ranked for r in why]
    return RunOutcome(code, reasons, converged, verdict.reasons if verdict else [])

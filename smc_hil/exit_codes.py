"""Exit statuses of every smc-hil run command (``simulate``, ``hil``, ``plant``, ``controller``,
``cia402-sim``), so that an automated HIL test can trust them. The worst outcome wins (the
highest code below, but FAILED and USER_ERROR win over all).

====  ==============  =========================================================================
code  name            meaning
====  ==============  =========================================================================
0     OK              every cycle ran, nothing went safe, deadlines held, the loop converged
1     FAILED          a process crashed or was killed (its log says why)
2     USER_ERROR      a mistake in the input (one line names file, key, value, allowed)
3     INCOMPLETE      the run ended early: measurements or commands stopped for good
4     WENT_SAFE       a safety limit, a watchdog, a drive fault or a quick stop made a side safe
5     DEADLINES       realtime: more deadline misses than ``timing.max_miss_fraction`` allows
6     NOT_CONVERGED   the loop did not reach the scenario's goals (``[goals]``)
====  ==============  =========================================================================
"""

from __future__ import annotations

OK, FAILED, USER_ERROR, INCOMPLETE, WENT_SAFE, DEADLINES, NOT_CONVERGED = range(7)

#: Codes that are a run's outcome, not a crash: a process that ends with one exited cleanly.
OUTCOMES = (OK, INCOMPLETE, WENT_SAFE, DEADLINES, NOT_CONVERGED)

#: Precedence when several outcomes apply: the first one found here is the run's status.
PRECEDENCE = (FAILED, USER_ERROR, WENT_SAFE, INCOMPLETE, DEADLINES, NOT_CONVERGED, OK)

NAMES = {OK: "ok", FAILED: "failed", USER_ERROR: "user error", INCOMPLETE: "incomplete",
         WENT_SAFE: "went safe", DEADLINES: "missed deadlines", NOT_CONVERGED: "did not converge"}


def worst(*codes: int) -> int:
    """The status of a run whose parts ended with ``codes`` (unknown codes count as FAILED)."""
    known = [c if c in NAMES else FAILED for c in codes]
    return next((c for c in PRECEDENCE if c in known), OK)

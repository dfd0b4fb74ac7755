"""The one safety monitor of every protocol and of the in-process loop: command limits, rate
limits and a position window, from the ``[safety]`` table of a HIL config or a scenario.

A violation is a reason to stop: the caller applies its protocol's safe reaction (smc-dbc: the
controller stops commanding and tells the plant, which latches SAFE_ZERO; the plant also checks
what it receives, as a drive would; CiA 402: quick stop; ``simulate``: the loop ends at that
cycle). Nothing is clamped silently here (the scenario's own limits saturate the controller's
output; a limit here is the machine's, not the controller's).

>>> m = SafetyMonitor({"max_abs_u1_N": 0.5, "max_abs_u2_N": 0.5, "max_rate_u1_N_per_s": 1e3,
...                    "max_rate_u2_N_per_s": 1e3, "q1_min_m": -1.0, "q1_max_m": 1.0}, 1e-3)
>>> m.check_command({"u1": 0.2, "u2": 0.6})
'safety: |u2| = 0.6 N > max_abs_u2_N = 0.5'
"""

from __future__ import annotations

from collections.abc import Mapping

from smc_hil.limits import SAFETY  # noqa: F401  (the table's schema, re-exported)


class SafetyMonitor:
    """Checks every command u_k [N] against ``[safety]`` and every measurement's q1 [m].

    Parameters
    ----------
    limits : the resolved ``[safety]`` table, or None / {} (no limits: every check passes)
    period_s : control period [s], for the rate limits (change between consecutive commands)
    """

    def __init__(self, limits: Mapping[str, float] | None, period_s: float) -> None:
        self.limits = dict(limits or {})
        self.period_s = period_s
        self._last: dict[str, float] | None = None
        self.violation: str | None = None  # the first reason to stop, kept for the report

    def __bool__(self) -> bool:
        """True where limits are configured."""
        return bool(self.limits)

    def check_command(self, cmd: Mapping[str, float]) -> str | None:
        """Reason to stop, or None. Rates compare with the previous command of the run."""
        lim = self.limits
        if not lim:
            return None
        names = [n for n in ("u1", "u2") if n in cmd]
        for name in names:
            value = cmd[name]
            bound = lim[f"max_abs_{name}_N"]
            if not abs(value) <= bound:  # also NaN
                return self._stop(f"safety: |{name}| = {abs(value):.4g} N > max_abs_{name}_N = {bound}")
            if self._last is not None:
                rate = abs(value - self._last[name]) / self.period_s
                bound = lim[f"max_rate_{name}_N_per_s"]
                if rate > bound:
                    return self._stop(f"safety: |d{name}/dt| = {rate:.4g} N/s > "
                                      f"max_rate_{name}_N_per_s = {bound}")
        self._last = {n: cmd[n] for n in names}
        return None

    def check_measurement(self, meas: Mapping[str, float]) -> str | None:
        """Reason to stop if q1 [m] left the position window [q1_min_m, q1_max_m]."""
        lim = self.limits
        if not lim or "q1" not in meas:
            return None
        q1 = meas["q1"]
        if not lim["q1_min_m"] <= q1 <= lim["q1_max_m"]:
            return self._stop(f"safety: q1 = {q1:.4g} m outside the window "
                              f"[{lim['q1_min_m']}, {lim['q1_max_m']}] m")
        return None

    def _stop(self, reason: str) -> str:
        if self.violation is None:
            self.violation = reason
        return reason

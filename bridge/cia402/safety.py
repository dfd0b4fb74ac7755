"""Safety layer of the CiA 402 path: command limits, rate limits and a position window.

Any violation is a reason to quick-stop the drives; nothing is clamped silently here (the
scenario's own limits already saturate the controller's output). The limits come from the
config's ``[safety]`` table, which :func:`bridge.cia402.schema.validate` requires on a real bus.
"""

from __future__ import annotations

from typing import Mapping


class SafetyMonitor:
    """Checks every command u_k [N] against ``[safety]`` and every measurement's q1 [m]."""

    def __init__(self, limits: Mapping[str, float] | None, period_s: float) -> None:
        self.limits = dict(limits or {})
        self.period_s = period_s
        self._last: dict[str, float] | None = None

    def check_command(self, cmd: Mapping[str, float]) -> str | None:
        """Reason to stop, or None. Rates compare with the previous command of the run."""
        lim = self.limits
        if not lim:
            return None
        for name in ("u1", "u2"):
            value = cmd[name]
            if abs(value) > lim[f"max_abs_{name}_N"]:
                return f"safety: |{name}| = {abs(value):.4g} N > max_abs_{name}_N = {lim[f'max_abs_{name}_N']}"
            if self._last is not None:
                rate = abs(value - self._last[name]) / self.period_s
                if rate > lim[f"max_rate_{name}_N_per_s"]:
                    return (f"safety: |d{name}/dt| = {rate:.4g} N/s > "
                            f"max_rate_{name}_N_per_s = {lim[f'max_rate_{name}_N_per_s']}")
        self._last = {"u1": cmd["u1"], "u2": cmd["u2"]}
        return None

    def check_measurement(self, meas: Mapping[str, float]) -> str | None:
        """Reason to stop if q1 [m] left the position window [q1_min_m, q1_max_m]."""
        lim = self.limits
        if not lim or "q1" not in meas:
            return None
        q1 = meas["q1"]
        if not lim["q1_min_m"] <= q1 <= lim["q1_max_m"]:
            return f"safety: q1 = {q1:.4g} m outside the window [{lim['q1_min_m']}, {lim['q1_max_m']}] m"
        return None

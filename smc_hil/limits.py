"""Schema of the ``[safety]`` table, shared by the HIL configs (every protocol) and the
scenarios (the in-process loop): the machine's limits, checked by :mod:`bridge.core.safety`."""

from __future__ import annotations

from smc_hil.config import Field

#: The ``[safety]`` table (optional as a whole; required on a real bus, bridge/protocols/cia402/schema.py).
SAFETY = {
    "max_abs_u1_N": Field(float, lo=0.0, lo_open=True, unit="N"),
    "max_abs_u2_N": Field(float, lo=0.0, lo_open=True, unit="N"),
    "max_rate_u1_N_per_s": Field(float, lo=0.0, lo_open=True, unit="N/s"),
    "max_rate_u2_N_per_s": Field(float, lo=0.0, lo_open=True, unit="N/s"),
    "q1_min_m": Field(float, unit="m", doc="position window, lower end"),
    "q1_max_m": Field(float, unit="m", doc="position window, upper end"),
}

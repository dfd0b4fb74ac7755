"""Moved from bridge.analysis.results (issue 16 layout)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from bridge.core.cycle import cycle_time_s

Row = dict[str, float]


#: plant.csv's suffix of the command the plant applied over [t_k, t_k+1).
APPLIED = "_applied"


def merge_run_logs(plant_rows: Sequence[Row], ctrl_rows: Sequence[Row],
                   dt: float) -> dict[str, np.ndarray]:
    """simulate's series from a HIL run's two logs (rows keyed by the cycle index ``k``).

    One row per plant sample t_k (``dt`` [s], the schedule of :mod:`bridge.core.cycle`) up to
    the last cycle the controller answered:
    the controller's row k (``<name>_meas``, ``<name>_cmd``, signals; NaN where the plant
    skipped the cycle), the plant's row k (outputs at t_k, ``<name>_applied``) and, as ``u1``,
    ``u2`` (``u``), the command that acted over [t_k, t_k+1): what the plant applied, on every
    protocol and in every timing mode (lockstep: the controller's u_k through the codec;
    realtime: the one ``cmd_k`` names; safe: zero). The last row holds what the plant held.
    """
    by_k = {int(r["k"]): r for r in ctrl_rows}
    last_k = max(by_k, default=-1)
    rows = []
    for prow in plant_rows:
        k = int(prow["k"])
        if k > last_k:
            break
        acted = {n[: -len(APPLIED)]: v for n, v in prow.items() if n.endswith(APPLIED)}
        rows.append({**by_k.get(k, {}), **prow, **acted, "time": cycle_time_s(k, dt)})
    names = list(dict.fromkeys(c for r in rows for c in r if c not in ("k", "t")))
    return {n: np.array([r.get(n, np.nan) for r in rows], dtype=float) for n in names}

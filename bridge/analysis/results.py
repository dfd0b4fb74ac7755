"""Results of a closed-loop run: ``result.csv``, ``metrics.json``, ``figures/*.png``.

Plain data in, files out, so the in-process simulation and the HIL run share it: a time series
dict (column name -> 1-D array, same length, ``time`` [s] first) and a metadata dict. The family
is recognised from the columns: ``q1``/``lambda`` (constrained robot) or ``x1`` (one-DOF drive).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

#: Window of the "after transient" metrics and of the "last second" metrics [s].
SETTLE_S = 1.0


def trapping_points(stuck: np.ndarray) -> int:
    """Number of stick phases that begin after the motion started (first sample with stuck=0)."""
    stuck = np.asarray(stuck) > 0.5
    moving = np.flatnonzero(~stuck)
    if moving.size == 0:
        return 0
    s = stuck[moving[0]:]
    return int(np.count_nonzero(s[1:] & ~s[:-1]))


def _max_abs(x: np.ndarray) -> float | None:
    """max |x| over the finite values (None: none), without a copy when all are finite (a
    whole run: a sweep computes this for every run)."""
    m = np.abs(x)
    if m.size and math.isfinite(worst := m.max()):
        return float(worst)
    m = m[np.isfinite(m)]
    return float(np.max(m)) if m.size else None


def _last(x: np.ndarray) -> float | None:
    return float(x[-1]) if x.size and math.isfinite(x[-1]) else None


def compute_metrics(series: Mapping[str, np.ndarray]) -> dict:
    """Metrics of one run (see the module text for the columns it expects)."""
    t = np.asarray(series["time"])
    after = t >= SETTLE_S
    last = t >= (t[-1] - SETTLE_S) if t.size else after
    pos, ref, sliding = (("q1", "q1_ref", ("s1", "s2")) if "q1" in series
                         else ("x1", "x1_ref", ("s",)))
    cmds = ("u1", "u2") if "u1" in series else ("u",)
    m: dict = {f"final_{pos}": _last(series[pos]), f"final_{ref}": _last(series[ref]),
               f"max_abs_{pos}_err_last_1s": _max_abs((series[pos] - series[ref])[last])}
    if "lambda" in series:
        lam, lam_ref = series["lambda"], series["lambda_ref"]
        m.update({"final_lambda": _last(lam), "final_lambda_ref": _last(lam_ref),
                  "max_abs_lambda_err_last_1s": _max_abs((lam - lam_ref)[last])})
    for s in sliding:
        m[f"max_abs_{s}_after_1s"] = _max_abs(np.asarray(series[s])[after])
    for u in cmds:
        m[f"max_abs_d{u}_per_step"] = _max_abs(np.diff(series[u])) if t.size > 1 else None
        m[f"{u}_range"] = [float(np.nanmin(series[u])), float(np.nanmax(series[u]))] if t.size else None
    m["trapping_points"] = trapping_points(series["stuck"])
    return m


def write_csv(path: Path, series: Mapping[str, np.ndarray], columns: Sequence[str] | None = None) -> None:
    """Write ``columns`` (default: all, ``time`` first) of ``series`` as CSV with a header."""
    cols = list(columns or ["time"] + [c for c in series if c != "time"])
    cols += [c for c in series if c not in cols]
    data = np.column_stack([np.asarray(series[c], dtype=float) for c in cols]) if cols else []
    # 17 significant digits round-trip every float64: result.csv compares exactly.
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.17g")


def write_results(out: str | Path, series: Mapping[str, np.ndarray], metadata: Mapping,
                  columns: Sequence[str] | None = None) -> dict:
    """Write ``out``/result.csv, metrics.json (metrics + metadata) and figures/*.png.

    Returns the metrics dict that was written.
    """
    out = Path(out)
    (out / "figures").mkdir(parents=True, exist_ok=True)
    write_csv(out / "result.csv", series, columns)
    metrics = {**compute_metrics(series), **metadata} if len(series["time"]) else dict(metadata)
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2, default=_json_default) + "\n")
    if len(series["time"]) > 1:
        from bridge.analysis.figures import plot_all  # here: matplotlib only when there is a plot
        plot_all(out / "figures", series, metadata)
    return metrics


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")






"""The paper's figure set for a run (matplotlib, Agg backend): references, controls, sliding."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (backend first)
import numpy as np  # noqa: E402

# (file stem, title, [(column, reference column or None, y label)])
ROBOT = (
    ("q1_lambda", "Position q1 and normal force lambda with their references (cf. Fig. 1/4)",
     [("q1", "q1_ref", "q1 [m]"), ("lambda", "lambda_ref", "lambda [N]")]),
    ("controls", "Continuous control forces u1, u2 (cf. Fig. 2/5)",
     [("u1", None, "u1 [N]"), ("u2", None, "u2 [N]")]),
    ("sliding", "Sliding outputs s1, s2 (cf. Fig. 3/6)",
     [("s1", None, "s1 [m/s]"), ("s2", None, "s2 [N s]")]),
)
DRIVE = (
    ("x1_x2", "Position x1 with its set point and velocity x2",
     [("x1", "x1_ref", "x1 [m]"), ("x2", None, "x2 [m/s]")]),
    ("controls", "Continuous control force u", [("u", None, "u [N]")]),
    ("sliding", "Sliding output s = x2 + c (x1 - x1_ref)", [("s", None, "s [m/s]")]),
)


def plot_all(folder: Path, series: Mapping[str, np.ndarray], metadata: Mapping) -> list[Path]:
    """Write one PNG per panel group into ``folder``; return their paths."""
    spec = ROBOT if "q1" in series else DRIVE
    timing = metadata.get("timing") or {}
    parts = (metadata.get("scenario"), metadata.get("controller"),
             timing.get("transport") and f"over CAN ({timing['transport']}, {timing.get('mode')})")
    label = " / ".join(str(p) for p in parts if p)
    paths = []
    for stem, title, panels in spec:
        paths.append(_figure(folder / f"{stem}.png", f"{title}\n{label}", series, panels))
    return paths


def _figure(path: Path, title: str, series, panels) -> Path:
    t = series["time"]
    fig, axes = plt.subplots(len(panels), 1, sharex=True, figsize=(8, 2.6 * len(panels) + 0.6),
                             squeeze=False)
    for ax, (col, ref, ylabel) in zip(axes[:, 0], panels):
        ax.plot(t, series[col], lw=1.2, label=col)
        if ref is not None:
            ax.plot(t, series[ref], "--", lw=1.0, label=ref)
        if "stuck" in series and col in ("q1", "x1"):
            _shade_stuck(ax, t, series["stuck"])
        ax.set_ylabel(ylabel)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("t [s]")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _shade_stuck(ax, t, stuck) -> None:
    """Grey bands where the mass is stuck (friction holds it)."""
    s = np.asarray(stuck) > 0.5
    if not s.any():
        return
    edges = np.flatnonzero(np.diff(np.r_[False, s, False].astype(int)))
    for a, b in zip(edges[::2], edges[1::2]):
        ax.axvspan(t[a], t[min(b, len(t) - 1)], color="0.85", lw=0, label="stuck" if a == edges[0] else None)

"""Maps of a sweep (``smc-hil sweep-plot DIR --x KEY [--y KEY] --metric NAME``).

- heatmap of a metric over two swept keys, averaged over the Monte Carlo draws at each point
  (a flag such as ``converged`` becomes the probability of convergence over the draws), log
  axes where the spec says so, with the checker's ``vm_conditions_ok`` boundary (the 0.5
  contour of its mean) drawn over it;
- the Monte Carlo draws as points over two drawn keys, coloured by convergence, one panel per
  value of the first grid key (default figure ``converged_draws.png``);
- with ``--x`` only: the metric against one key, one line per controller; against
  ``scenario.rate_hz`` the x axis is the sampling period tau = 1/rate on log-log axes with the
  fitted slope of each controller (Levant: about 1 for first-order, 2 for second-order SMC).

``smc-hil sweep`` writes a default set (:func:`default_figures`) into DIR/figures/.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (backend first)
import numpy as np  # noqa: E402

from bridge.core.channels import QUANTITIES, label  # noqa: E402  (names and units: one table)
from bridge.sweep.engine import META, read_results  # noqa: E402
from smc_hil.errors import UserError  # noqa: E402

RATE_KEY = "scenario.rate_hz"
BOUNDARY = "vm_conditions_ok"
#: Metrics shown by default (if the dataset has them): name -> colour-bar label.
DEFAULT_MAPS = ("converged", "reaching_time_s", "chattering_N_per_s")
ACCURACY_METRIC = "max_abs_s1_after_1s"


def load_frame(out: str | Path):
    """(every row as a pandas DataFrame, the sweep's sweep.json)."""
    out = Path(out)
    if not (out / META).is_file():
        raise UserError(f"{out}: no sweep here ({META} missing; run smc-hil sweep --out {out})")
    return read_results(out).to_pandas(), json.loads((out / META).read_text())


def _column(df, key: str, what: str):
    if key not in df.columns:
        allowed = ", ".join(c for c in df.columns if df[c].dtype.kind in "fiub")
        raise UserError(f"{what}: no column {key!r} in the dataset (allowed: {allowed})")
    return df[key]


def _numeric(series):
    return series.astype(float) if series.dtype.kind in "fiub" else None


def _log_of(meta: dict, key: str) -> bool:
    return next((a["log"] for a in meta["axes"] if a["key"] == key), False)


def grid_mean(df, x: str, y: str, metric: str):
    """(xs, ys, Z[y, x]) mean of ``metric`` at each (x, y) point; NaN where no finite value."""
    values = _numeric(df[metric])
    if values is None:
        raise UserError(f"--metric: column {metric!r} is not numeric")
    table = df.assign(_v=values).groupby([y, x])["_v"].mean().unstack(x)
    return table.columns.to_numpy(float), table.index.to_numpy(float), table.to_numpy(float)


def heatmap(df, meta: dict, x: str, y: str, metric: str, path: Path,
            colorbar: str | None = None) -> Path:
    """Heatmap of ``metric`` over (x, y), with the vm_conditions_ok boundary if it varies."""
    _column(df, x, "--x"), _column(df, y, "--y"), _column(df, metric, "--metric")
    xs, ys, z = grid_mean(df, x, y, metric)
    fig, ax = plt.subplots(figsize=(7, 5))
    prob = df[metric].dtype.kind == "b"        # a flag: its mean is a probability in [0, 1]
    mesh = ax.pcolormesh(_edges(xs, _log_of(meta, x)), _edges(ys, _log_of(meta, y)),
                         np.ma.masked_invalid(z), shading="flat", cmap="viridis",
                         vmin=0.0 if prob else None, vmax=1.0 if prob else None)
    fig.colorbar(mesh, ax=ax, label=colorbar or _metric_label(df, metric))
    title = f"{_name(metric)}, mean over the draws: {len(df)} runs ({meta['scenario']})"
    if np.isnan(z).any():  # masked cells are drawn white: say what they mean
        fig.text(0.01, 0.01, "white: no run with a finite value there "
                 "(e.g. reaching time: never reached)", fontsize=8)
    if BOUNDARY in df.columns and metric != BOUNDARY:
        _, _, ok = grid_mean(df, x, y, BOUNDARY)
        if np.nanmin(ok) < 0.5 < np.nanmax(ok):
            ax.contour(xs, ys, ok, levels=[0.5], colors="white", linewidths=2, linestyles="--")
            ax.plot([], [], "w--", lw=2, label="checker: vm_conditions_ok boundary")
            ax.legend(loc="lower right", facecolor="0.5", labelcolor="white", fontsize=8)
        else:
            title += f"\nchecker: vm_conditions_ok = {bool(np.nanmax(ok) >= 0.5)} everywhere"
    _axes(ax, meta, x, y)
    ax.set_title(title, fontsize=9)
    return _save(fig, path)


def line_plot(df, meta: dict, x: str, metric: str, path: Path, tau: bool = False) -> Path:
    """``metric`` against ``x`` per controller; ``tau``: x is the rate, plotted as the sampling
    period on log-log axes with each controller's fitted slope."""
    _column(df, x, "--x"), _column(df, metric, "--metric")
    fig, ax = plt.subplots(figsize=(7, 5))
    accuracy = tau
    for name, group in df.groupby("controller"):
        g = group.assign(_v=_numeric(group[metric])).groupby(x)["_v"].mean()
        xs = g.index.to_numpy(float)
        xs = 1.0 / xs if accuracy else xs
        ys = g.to_numpy(float)
        legend = str(name)
        if accuracy:
            slope = fitted_slope(xs, ys)
            legend += f": slope {slope:.2f}" if np.isfinite(slope) else ""
        ax.plot(xs, ys, "o-", label=legend)
    if accuracy:
        ax.set_xscale("log"), ax.set_yscale("log"), ax.set_xlabel("sampling period tau [s]")
    else:
        ax.set_xlabel(label(x)), ax.set_xscale("log" if _log_of(meta, x) else "linear")
    ax.set_ylabel(_metric_label(df, metric))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(title="controller", fontsize=8)
    ax.set_title(f"{_name(metric)} ({meta['scenario']}, {len(df)} runs)", fontsize=9)
    return _save(fig, path)


def draw_scatter(df, meta: dict, x: str, y: str, metric: str, by: str | None, path: Path) -> Path:
    """The Monte Carlo draws as points over two drawn keys, coloured by ``metric`` (e.g.
    converged), one panel per value of the grid key ``by``, each titled with P(metric)."""
    _column(df, x, "--x"), _column(df, y, "--y"), _column(df, metric, "--metric")
    groups = list(df.groupby(by)) if by else [(None, df)]
    flag = df[metric].dtype.kind == "b"
    fig, axes = plt.subplots(1, len(groups), figsize=(5.5 * len(groups), 5), squeeze=False,
                             sharey=True)
    for ax, (value, group) in zip(axes[0], groups):
        v = _numeric(group[metric])
        pts = ax.scatter(group[x], group[y], c=v, cmap="RdYlGn", vmin=0, vmax=1 if
                         group[metric].dtype.kind == "b" else None, s=14)
        head = f"{_name(by)}: {value}\n" if by else ""  # two lines: panels side by side
        what = f"P({metric})" if flag else f"mean {_name(metric)}"
        ax.set_title(f"{head}{what} = {np.nanmean(v):.2f} over {len(group)} draws", fontsize=9)
        _axes(ax, meta, x, y)
    # one point per draw: a flag is 1 or 0 there, not a probability
    fig.colorbar(pts, ax=axes[0].tolist(), label=f"{metric} (1 yes, 0 no)" if flag
                 else label(metric))
    return _save(fig, path, tight=False)


def fitted_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Least-squares slope of log10 y against log10 x over the finite, positive points."""
    ok = np.isfinite(x) & np.isfinite(y) & (x > 0) & (y > 0)
    if np.count_nonzero(ok) < 2:
        return float("nan")
    return float(np.polyfit(np.log10(x[ok]), np.log10(y[ok]), 1)[0])


def _edges(values: np.ndarray, log: bool) -> np.ndarray:
    """Cell edges around sorted centres (geometric midpoints on a log axis)."""
    v = np.log10(values) if log else values.astype(float)
    if v.size == 1:
        mid = np.array([v[0] - 0.5, v[0] + 0.5])
    else:
        inner = (v[1:] + v[:-1]) / 2
        mid = np.concatenate([[2 * v[0] - inner[0]], inner, [2 * v[-1] - inner[-1]]])
    return 10 ** mid if log else mid


def _name(key: str) -> str:
    """The quantity's name without its unit (for titles)."""
    known = QUANTITIES.get(key)
    return known.comment if known else key


def _metric_label(df, metric: str) -> str:
    """A flag's mean over draws is a probability; any other metric keeps its unit."""
    if df[metric].dtype.kind == "b":
        return f"P({_name(metric).removeprefix('P(').removesuffix(')')}) over the draws [1]"
    return label(metric)


def _axes(ax, meta: dict, x: str, y: str) -> None:
    ax.set_xlabel(label(x)), ax.set_ylabel(label(y))
    if _log_of(meta, x):
        ax.set_xscale("log")
    if _log_of(meta, y):
        ax.set_yscale("log")


def _save(fig, path: Path, tight: bool = True) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def default_figures(out: str | Path) -> list[Path]:
    """The maps every sweep gets: over its first two grid keys (or one key per controller),
    and accuracy against tau when the rate is swept."""
    df, meta = load_frame(out)
    folder = Path(out) / "figures"
    grid = [a["key"] for a in meta["axes"] if a["kind"] in ("values", "linspace", "logspace")
            and a["n"] > 1 and a["key"] != "controller"]
    df_ok = df[df["error"].isna()] if "error" in df.columns else df
    paths = []
    for metric in DEFAULT_MAPS:
        if metric not in df.columns:
            continue
        if len(grid) >= 2:
            paths.append(heatmap(df, meta, grid[0], grid[1], metric, folder / f"{metric}.png"))
        elif grid:
            paths.append(line_plot(df, meta, grid[0], metric, folder / f"{metric}.png"))
    drawn = [a["key"] for a in meta["axes"] if a["kind"] in ("uniform", "normal", "lognormal")]
    if len(drawn) >= 2 and "converged" in df.columns:
        paths.append(draw_scatter(df, meta, drawn[-1], drawn[0], "converged",
                                  grid[0] if grid else None, folder / "converged_draws.png"))
    if RATE_KEY in grid and ACCURACY_METRIC in df_ok.columns:
        paths.append(line_plot(df_ok, meta, RATE_KEY, ACCURACY_METRIC,
                               folder / "accuracy_vs_tau.png", tau=True))
    return paths


# ---------------------------------------------------------------------------------------------
# Command line: smc-hil sweep-plot

EPILOG = """\
examples:
  smc-hil sweep-plot runs/vm1 --x suboptimal.V_M1 --y scenario.rate_hz --metric converged
  smc-hil sweep-plot runs/mc --x plant.mu --y plant.m1 --by surfaces.adaptive --metric converged
  smc-hil sweep-plot runs/smoke --x scenario.rate_hz --metric max_abs_s1_after_1s  # vs tau
writes --out FILE (default DIR/figures/<metric>[_<x>_<y>].png). Columns: the swept keys, the
metrics.json names, converged, reaching_time_s, chattering_N_per_s, wall_s.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``smc-hil sweep-plot``."""
    parser.epilog = EPILOG
    parser.add_argument("dir", metavar="DIR", help="a folder written by smc-hil sweep")
    parser.add_argument("--x", required=True, metavar="KEY", help="swept key on the x axis")
    parser.add_argument("--y", metavar="KEY", help="swept key on the y axis (heatmap)")
    parser.add_argument("--metric", required=True, metavar="NAME", help="column to map")
    parser.add_argument("--by", metavar="KEY",
                        help="over drawn keys: one panel per value of this grid key")
    parser.add_argument("--out", metavar="FILE", help="PNG to write")


def run(args: argparse.Namespace) -> int:
    df, meta = load_frame(args.dir)
    stem = "_".join(p for p in (args.metric, args.x, args.y) if p).replace(".", "-")
    path = Path(args.out) if args.out else Path(args.dir) / "figures" / f"{stem}.png"
    drawn = {a["key"] for a in meta["axes"] if a["kind"] in ("uniform", "normal", "lognormal")}
    if args.y and {args.x, args.y} & drawn:
        draw_scatter(df, meta, args.x, args.y, args.metric, args.by, path)
    elif args.y:
        heatmap(df, meta, args.x, args.y, args.metric, path)
    else:
        line_plot(df, meta, args.x, args.metric, path, tau=args.x == RATE_KEY)
    print(f"wrote {path}")
    return 0

"""``smc-hil sweep --spec FILE --out DIR``: a robustness sweep on Dask distributed."""

from __future__ import annotations

import argparse

from bridge.sweep.engine import run_sweep
from bridge.sweep.spec import load_spec

EPILOG = """\
specs (hil_configs/sweeps/*.toml; the format is in bridge/sweep/spec.py):
  smoke.toml           12 short runs: 3 controllers x 4 rates (under a minute)
  vm1-tau.toml         V_M1 x sampling period: the checker's bound against what converges
  masses-mu.toml       masses +-40 %, mu 0.05-0.3, 200 draws: fixed against adaptive surfaces
  frame-loss.toml      frame loss 0-30 % x transport delay 0-2 cycles, over the real codec
examples:
  smc-hil sweep --spec hil_configs/sweeps/smoke.toml --out runs/smoke
  smc-hil sweep --spec hil_configs/sweeps/vm1-tau.toml --out runs/vm1 --resume
  smc-hil sweep --spec hil_configs/sweeps/masses-mu.toml --out runs/mc --scheduler tcp://10.0.0.5:8786
writes DIR/results/part-*.parquet (one row per run: swept values, seed, metrics.json figures,
converged, reaching_time_s, chattering_N_per_s, wall_s, error), DIR/sweep.json, DIR/spec.toml and
DIR/figures/*.png. Rows are written as tasks complete: after Ctrl-C or a lost cluster, --resume
runs only what is missing. Exit 0 (also with failed runs: they are rows with their error), 2 on
a bad spec (nothing started).
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``smc-hil sweep``."""
    parser.epilog = EPILOG
    parser.add_argument("--spec", required=True, metavar="FILE", help="sweep spec (TOML)")
    parser.add_argument("--out", required=True, metavar="DIR", help="dataset and figures folder")
    parser.add_argument("--scheduler", metavar="ADDRESS",
                        help="a running Dask scheduler, e.g. tcp://HOST:8786 (default: start a "
                             "LocalCluster on 127.0.0.1)")
    parser.add_argument("--workers", type=_positive, metavar="N",
                        help="LocalCluster worker processes (default: as many as cores)")
    parser.add_argument("--resume", action="store_true",
                        help="continue the sweep in DIR: run only the missing runs")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    parser.add_argument("--no-figures", action="store_true", help="skip DIR/figures/")


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{value} is below 1")
    return value


def run(args: argparse.Namespace) -> int:
    """Check the spec (exit 2 on a mistake, nothing started), run, write the default maps."""
    spec = load_spec(args.spec)
    summary = run_sweep(spec, args.out, args.scheduler, args.workers, args.resume,
                        progress=not args.no_progress)
    figures = []
    if not args.no_figures:
        from bridge.sweep.plots import default_figures  # here: matplotlib only when figures are drawn
        figures = default_figures(args.out)
    print(f"wrote {args.out}/results/: {summary.ran} runs now ({summary.failed} failed), "
          f"{summary.present} already there, {summary.total} in the spec; "
          f"{summary.wall_s:.1f} s; figures: {', '.join(p.name for p in figures) or 'none'}")
    return 0

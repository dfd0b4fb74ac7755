"""Fault campaign (issue 13; not a test): frame loss 0-50 % x measurement delay 0-3 cycles ->
convergence of real HIL loops, lockstep and realtime.

Each run is both real loops -- :class:`bridge.protocols.smc_dbc.plant_process.PlantLoop` (the plant FMU) and
:class:`bridge.hil.controller_process.ControllerLoop` over :class:`bridge.protocols.smc_dbc.link.DbcPlantLink`
-- in one process on a virtual bus (``tests/fixtures_bridge.run_loops_in_process``; ``smc-hil
hil`` costs 20-30 s of process start-up per run on the shared machine), with ``[faults]``
(bridge/can/bus_faults.py) on both sides' send paths: ``drop_rate`` = the loss (each PDU, either
direction), ``latency_cycles`` = the delay (every measurement PDU), one seed per run. Base
configs: ``hil_configs/default.toml`` (lockstep: command watchdog 5 cycles, safe action zero)
and ``realtime.toml`` (SCHED_FIFO 10, watchdogs 20 cycles, ``command_max_age_cycles`` 2),
scenario ``cartesian`` for ``--duration`` s at 1 kHz.

Per run: the status ``smc-hil hil`` would exit with (:func:`bridge.hil.run.run_outcome`) and the
tracking verdict of :func:`bridge.core.goals.evaluate` over the last ``goals.window_s``, with the
references q1d(t), lambda_d(t) -- functions of time -- filled in where the controller never got
the cycle (goals.py counts such samples as missing, so any loss in the window would fail it).
Lockstep: a lost cycle costs ``--lockstep-timeout`` of wall time (a spurious timeout of a
loaded machine counts as one more lost cycle).

Run: .venv/bin/python benchmarks/bench_fault_campaign.py [--duration S] [--out DIR]
     [--figure docs/img/fault_campaign.png] [--losses 0,0.1,...] [--delays 0,1,2,3]
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from fixtures_bridge import run_loops_in_process  # noqa: E402

from bridge.config.hil_config import load_hil_config, scenario_overrides  # noqa: E402
from bridge.config.scenario import load_scenario
from bridge.core.goals import evaluate
from bridge.hil.run import _read_rows, _stats, run_outcome, timing_metrics
from bridge.protocols.smc_dbc.link import DbcPlantLink  # noqa: E402
from bridge.protocols.smc_dbc.plant_process import PlantLoop  # noqa: E402
from bridge.protocols.smc_dbc.run_view import DbcRunView
from smc_hil import CONFIG_DIR  # noqa: E402

#: Campaign modes: (base config, extra --set items, title). "lockstep-hold": the same lockstep
#: run with watchdogs of 50 cycles holding the last command (a lost cycle costs a timeout of
#: wall time and nothing else).
MODES = {
    "lockstep": (CONFIG_DIR / "default.toml", [], "lockstep (default.toml: watchdog 5, zero)"),
    "lockstep-hold": (CONFIG_DIR / "default.toml",
                      ["watchdog.command_cycles=50", "watchdog.measurement_cycles=50",
                       "watchdog.safe_action=hold"], "lockstep, watchdog 50 cycles, hold"),
    "realtime": (CONFIG_DIR / "realtime.toml", [],
                 "realtime (realtime.toml: watchdog 20, max age 2)"),
}
#: Reference columns the controller computes (NaN in a cycle it never received).
REFERENCES = ("q1_ref", "lambda_ref")


def run_one(mode: str, loss: float, delay: int, seed: int, duration_s: float,
            lockstep_timeout_s: float, out: Path) -> dict:
    """One HIL run with ``loss`` on both sides and ``delay`` on the measurements."""
    items = ["bus.transport=virtual", f"bus.channel=campaign_{mode}_{loss}_{delay}",
             f"timing.lockstep_timeout_s={lockstep_timeout_s}", f"faults.seed={seed}",
             "faults.sides=both", f"faults.drop_rate={loss}", f"faults.latency_cycles={delay}"]
    config, extra, _title = MODES[mode]
    cfg = load_hil_config(config, items + extra, duration_s)
    t0 = time.perf_counter()
    codes = run_loops_in_process(out, cfg, PlantLoop, DbcPlantLink)
    wall_s = time.perf_counter() - t0
    return judge(cfg, out) | {"mode": mode, "loss": loss, "delay": delay, "seed": seed,
                              "exit_codes": list(codes), "wall_s": round(wall_s, 2)}


def judge(cfg: dict, out: Path) -> dict:
    """The run's outcome as ``hil`` reports it, and the tracking verdict with filled references."""
    series = DbcRunView(cfg).series(_read_rows(out / "plant.csv"),
                                    _read_rows(out / "controller.csv"), 1.0 / cfg["timing"]["rate_hz"])
    plant, ctrl = _stats(out / "plant_stats.json"), _stats(out / "controller_stats.json")
    timing = timing_metrics(out, cfg)["timing"]
    outcome = run_outcome(series, cfg, plant, ctrl, timing)
    scenario = load_scenario(cfg["run"]["scenario"], scenario_overrides(cfg))
    tracking = evaluate(_filled(series), scenario)
    return {"status": outcome.status, "reasons": outcome.reasons,
            "tracking_converged": tracking.converged,
            "tracking": {c.name: c.value for c in tracking.checks},
            "cycles_missing": ctrl.get("cycles_missing"),
            "injected": sum(timing["faults"].values()),
            "rejected": sum(timing["frames_rejected"].values()),
            "deadline_misses": timing["deadline_misses"]}


def _filled(series: dict) -> dict:
    """``series`` with the references interpolated over the cycles the controller missed."""
    out = dict(series)
    t = np.asarray(series["time"], dtype=float)
    for name in REFERENCES:
        ref = np.asarray(series[name], dtype=float)
        ok = np.isfinite(ref)
        if ok.any():
            out[name] = np.interp(t, t[ok], ref[ok])
    return out


# -- figure ---------------------------------------------------------------------------------
CATEGORIES = (("tracking within [goals]", "#2e7d32"), ("outside [goals]", "#f9a825"),
              ("went safe", "#c62828"), ("incomplete", "#757575"))


def category(row: dict) -> int:
    """The control outcome: safe, incomplete, or the tracking verdict (a realtime run whose
    only fault was the loaded machine's deadline misses is judged by its tracking, marked *)."""
    if row["status"] == "went safe":
        return 2
    if row["status"] == "incomplete":
        return 3
    return 0 if row["tracking_converged"] else 1


def figure(rows: list[dict], path: Path, duration_s: float) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    losses = sorted({r["loss"] for r in rows})
    delays = sorted({r["delay"] for r in rows})
    modes = [m for m in MODES if any(r["mode"] == m for r in rows)]
    fig, axes = plt.subplots(1, len(modes), figsize=(5 * len(modes), 4.2), sharey=True,
                             squeeze=False)
    axes = axes[0]
    cmap = ListedColormap([c for _n, c in CATEGORIES])
    for ax, mode in zip(axes, modes):
        grid = np.full((len(delays), len(losses)), np.nan)
        for r in (r for r in rows if r["mode"] == mode):
            i, j = delays.index(r["delay"]), losses.index(r["loss"])
            grid[i, j] = category(r)
            err = r["tracking"].get("lambda_tol")
            text = "-" if err is None or not np.isfinite(err) else f"{err:.2g} N"
            mark = "*" if r["status"] == "missed deadlines" else ""
            ax.text(j, i, text + mark, ha="center", va="center", fontsize=8, color="white")
        ax.imshow(grid, cmap=cmap, vmin=-0.5, vmax=len(CATEGORIES) - 0.5, origin="lower",
                  aspect="auto")
        ax.set_xticks(range(len(losses)), [f"{100 * x:g}" for x in losses])
        ax.set_yticks(range(len(delays)), [str(d) for d in delays])
        ax.set_xlabel("frame loss per PDU, each direction [%]")
        ax.set_title(MODES[mode][2], fontsize=10)
    axes[0].set_ylabel("measurement delay [cycles of 1 ms]")
    fig.legend(handles=[Patch(color=c, label=n) for n, c in CATEGORIES], loc="lower center",
               ncol=4, frameon=False)
    fig.suptitle(f"cartesian, {duration_s:g} s at 1 kHz: outcome and max |lambda - lambda_d| "
                 "over the last 0.5 s (* the run also missed deadlines: the loaded machine)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--duration", type=float, default=2.0, metavar="S")
    parser.add_argument("--losses", default="0,0.1,0.2,0.3,0.4,0.5")
    parser.add_argument("--delays", default="0,1,2,3")
    parser.add_argument("--modes", default=",".join(MODES))
    parser.add_argument("--lockstep-timeout", type=float, default=0.005, metavar="S",
                        help="timing.lockstep_timeout_s: the wall time a lost cycle costs")
    parser.add_argument("--seed", type=int, default=13)
    parser.add_argument("--out", default=None, metavar="DIR", help="campaign.json and the runs")
    parser.add_argument("--figure", default=None, metavar="PNG")
    args = parser.parse_args(argv)
    sys.setswitchinterval(1e-4)  # both loops share one interpreter
    out = Path(args.out or tempfile.mkdtemp(prefix="fault_campaign_"))
    rows = []
    for mode in args.modes.split(","):
        for delay in map(int, args.delays.split(",")):
            for loss in map(float, args.losses.split(",")):
                run_dir = out / f"{mode}_loss{loss:g}_delay{delay}"
                row = run_one(mode, loss, delay, args.seed + len(rows), args.duration,
                              args.lockstep_timeout, run_dir)
                rows.append(row)
                print(f"{mode:13} loss {loss:4.2f} delay {delay}: {row['status']:16} tracking "
                      f"{'ok ' if row['tracking_converged'] else 'no '} lambda err "
                      f"{row['tracking'].get('lambda_tol', float('nan')):.3g} N, faults "
                      f"{row['injected']}, missing {row['cycles_missing']}, misses "
                      f"{row['deadline_misses']}, {row['wall_s']} s", flush=True)
                (out / "campaign.json").write_text(json.dumps(rows, indent=1) + "\n")
    if args.figure:
        figure(rows, Path(args.figure), args.duration)
    print(f"wrote {out / 'campaign.json'}" + (f" and {args.figure}" if args.figure else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())

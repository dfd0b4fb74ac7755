"""``smc-hil simulate``: the closed loop in one process (FMU stepped by FMPy, controller in Python).

The loop and its sample timing (couplings, first exchange, actuation phase) are
:class:`bridge.sim.closed_loop.ClosedLoop` and that module's text; here are :func:`simulate`
and the command line, which picks the Python loop or the compiled one
(:func:`bridge.sim.compiled_loop.make_loop`). The loop's names stay importable from here.
"""

from __future__ import annotations

import argparse
import sys

from bridge.analysis.results import write_results
from bridge.config.scenario import CONTROLLER_KINDS, add_scenario_arguments, load_scenario
from bridge.core.cycle import PHASE_AT_SAMPLE
from bridge.plant.plant_map import check_plant
from bridge.sim.closed_loop import (  # the loop's names, importable from here as before
    COLUMNS,
    COUPLINGS,
    FIRST_EXCHANGES,
    ClosedLoop,
    Hook,
    check_simulate_phase,
    progress_bar,
)
from bridge.sim.compiled_loop import make_loop
from smc_hil import exit_codes
from smc_hil.errors import UserError
from smc_hil.paths import prepare_out_dir

__all__ = ["COLUMNS", "COUPLINGS", "CSV_ORDER", "FIRST_EXCHANGES", "ClosedLoop", "Hook", "add_arguments",
           "check_simulate_phase", "progress_bar", "run", "simulate"]

CSV_ORDER = {
    "robot": ("time", "q1", "q1_ref", "q1_dot", "lambda", "lambda_ref", "u1", "u2", "s1", "s2",
              "stuck", "friction"),
    "drive": ("time", "x1", "x1_ref", "x2", "u", "s", "stuck", "friction"),
}

def simulate(scenario, kind: str | None = None, quantize_meas: Hook | None = None,
             quantize_cmd: Hook | None = None, progress: bool = False,
             coupling: str = "sequential",
             actuation_phase: float = PHASE_AT_SAMPLE) -> tuple[dict, dict]:
    """Run the closed loop of ``scenario``; return (series dict of numpy arrays, metadata)."""
    loop = ClosedLoop(scenario, kind, quantize_meas, quantize_cmd, coupling=coupling,
                      actuation_phase=actuation_phase)
    loop.run(progress)
    return loop.valid_series(), loop.metadata()


# ---------------------------------------------------------------------------------------------
# Command line


EPILOG = """\
scenarios (hil_configs/scenarios/NAME.toml; every tunable number is there):
  friction-1dof        section 2: one-DOF point-to-point with Stribeck friction
  mass                 section 3.1: mass on the line q2 = gamma q1
  cartesian            section 3.2: Cartesian robot, sliding outputs (15), Figures 1-3
  cartesian-adaptive   section 3.2: masses unknown (30 % off), outputs (16), Figures 4-6
examples:
  smc-hil simulate --scenario cartesian --out runs/sim
  smc-hil simulate --scenario friction-1dof --controller pid --out runs/pid
  smc-hil simulate --scenario cartesian --rate 1000 --set suboptimal.V_M1=80 --out runs/x
  smc-hil simulate --scenario cartesian --set surfaces.decoupling=false \\
      --set reference.kind=reversing --out runs/coupled     # the coupling the paper removes
writes DIR/result.csv (time series), DIR/metrics.json (convergence, conditions on V_M),
DIR/figures/{q1_lambda,controls,sliding}.png. Timing: row k holds t_k, the plant outputs at t_k
and the command applied over [t_k, t_k+1): u_k with --coupling sequential (the default: the
controller, then the plant), u_{k-1} with --coupling parallel (the Jacobi step of co-simulation
masters such as libcosim and FMPy's SSP simulation: one control period more delay; it equals
`smc-hil export-ssp` run in libcosim; FMPy's simulate_ssp starts the connected inputs at 0.0:
add --first-exchange zero). --actuation-phase P: u_k acts from t_k + P * period (u_k-1 before),
the timing of a realtime HIL run at timing.actuation_phase = P; row k holds u_k.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``smc-hil simulate``."""
    parser.epilog = EPILOG
    add_scenario_arguments(parser)
    parser.add_argument("--rate", metavar="HZ", help="control rate (= FMU communication rate)")
    parser.add_argument("--duration", metavar="S", help="simulated time [s]")
    parser.add_argument("--fmi", metavar="VERSION", help="FMI version of the plant FMU: 2.0 | 3.0")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a scenario value, e.g. --set suboptimal.V_M1=80 (repeatable)")
    parser.add_argument("--out", required=True, metavar="DIR",
                        help="output folder: result.csv, metrics.json, figures/")
    parser.add_argument("--coupling", choices=COUPLINGS, default="sequential",
                        help="sequential: controller then plant, u_k acts over [t_k, t_k+1) "
                        "(default); parallel: both step from the last exchange, u_k acts over "
                        "[t_k+1, t_k+2) (co-simulation masters, SSP)")
    parser.add_argument("--first-exchange", choices=FIRST_EXCHANGES, default="outputs",
                        help="parallel only: outputs = u(0) and y(t_0) (libcosim, container FMU; "
                        "default); zero = every connected input 0.0 before the first step "
                        "(FMPy's simulate_ssp)")
    parser.add_argument("--actuation-phase", type=float, default=PHASE_AT_SAMPLE, metavar="P",
                        help="sequential only: u_k acts from t_k + P * period (0 <= P < 1; the "
                        "plant steps [t_k, t_k + P T) with u_k-1): a realtime HIL run's "
                        "timing.actuation_phase without jitter (default 0)")
    parser.add_argument("--engine", choices=("python", "compiled"), default="python",
                        help="python: the reference loop (default); compiled: plant and "
                        "controller stepped in C in one call, equal bit for bit "
                        "(bridge/sim/compiled_loop.py; [safety] and [plant_fmu] scenarios run "
                        "the Python loop, and say so)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _overrides(args: argparse.Namespace) -> list:
    items: list = list(args.set)
    for flag, key, value in (("--rate", "scenario.rate_hz", args.rate),
                             ("--duration", "scenario.duration_s", args.duration),
                             ("--fmi", "scenario.fmi_version", args.fmi)):
        if value is not None:
            items.append((flag, f"{key}={value}"))
    return items


def run(args: argparse.Namespace) -> int:
    """Validate everything, then run and write DIR/result.csv, metrics.json, figures/."""
    scenario = load_scenario(args.scenario, _overrides(args))
    kind = args.controller or scenario.run["controller"]
    if kind not in CONTROLLER_KINDS:
        raise UserError(f"--controller: unknown controller {kind!r} "
                        f"(allowed: {', '.join(CONTROLLER_KINDS)})")
    loop = make_loop(scenario, kind, engine=args.engine, coupling=args.coupling,
                     first_exchange=args.first_exchange, actuation_phase=args.actuation_phase)
    if loop.engine_fallback is not None:
        print(f"smc-hil: simulate: --engine compiled: {loop.engine_fallback} needs the Python "
              "loop; running it", file=sys.stderr)
    check_plant(scenario)
    loop.metadata()  # the convergence conditions: contradictory bounds are refused here
    out = prepare_out_dir(args.out)
    try:
        loop.run(progress=not args.no_progress)
    finally:
        # written also after a crash or Ctrl-C: the rows completed so far are kept
        meta = loop.metadata()
        meta["overrides"] = [i if isinstance(i, str) else i[1] for i in _overrides(args)]
        outcome = loop.outcome()
        meta["outcome"] = outcome.as_dict()
        metrics = write_results(out, loop.valid_series(), meta, CSV_ORDER[scenario.family])
    # the V_M conditions are the sub-optimal algorithm's: for another law they mean nothing
    vm = (f"vm_conditions_ok={metrics['vm_conditions_ok']}; " if kind == "suboptimal" else "")
    print(f"wrote {out}/result.csv, metrics.json, figures/ ({loop.n} rows, "
          f"{loop.wall_time_s:.2f} s wall); {vm}{outcome.status}")
    if outcome.code != exit_codes.OK:
        print(outcome.line("simulate"), file=sys.stderr)
    return outcome.code

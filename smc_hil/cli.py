"""The one command line of the project: ``smc-hil <subcommand> ...``.

Subcommands are looked up in one table and their modules imported lazily (as python-can does
with its interfaces), so ``smc-hil --help`` is instant and one broken backend does not break the
others. Each module named in the table provides::

    def add_arguments(parser: argparse.ArgumentParser) -> None: ...
    def run(args: argparse.Namespace) -> int: ...

A :class:`~smc_hil.errors.UserError` raised by ``run`` is printed on one line (``smc-hil: ...``)
and the process exits with status 2; no traceback is shown for user mistakes.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from smc_hil.errors import UserError

#: name -> (module, one-line help). The order is the order shown by ``--help``.
COMMANDS: dict[str, tuple[str, str]] = {
    "build-fmu": ("fmu_src.cli", "compile the plant FMUs (FMI 2.0 and 3.0) with gcc"),
    "simulate": ("bridge.sim.simulate", "closed loop in one process: FMU stepped by FMPy, controller"),
    "plant": ("bridge.protocols.smc_dbc.plant_process", "plant process: step the FMU, talk CAN (used by 'hil')"),
    "controller": ("bridge.hil.controller_process", "fixed-rate controller process on a CAN bus"),
    "hil": ("bridge.hil.run", "HIL run: plant and controller as separate processes over CAN"),
    "bus": ("bridge.hil.bus_cli", "start the embedded CAN bus alone and print how to join it (until Ctrl-C)"),
    "conformance": ("bridge.hil.conformance", "test a third-party plant or controller node against docs/protocol.md"),
    "check-config": ("bridge.hil.check_config", "validate a hil_configs/*.toml file and print it resolved"),
    "export-fmus": ("bridge.sim.fmu_export", "write the FMI cross-check layout with reference results"),
    "export-ssp": ("bridge.sim.ssp", "the closed loop (plant + controller FMU) as an SSP 1.0 archive"),
    "export-container": ("bridge.sim.container", "the closed loop as one container FMU (FMPy's)"),
    "export": ("bridge.analysis.export", "a run's result.csv and CAN trace as MF4 (asammdf), parquet or csv"),
    "report": ("bridge.analysis.report", "a run as one self-contained HTML report (figures, goals, timing)"),
    "monitor": ("bridge.analysis.monitor", "live page on 127.0.0.1 of a bus: decoded plots, lateness, load"),
    "cia402-sim": ("bridge.protocols.cia402.sim_process",
                   "simulated CiA 402 drives + force sensor around the plant FMU (used by 'hil')"),
    "sweep": ("bridge.sweep.cli", "robustness sweep on Dask: many closed-loop runs to Parquet"),
    "sweep-plot": ("bridge.sweep.plots", "maps of a sweep: heatmaps, P(converged), accuracy vs tau"),
    "test": ("smc_hil.acceptance_cli", "the acceptance suite under pytest: JUnit XML, HTML, any bus (-n 2)"),
}

EPILOG = """\
typical use:
  smc-hil simulate --scenario cartesian --out runs/sim      # the paper's Figures 1-3, in process
  smc-hil hil --out runs/hil                                # same loop over CAN (embedded bus)
  smc-hil hil --config hil_configs/vcan.toml --out runs/v   # over SocketCAN vcan0
  smc-hil <subcommand> --help                               # what each one takes
"""


class _Parser(argparse.ArgumentParser):
    """argparse with its errors as one-line user errors (no usage block, exit 2)."""

    def error(self, message: str):
        where = self.prog.removeprefix("smc-hil").strip()
        raise UserError(f"{where + ': ' if where else ''}{message} (see {self.prog} --help)")


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser; import only the module of ``only`` (or none)."""
    parser = _Parser(
        prog="smc-hil",
        description="Second-order sliding-mode force/position control of a constrained "
        "mechanism with friction (Bartolini & Punta): plant FMUs, controller, CAN HIL bridge.",
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    sub = parser.add_subparsers(dest="command", metavar="<subcommand>", parser_class=_Parser)
    for name, (module, text) in COMMANDS.items():
        sp = sub.add_parser(name, help=text, description=text,
                            formatter_class=argparse.RawDescriptionHelpFormatter)
        if name == only:
            _load(module).add_arguments(sp)
    return parser


def _load(module: str):
    try:
        return importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and module.startswith(exc.name):
            raise UserError(f"this subcommand is not available yet ({module} is missing)") from None
        raise


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``smc-hil`` console script; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    chosen = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(chosen if chosen in COMMANDS else None)
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        return int(_load(COMMANDS[args.command][0]).run(args) or 0)
    except UserError as exc:
        print(f"smc-hil: {exc}", file=sys.stderr)
        return exc.exit_status
    except KeyboardInterrupt:
        print("smc-hil: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `smc-hil check-config X | head`: the reader left, not an error
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0


if __name__ == "__main__":
    sys.exit(main())

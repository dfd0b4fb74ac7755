"""``smc-hil build-fmu --out DIR``: compile the plant and controller FMUs and print their paths."""

from __future__ import annotations

import argparse

from fmu_src.build import build_all
from smc_hil.paths import prepare_out_dir

EPILOG = """\
builds, with gcc against the FMI headers that the installed FMPy ships:
  DIR/ConstrainedRobot_fmi2.fmu  DIR/ConstrainedRobot_fmi3.fmu   (paper section 3: robot on y = gamma x)
  DIR/FrictionDrive1D_fmi2.fmu   DIR/FrictionDrive1D_fmi3.fmu    (paper section 2: 1-DOF with Stribeck)
  DIR/SmcController_fmi2.fmu     DIR/SmcController_fmi3.fmu      (the controllers; docs/controller-fmu.md)
each with its C sources inside, so `fmpy compile X.fmu` rebuilds it on another platform.
example:
  smc-hil build-fmu --out build/fmus && fmpy info build/fmus/ConstrainedRobot_fmi2.fmu
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG
    parser.add_argument("--out", default="build/fmus", metavar="DIR",
                        help="output directory (default: build/fmus)")


def run(args: argparse.Namespace) -> int:

    for path in build_all(prepare_out_dir(args.out)):
        print(path)
    return 0

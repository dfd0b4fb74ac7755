"""``smc-hil build-fmu --out DIR``: compile the four plant FMUs and print their paths."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="build/fmus", help="output directory (default: build/fmus)")


def run(args: argparse.Namespace) -> int:
    from fmu_src.build import build_all

    for path in build_all(args.out):
        print(path)
    return 0

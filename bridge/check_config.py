"""``smc-hil check-config FILE``: print a HIL config resolved (with units), or its error (exit 2)."""

from __future__ import annotations

import argparse

from bridge import codec as cc
from bridge.hil_config import SCHEMA, load_hil_config
from smc_hil.config import describe

#: Frames sent once per cycle by the smc-dbc protocol (for the bus-load line).
CYCLE_FRAMES = (cc.SYNC, cc.COMMAND, "HIL_MEAS_POS", "HIL_MEAS_VEL", "HIL_MEAS_FORCE")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help="a hil_configs/*.toml file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")


def run(args: argparse.Namespace) -> int:
    cfg = load_hil_config(args.file, args.set)
    print(f"# {cfg['_source']} (resolved)")
    for line in describe(cfg, SCHEMA):
        print(line)
    if cfg["_scenario_overrides"]:
        print(f"# scenario overrides: {' '.join(cfg['_scenario_overrides'])}")
    codec = cc.Codec(cfg["_dbc_path"])
    rate, bitrate = cfg["timing"]["rate_hz"], cfg["bus"]["bitrate"]
    lo = cc.cycle_load(codec, CYCLE_FRAMES, rate, bitrate, stuffed=False)
    hi = cc.cycle_load(codec, CYCLE_FRAMES, rate, bitrate)
    print(f"# bus load of {len(CYCLE_FRAMES)} frames/cycle at {rate:g} Hz, {bitrate} bit/s: "
          f"{lo:.0%} (no stuffing) .. {hi:.0%} (worst-case stuffing)")
    return 0

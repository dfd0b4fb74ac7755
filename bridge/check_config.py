"""``smc-hil check-config FILE``: print a HIL config resolved (with units), or its error (exit 2)."""

from __future__ import annotations

import argparse

from bridge import codec as cc
from bridge.hil_config import SCHEMA, load_hil_config
from smc_hil.config import describe

#: Frames sent once per cycle by the smc-dbc protocol (for the bus-load line).
CYCLE_FRAMES = (cc.SYNC, cc.COMMAND, "HIL_MEAS_POS", "HIL_MEAS_VEL", "HIL_MEAS_FORCE")


EPILOG = """\
configs:
{configs}
examples:
  smc-hil check-config hil_configs/default.toml
  smc-hil check-config hil_configs/examples/can0.toml --set cia402.dry_run=true
prints every key resolved (with units and meaning), the scenario overrides and the smc-dbc bus
load; a bad file, key or value is one line naming it and what is allowed (exit 2). The schema:
bridge/hil_config.py SCHEMA, bridge/cia402/schema.py, docs/deploying.md.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.hil_config import config_index
    parser.epilog = EPILOG.format(configs=config_index())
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

"""``smc-hil check-config FILE``: print a config resolved (with units), or its error (exit 2).

Every kind of config the project ships is accepted, recognised by its tables: a HIL config
(``hil_configs/*.toml``, ``examples/``), a scenario (``[scenario]``: ``hil_configs/scenarios/``)
and the FMU export experiment (``[experiment]``: ``hil_configs/export-fmus.toml``).
"""

from __future__ import annotations

import argparse

from bridge import codec as cc
from bridge.hil_config import SCHEMA, load_hil_config
from smc_hil.config import describe, load_toml
from smc_hil.errors import UserError

#: Frames sent once per cycle by the smc-dbc protocol (for the bus-load line).
CYCLE_FRAMES = (cc.SYNC, cc.COMMAND, "HIL_MEAS_POS", "HIL_MEAS_VEL", "HIL_MEAS_FORCE")


EPILOG = """\
configs:
{configs}
examples:
  smc-hil check-config hil_configs/default.toml
  smc-hil check-config hil_configs/examples/can0.toml --set cia402.dry_run=true
  smc-hil check-config hil_configs/scenarios/cartesian.toml --set suboptimal.V_M1=80
  smc-hil check-config hil_configs/export-fmus.toml
a HIL config, a scenario ([scenario] table) or the FMU export experiment ([experiment]);
prints every key resolved (with units and meaning), for a HIL config the scenario overrides and
the smc-dbc bus load, for a scenario the conditions on V_M; a bad file, key or value is one line naming it and what is allowed (exit 2). The schema:
bridge/hil_config.py SCHEMA, bridge/cia402/schema.py, docs/deploying.md.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from bridge.hil_config import config_index
    parser.epilog = EPILOG.format(configs=config_index())
    parser.add_argument("file", help="a hil_configs/*.toml file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")


def file_kind(path: str) -> str:
    """The key of :data:`KINDS` whose marker table the file has (default: a HIL config)."""
    tables = load_toml(path)
    return next((marker for marker in KINDS if marker in tables), "hil")


def run(args: argparse.Namespace) -> int:
    KINDS[file_kind(args.file)](args)
    return 0


def _scenario(args: argparse.Namespace) -> None:
    from controller.scenario import SCHEMAS, conditions_summary, load_scenario
    sc = load_scenario(args.file, args.set)
    print(f"# {sc.source} (scenario, resolved)")
    for line in describe(sc.data, SCHEMAS[sc.family]):
        print(line)
    cond = conditions_summary(sc)
    print(f"# vm_conditions_ok = {cond['vm_conditions_ok']} (" + ", ".join(
        f"{k} {v:.4g}" for k, v in cond.items() if k.endswith("vm_min") and v is not None) + ")")


def _export_fmus(args: argparse.Namespace) -> None:
    from fmu_src.export import SCHEMA as EXPORT_SCHEMA, load_config
    if args.set:
        raise UserError(f"--set: {args.file} is the FMU export experiment; edit the file "
                        "(smc-hil export-fmus reads it as is)")
    cfg = load_config(args.file)
    print(f"# {args.file} (smc-hil export-fmus experiment, resolved)")
    for line in describe(cfg, EXPORT_SCHEMA):
        print(line)


def _hil(args: argparse.Namespace) -> None:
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


#: Config kinds by a top-level table only that kind has -> its checker (prints the resolved
#: file or raises a UserError). A new kind of shipped config adds its entry here.
KINDS = {"scenario": _scenario, "experiment": _export_fmus, "hil": _hil}

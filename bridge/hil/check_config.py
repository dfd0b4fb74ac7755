"""``smc-hil check-config FILE``: print a config resolved (with units), or its error (exit 2).

Every kind of config the project ships is accepted, recognised by its tables: a HIL config
(``hil_configs/*.toml``, ``examples/``), a scenario (``[scenario]``: ``hil_configs/scenarios/``)
and the FMU export experiment (``[experiment]``: ``hil_configs/export-fmus.toml``).
"""

from __future__ import annotations

import argparse

from bridge.can import codec as cc
from bridge.config.hil_config import SCHEMA, config_index, load_hil_config
from bridge.config.protocols import part
from bridge.config.run_config import RunConfig
from bridge.config.scenario import conditions_summary, load_scenario
from bridge.plant.plant_map import check_map
from bridge.sim.fmu_export import SCHEMA as EXPORT_SCHEMA
from bridge.sim.fmu_export import load_config
from bridge.sim.ssp import check_cli
from bridge.sweep.spec import ENGINE, load_spec
from smc_hil.config import check, describe, load_toml
from smc_hil.errors import UserError

#: Frames sent once per cycle by the smc-dbc protocol on a classic bus (the DBC's layout).
CYCLE_FRAMES = cc.Codec().cycle_frames()


EPILOG = """\
configs:
{configs}
examples:
  smc-hil check-config hil_configs/default.toml
  smc-hil check-config hil_configs/examples/can0.toml --set cia402.dry_run=true
  smc-hil check-config hil_configs/scenarios/cartesian.toml --set suboptimal.V_M1=80
  smc-hil check-config hil_configs/export-fmus.toml
  smc-hil check-config cartesian.ssp       # an SSP of export-ssp: wiring, parameter sets, ranges
a HIL config, a scenario ([scenario] table) or the FMU export experiment ([experiment]);
prints every key resolved (with units and meaning), for a HIL config the scenario overrides and
the bus load of a cycle (smc-dbc: FD frames with FD bit counts at bus.bitrate /
bus.data_bitrate; cia402: SYNC + RPDOs + TPDOs at bus.bitrate; a realtime config whose frames
do not fit one period at those rates with worst-case stuffing is refused),
for a scenario the conditions on V_M; a bad file, key or value is one line naming it and what is
allowed (exit 2). The schema:
bridge/config/hil_config.py SCHEMA, bridge/protocols/cia402/schema.py, docs/deploying.md.
"""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.epilog = EPILOG.format(configs=config_index())
    parser.add_argument("file", help="a hil_configs/*.toml file")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")


def file_kind(path: str) -> str:
    """The key of :data:`KINDS` whose marker table the file has (default: a HIL config)."""
    tables = load_toml(path)
    return next((marker for marker in KINDS if marker in tables), "hil")


def run(args: argparse.Namespace) -> int:
    if args.file.endswith((".ssp", ".ssv")):   # an SSP archive or parameter set (export-ssp)
        return check_cli(args.file)
    KINDS[file_kind(args.file)](args)
    return 0


def _scenario(args: argparse.Namespace) -> None:
    sc = load_scenario(args.file, args.set)
    print(f"# {sc.source} (scenario, resolved)")
    for line in describe(sc.data, sc.schema):
        print(line)
    if sc.plant_fmu is not None:
        print(_plant_fmu_note(sc))
    cond = conditions_summary(sc)
    print(f"# vm_conditions_ok = {cond['vm_conditions_ok']} (" + ", ".join(
        f"{k} {v:.4g}" for k, v in cond.items() if k.endswith("vm_min") and v is not None) + ")")


def _plant_fmu_note(sc) -> str:
    """The [plant_fmu] map checked against its FMU, or why it cannot be yet (not built)."""
    path = sc.plant_fmu_file()
    if not path.is_file():
        return f"# plant_fmu: {path} does not exist yet: its map is checked when a run loads it"
    names = check_map(sc, path)
    return f"# plant_fmu: {path}: map ok (" + ", ".join(
        f"{c} = {f}" for c, f in names.items() if f is not None) + ")"


def _export_fmus(args: argparse.Namespace) -> None:
    if args.set:
        raise UserError(f"--set: {args.file} is the FMU export experiment; edit the file "
                        "(smc-hil export-fmus reads it as is)")
    cfg = load_config(args.file)
    print(f"# {args.file} (smc-hil export-fmus experiment, resolved)")
    for line in describe(cfg, EXPORT_SCHEMA):
        print(line)


def _sweep(args: argparse.Namespace) -> None:
    """A sweep spec: checked as `smc-hil sweep` checks it (axes, draws, corners), not run."""
    if args.set:
        raise UserError(f"--set: {args.file} is a sweep spec; its axes and [fixed] tables say "
                        "what changes")
    spec = load_spec(args.file)
    runs = list(spec.runs())
    print(f"# {spec.source} (sweep spec, resolved): scenario {spec.scenario}, {len(runs)} runs, "
          f"seed {spec.seed}, draws {spec.draws}")
    for axis in spec.axes:
        print(f"# axis {axis.key}: {len(axis.values)} value(s)")


def _sweep_engine(args: argparse.Namespace) -> None:
    """hil_configs/sweeps/engine.toml: the task sizing every spec starts from."""
    if args.set:
        raise UserError(f"--set: {args.file} holds the sweeps' engine defaults; edit the file")
    raw = load_toml(args.file)
    engine = check(raw.get("engine", {}), ENGINE, args.file, "engine.")
    print(f"# {args.file} (sweep engine defaults, resolved)")
    for key, value in engine.items():
        print(f"engine.{key} = {value!r}")
    for key, value in raw.get("dask", {}).items():
        print(f"dask.{key} = {value!r}")


def _hil(args: argparse.Namespace) -> None:
    cfg = load_hil_config(args.file, args.set)
    run = RunConfig.of(cfg)
    print(f"# {run.source} (resolved)")
    for line in describe(cfg, SCHEMA):
        print(line)
    if run.scenario_overrides:
        print(f"# scenario overrides: {' '.join(run.scenario_overrides)}")
    print(bus_load_line(run))


def cycle_frames(codec: cc.Codec) -> tuple[str, ...]:
    """The smc-dbc frames of one cycle on ``codec``'s layout (classic or FD)."""
    return codec.cycle_frames()


def bus_load_line(cfg: RunConfig | dict) -> str:
    """One line: frames per cycle and their share of the period at the configured bit rates,
    as the protocol's run view counts them (``bus_load_line``). Raises ConfigError for a
    realtime config whose frames (worst-case stuffing) do not fit the period."""
    run = RunConfig.of(cfg)
    return part(run.protocol, "run_view")(run).bus_load_line()


#: Config kinds by a top-level table only that kind has -> its checker (prints the resolved
#: file or raises a UserError). A new kind of shipped config adds its entry here.
KINDS = {"scenario": _scenario, "experiment": _export_fmus, "sweep": _sweep,
         "engine": _sweep_engine, "hil": _hil}

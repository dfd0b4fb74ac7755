"""Schema and loading of the HIL configs ``hil_configs/*.toml`` (bus, timing, watchdog, trace).

The schema is a plain dict of :class:`smc_hil.config.Field` (checked by
:func:`smc_hil.config.check`); other parts extend it by adding tables to :data:`SCHEMA` (e.g. the
CiA 402 drive and sensor sections) and plant-side backends to :data:`PROTOCOLS`.

``--set key=value`` items whose first part is a table of :data:`SCHEMA` (``bus.``, ``timing.``,
``watchdog.``, ``trace.``, ``run.``) change the HIL config; every other item is passed to the
scenario unchanged, as in ``smc-hil simulate``. The scenario's rate is the bus rate
(``timing.rate_hz``) and ``--duration`` / ``run.duration_s`` its duration: see
:func:`scenario_overrides`.
"""

from __future__ import annotations

import argparse
import textwrap
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from bridge.can.bus_config import BusConfig
from bridge.can.bus_faults import FAULTS, check_faults
from bridge.can.transport import TRANSPORTS, check_bus
from bridge.config.controller_choice import SCHEMA as CONTROLLER_TABLE
from bridge.config.controller_choice import resolve as resolve_controller
from bridge.config.protocols import PROTOCOLS, schema_tables, validate_all
from bridge.config.run_config import ControllerInterface, RunConfig, check_actuation_phase
from bridge.config.scenario import load_scenario, make_controller
from bridge.core import cycle
from smc_hil import CONFIG_DIR
from smc_hil.config import Field, OptionalTable, Schema, apply_overrides, check, check_value, load_toml, lookup_field
from smc_hil.errors import ConfigError

DEFAULT_CONFIG = CONFIG_DIR / "default.toml"


SCHEMA: Schema = {
    "bus": {
        "protocol": Field(str, choices=tuple(PROTOCOLS), doc="plant-link backend"),
        "transport": Field(str, choices=TRANSPORTS,
                           doc="socketcan | embedded | virtual | a python-can hardware interface "
                               "(bridge/can/transport.py HARDWARE)"),
        "channel": Field(str, doc="socketcan interface, virtual channel name, the unix bus's "
                               "directory, or the hardware interface's channel (PCAN_USBBUS1, "
                               "0, /dev/ttyACM0)"),
        "host": Field(str, doc="embedded server host: a loopback address unless "
                               "bus.allow_non_loopback"),
        "allow_non_loopback": Field(bool, optional=True,
                                    doc="embedded server may listen on a non-loopback bus.host "
                                        "(absent: false)"),
        "emulate_timing": Field(bool, optional=True,
                                doc="embedded hub or unix bus wire holds each frame for its "
                                    "wire time at bitrate (FD data phase: data_bitrate), one at "
                                    "a time, arbitration by ID (absent: false)"),
        "port": Field(int, lo=0, hi=65535, doc="embedded server TCP port, 0 = hil picks one"),
        "bitrate": Field(int, lo=10_000, hi=1_000_000, unit="bit/s", doc="nominal bit rate"),
        "data_bitrate": Field(int, lo=10_000, hi=8_000_000, unit="bit/s", doc="CAN FD data"),
        "fd": Field(bool, doc="send CAN FD frames"),
        "dbc": Field(str, doc="DBC file, relative to hil_configs/"),
        "embedded_server": Field(str, choices=("unix", "hub", "can-remote"), optional=True,
                                 doc="embedded transport: unix (AF_UNIX datagram nodes in the "
                                     "directory bus.channel, \"\": hil makes one; no server), "
                                     "or the server of python-can remote clients (absent: hub)"),
        "remote_port": Field(int, lo=0, hi=65535, optional=True,
                             doc="unix bus: python-can-remote's server for foreign clients on "
                                 "this TCP port of bus.host (0 or absent: none)"),
        "send_timeout_s": Field(float, lo=0.0, hi=10.0, optional=True, unit="s",
                                doc="unix bus, lockstep: a sender waits this long for a node whose "
                                    "receive queue is full, then that node misses the frame "
                                    "(absent: 0, never waits; realtime never waits)"),
    },
    "timing": {
        "mode": Field(str, choices=("lockstep", "realtime")),
        "rate_hz": Field(float, lo=1.0, hi=20_000.0, unit="Hz", doc="control and bus cycle rate"),
        "lockstep_timeout_s": Field(float, lo=0.0, lo_open=True, unit="s",
                                    doc="lockstep: wait per cycle before a watchdog cycle"),
        "spin_s": Field(float, lo=0.0, hi=0.01, unit="s",
                        doc="realtime: busy-wait this long before each deadline "
                            "(at most a quarter of the period)"),
        "command_max_age_cycles": Field(int, lo=0, hi=100, optional=True, unit="cycles",
                                        doc="realtime: a command that missed its boundary is "
                                            "applied up to this many cycles late (absent: 0)"),
        "realtime_priority": Field(int, lo=0, hi=99, optional=True,
                                   doc="realtime: SCHED_FIFO priority of plant, controller and "
                                       "embedded server (0 or absent: normal scheduling)"),
        "cpu_affinity": Field(list, optional=True, doc="realtime: CPUs each realtime process may "
                              "run on, e.g. [1] (absent: any; bridge/core/cycle_engine.py)"),
        "lock_memory": Field(bool, optional=True, doc="realtime: mlockall, no page faults in the "
                             "cycle (absent: false; needs CAP_IPC_LOCK or a large RLIMIT_MEMLOCK)"),
        "late_after_s": Field(float, lo=0.0, optional=True, unit="s",
                              doc="realtime: a cycle waking later than this is late (absent: "
                                  "half a period)"),
        "ready_timeout_s": Field(float, lo=0.0, lo_open=True, optional=True, unit="s",
                                 doc="smc-dbc plant: wait this long for the controller's READY "
                                     "before y(t_0) (absent: 60)"),
        "actuation_phase": Field(float, lo=0.0, hi=1.0, optional=True, unit="period",
                                 doc="smc-dbc: u_k acts from t_k + actuation_phase * period on "
                                     "(bridge/core/cycle.py; lockstep < 1; absent: lockstep 0, "
                                     "realtime 1 = the next boundary)"),
        "controller_cycle": Field(str, choices=("auto", "python"), optional=True,
                                  doc="smc-dbc controller: auto = the compiled cycle where it "
                                      "can serve (bridge/protocols/smc_dbc/cycle_kernel.py), "
                                      "python = the Python path always (absent: auto)"),
        "max_miss_fraction": Field(float, lo=0.0, hi=1.0, optional=True,
                                   doc="realtime: deadline misses (late + skipped cycles) "
                                       "allowed per cycle before the run exits 5 (absent: 0.001)"),
    },
    "watchdog": {
        "command_cycles": Field(int, lo=1, doc="plant: cycles without a valid command"),
        "safe_action": Field(str, choices=("zero", "hold"), doc="plant: u = 0 or last u"),
        "measurement_cycles": Field(int, lo=1, doc="controller: cycles without measurement"),
    },
    "trace": {
        "format": Field(str, choices=("blf", "asc"), doc="CAN trace written by hil"),
        "flush_s": Field(float, lo=0.0, lo_open=True, optional=True, unit="s",
                         doc="hil writes the trace to disk at least this often (whole objects: "
                             "a trace cut short stays readable; absent: 0.5)"),
        "buffer_frames": Field(int, lo=1000, hi=10_000_000, optional=True, unit="frames",
                               doc="frames hil's trace node holds between its bus reader and the "
                                   "writer; more are dropped, counted (absent: 100000)"),
    },
    "monitor": {  # smc-hil monitor / hil --monitor (bridge/analysis/monitor.py): every key optional
        "refresh_hz": Field(float, lo=10.0, hi=60.0, optional=True, unit="Hz",
                            doc="page updates per second (absent: 20)"),
        "window_s": Field(float, lo=0.5, hi=600.0, optional=True, unit="s",
                          doc="simulated time the plots show (absent: 10)"),
        "load_window_s": Field(float, lo=0.01, hi=10.0, optional=True, unit="s",
                               doc="bus load measured per window (absent: 0.1)"),
        "nice": Field(int, lo=0, hi=19, optional=True,
                      doc="nice increment of the monitor process (absent: 10)"),
        "buffer_frames": Field(int, lo=1000, hi=10_000_000, optional=True, unit="frames",
                               doc="frames the monitor holds between its bus reader and the "
                                   "decoder; more are dropped, counted (absent: 100000)"),
    },
    "run": {
        "scenario": Field(str, doc="scenario name (hil_configs/scenarios/) or path"),
        "duration_s": Field(float, lo=0.0, lo_open=True, optional=True, unit="s",
                            doc="overrides the scenario's duration"),
    },
}


SCHEMA.update(schema_tables())  # each protocol's tables, e.g. [cia402] and [safety]
SCHEMA["faults"] = OptionalTable(FAULTS)  # faults on a side's send path, bridge/can/bus_faults.py
SCHEMA["controller"] = CONTROLLER_TABLE  # [controller] fmu: the C law, bridge/config/controller_choice.py


def config_index() -> str:
    """Lines ``  NAME  first comment line`` of hil_configs/*.toml and examples/*.toml, for the
    ``--help`` epilogs (read from the files, so the list never goes stale)."""
    lines = []
    for path in sorted(CONFIG_DIR.glob("*.toml")) + sorted((CONFIG_DIR / "examples").glob("*.toml")):
        first = next((ln.lstrip("# ").strip() for ln in path.read_text().splitlines()
                      if ln.startswith("#")), "")
        name = str(path.relative_to(CONFIG_DIR.parent))
        lines.append(f"  {name:<44} {textwrap.shorten(first, 52, placeholder=' ...')}")
    return "\n".join(lines)


def split_overrides(items: Iterable[str]) -> tuple[list[str], list[str]]:
    """Split ``--set`` items into (HIL config items, scenario items) by their first key part."""
    hil: list[str] = []
    scenario: list[str] = []
    for item in items:
        head = item.partition("=")[0].strip().split(".")[0]
        (hil if head in SCHEMA else scenario).append(item)
    return hil, scenario


def load_hil_config(path: str | Path | None = None, overrides: Iterable[str] = (),
                    duration_s: float | None = None) -> dict:
    """Load, override and check a HIL config; returns the resolved dict.

    The result carries ``_source`` (the file) and ``_scenario_overrides`` (the ``--set`` items
    meant for the scenario).
    """
    source = str(path or DEFAULT_CONFIG)
    hil_items, scenario_items = split_overrides(overrides)
    raw = load_toml(source)
    interface = raw.pop("interface", None)  # a run.toml's [interface]: bridge/config/run_config.py
    data = apply_overrides(raw, hil_items, SCHEMA)
    if duration_s is not None:  # checked here so that an error names the flag, not the file
        field = lookup_field(SCHEMA, "run.duration_s")
        data.setdefault("run", {})["duration_s"] = check_value(duration_s, field, "--duration",
                                                               "run.duration_s")
    cfg = check(data, SCHEMA, source)
    bus = BusConfig.from_table(cfg["bus"])
    check_bus(bus, source)  # hardware interfaces: channel kind, FD
    check_actuation_phase(cfg, source)
    validate_all(cfg, source)  # each protocol's cross-table rules ([cia402], [safety] on real buses)
    dbc = CONFIG_DIR / cfg["bus"]["dbc"]
    if not dbc.is_file():
        raise ConfigError(source, "bus.dbc", f"value {cfg['bus']['dbc']!r}: no such file",
                          "a DBC file under hil_configs/")
    cfg["_dbc_path"] = str(dbc)
    check_faults(cfg.get("faults"), bus, source)
    resolve_controller(cfg, source)
    cfg["_source"] = source
    cfg["_scenario_overrides"] = scenario_items
    cfg["_hil_overrides"] = hil_items
    if interface is not None:
        cfg["interface"] = ControllerInterface.from_table(interface, source).to_table()
    return cfg


def scenario_ref(cfg: Mapping[str, Any]) -> str:
    """``run.scenario`` resolved: a relative ``.toml`` path next to the config file (a run
    folder's scenario.toml) is taken from there; anything else as given (a name or a path)."""
    ref = cfg["run"]["scenario"]
    beside = Path(cfg["_source"]).parent / ref
    if ref.endswith(".toml") and not Path(ref).is_absolute() and beside.is_file():
        return str(beside)
    return ref


def load_run_scenario(cfg: Mapping[str, Any]):
    """The scenario of a resolved config (rate and duration from the config)."""

    return load_scenario(scenario_ref(cfg), scenario_overrides(cfg))


def derive_interface(cfg: dict, scenario: Any) -> ControllerInterface:
    """The interface of the scenario's controller, built once in the parent; a config that
    states another [interface] (an edited run.toml) is refused, naming both."""

    derived = ControllerInterface.of(make_controller(scenario))
    if "interface" in cfg and cfg["interface"] != derived.to_table():
        raise ConfigError(cfg["_source"], "interface", f"value {cfg['interface']!r} does not "
                          "match the scenario's controller", str(derived.to_table()))
    return derived


def controller_interface(cfg: Mapping[str, Any], scenario: Any = None,
                         controller: Any = None) -> ControllerInterface:
    """What the run's controller measures and commands and its u(0): from the config's
    [interface] (a run.toml), else from ``controller``, else from a controller of ``scenario``."""
    if "interface" in cfg:
        return ControllerInterface.from_table(cfg["interface"], cfg["_source"])
    if controller is None:
        controller = make_controller(scenario if scenario is not None else load_run_scenario(cfg))
    return ControllerInterface.of(controller)


def scenario_overrides(cfg: Mapping[str, Any]) -> list[str]:
    """``--set`` items for ``load_scenario``: the user's, then rate (and duration) from the HIL
    config, which win because the bus fixes the control rate."""
    items = list(cfg["_scenario_overrides"]) + [f"scenario.rate_hz={cfg['timing']['rate_hz']!r}"]
    if "duration_s" in cfg["run"]:
        items.append(f"scenario.duration_s={cfg['run']['duration_s']!r}")
    return items


def cycle_count(cfg: Mapping[str, Any], scenario: Any) -> int:
    """Cycles of the run: the scenario's duration [s] (set from run.duration_s) times
    timing.rate_hz [Hz]."""
    return cycle.cycle_count(scenario.run["duration_s"], cfg["timing"]["rate_hz"])


def run_scenario(run: RunConfig):
    """:func:`load_run_scenario` of a typed run config."""
    return load_run_scenario(run.tables)


def run_interface(run: RunConfig, scenario: Any = None) -> ControllerInterface:
    """:func:`controller_interface` of a typed run config: its [interface] (a run.toml), else
    the interface of a controller of ``scenario`` (None: of its own scenario, loaded)."""
    return run.interface if run.interface is not None else controller_interface(run.tables, scenario)


def run_cycle_count(run: RunConfig) -> int:
    """N of a typed run config: run.duration_s x rate (a run.toml, --duration), else the
    scenario's duration, the scenario then loaded."""
    if run.duration_s is not None:
        return run.n_cycles
    return cycle_count(run.tables, run_scenario(run))


def child_args(run_toml: str | Path) -> list[str]:
    """Command-line arguments that hand a child process the run's resolved config: the run
    folder's run.toml, nothing else (bridge/config/run_config.py)."""
    return ["--config", str(run_toml)]


def add_run_arguments(parser: argparse.ArgumentParser, out_help: str,
                      out_default: str | None = None) -> None:
    """The options every HIL-side subcommand takes: --config, --set, --duration, --out."""
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="HIL config (default hil_configs/default.toml)")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="override a config key (bus., timing., ...) or a scenario key "
                             "(repeatable)")
    parser.add_argument("--duration", type=float, default=None, metavar="S",
                        help="simulated time [s]")
    parser.add_argument("--out", default=out_default, required=out_default is None,
                        metavar="DIR", help=out_help)


def load_run(args: argparse.Namespace) -> tuple[dict, Any]:
    """The checked HIL config and its scenario (rate and duration from the config)."""
    cfg = load_hil_config(args.config, args.set, args.duration)
    return cfg, load_run_scenario(cfg)

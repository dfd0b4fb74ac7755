"""The resolved run config: checked once in the parent, written once into the run folder.

``smc-hil hil`` resolves its HIL config (TOML plus ``--set`` and ``--duration``) and the
scenario once, then writes the exact config of the run into the run folder:

- ``DIR/scenario/<name>.toml`` -- the scenario as checked, with every override applied (in a
  folder of its own, so that it keeps its name);
- ``DIR/run.toml`` -- the HIL config as checked, ``run.scenario = "scenario/<name>.toml"``,
  ``run.duration_s``, the embedded bus's port, and ``[interface]``: what the controller measures
  and commands and its initial command u(0).

Each child process is handed that one file (``--config DIR/run.toml``): it never re-parses the
parent's flags and never builds a controller only to learn signal names. The same file makes a
run reproducible: ``smc-hil hil --config runs/x/run.toml --out runs/y``.

The typed, frozen views (:class:`RunConfig` and its parts: :class:`~bridge.can.bus_config.
BusConfig`, :class:`Timing`, :class:`WatchdogConfig`, :class:`TraceConfig`, :class:`MonitorSettings`,
:class:`RunTable`, :class:`SafetyLimits`, the fault plan, the protocol's own settings and
:class:`ControllerInterface`) are what code reads instead of string lookups into the checked
dict; :meth:`RunConfig.of` builds them all once. The private keys of the checked dict
(``_source``, ``_dbc_path``, ``_*_overrides``) are read here and in ``hil_config`` only.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import MappingProxyType
from typing import Any

import tomli_w

from bridge.can.bus_config import BusConfig
from bridge.can.bus_faults import FaultPlan
from bridge.can.drain import DEFAULT_BUFFER_FRAMES
from bridge.config.protocols import protocol_settings
from bridge.core import cycle
from bridge.core.cycle_engine import CycleEngine, RealtimeSettings
from bridge.core.outcome import DEFAULT_MAX_MISS_FRACTION  # when timing.max_miss_fraction is absent
from smc_hil.errors import ConfigError

#: File names inside a run folder: the config, and the folder of the scenario's file.
RUN_CONFIG = "run.toml"
RUN_SCENARIO_DIR = "scenario"


def scenario_path(name: str) -> str:
    """Where a run folder holds the scenario ``name`` (relative to the folder)."""
    return f"{RUN_SCENARIO_DIR}/{name}.toml"
#: Tables of the checked dict that are not written to run.toml (resolved elsewhere).
_PRIVATE_PREFIX = "_"


@dataclass(frozen=True)
class Timing:
    """``[timing]``: the cycle of the run. ``rate_hz`` [Hz]; ``period_s`` = 1 / rate_hz [s]."""

    mode: str
    rate_hz: float
    lockstep_timeout_s: float
    spin_s: float
    command_max_age_cycles: int = 0
    realtime_priority: int = 0
    late_after_s: float | None = None  # None: half a period (bridge/core/cycle_engine.py)
    max_miss_fraction: float = DEFAULT_MAX_MISS_FRACTION
    cpu_affinity: tuple[int, ...] = ()
    lock_memory: bool = False
    ready_timeout_s: float | None = None  # None: the smc-dbc plant's own default (60 s)
    actuation_phase: float | None = None
    #: smc-dbc controller: "auto" (the compiled cycle where it can serve) or "python".
    controller_cycle: str = "auto"

    @property
    def phase(self) -> float:
        """Where u_k starts to act, a fraction of the period after t_k (bridge/core/cycle.py,
        "Actuation phase"); absent: the mode's own (lockstep 0, realtime 1: the next boundary)."""
        return actuation_phase({"mode": self.mode, "actuation_phase": self.actuation_phase})

    @property
    def period_s(self) -> float:
        """The control and bus period [s]."""
        return cycle.period_s(self.rate_hz)

    @property
    def realtime(self) -> bool:
        return self.mode == "realtime"

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> Timing:
        return cls(mode=t["mode"], rate_hz=float(t["rate_hz"]),
                   lockstep_timeout_s=float(t["lockstep_timeout_s"]), spin_s=float(t["spin_s"]),
                   command_max_age_cycles=int(t.get("command_max_age_cycles", 0)),
                   realtime_priority=int(t.get("realtime_priority", 0)),
                   late_after_s=t.get("late_after_s"),
                   max_miss_fraction=float(t.get("max_miss_fraction",
                                                 DEFAULT_MAX_MISS_FRACTION)),
                   cpu_affinity=tuple(int(c) for c in t.get("cpu_affinity", ())),
                   lock_memory=bool(t.get("lock_memory", False)),
                   ready_timeout_s=t.get("ready_timeout_s"),
                   actuation_phase=t.get("actuation_phase"),
                   controller_cycle=t.get("controller_cycle", "auto"))

    def cycle_engine(self, capacity: int) -> CycleEngine:
        """The realtime cycle engine of this timing, ``capacity`` cycles of lateness kept."""
        return CycleEngine.paced(self.period_s, self.spin_s, self.late_after_s, capacity)

    def passive_reader(self) -> tuple[int, float]:
        """How a passive node's relay (bridge/can/drain.py: the trace, the monitor) reads: its
        SCHED_FIFO priority and its wake period [s] -- realtime: the loops' priority, once a
        control period; lockstep: the normal scheduler, on every datagram (0)."""
        return (self.realtime_priority, self.period_s) if self.realtime else (0, 0.0)

    def realtime_settings(self) -> RealtimeSettings:
        """What a realtime process asks of the OS: SCHED_FIFO priority, CPUs, mlockall."""
        return RealtimeSettings(self.realtime_priority, self.cpu_affinity, self.lock_memory)


def _bus_of(table: Mapping[str, Any], timing: Timing) -> BusConfig:
    """The run's bus; ``bus.send_timeout_s`` holds in lockstep only: a realtime cycle never
    waits for a slow listener (measured on cia402-sim.toml at load 9-12: senders waiting for
    the trace's relay, 12, 10 and 0 missed deadlines in 5000 cycles against 1, 1 and 2)."""
    bus = BusConfig.from_table(table)
    return replace(bus, send_timeout_s=0.0) if timing.realtime else bus


def actuation_phase(timing: Mapping[str, Any]) -> float:
    """``timing.actuation_phase`` of a checked ``[timing]`` table, or the mode's default when
    it is absent: lockstep 0 (u_k acts at t_k), realtime 1 (u_k acts at t_k+1)."""
    phase = timing.get("actuation_phase")
    if phase is not None:
        return float(phase)
    return cycle.PHASE_NEXT_BOUNDARY if timing["mode"] == "realtime" else cycle.PHASE_AT_SAMPLE


def check_actuation_phase(cfg: Mapping[str, Any], source: str) -> None:
    """Lockstep takes a phase below 1 only: its plant waits for u_k within cycle k, so a
    command acting a whole period later is realtime's (or ``simulate --coupling parallel``).
    CiA 402 drives apply their RPDO at SYNC, as the standard says: no phase there."""
    timing = cfg["timing"]
    phase = timing.get("actuation_phase")
    if phase is not None and cfg["bus"]["protocol"] != "smc-dbc":
        raise ConfigError(source, "timing.actuation_phase", f"value {phase!r} is not allowed with "
                          f"bus.protocol {cfg['bus']['protocol']!r}", "smc-dbc only (CiA 402 "
                          "drives apply their RPDO at SYNC)")
    if phase is not None and timing["mode"] == "lockstep" and phase >= cycle.PHASE_NEXT_BOUNDARY:
        raise ConfigError(source, "timing.actuation_phase", f"value {phase!r} is not allowed "
                          "in lockstep", "0 <= actuation_phase < 1 in lockstep (1: realtime only)")


@dataclass(frozen=True)
class WatchdogConfig:
    """``[watchdog]``: the plant's command watchdog and the controller's measurement watchdog
    [cycles], and what the plant does when its watchdog trips (``zero`` | ``hold``)."""

    command_cycles: int
    safe_action: str
    measurement_cycles: int

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> WatchdogConfig:
        return cls(int(t["command_cycles"]), t["safe_action"], int(t["measurement_cycles"]))


@dataclass(frozen=True)
class TraceConfig:
    """``[trace]``: the CAN trace ``hil`` writes (``blf`` | ``asc``), flushed every ``flush_s`` [s];
    its node buffers up to ``buffer_frames`` frames between reader and writer (bridge/can/drain.py)."""

    format: str
    flush_s: float = 0.5
    buffer_frames: int = DEFAULT_BUFFER_FRAMES

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> TraceConfig:
        return cls(t["format"], float(t.get("flush_s", 0.5)),
                   int(t.get("buffer_frames", DEFAULT_BUFFER_FRAMES)))


@dataclass(frozen=True)
class MonitorSettings:
    """``[monitor]`` (every key optional): page updates [Hz], the plots' window of simulated
    time [s], the bus-load window [s], the monitor process's nice increment and the frames it
    buffers between its bus reader and its decoder (bridge/can/drain.py)."""

    refresh_hz: float = 20.0
    window_s: float = 10.0
    load_window_s: float = 0.1
    nice: int = 10
    buffer_frames: int = DEFAULT_BUFFER_FRAMES

    @classmethod
    def from_table(cls, t: Mapping[str, Any] | None) -> MonitorSettings:
        return cls(**(t or {}))


@dataclass(frozen=True)
class RunTable:
    """``[run]``: the scenario (a name under hil_configs/scenarios/ or a path) and, when the
    config fixes it, the duration [s] (run.toml always does)."""

    scenario: str
    duration_s: float | None = None

    @classmethod
    def from_table(cls, t: Mapping[str, Any]) -> RunTable:
        return cls(t["scenario"], t.get("duration_s"))


@dataclass(frozen=True)
class SafetyLimits:
    """``[safety]`` (smc_hil/limits.py SAFETY): bounds on u [N], on its rate [N/s] and the
    position window of q1 [m]."""

    max_abs_u1_N: float
    max_abs_u2_N: float
    max_rate_u1_N_per_s: float
    max_rate_u2_N_per_s: float
    q1_min_m: float
    q1_max_m: float

    @classmethod
    def from_table(cls, t: Mapping[str, Any] | None) -> SafetyLimits | None:
        return None if t is None else cls(**t)

    def limits(self) -> dict[str, float]:
        """The table, as :class:`bridge.core.safety.SafetyMonitor` takes it."""
        return dict(self.__dict__)


@dataclass(frozen=True)
class ControllerInterface:
    """What the run's controller measures and commands, and u(0), applied before the first
    measurement (names as in ``controller/``; u(0) in the command's SI unit, e.g. [N])."""

    measurement_names: tuple[str, ...]
    command_names: tuple[str, ...]
    initial_command: Mapping[str, float] = field(default_factory=dict)

    @classmethod
    def of(cls, controller: Any) -> ControllerInterface:
        """The interface of a controller object (``bridge.config.scenario.make_controller``)."""
        return cls(tuple(controller.measurement_names), tuple(controller.command_names),
                   MappingProxyType({k: float(v) for k, v in
                                     controller.initial_command().items()}))

    @classmethod
    def from_table(cls, t: Any, source: str) -> ControllerInterface:
        """``[interface]`` of a run.toml; a malformed table is a ConfigError naming the key."""
        if not isinstance(t, Mapping):
            raise ConfigError(source, "interface", "must be a table",
                              "measurement_names, command_names, initial_command")
        names = {}
        for key in ("measurement_names", "command_names"):
            value = t.get(key)
            if not isinstance(value, list) or not value \
                    or not all(isinstance(n, str) and n for n in value):
                raise ConfigError(source, f"interface.{key}", f"value {value!r} is not allowed",
                                  "a non-empty list of signal names")
            names[key] = tuple(value)
        u0 = t.get("initial_command")
        if not isinstance(u0, Mapping) or set(u0) != set(names["command_names"]) \
                or not all(isinstance(v, (int, float)) and math.isfinite(v)
                           for v in u0.values()):
            raise ConfigError(source, "interface.initial_command", f"value {u0!r} is not allowed",
                              "a table of a finite number per command name "
                              f"({', '.join(names['command_names'])})")
        extra = set(t) - {"measurement_names", "command_names", "initial_command"}
        if extra:
            raise ConfigError(source, f"interface.{sorted(extra)[0]}", "unknown key",
                              "measurement_names, command_names, initial_command")
        return cls(names["measurement_names"], names["command_names"],
                   MappingProxyType({k: float(v) for k, v in u0.items()}))

    def to_table(self) -> dict[str, Any]:
        return {"measurement_names": list(self.measurement_names),
                "command_names": list(self.command_names),
                "initial_command": dict(self.initial_command)}


@dataclass(frozen=True)
class RunConfig:
    """The typed view of a resolved HIL config (``bridge.config.hil_config.load_hil_config``).

    ``source`` is the file it came from; ``hil_overrides`` / ``scenario_overrides`` the
    ``--set`` items it was resolved with (for the config, for the scenario);
    ``protocol_settings`` the protocol's own typed tables (opaque here: built by the
    protocol's ``settings`` entry in ``bridge.config.protocols.PROTOCOLS``; cia402:
    :class:`bridge.protocols.cia402.schema.Cia402Settings`; smc-dbc: None); ``tables`` the
    checked dict itself, read inside ``bridge/config`` only (loading the scenario, writing
    run.toml: :func:`bridge.config.hil_config.run_scenario`, :func:`write_run_files`).
    """

    source: str
    bus: BusConfig
    timing: Timing
    watchdog: WatchdogConfig
    trace: TraceConfig
    monitor: MonitorSettings
    run: RunTable
    safety: SafetyLimits | None
    faults: FaultPlan | None
    protocol_settings: Any
    interface: ControllerInterface | None
    hil_overrides: tuple[str, ...] = ()
    scenario_overrides: tuple[str, ...] = ()
    tables: Mapping[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def of(cls, cfg: RunConfig | Mapping[str, Any]) -> RunConfig:
        """Every view of a checked config, built once (a RunConfig is returned as it is)."""
        if isinstance(cfg, RunConfig):
            return cfg
        source = cfg["_source"]
        iface = cfg.get("interface")
        faults = cfg.get("faults")
        timing = Timing.from_table(cfg["timing"])
        return cls(source=source, bus=_bus_of(cfg["bus"], timing),
                   timing=timing,
                   watchdog=WatchdogConfig.from_table(cfg["watchdog"]),
                   trace=TraceConfig.from_table(cfg["trace"]),
                   monitor=MonitorSettings.from_table(cfg.get("monitor")),
                   run=RunTable.from_table(cfg["run"]),
                   safety=SafetyLimits.from_table(cfg.get("safety")),
                   faults=None if faults is None else FaultPlan.from_table(faults),
                   protocol_settings=protocol_settings(cfg),
                   interface=None if iface is None else ControllerInterface.from_table(iface, source),
                   hil_overrides=tuple(cfg.get("_hil_overrides", ())),
                   scenario_overrides=tuple(cfg.get("_scenario_overrides", ())),
                   tables=cfg)

    @property
    def protocol(self) -> str:
        return self.bus.protocol

    @property
    def transport(self) -> str:
        return self.bus.transport

    @property
    def dbc_path(self) -> str:
        """The DBC resolved under hil_configs/."""
        return self.bus.dbc_path

    @property
    def duration_s(self) -> float | None:
        return self.run.duration_s

    @property
    def overrides(self) -> list[str]:
        """Every ``--set`` item of the run, the config's first (metrics.json config_overrides)."""
        return [*self.hil_overrides, *self.scenario_overrides]

    def joined(self, port: int, channel: str) -> RunConfig:
        """The config once ``hil`` has started the bus: its port and channel (the unix bus's
        directory) in the view and in the tables written to run.toml."""
        tables = {**self.tables, "bus": {**self.tables["bus"], "port": port, "channel": channel}}
        return replace(self, bus=self.bus.joined(port, channel), tables=tables)

    @property
    def n_cycles(self) -> int:
        """Cycles of the run: duration [s] times rate [Hz] (needs ``duration_s``)."""
        if self.duration_s is None:
            raise ValueError(f"{self.source}: run.duration_s is not resolved")
        return cycle.cycle_count(self.duration_s, self.timing.rate_hz)


def scenario_table(scenario: Any) -> dict[str, Any]:
    """The checked data of a scenario as TOML tables, every relative path made absolute
    (the file is written into the run folder, away from the original)."""
    data = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in scenario.data.items()}
    fmu_file = scenario.plant_fmu_file()
    if fmu_file is not None:
        data["plant_fmu"] = {**data["plant_fmu"], "path": str(Path(fmu_file).resolve())}
    return data


def run_tables(cfg: Mapping[str, Any], interface: ControllerInterface,
               duration_s: float, scenario_name: str) -> dict[str, Any]:
    """The public tables of a resolved config, as written to run.toml."""
    tables = {k: v for k, v in cfg.items()
              if not k.startswith(_PRIVATE_PREFIX) and k != "interface"}
    tables["run"] = {**tables.get("run", {}), "scenario": scenario_path(scenario_name),
                     "duration_s": duration_s}
    tables["interface"] = interface.to_table()
    return tables


def write_run_files(config: RunConfig, scenario: Any, interface: ControllerInterface,
                    out: Path) -> Path:
    """Write DIR/scenario/<name>.toml and DIR/run.toml (see the module doc); returns run.toml's
    path."""
    header = (f"# The exact config of this run, resolved by smc-hil from {config.source}\n"
              f"# (overrides: {' '.join(config.overrides) or 'none'}).\n"
              "# Rerun it: smc-hil hil --config THIS_FILE --out DIR\n")
    scenario_file = out / scenario_path(scenario.name)
    scenario_file.parent.mkdir(exist_ok=True)
    scenario_file.write_text(f"# The scenario of this run, every override applied "
                                    f"(from {scenario.source}).\n"
                                    + tomli_w.dumps(scenario_table(scenario)))
    path = out / RUN_CONFIG
    path.write_text(header + tomli_w.dumps(run_tables(config.tables, interface, scenario.run["duration_s"],
                                                      scenario.name)))
    return path

"""Schema of the ``[cia402]`` and ``[safety]`` sections (built with smc_hil.config.Field).

They are part of the one config schema of hil_configs/*.toml; see docs/deploying.md for the
meaning of every key. Cross-field rules (a real bus needs ``[safety]``) are in
:func:`check_cia402`.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from types import MappingProxyType
from typing import Any

from bridge.can.bus_config import BusConfig
from bridge.can.transport import is_real_bus
from smc_hil.config import Field, OptionalTable
from smc_hil.errors import ConfigError
from smc_hil.limits import SAFETY

SOURCES = ("x.position", "x.velocity", "x.torque", "y.position", "y.velocity", "y.torque",
           "sensor.force", "allocation.u1", "allocation.u2")

AXIS = {
    "node_id": Field(int, lo=1, hi=127, doc="CANopen node-ID of the drive"),
    "eds": Field(str, optional=True, doc="vendor EDS file, a relative path is from the config "
                 "file's folder; absent: the generic 402 dictionary"),
    "rated_torque_Nm": Field(float, lo=0.0, lo_open=True, unit="N m", doc="0x6076"),
    "gear_ratio": Field(float, lo=0.0, lo_open=True, unit="1",
                        doc="motor revolutions per output revolution"),
    "lead_m": Field(float, lo=0.0, lo_open=True, unit="m", doc="travel per output revolution"),
    "counts_per_rev": Field(float, lo=1.0, unit="increments", doc="per motor revolution"),
    "velocity_factor": Field(float, lo=0.0, lo_open=True, unit="1",
                             doc="0x606C units per increment/s"),
    "direction": Field(int, choices=(1, -1), doc="motor sense relative to the axis"),
    "write_rated_torque": Field(bool, optional=True,
                                doc="write rated_torque_Nm to 0x6076 at set-up (where the drive "
                                    "takes it); absent/false: 0x6076 is read and must match"),
}

SENSOR = {
    "mode": Field(str, choices=("tpdo", "frame"), doc="CANopen TPDO 1 or an own frame"),
    "node_id": Field(int, lo=1, hi=127, doc="CANopen node-ID (tpdo mode)"),
    "eds": Field(str, optional=True, doc="sensor EDS file, a relative path is from the config "
                 "file's folder; absent: the generic dictionary"),
    "object_index": Field(int, lo=0x2000, hi=0x9FFF, doc="force object mapped in TPDO 1"),
    "frame_cob_id": Field(int, lo=0x001, hi=0x7FF, doc="frame mode: INTEGER32 LE in bytes 0-3"),
    "counts_per_N": Field(float, lo=0.0, lo_open=True, unit="1/N"),
    "direction": Field(int, choices=(1, -1)),
}

MEASUREMENTS = {
    name: Field(str, choices=SOURCES, optional=True, doc=f"source of the controller's {name}")
    for name in ("q1", "q1_dot", "lambda", "u2", "x1", "x2")
}

SIM = {
    "rpdo_timeout_syncs": Field(int, lo=1, doc="SYNCs without RPDO = connection lost (0x6007)"),
    "fault_kind": Field(str, choices=("none", "fault", "emcy", "heartbeat_loss")),
    "fault_axis": Field(str, choices=("x", "y")),
    "fault_at_s": Field(float, lo=0.0, unit="s", doc="simulated time of the injected fault"),
    "emcy_code": Field(int, lo=0x1000, hi=0xFFFF, doc="EMCY error code of the injected fault"),
    "torque_timing": Field(str, choices=("cyclic_synchronous", "zero_delay"), optional=True,
                           doc="when a latched torque acts: from its SYNC over the next period "
                               "(absent: cyclic_synchronous, as a CST drive), or zero_delay "
                               "(simulate's convention, to measure what the delay costs)"),
}

CIA402 = {
    "mode": Field(str, choices=("cyclic_synchronous_torque", "profile_torque"),
                  doc="0x6060: 10 or 4"),
    "abort_connection_option": Field(int, choices=(0, 1, 2, 3),
                                     doc="0x6007: 0 none, 1 fault, 2 disable voltage, 3 quick stop"),
    "quick_stop_option_code": Field(int, choices=(0, 1, 2, 5, 6),
                                    doc="0x605A: 0 torque off at once; 1, 2 ramp then SWITCH ON "
                                        "DISABLED; 5, 6 ramp and stay in QUICK STOP ACTIVE"),
    "quick_stop_deceleration": Field(int, lo=1, hi=0xFFFFFFFF, unit="drive units",
                                     doc="0x6085; the simulated torque drive reads it as the "
                                         "torque ramp in per mille of rated torque per second"),
    "master_node_id": Field(int, lo=1, hi=127, doc="the master's node-ID (its heartbeat COB-ID "
                            "0x700 + id); differs from every drive and sensor"),
    "master_heartbeat_ms": Field(int, lo=1, hi=65535, unit="ms",
                                 doc="period of the master's own heartbeat (its 0x1017)"),
    "master_heartbeat_timeout_ms": Field(int, lo=1, hi=65535, unit="ms",
                                         doc="0x1016 written to every drive: the drives' 0x6007 "
                                             "reaction after this long without it"),
    "heartbeat_ms": Field(int, lo=1, hi=65535, unit="ms", doc="0x1017 written to every node"),
    "heartbeat_timeout_s": Field(float, lo=0.0, lo_open=True, unit="s",
                                 doc="master: drive heartbeat older than this stops the run"),
    "tpdo_timeout_s": Field(float, lo=0.0, lo_open=True, unit="s",
                            doc="wait for the TPDOs after each SYNC"),
    "tpdo_window_s": Field(float, lo=0.0, lo_open=True, unit="s", optional=True,
                           doc="realtime: a TPDO is accepted only this long after the SYNC it "
                               "answers, also written to the nodes' 0x1007; absent: one period "
                               "(0x1007 = 0)"),
    "sync_producer": Field(str, choices=("loop", "bcm"), optional=True,
                           doc="who sends SYNC in realtime: the master's loop (absent) or, on "
                               "socketcan, the kernel's broadcast manager"),
    "tpdo_read": Field(str, choices=("on_arrival", "before_sync"), optional=True,
                       doc="realtime, SYNC from the master's loop: when the master reads a SYNC's "
                           "TPDOs -- on_arrival (absent): right after the SYNC, woken by them; "
                           "before_sync: timing.spin_s before the next SYNC's deadline, where "
                           "they wait in the socket, then it computes and sends RPDOs and SYNC "
                           "(one wake-up a cycle: receive, compute, send)"),
    "sync_counter_overflow": Field(int, lo=0, hi=240, optional=True,
                                   doc="0x1019: SYNC carries a counter 1..value (0 or absent: "
                                       "none; 1 is reserved)"),
    "max_missed_cycles": Field(int, lo=1, doc="consecutive lost cycles before the safe action"),
    "max_state_syncs": Field(int, lo=4, doc="SYNCs allowed for one state-machine walk"),
    "on_emcy": Field(str, choices=("quick_stop", "log")),
    "on_fault": Field(str, choices=("quick_stop", "reset"),
                      doc="reset: fault reset and re-enable, up to fault_reset_attempts"),
    "fault_reset_attempts": Field(int, lo=0, hi=10),
    "dry_run": Field(bool, doc="only read the drives and print what would be commanded"),
    "dry_run_cycles": Field(int, lo=1, doc="SYNCs read in a dry run"),
    "allocation": {"gamma": Field(float, unit="1", doc="constraint line q2 = gamma q1, eq. (11)")},
    "drives": {"x": AXIS, "y": AXIS},
    "sensor": SENSOR,
    "measurements": MEASUREMENTS,
    "sim": SIM,
}


#: Sections this module adds to the one config schema (bridge.config.hil_config.SCHEMA); both may be
#: absent as a whole. [safety] applies to every protocol.
SECTIONS = {"cia402": OptionalTable(CIA402), "safety": OptionalTable(SAFETY)}
#: What every node-ID clash is told to use instead.
UNIQUE_NODE_ID = "a node-ID different from every other node"


def validate(cfg: dict, source: str) -> None:
    """Rules across sections of a checked config (raise ConfigError naming key and value)."""
    bus = BusConfig.from_table(cfg["bus"])
    if is_real_bus(bus) and "safety" not in cfg:
        raise ConfigError(source, "safety", f"missing table: bus {bus.transport} "
                          f"{bus.channel!r} is a real bus, explicit limits are required",
                          ", ".join(SAFETY))
    if bus.protocol == "cia402":
        if "cia402" not in cfg:
            raise ConfigError(source, "cia402", "missing table: bus.protocol is 'cia402'",
                              ", ".join(CIA402))
        c = Cia402Settings.from_table(cfg["cia402"])
        _cross_checks(c, source)
        _check_producer(c, bus, cfg["timing"]["mode"], source)
        _resolve_eds(cfg["cia402"], source)  # the table: what run.toml and the master get
    safety = cfg.get("safety")
    if safety is not None and safety["q1_min_m"] >= safety["q1_max_m"]:
        raise ConfigError(source, "safety.q1_max_m",
                          f"value {safety['q1_max_m']!r} is not above q1_min_m",
                          "q1_max_m > q1_min_m")


def _check_producer(c: Cia402Settings, bus: BusConfig, mode: str, source: str) -> None:
    """The kernel's broadcast manager exists on socketcan only, and paces a realtime run."""
    if c.sync_producer == "bcm" and (bus.transport != "socketcan" or mode != "realtime"):
        raise ConfigError(source, "cia402.sync_producer", "value 'bcm' needs bus.transport = "
                          "\"socketcan\" and timing.mode = \"realtime\" (the kernel's broadcast "
                          "manager paces the SYNCs)", "loop, or bcm on a realtime socketcan bus")
    if c.tpdo_read == "before_sync" and c.sync_producer == "bcm":
        raise ConfigError(source, "cia402.tpdo_read", "value 'before_sync' needs the SYNCs "
                          "from the master's loop (sync_producer = \"bcm\": the kernel sends "
                          "them)", "on_arrival with bcm")


def _cross_checks(c: Cia402Settings, source: str) -> None:
    x, y = c.node_ids
    if x == y:
        raise ConfigError(source, "cia402.drives.y.node_id", f"value {y} is also drives.x.node_id",
                          UNIQUE_NODE_ID)
    s = c.sensor
    if s.mode == "tpdo" and s.node_id in (x, y):
        raise ConfigError(source, "cia402.sensor.node_id", f"value {s.node_id} is a drive's node-ID",
                          UNIQUE_NODE_ID)
    ids = {x, y} | ({s.node_id} if s.mode == "tpdo" else set())
    if c.master_node_id in ids:
        raise ConfigError(source, "cia402.master_node_id", f"value {c.master_node_id} is "
                          "also a drive's or the sensor's node-ID", UNIQUE_NODE_ID)
    if c.sync_counter_overflow == 1:
        raise ConfigError(source, "cia402.sync_counter_overflow", "value 1 is reserved (CiA 301)",
                          "0 (no counter) or 2..240")
    if c.master_heartbeat_ms >= c.master_heartbeat_timeout_ms:
        raise ConfigError(source, "cia402.master_heartbeat_timeout_ms",
                          f"value {c.master_heartbeat_timeout_ms!r} is not above master_heartbeat_ms",
                          "a timeout longer than the heartbeat period")
    if c.heartbeat_ms / 1000 >= c.heartbeat_timeout_s:
        raise ConfigError(source, "cia402.heartbeat_timeout_s",
                          f"value {c.heartbeat_timeout_s!r} is not above heartbeat_ms",
                          "a timeout longer than the heartbeat period")


def _resolve_eds(c: dict, source: str) -> None:
    """Relative ``eds`` paths are from the config file's folder, not the working directory
    (the same config works from any cwd, and in the child processes ``hil`` starts)."""
    base = Path(source).resolve().parent
    for table in (c["drives"]["x"], c["drives"]["y"], c["sensor"]):
        if table.get("eds"):
            table["eds"] = str(base / Path(table["eds"]).expanduser())


# -- the typed view (issue 16 item 2): RunConfig.protocol_settings of a cia402 run -------------
def _of(cls: type, table: Mapping[str, Any]) -> Any:
    """A frozen view of a checked table: its keys as fields (optional keys absent: the field's
    default, the "absent: ..." of the schema's doc)."""
    names = {f.name for f in fields(cls)}
    return cls(**{k: v for k, v in table.items() if k in names})


@dataclass(frozen=True)
class AxisSettings:
    """``[cia402.drives.x]`` / ``.y``: one drive's node and its scaling (units as in :data:`AXIS`)."""

    node_id: int
    rated_torque_Nm: float
    gear_ratio: float
    lead_m: float
    counts_per_rev: float
    velocity_factor: float
    direction: int
    eds: str | None = None  # resolved against the config file's folder (:func:`validate`)
    write_rated_torque: bool = False


@dataclass(frozen=True)
class SensorSettings:
    """``[cia402.sensor]``: the force sensor, a CANopen TPDO 1 or an own frame."""

    mode: str
    node_id: int
    object_index: int
    frame_cob_id: int
    counts_per_N: float
    direction: int
    eds: str | None = None


@dataclass(frozen=True)
class SimSettings:
    """``[cia402.sim]``: the simulated drives' watchdog and the fault they inject."""

    rpdo_timeout_syncs: int
    fault_kind: str
    fault_axis: str
    fault_at_s: float
    emcy_code: int
    torque_timing: str = "cyclic_synchronous"


@dataclass(frozen=True)
class Cia402Settings:
    """``[cia402]`` of a checked config, typed (keys, units and meaning: :data:`CIA402`): what
    the master (:mod:`bridge.protocols.cia402.master`) and the simulated cell
    (:mod:`bridge.protocols.cia402.sim_process`) read.
    """

    mode: str
    abort_connection_option: int
    quick_stop_option_code: int
    quick_stop_deceleration: int
    master_node_id: int
    master_heartbeat_ms: int
    master_heartbeat_timeout_ms: int
    heartbeat_ms: int
    heartbeat_timeout_s: float
    tpdo_timeout_s: float
    max_missed_cycles: int
    max_state_syncs: int
    on_emcy: str
    on_fault: str
    fault_reset_attempts: int
    dry_run: bool
    dry_run_cycles: int
    gamma: float
    drives: Mapping[str, AxisSettings]
    sensor: SensorSettings
    measurements: Mapping[str, str]
    sim: SimSettings
    tpdo_window_s: float | None = None
    sync_producer: str = "loop"
    tpdo_read: str = "on_arrival"
    sync_counter_overflow: int = 0

    @classmethod
    def from_table(cls, c: Mapping[str, Any]) -> Cia402Settings:
        scalars = {k: v for k, v in c.items()
                   if k not in ("allocation", "drives", "sensor", "measurements", "sim")}
        return cls(**scalars, gamma=c["allocation"]["gamma"],
                   drives=MappingProxyType({n: _of(AxisSettings, c["drives"][n]) for n in ("x", "y")}),
                   sensor=_of(SensorSettings, c["sensor"]),
                   measurements=MappingProxyType(dict(c["measurements"])),
                   sim=_of(SimSettings, c["sim"]))

    @property
    def node_ids(self) -> tuple[int, int]:
        """The drives' node-IDs, (x, y)."""
        return self.drives["x"].node_id, self.drives["y"].node_id


def settings(cfg: Mapping[str, Any]) -> Cia402Settings | None:
    """The typed ``[cia402]`` of a checked config (None: no such table), built once by
    ``bridge.config.run_config.RunConfig.of`` (entry ``settings`` of the protocols' table)."""
    table = cfg.get("cia402")
    return None if table is None else Cia402Settings.from_table(table)

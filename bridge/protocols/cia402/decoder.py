"""Moved from bridge.analysis.monitor (issue 16 layout)."""

from __future__ import annotations

import struct

import can

from bridge.config.run_config import RunConfig
from bridge.core.cycle import cycle_time_s
from bridge.protocols.base import Lateness, Shadow, _cycle_row
from bridge.protocols.cia402 import od
from bridge.protocols.cia402.run_view import Cia402RunView
from bridge.protocols.cia402.scaling import Allocation, AxisScaling, SensorScaling
from bridge.protocols.cia402.schema import Cia402Settings


# -- cia402 -------------------------------------------------------------------------------------
class Cia402Decoder:
    """cia402 frames to cycle rows: one row per SYNC once the drives are enabled, with the
    TPDOs and RPDOs seen since the previous SYNC (see the module doc)."""

    #: The start of a cycle on the trace: (name for labels, what starts it).
    CYCLE_START = ("SYNC", "the master's SYNC")

    @staticmethod
    def label(cfg: RunConfig) -> str:
        """The protocol as the monitor page names it."""
        return "cia402 (PDOs scaled by [cia402])"

    @staticmethod
    def cycle_ids(cfg: RunConfig) -> tuple[int, set[int]]:
        """(SYNC frame ID, IDs of the master's RPDOs: the controller's command frames)."""
        return od.SYNC_COB_ID, set(range(od.RPDO1_BASE + 1, od.RPDO1_BASE + 0x80))

    def __init__(self, cfg: RunConfig | dict, scenario) -> None:
        run = RunConfig.of(cfg)
        c: Cia402Settings = run.protocol_settings
        self.view = Cia402RunView(run)
        self.period_s = run.timing.period_s
        self.lateness = Lateness(self.period_s, run.timing.realtime)
        self.shadow = Shadow(scenario)
        self.allocation = Allocation(c.gamma)
        self.measure_map = dict(c.measurements)
        self.axes = {n: AxisScaling.from_config(c.drives[n]) for n in ("x", "y")}
        self.sensor = SensorScaling(c.sensor.counts_per_N, c.sensor.direction)
        self.handlers: dict[int, tuple] = {}
        for name in ("x", "y"):
            nid = c.drives[name].node_id
            layouts = _pdo_layouts(od.drive_od(nid))
            self.handlers[od.TPDO1_BASE + nid] = (self._tpdo1, name, layouts["tpdo1"])
            self.handlers[od.TPDO1_BASE + 0x100 + nid] = (self._tpdo2, name, layouts["tpdo2"])
            self.handlers[od.RPDO1_BASE + nid] = (self._rpdo1, name, layouts["rpdo1"])
        s = c.sensor
        if s.mode == "tpdo":
            fmt = _struct_of(od.sensor_od(s.node_id)[s.object_index])
            self.handlers[od.TPDO1_BASE + s.node_id] = (self._force, "sensor", fmt)
        else:
            self.handlers[s.frame_cob_id] = (self._force, "sensor", struct.Struct("<i"))
        self.sync_id = od.SYNC_COB_ID
        self.raw: dict[str, float] = {}
        self.torque_cmd: dict[str, float] = {}
        self.short_pdos = 0
        self.sync_stamp: float | None = None
        self.rpdo_stamp: float | None = None
        self.k_exact = True  # SYNCs are counted from the drives' enabling on

    def rejected(self) -> dict[str, int]:
        return {"short_pdo": self.short_pdos}

    def on_frame(self, msg: can.Message, stamp: float) -> list | None:
        cob = msg.arbitration_id
        if cob == self.sync_id and not msg.is_remote_frame:
            was_released, k_before = self.view.released, self.view.k
            self.view.on_frame(msg)
            row = self._row(k_before, stamp) if was_released else None
            self.sync_stamp, self.rpdo_stamp = stamp, None
            return row
        self.view.on_frame(msg)
        handler = self.handlers.get(cob)
        if handler is not None:
            fn, name, layout = handler
            try:
                fn(name, layout.unpack_from(bytes(msg.data)), stamp)
            except struct.error:
                self.short_pdos += 1
        return None

    def flush(self) -> list | None:
        return None  # a row is complete only at the next SYNC

    def _tpdo1(self, name: str, raw: tuple, stamp: float) -> None:  # statusword, torque actual
        self.raw[f"{name}.torque"] = self.axes[name].permille_to_force(raw[1])

    def _tpdo2(self, name: str, raw: tuple, stamp: float) -> None:  # position, velocity actual
        self.raw[f"{name}.position"] = self.axes[name].counts_to_position(raw[0])
        self.raw[f"{name}.velocity"] = self.axes[name].units_to_velocity(raw[1])

    def _rpdo1(self, name: str, raw: tuple, stamp: float) -> None:  # controlword, target torque
        self.torque_cmd[name] = self.axes[name].permille_to_force(raw[1])
        self.rpdo_stamp = stamp

    def _force(self, name: str, raw: tuple, stamp: float) -> None:
        self.raw["sensor.force"] = self.sensor.counts_to_force(raw[0])

    def _row(self, k: int, stamp: float) -> list | None:
        """Cycle k = the SYNC before this one: y(t_k) from its TPDOs, u_k from its RPDOs."""
        raw = dict(self.raw)
        if {"x.torque", "y.torque"} <= raw.keys():
            raw.update({f"allocation.{n}": v for n, v in self.allocation.inputs(
                {a: raw[f"{a}.torque"] for a in self.axes}).items()})
        meas = {n: raw[src] for n, src in self.measure_map.items() if src in raw}
        if not set(self.shadow.names) <= meas.keys():
            return None  # not every measurement seen yet
        t = cycle_time_s(k, self.period_s)
        sig = self.shadow.step(t, meas, self.period_s)
        cmd = (self.allocation.inputs(self.torque_cmd) if len(self.torque_cmd) == 2 else None)
        resp = (None if self.rpdo_stamp is None or self.sync_stamp is None
                else (self.rpdo_stamp - self.sync_stamp) * 1e6)
        late = self.lateness.of(k, self.sync_stamp) if self.sync_stamp is not None else None
        return _cycle_row(k, t, meas, sig, cmd, late, resp)


def _struct_of(var) -> struct.Struct:
    from canopen.objectdictionary import ODVariable
    return struct.Struct("<" + ODVariable.STRUCT_TYPES[var.data_type].format.lstrip("<"))


def _pdo_layouts(od_) -> dict[str, struct.Struct]:
    """The byte layouts of the PDOs the master maps (bridge.protocols.cia402.master.DriveAxis.configure)."""
    maps = {"rpdo1": (0x6040, 0x6071), "tpdo1": (0x6041, 0x6077), "tpdo2": (0x6064, 0x606C)}
    return {name: struct.Struct("<" + "".join(_struct_of(od_[i]).format.lstrip("<")
                                              for i in idx)) for name, idx in maps.items()}

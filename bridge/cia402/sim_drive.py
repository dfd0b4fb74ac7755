"""Simulated CiA 402 drives and force sensor: the plant behind canopen ``LocalNode``s.

``LocalNode`` serves SDO, NMT and heartbeat; this module adds what it lacks: the 402 state
machine (:mod:`bridge.cia402.state402`), RPDOs stored into the object dictionary, TPDOs sent on
SYNC, EMCY on faults, and the plant stepping. One :class:`SimCell` owns the plant and reacts to
every SYNC the master sends, so the whole cell is paced by the protocol, not by a clock:

1. latch each drive's controlword and target torque (received by RPDO since the last SYNC;
   in QUICK STOP ACTIVE the torque ramps down as 0x605A/0x6085 say, see ``state402``);
2. if the brakes are released, step the plant over [t_k, t_k + dt) with the axis forces;
3. apply the controlwords to the state machines, inject configured faults;
4. release the brakes once every drive is in OPERATION ENABLED (the plant starts at t0 there);
5. write the sampled outputs at t_{k+1} into the dictionaries and send the TPDOs.

Each drive also consumes the master's heartbeat as 0x1016 sub 1 says (producer node-ID << 16 |
time in ms, written by the master): a watchdog thread of the cell checks it every
``HEARTBEAT_POLL_S`` while the drive is NMT OPERATIONAL, and a silence longer than the consumer
time is a lost connection: the 0x6007 reaction (as after ``rpdo_timeout_syncs`` SYNCs without
RPDO), recorded in ``SimCell.reactions``. A dead master sends no SYNC either, so this is the
check that catches it.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from typing import Mapping, Protocol

import canopen

from bridge.cia402 import od as odefs
from bridge.cia402 import state402 as sm
from bridge.cia402.od import HEARTBEAT_BASE, NMT_COB_ID, SYNC_COB_ID
from bridge.cia402.scaling import Allocation, AxisScaling, SensorScaling

log = logging.getLogger(__name__)

#: Period of the heartbeat-consumer check [s]; a loss is detected within consumer time + this.
HEARTBEAT_POLL_S = 0.005


class Plant(Protocol):
    """What the cell needs of a plant (``bridge.fmu_plant.FmuPlant`` has it)."""

    def step(self, t: float, h: float, inputs: Mapping[str, float]) -> dict[str, float]: ...
    def outputs(self) -> dict[str, float]: ...


class _SimNode:
    """A LocalNode that stores RPDO data in its dictionary and sends its TPDOs on SYNC."""

    def __init__(self, network: canopen.Network, node_id: int, od) -> None:
        self.node = canopen.LocalNode(node_id, od)
        network.add_node(self.node)
        self.network = network
        self._sync_count = 0
        network.subscribe(NMT_COB_ID, self._on_nmt)
        self.node.nmt.send_command(0x81)  # reset: boot-up message
        self.node.nmt.send_command(0x80)  # pre-operational, heartbeat per 0x1017

    @property
    def id(self) -> int:
        return self.node.id

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        # The master writes the PDO parameters by SDO in PRE-OPERATIONAL; take them over when
        # it starts the node, as a real node does when the PDO becomes valid.
        if self.node.nmt.state == "OPERATIONAL":
            for pdo in (self.node.rpdo, self.node.tpdo):
                for pdo_map in pdo.map.values():
                    if pdo_map.cob_id in self.network.subscribers:
                        self.network.unsubscribe(pdo_map.cob_id)
                pdo.read()
            for pdo_map in self.node.rpdo.map.values():
                pdo_map.callbacks = [self._store_rpdo]

    def _store_rpdo(self, pdo_map) -> None:
        for var in pdo_map:
            self.node.set_data(var.index, var.subindex, var.get_data())

    def _entry(self, index: int, subindex: int):
        obj = self.node.object_dictionary[index]
        return obj[subindex] if hasattr(obj, "subindices") else obj  # record or variable

    def get(self, index: int, subindex: int = 0) -> int:
        return self._entry(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def put(self, index: int, value: int, subindex: int = 0) -> None:
        self.node.set_data(index, subindex, self._entry(index, subindex).encode_raw(value))

    def send_tpdos(self) -> None:
        """Send every valid synchronous TPDO whose transmission type divides the SYNC count."""
        if self.node.nmt.state != "OPERATIONAL":
            return
        self._sync_count += 1
        for pdo_map in self.node.tpdo.map.values():
            kind = pdo_map.trans_type or 0
            if not pdo_map.enabled or not 1 <= kind <= 240 or self._sync_count % kind:
                continue
            for var in pdo_map:
                var.set_data(self.node.get_data(var.index, var.subindex))
            pdo_map.transmit()


class SimDrive(_SimNode):
    """One simulated CiA 402 torque drive of a linear axis."""

    def __init__(self, network: canopen.Network, node_id: int, scaling: AxisScaling,
                 rpdo_timeout_syncs: int) -> None:
        super().__init__(network, node_id, odefs.drive_od(node_id))
        self.scaling = scaling
        self.machine = sm.DriveStateMachine()
        self.machine.power_on()
        self.rpdo_timeout_syncs = rpdo_timeout_syncs
        self._syncs_without_rpdo = 0
        self._rpdo_seen = self._connection_lost = False
        self.torque = 0  # applied over the current step [per mille]
        self._quick_stop_from, self._quick_stop_s = 0, 0.0
        self.node.add_write_callback(self._on_sdo_write)
        self.put(0x6041, self.machine.statusword)
        self.consumer_s = 0.0  # 0x1016 consumer time [s], 0: not consuming
        self._master_seen: float | None = None
        self.master_lost: str | None = None

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        super()._on_nmt(can_id, data, timestamp)
        if self.node.nmt.state != "OPERATIONAL" or self.consumer_s:
            return
        value = self.get(0x1016, 1)
        producer, time_ms = (value >> 16) & 0x7F, value & 0xFFFF
        if producer and time_ms:
            self.consumer_s = time_ms / 1000
            # Armed by the NMT start, as if the master's heartbeat had just come (CiA 301 arms at
            # the first heartbeat: a master dying right after the start would go unnoticed).
            self._master_seen = time.monotonic()
            self.network.subscribe(HEARTBEAT_BASE + producer, self._on_master_heartbeat)

    def _on_master_heartbeat(self, can_id: int, data: bytes, timestamp: float) -> None:
        self._master_seen = time.monotonic()

    def check_master(self, now: float) -> str | None:
        """The 0x6007 reaction once the master's heartbeat is older than 0x1016 (armed by the
        NMT start; only while NMT OPERATIONAL: the master stops the nodes before it stops its
        heartbeat); returns what happened, once."""
        seen = self._master_seen
        if (self.master_lost or not self.consumer_s or seen is None
                or self.node.nmt.state != "OPERATIONAL" or now - seen <= self.consumer_s):
            return None
        before = self.machine.state
        self.abort_connection()
        self.master_lost = (f"drive {self.id}: master heartbeat lost ({now - seen:.3f} s > 0x1016 "
                            f"{self.consumer_s * 1000:.0f} ms): 0x6007 = {self.get(0x6007)}, "
                            f"{before} -> {self.machine.state}")
        log.warning(self.master_lost)
        return self.master_lost

    def _on_sdo_write(self, index: int, subindex: int, od, data: bytes) -> None:
        if index == 0x6060:  # mode switch: display follows if the mode is a supported one
            mode = od.decode_raw(data)
            if mode in (4, 10):
                self.put(0x6061, mode)

    def _store_rpdo(self, pdo_map) -> None:
        super()._store_rpdo(pdo_map)
        self._rpdo_seen = True

    def latch(self, dt_s: float = 0.0) -> int:
        """Torque to apply over the coming step of ``dt_s`` [s] [per mille]; checks the
        connection. In QUICK STOP ACTIVE it is the ramp from the torque at the quick stop."""
        if self._rpdo_seen:
            self._syncs_without_rpdo = 0
            self._connection_lost = False
        elif self.machine.state == sm.ENABLED:
            self._syncs_without_rpdo += 1
            if self._syncs_without_rpdo >= self.rpdo_timeout_syncs:
                log.warning("drive %d: no RPDO for %d SYNCs, abort connection option %d",
                            self.id, self._syncs_without_rpdo, self.get(0x6007))
                self.abort_connection()
        self._rpdo_seen = False
        if self.machine.state == sm.QUICK_STOP:
            self.torque = self._ramp(dt_s)
        else:
            self.torque = self.get(0x6071) if self.machine.torque_enabled else 0
        return self.torque

    def _ramp(self, dt_s: float) -> int:
        option = self.get(0x605A)
        self._quick_stop_s += dt_s
        torque = sm.quick_stop_torque(self._quick_stop_from, self.get(0x6085),
                                      self._quick_stop_s, option)
        if torque == 0:
            self.machine.quick_stop_done(option)
        return torque

    def _track_quick_stop(self, before: str) -> None:
        """Entering QUICK STOP ACTIVE from OPERATION ENABLED starts the ramp at the torque
        applied until now."""
        if before == sm.ENABLED and self.machine.state == sm.QUICK_STOP:
            self._quick_stop_from, self._quick_stop_s = self.torque, 0.0

    def abort_connection(self) -> None:
        # The reaction latches: the stale controlword must not re-enable the drive (QUICK STOP
        # -> OPERATION ENABLED); only a fresh RPDO is a command again.
        self._connection_lost = True
        before = self.machine.state
        self.machine.abort_connection(self.get(0x6007))
        self._track_quick_stop(before)
        if self.machine.state == sm.FAULT_REACTION and before != sm.FAULT_REACTION:
            self._emcy(0x8130)  # CiA 301: life guard / heartbeat error

    def inject_fault(self, code: int) -> None:
        """An internal drive error: FAULT REACTION ACTIVE, 0x603F and an EMCY frame."""
        self.machine.fault()
        self._emcy(code)

    def _emcy(self, code: int) -> None:
        self.put(0x603F, code)
        self.put(0x1001, 0x01)
        self.node.emcy.send(code, 0x01)

    def apply_controlword(self) -> None:
        if self._connection_lost:
            return
        before = self.machine.state
        was_fault = before in (sm.FAULT, sm.FAULT_REACTION)
        self.machine.apply(self.get(0x6040))
        self._track_quick_stop(before)
        if was_fault and self.machine.state == sm.DISABLED:
            self.put(0x603F, 0)
            self.put(0x1001, 0)
            self.node.emcy.reset()

    def publish(self, position_m: float, velocity_m_s: float, torque_permille: int) -> None:
        self.put(0x6041, self.machine.statusword)
        self.put(0x6064, self.scaling.position_to_counts(position_m))
        self.put(0x606C, self.scaling.velocity_to_units(velocity_m_s))
        self.put(0x6077, torque_permille)
        self.send_tpdos()


class SimForceSensor(_SimNode):
    """A force sensor node: lambda as counts at 0x2000 by TPDO, or as a raw frame."""

    def __init__(self, network: canopen.Network, node_id: int, scaling: SensorScaling,
                 frame_cob_id: int | None = None) -> None:
        super().__init__(network, node_id, odefs.sensor_od(node_id))
        self.scaling = scaling
        self.frame_cob_id = frame_cob_id

    def publish(self, force_N: float) -> None:
        counts = self.scaling.force_to_counts(force_N)
        self.put(odefs.FORCE_OBJECT, counts)
        if self.frame_cob_id is None:
            self.send_tpdos()
        else:  # own frame: INTEGER32 little endian in bytes 0-3, sent on every SYNC
            self.network.send_message(self.frame_cob_id, struct.pack("<i", counts))


class SimCell:
    """The plant with two simulated drives (axes x, y) and a force sensor, paced by SYNC."""

    def __init__(self, network: canopen.Network, plant: Plant, allocation: Allocation,
                 drives: Mapping[str, SimDrive], sensor: SimForceSensor, dt_s: float,
                 faults: Mapping | None = None) -> None:
        self.network, self.plant, self.allocation = network, plant, allocation
        self.drives, self.sensor, self.dt_s = dict(drives), sensor, dt_s
        self.faults = dict(faults or {})
        self.k = 0  # plant steps taken; t_k = k * dt_s
        self.released = False
        self.syncs = 0
        self.rows: list[dict[str, float]] = []
        self.applied = {"u1": 0.0, "u2": 0.0}
        self._fault_done = self._heartbeat_done = False
        self.reactions: list[str] = []
        self.lock = threading.Lock()  # SYNC handling (notifier) vs. heartbeat watchdog thread
        self._closed = threading.Event()
        network.subscribe(SYNC_COB_ID, self.on_sync)
        self._watchdog = threading.Thread(target=self._watch_master, daemon=True,
                                          name="cia402-heartbeat-consumer")
        self._watchdog.start()

    def _watch_master(self) -> None:
        while not self._closed.wait(HEARTBEAT_POLL_S):
            with self.lock:
                for drive in self.drives.values():
                    what = drive.check_master(time.monotonic())
                    if what:
                        self.reactions.append(what)

    def master_lost(self) -> bool:
        return any(d.master_lost for d in self.drives.values())

    def close(self) -> None:
        """Stop the heartbeat watchdog (idempotent)."""
        self._closed.set()
        self._watchdog.join()

    @property
    def t(self) -> float:
        return self.k * self.dt_s  # never accumulated: no float drift

    def on_sync(self, can_id: int, data: bytes, timestamp: float) -> None:
        with self.lock:
            self._on_sync()

    def _on_sync(self) -> None:
        self.syncs += 1
        torque = {axis: d.latch(self.dt_s) for axis, d in self.drives.items()}
        if self.released:
            tau = {axis: d.scaling.permille_to_force(torque[axis]) for axis, d in self.drives.items()}
            self.applied = self.allocation.inputs(tau)
            self.rows.append(self._row())
            self.plant.step(self.t, self.dt_s, self.applied)
            self.k += 1
        for d in self.drives.values():
            d.apply_controlword()
        self._inject_faults()
        if not self.released and all(d.machine.state == sm.ENABLED for d in self.drives.values()):
            self.released = True  # brakes open: the plant starts at t0 = 0 on this SYNC
        self._publish(torque)

    def _row(self) -> dict[str, float]:
        """Row k as in every plant.csv: y(t_k) and the u1, u2 [N] that act over [t_k, t_k+1)."""
        return {"k": self.k, "t": self.t, **self.plant.outputs(),
                **{f"{n}_applied": v for n, v in self.applied.items()}}

    def final_row(self) -> dict[str, float] | None:
        """The last row of plant.csv, y(t_n), with the torque still applied (None: never ran)."""
        return self._row() if self.released else None

    def _inject_faults(self) -> None:
        kind = self.faults.get("kind", "none")
        if kind == "none" or not self.released or self.t < self.faults["at_s"]:
            return
        drive = self.drives[self.faults["axis"]]
        if kind in ("fault", "emcy") and not self._fault_done:
            self._fault_done = True
            if kind == "fault":
                drive.inject_fault(self.faults["emcy_code"])
            else:  # a warning only: EMCY frame, the drive stays enabled
                drive.node.emcy.send(self.faults["emcy_code"], 0x01)
        if kind == "heartbeat_loss" and not self._heartbeat_done:
            self._heartbeat_done = True
            drive.node.nmt.stop_heartbeat()

    def _publish(self, torque: Mapping[str, int]) -> None:
        # Torque actual 0x6077 is what the drive applied over the step that just ended.
        y = self.plant.outputs()
        gamma = self.allocation.gamma
        self.drives["x"].publish(y["q1"], y["q1_dot"], torque["x"])
        self.drives["y"].publish(y["q2"], gamma * y["q1_dot"], torque["y"])
        self.sensor.publish(y["lambda"])

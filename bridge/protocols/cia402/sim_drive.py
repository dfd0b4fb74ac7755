"""Simulated CiA 402 drives and force sensor: the plant behind canopen ``LocalNode``s.

``LocalNode`` serves SDO, NMT and heartbeat; this module adds what it lacks: the 402 state
machine (:mod:`bridge.protocols.cia402.state402`), RPDOs stored into the object dictionary, TPDOs sent on
SYNC, EMCY on faults, and the plant stepping. One :class:`SimCell` owns the plant and reacts to
every SYNC the master sends, so the whole cell is paced by the protocol, not by a clock. The
cell's own loop (:meth:`SimCell.poll`) is the only reader of its bus: SYNC, the RPDOs and the
TPDOs are raw frames on the bus's raw-frame path (:func:`bridge.can.raw_frames.raw_path`:
identifier and bytes, no ``can.Message`` where the transport has it; codecs compiled from the
dictionary's PDO maps at the NMT start), everything else (SDO, NMT, the master's heartbeat)
goes to canopen's listeners in the same thread -- no notifier thread, no PDO callbacks;
canopen's own sends (SDO answers, heartbeat, EMCY) go through the bus as ever. Per SYNC k+1
(time t_k+1), as a cyclic-synchronous drive does (``torque_timing = "cyclic_synchronous"``,
the default; docs/protocol-cia402.md):

1. if the brakes are released, step the plant over [t_k, t_k+1) with the torque each drive
   latched at SYNC k (the RPDO data in force since then);
2. apply the controlwords received since SYNC k to the state machines, inject faults;
3. latch each drive's target torque (RPDO data received since SYNC k): it acts over
   [t_k+1, t_k+2); in QUICK STOP ACTIVE the ramp of 0x605A/0x6085 instead (``state402``);
4. release the brakes once every drive is in OPERATION ENABLED (the plant starts at t0 there);
5. write the sampled outputs at t_k+1 (0x6077: the torque of step 1) and send the TPDOs.

So a command computed from y(t_k) and sent before SYNC k+1 acts over [t_k+1, t_k+2): one
period of transport delay, as in a realtime smc-dbc run. ``torque_timing = "zero_delay"`` is
the convention of ``simulate`` (u_k over [t_k, t_k+1)): the RPDO is latched at SYNC k+1 and
the plant then steps over the period that just ended with it -- no real drive can do this; it
is kept only to measure what the delay costs (docs/protocol-cia402.md); no identity test
needs it.

The nodes honour the SYNC objects the master writes (CiA 301): with 0x1019 > 0 every SYNC
carries a counter, and a gap in it is a lost SYNC (``SimCell.sync_gaps``); a SYNC is answered
only while it is the newest one (when the loop finds the next SYNC already waiting, the answer
would pass for that one's) and, with 0x1007 > 0, only within that window after the SYNC's bus
time. An answer not sent is counted in ``SimCell.withheld`` (the plant steps all the same).

Each drive also consumes the master's heartbeat as 0x1016 sub 1 says (producer node-ID << 16 |
time in ms, written by the master): the cell's loop checks it every ``HEARTBEAT_POLL_S`` while
the drive is NMT OPERATIONAL, and a silence longer than the consumer time is a lost connection:
the 0x6007 reaction (as after ``rpdo_timeout_syncs`` SYNCs without RPDO), recorded in
``SimCell.reactions``. A dead master sends no SYNC either, so this is the check that catches it.
"""

from __future__ import annotations

import logging
import struct
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from typing import Protocol

import canopen
from canopen.sdo import SdoAbortedError

from bridge.can.raw_frames import RawFrame, raw_path, send_frames
from bridge.core.cycle import cycle_time_s
from bridge.core.lifecycle import DurationLog
from bridge.protocols.cia402 import od as odefs
from bridge.protocols.cia402 import state402 as sm
from bridge.protocols.cia402.od import HEARTBEAT_BASE, NMT_COB_ID, SYNC_COB_ID
from bridge.protocols.cia402.pdo import PdoCodec, host_stamp, next_sync_counter, sync_counter_of
from bridge.protocols.cia402.scaling import Allocation, AxisScaling, SensorScaling

log = logging.getLogger(__name__)

#: CiA 301 SDO abort: data cannot be stored because of the present device state.
ABORT_DEVICE_STATE = 0x08000022
#: When the latched torque acts (module doc).
TORQUE_TIMINGS = ("cyclic_synchronous", "zero_delay")

#: Period of the heartbeat-consumer check [s]; a loss is detected within consumer time + this.
HEARTBEAT_POLL_S = 0.005
#: Frames taken off the bus in one go before they are handled (a SYNC is answered only if no
#: later SYNC is among them).
MAX_BATCH = 64


class Plant(Protocol):
    """What the cell needs of a plant (``bridge.plant.fmu_plant.FmuPlant`` has it)."""

    def step(self, t: float, h: float, inputs: Mapping[str, float]) -> dict[str, float]: ...
    def outputs(self) -> dict[str, float]: ...


class _SimNode:
    """A LocalNode that stores RPDO data and sends its TPDOs on SYNC.

    The PDO-mapped objects live in ``cyclic`` (plain integers, from the NMT start on) instead
    of canopen's data store, so a SYNC costs dictionary look-ups, not canopen encode/decode per
    object; SDO access to them still works through a read and a write callback."""

    def __init__(self, network: canopen.Network, node_id: int, od) -> None:
        self.node = canopen.LocalNode(node_id, od)
        network.add_node(self.node)
        self.network = network
        self._sync_count = 0
        self.rpdos: dict[int, PdoCodec] = {}
        self.tpdos: list[tuple[PdoCodec, int]] = []  # (codec, transmission type)
        self.cyclic: dict[tuple[int, int], int] = {}
        self.sync_overflow = self.window_us = 0  # 0x1019, 0x1007 as of the NMT start
        self.node.add_read_callback(self._read_cyclic)
        self.node.add_write_callback(self._check_sync_write)
        self.node.add_write_callback(self._write_cyclic)
        network.subscribe(NMT_COB_ID, self._on_nmt)
        self.node.nmt.send_command(0x81)  # reset: boot-up message
        self.node.nmt.send_command(0x80)  # pre-operational, heartbeat per 0x1017

    @property
    def id(self) -> int:
        return self.node.id

    def _on_nmt(self, can_id: int, data: bytes, timestamp: float) -> None:
        # The master writes the PDO parameters by SDO in PRE-OPERATIONAL; take them over when
        # it starts the node, as a real node does when the PDO becomes valid.
        # Compiled once into raw codecs; canopen's own PDO subscriptions are dropped (the cell's
        # loop dispatches PDO frames itself).
        if self.node.nmt.state != "OPERATIONAL":
            return
        for pdo in (self.node.rpdo, self.node.tpdo):
            pdo.read()
            for pdo_map in pdo.map.values():
                self.network.subscribers.pop(pdo_map.cob_id & 0x7FF, None)
        self.rpdos = {c.cob_id: c for c in (PdoCodec.from_map(m) for m in self.node.rpdo.map.values()
                                            if m.enabled)}
        self.tpdos = [(PdoCodec.from_map(m), m.trans_type or 0)
                      for m in self.node.tpdo.map.values() if m.enabled]
        mapped = {e for c in (*self.rpdos.values(), *(c for c, _ in self.tpdos)) for e in c.entries}
        self.cyclic = {}
        self.cyclic = {(i, s): self.get(i, s) for i, s in mapped}
        self.take_sync_objects()

    def take_sync_objects(self) -> None:
        """0x1019 and 0x1007 as the master wrote them (read once, not per SYNC)."""
        self.sync_overflow, self.window_us = self.get(0x1019), self.get(0x1007)

    def _check_sync_write(self, index: int, subindex: int, od, data: bytes) -> None:
        """CiA 301: 0x1019 may be written only while 0x1006 is 0 (abort 0x08000022 else)."""
        if index == 0x1019 and self.get(0x1006):
            raise SdoAbortedError(ABORT_DEVICE_STATE)

    def _read_cyclic(self, index: int, subindex: int, od) -> int | None:
        return self.cyclic.get((index, subindex))

    def _write_cyclic(self, index: int, subindex: int, od, data: bytes) -> None:
        if (index, subindex) in self.cyclic:
            self.cyclic[index, subindex] = od.decode_raw(data)

    def store_rpdo(self, codec: PdoCodec, data: bytes) -> None:
        """A received RPDO's values into ``cyclic``."""
        for entry, value in zip(codec.entries, codec.unpack(data)):
            self.cyclic[entry] = value

    def _entry(self, index: int, subindex: int):
        obj = self.node.object_dictionary[index]
        return obj[subindex] if hasattr(obj, "subindices") else obj  # record or variable

    def get(self, index: int, subindex: int = 0) -> int:
        value = self.cyclic.get((index, subindex))
        if value is not None:
            return value
        return self._entry(index, subindex).decode_raw(self.node.get_data(index, subindex))

    def put(self, index: int, value: int, subindex: int = 0) -> None:
        if (index, subindex) in self.cyclic:
            self.cyclic[index, subindex] = value
            return
        self.node.set_data(index, subindex, self._entry(index, subindex).encode_raw(value))

    def tpdo_frames(self) -> list[tuple[int, bytes]]:
        """(COB-ID, data) of every valid synchronous TPDO whose transmission type divides the
        SYNC count; the cell sends them (or withholds them)."""
        if self.node.nmt.state != "OPERATIONAL":
            return []
        self._sync_count += 1
        values = self.cyclic
        return [(codec.cob_id, codec.pack(*[values[entry] for entry in codec.entries]))
                for codec, kind in self.tpdos if 1 <= kind <= 240 and not self._sync_count % kind]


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
        self.put(0x6076, round(scaling.rated_torque_Nm * 1000))  # [mN m]: the motor's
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
        if index == 0x6076:  # rated torque [mN m]: the per mille of 0x6071/0x6077 follow it
            self.scaling = replace(self.scaling, rated_torque_Nm=od.decode_raw(data) / 1000)
        if index == 0x6060:  # mode switch: display follows if the mode is a supported one
            mode = od.decode_raw(data)
            if mode in (4, 10):
                self.put(0x6061, mode)

    def store_rpdo(self, codec: PdoCodec, data: bytes) -> None:
        super().store_rpdo(codec, data)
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

    def publish(self, position_m: float, velocity_m_s: float,
                torque_permille: int) -> list[tuple[int, bytes]]:
        """The sampled values into the dictionary; the TPDO frames that carry them."""
        self.put(0x6041, self.machine.statusword)
        self.put(0x6064, self.scaling.position_to_counts(position_m))
        self.put(0x606C, self.scaling.velocity_to_units(velocity_m_s))
        self.put(0x6077, torque_permille)
        return self.tpdo_frames()


class SimForceSensor(_SimNode):
    """A force sensor node: lambda as counts at 0x2000 by TPDO, or as a raw frame."""

    def __init__(self, network: canopen.Network, node_id: int, scaling: SensorScaling,
                 frame_cob_id: int | None = None) -> None:
        super().__init__(network, node_id, odefs.sensor_od(node_id))
        self.scaling = scaling
        self.frame_cob_id = frame_cob_id

    def publish(self, force_N: float) -> list[tuple[int, bytes]]:
        counts = self.scaling.force_to_counts(force_N)
        self.put(odefs.FORCE_OBJECT, counts)
        if self.frame_cob_id is None:
            return self.tpdo_frames()
        # own frame: INTEGER32 little endian in bytes 0-3, sent on every SYNC
        return [(self.frame_cob_id, struct.pack("<i", counts))]


class SimCell:
    """The plant with two simulated drives (axes x, y) and a force sensor, paced by SYNC."""

    def __init__(self, network: canopen.Network, plant: Plant, allocation: Allocation,
                 drives: Mapping[str, SimDrive], sensor: SimForceSensor, dt_s: float,
                 faults: Mapping | None = None, torque_timing: str = "cyclic_synchronous") -> None:
        if torque_timing not in TORQUE_TIMINGS:
            raise ValueError(f"torque_timing {torque_timing!r}: one of {TORQUE_TIMINGS}")
        self.torque_timing = torque_timing
        self.network, self.plant, self.allocation = network, plant, allocation
        self.drives, self.sensor, self.dt_s = dict(drives), sensor, dt_s
        self.faults = dict(faults or {})
        self.k = 0  # plant steps taken; t_k = k * dt_s
        self.released = False
        self.syncs = 0
        self.rows: list[dict[str, float]] = []
        self.applied = {"u1": 0.0, "u2": 0.0}
        self._y: dict[str, float] | None = None  # the plant's outputs now (:meth:`_outputs`)
        self._fault_done = self._heartbeat_done = False
        self.reactions: list[str] = []
        self.sync_gaps = 0   # SYNCs lost on the way (a jump of the 0x1019 counter)
        self.withheld = 0    # SYNCs not answered: a newer one waited, or 0x1007 had passed
        self._counter = 0
        self._next_check = 0.0
        self._closed = threading.Event()
        self._thread: threading.Thread | None = None
        self.frames = raw_path(network.bus)  # the cell's cyclic frames as bytes (module doc)
        self._recv_frames = getattr(self.frames, "recv_raw_batch", None)  # :meth:`_read`
        self._backlog: list[RawFrame] = []  # frames read while answering, handled next
        #: called once the SYNCs of a batch are answered (realtime: the cycle engine's slack)
        self.slack: Callable[[], None] | None = None
        #: the loop's thread CPU per turn that handled a SYNC: the wake-up, the frames, the
        #: plant step, the answer [ns] (plant_stats.json ``cell_cycle_cpu_us``)
        self.cycle_cpu_ns = DurationLog()

    # -- the cell's loop ---------------------------------------------------------------------
    def poll(self, timeout_s: float) -> None:
        """One turn of the loop: wait up to ``timeout_s`` [s] for a frame, take what else is
        waiting, handle it all in bus order; check the master's heartbeat."""
        batch, self._backlog = self._backlog, []
        cpu0 = time.thread_time_ns()
        self._read(batch, 0 if batch else timeout_s)
        syncs = [i for i, m in enumerate(batch) if _is_sync(m)]
        for i, m in enumerate(batch):
            self._dispatch(m, newest=bool(syncs) and i == syncs[-1])
        if syncs:
            self.cycle_cpu_ns.append(time.thread_time_ns() - cpu0)
            if self.slack is not None:
                self.slack()
        now = time.monotonic()
        if now >= self._next_check:
            self._next_check = now + HEARTBEAT_POLL_S
            self._check_master(now)

    def _read(self, into: list[RawFrame], timeout_s: float) -> None:
        """Frames of the bus into ``into``, in order: the first within ``timeout_s`` [s], then
        those already waiting, while ``into`` holds fewer than :data:`MAX_BATCH`. Where the bus
        hands over a datagram whole (the unix bus's ``recv_raw_batch``: the master's RPDOs and
        SYNC come in one), one wait and one receive a datagram; else ``recv_raw`` frame by frame."""
        wait, recv_frames = timeout_s, self._recv_frames
        if recv_frames is not None:
            while len(into) < MAX_BATCH and (got := recv_frames(wait)):
                into.extend(got)
                wait = 0
            return
        while len(into) < MAX_BATCH and (msg := self.frames.recv_raw(wait)) is not None:
            into.append(msg)
            wait = 0

    def _dispatch(self, msg: RawFrame, newest: bool) -> None:
        cob = msg.arbitration_id
        if _is_sync(msg):
            self._on_sync(msg, newest)
            return
        for drive in self.drives.values():
            codec = None if msg.is_extended_id else drive.rpdos.get(cob)
            if codec is not None:
                drive.store_rpdo(codec, msg.data)
                return
        self.network.notify(cob, msg.data, msg.timestamp)  # SDO, NMT, heartbeat: canopen

    def _check_master(self, now: float) -> None:
        for drive in self.drives.values():
            what = drive.check_master(now)
            if what:
                self.reactions.append(what)

    def start(self) -> None:
        """Run the loop in a thread (tests; ``smc-hil cia402-sim`` runs it in its main thread)."""
        self._thread = threading.Thread(target=self._serve, daemon=True, name="cia402-sim-cell")
        self._thread.start()

    def _serve(self) -> None:
        while not self._closed.is_set():
            self.poll(HEARTBEAT_POLL_S)

    def master_lost(self) -> bool:
        return any(d.master_lost for d in self.drives.values())

    def close(self) -> None:
        """Stop the loop's thread if :meth:`start` made one (idempotent)."""
        self._closed.set()
        if self._thread is not None:
            self._thread.join()

    @property
    def t(self) -> float:
        return cycle_time_s(self.k, self.dt_s)

    def _count_sync(self, counter: int) -> None:
        """0x1019 honoured: a counter that does not follow the last one means lost SYNCs."""
        overflow = self.drives["x"].sync_overflow
        if counter and overflow and self._counter and \
                counter != next_sync_counter(self._counter, overflow):
            self.sync_gaps += 1
        self._counter = counter

    def _in_window(self, sync: RawFrame) -> bool:
        """0x1007 honoured: is it still within the synchronous window after the SYNC?"""
        window_us = self.drives["x"].window_us
        return not window_us or (time.time() - host_stamp(sync.timestamp)) * 1e6 <= window_us

    def _on_sync(self, sync: RawFrame, newest: bool) -> None:
        self.syncs += 1
        self._count_sync(sync_counter_of(sync.data))
        if self.torque_timing == "zero_delay":
            acting = {axis: d.latch(self.dt_s) for axis, d in self.drives.items()}
            self._step(acting)
            self._apply_controlwords()
        else:  # latched at the last SYNC, acting until this one; then the next one latched
            acting = {axis: d.torque for axis, d in self.drives.items()}
            self._step(acting)
            self._apply_controlwords()
            for d in self.drives.values():
                d.latch(self.dt_s)
        if not self.released and all(d.machine.state == sm.ENABLED for d in self.drives.values()):
            self.released = True  # brakes open: the plant starts at t0 = 0 on this SYNC
        self._publish(acting, newest and self._in_window(sync))

    def _step(self, torque: Mapping[str, int]) -> None:
        """Released: the plant over [t_k, t_k+1) with the drives' ``torque`` [per mille]."""
        if not self.released:
            return
        tau = {axis: d.scaling.permille_to_force(torque[axis]) for axis, d in self.drives.items()}
        self.applied = self.allocation.inputs(tau)
        self.rows.append(self._row())
        self._y = self.plant.step(self.t, self.dt_s, self.applied)  # y(t_k+1), as step returns it
        self.k += 1

    def _outputs(self) -> dict[str, float]:
        """The plant's outputs now: those its last step returned (nothing touches the plant
        between a step and the next one), read from the plant before the first step."""
        if self._y is None:
            self._y = self.plant.outputs()
        return self._y

    def _apply_controlwords(self) -> None:
        for d in self.drives.values():
            d.apply_controlword()
        self._inject_faults()

    def _row(self) -> dict[str, float]:
        """Row k as in every plant.csv: y(t_k) and the u1, u2 [N] that act over [t_k, t_k+1)."""
        return {"k": self.k, "t": self.t, **self._outputs(),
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

    def _publish(self, torque: Mapping[str, int], answer: bool) -> None:
        # Torque actual 0x6077 is what the drive applied over the step that just ended.
        y = self._outputs()
        gamma = self.allocation.gamma
        frames = [*self.drives["x"].publish(y["q1"], y["q1_dot"], torque["x"]),
                  *self.drives["y"].publish(y["q2"], gamma * y["q1_dot"], torque["y"]),
                  *self.sensor.publish(y["lambda"])]
        # One look for a newer SYNC before the answer, not one per frame: the answer then goes
        # out whole, in one go where the bus can (the unix bus: one datagram per peer), so it
        # never passes, in part, for the newer SYNC's.
        if not answer or (frames and self._newer_sync_waiting()):
            self.withheld += 1
            return
        send_frames(self.frames, [(cob_id, data, False, False) for cob_id, data in frames])

    def _newer_sync_waiting(self) -> bool:
        """Take what has arrived since the batch (handled next, in order): a SYNC among it?"""
        backlog = self._backlog
        self._read(backlog, 0)
        return any(_is_sync(m) for m in backlog)


def _is_sync(frame: RawFrame) -> bool:
    """The SYNC (11-bit 0x080); the raw path hands over data frames only (no remote SYNC)."""
    return frame.arbitration_id == SYNC_COB_ID and not frame.is_extended_id

"""A strict CiA 402 bench written from docs/protocol-cia402.md alone: two torque drives and a
force sensor as canopen ``LocalNode``s around the plant.

Nothing of the project's bus side is used (no ``bridge.protocols.cia402``, ``bridge.can``): the
dictionaries, the CiA 301 rules on SDO writes, the PDO mapping procedure, the 402 state machine,
the SYNC latching, the heartbeat consumer and the fault reactions are written here from the
page. The plant physics is the project's plant FMU (``plant``: any object with ``step(t, h,
inputs)`` and ``outputs()``), which is no part of the protocol.

Rules enforced (each refusal an SDO abort with the CiA 301 code, recorded in ``refusals``):
0x1019 only while 0x1006 = 0 and 2..240 or 0; a PDO's mapping only while the PDO is not valid
and, for the entries, while sub 0 = 0; only mappable objects of the right length, at most
8 bytes; a valid PDO's COB-ID not changed; inhibit time only while not valid; 0x6060, 0x605A,
0x6007 only their CiA 402 values; read-only objects not written (canopen's SDO server).
Per SYNC k+1: the plant steps over [t_k, t_k+1) with the torques latched at SYNC k; the
controlwords received since SYNC k are applied; the target torques are latched (acting until
SYNC k+2); the outputs at t_k+1 are sent in the TPDOs (0x6077: the torque of [t_k, t_k+1)).
"""

from __future__ import annotations

import math
import struct
import threading
import time
from dataclasses import dataclass

import can
import canopen
from canopen import objectdictionary as odm
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable
from canopen.sdo import SdoAbortedError

# -- CiA 301 constants (the page's "Nodes and bus" and "Set-up") ----------------------------------
SYNC_ID, NMT_ID, HEARTBEAT_BASE = 0x080, 0x000, 0x700
TPDO_BASE, RPDO_BASE = 0x180, 0x200
NOT_VALID = 1 << 31
ABORT_DEVICE_STATE, ABORT_CANNOT_MAP, ABORT_PDO_LENGTH = 0x08000022, 0x06040041, 0x06040042
ABORT_VALUE_RANGE = 0x06090030

U8, U16, U32 = odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32
I8, I16, I32 = odm.INTEGER8, odm.INTEGER16, odm.INTEGER32
BITS = {U8: 8, U16: 16, U32: 32, I8: 8, I16: 16, I32: 32}
FORMAT = {U8: "B", U16: "H", U32: "I", I8: "b", I16: "h", I32: "i"}

# -- CiA 402 (the page's "State machine") ------------------------------------------------------------
DISABLED, READY, SWITCHED_ON = "SWITCH ON DISABLED", "READY TO SWITCH ON", "SWITCHED ON"
ENABLED, QUICK_STOP = "OPERATION ENABLED", "QUICK STOP ACTIVE"
FAULT_REACTION, FAULT = "FAULT REACTION ACTIVE", "FAULT"
STATUSWORD = {DISABLED: 0x0240, READY: 0x0231, SWITCHED_ON: 0x0233, ENABLED: 0x0237,
              QUICK_STOP: 0x0217, FAULT_REACTION: 0x021F, FAULT: 0x0218}


def device_command(cw: int) -> str:
    """CiA 402 table of device control commands (bits 0-3, 7)."""
    if cw & 0x80:
        return "fault reset"
    if cw & 0x02 == 0:
        return "disable voltage"
    if cw & 0x06 == 0x02:
        return "quick stop"
    if cw & 0x07 == 0x06:
        return "shutdown"
    if cw & 0x0F == 0x07:
        return "switch on"
    if cw & 0x0F == 0x0F:
        return "enable operation"
    return "none"


TRANSITIONS = {  # (state, command) -> state, CiA 402 transition numbers
    (DISABLED, "shutdown"): READY,               # 2
    (READY, "switch on"): SWITCHED_ON,           # 3
    (SWITCHED_ON, "enable operation"): ENABLED,  # 4
    (ENABLED, "switch on"): SWITCHED_ON,         # 5
    (SWITCHED_ON, "shutdown"): READY,            # 6
    (READY, "disable voltage"): DISABLED,        # 7
    (READY, "quick stop"): DISABLED,             # 7
    (ENABLED, "shutdown"): READY,                # 8
    (ENABLED, "disable voltage"): DISABLED,      # 9
    (SWITCHED_ON, "disable voltage"): DISABLED,  # 10
    (SWITCHED_ON, "quick stop"): DISABLED,       # 10
    (ENABLED, "quick stop"): QUICK_STOP,         # 11
    (QUICK_STOP, "disable voltage"): DISABLED,   # 12
    (QUICK_STOP, "enable operation"): ENABLED,   # 16
}


# -- dictionaries (the page's "Objects") ----------------------------------------------------------
def _var(name, index, sub, dtype, default=0, access="rw") -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type, var.default, var.access_type = dtype, default, access
    return var


def _pdo_records(od, node_id, comm, mapping, base, n):
    for i in range(n):
        rec = ODRecord(f"PDO communication {comm + i:04X}", comm + i)
        rec.add_member(_var("Highest sub-index supported", comm + i, 0, U8, 5, "ro"))
        rec.add_member(_var("COB-ID", comm + i, 1, U32, NOT_VALID | (base + 0x100 * i + node_id)))
        rec.add_member(_var("Transmission type", comm + i, 2, U8, 255))
        rec.add_member(_var("Inhibit time", comm + i, 3, U16, 0))
        rec.add_member(_var("Event timer", comm + i, 5, U16, 0))
        od.add_object(rec)
        rec = ODRecord(f"PDO mapping {mapping + i:04X}", mapping + i)
        rec.add_member(_var("Number of mapped objects", mapping + i, 0, U8, 0))
        for sub in range(1, 9):
            rec.add_member(_var(f"Mapped object {sub}", mapping + i, sub, U32, 0))
        od.add_object(rec)


def dictionary(node_id: int, device_type: int, objects) -> ObjectDictionary:
    od = ObjectDictionary()
    od.node_id = node_id
    for index, name, dtype, access, default in (
            (0x1000, "Device type", U32, "ro", device_type),
            (0x1001, "Error register", U8, "ro", 0),
            (0x1006, "Communication cycle period", U32, "rw", 0),
            (0x1007, "Synchronous window length", U32, "rw", 0),
            (0x1017, "Producer heartbeat time", U16, "rw", 0),
            (0x1019, "Synchronous counter overflow value", U8, "rw", 0), *objects):
        od.add_object(_var(name, index, 0, dtype, default, access))
    rec = ODRecord("Consumer heartbeat time", 0x1016)
    rec.add_member(_var("Highest sub-index supported", 0x1016, 0, U8, 1, "ro"))
    rec.add_member(_var("Consumer heartbeat time 1", 0x1016, 1, U32, 0))
    od.add_object(rec)
    _pdo_records(od, node_id, 0x1400, 0x1600, RPDO_BASE, 2)
    _pdo_records(od, node_id, 0x1800, 0x1A00, TPDO_BASE, 2)
    return od


def drive_objects(rated_torque_mNm: int):
    return ((0x6007, "Abort connection option code", I16, "rw", 0),
            (0x603F, "Error code", U16, "ro", 0),
            (0x6040, "Controlword", U16, "rw", 0),
            (0x6041, "Statusword", U16, "ro", STATUSWORD[DISABLED]),
            (0x605A, "Quick stop option code", I16, "rw", 2),
            (0x6060, "Modes of operation", I8, "rw", 0),
            (0x6061, "Modes of operation display", I8, "ro", 0),
            (0x6064, "Position actual value", I32, "ro", 0),
            (0x606C, "Velocity actual value", I32, "ro", 0),
            (0x6071, "Target torque", I16, "rw", 0),
            (0x6076, "Motor rated torque", U32, "ro", rated_torque_mNm),
            (0x6077, "Torque actual value", I16, "ro", 0),
            (0x6085, "Quick stop deceleration", U32, "rw", 0),
            (0x6502, "Supported drive modes", U32, "ro", (1 << 9) | (1 << 3)))


RPDO_MAPPABLE = {0x6040, 0x6071}
TPDO_MAPPABLE = {0x6041, 0x6077, 0x6064, 0x606C, 0x603F, 0x2000}
ALLOWED = {0x6060: (4, 10), 0x605A: (0, 1, 2, 5, 6), 0x6007: (0, 1, 2, 3)}


@dataclass
class Pdo:
    cob_id: int
    entries: tuple[tuple[int, int], ...]
    layout: struct.Struct
    trans_type: int


class StrictNode:
    """One CiA 301 node: the dictionary's values in ``values``, every SDO write checked."""

    def __init__(self, network: canopen.Network, node_id: int, od: ObjectDictionary) -> None:
        self.network, self.id = network, node_id
        self.node = canopen.LocalNode(node_id, od)
        network.add_node(self.node)
        self.od = od
        self.values: dict[tuple[int, int], int] = {}
        for obj in od.values():
            for var in (obj.values() if isinstance(obj, ODRecord) else (obj,)):
                self.values[var.index, var.subindex] = var.default
        self.refusals: list[tuple[int, int, int]] = []  # (index, sub, abort code)
        self.writes: list[tuple[int, int, int]] = []    # accepted: (index, sub, value)
        self.rpdos: list[Pdo] = []
        self.tpdos: list[Pdo] = []
        self.node.add_read_callback(self._read)
        self.node.add_write_callback(self._write)
        network.subscribe(NMT_ID, self._on_nmt)
        self.node.nmt.send_command(0x80)  # boot-up: pre-operational (heartbeat per 0x1017)

    def get(self, index: int, sub: int = 0) -> int:
        return self.values[index, sub]

    def _read(self, index, subindex, od):
        return self.values.get((index, subindex))

    def _write(self, index, subindex, od, data):
        value = od.decode_raw(data)
        code = self.refuse(index, subindex, value)
        if code:
            self.refusals.append((index, subindex, code))
            raise SdoAbortedError(code)
        self.values[index, subindex] = value
        self.writes.append((index, subindex, value))

    # -- CiA 301 rules ---------------------------------------------------------------------------
    def refuse(self, index: int, sub: int, value: int) -> int:
        """The abort code of a write the rules forbid, else 0."""
        if index == 0x1019:
            if self.get(0x1006):
                return ABORT_DEVICE_STATE
            return ABORT_VALUE_RANGE if value == 1 or value > 240 else 0
        if index in ALLOWED and value not in ALLOWED[index]:
            return ABORT_VALUE_RANGE
        if 0x1400 <= index <= 0x1401 or 0x1800 <= index <= 0x1801:
            return self._refuse_communication(index, sub, value)
        if 0x1600 <= index <= 0x1601 or 0x1A00 <= index <= 0x1A01:
            return self._refuse_mapping(index, sub, value)
        return 0

    def _valid(self, comm: int) -> bool:
        return not self.get(comm, 1) & NOT_VALID

    def _refuse_communication(self, index: int, sub: int, value: int) -> int:
        if not self._valid(index):
            return 0
        if sub == 1 and not value & NOT_VALID and value & 0x7FF != self.get(index, 1) & 0x7FF:
            return ABORT_VALUE_RANGE  # a valid PDO's CAN-ID does not change
        return ABORT_DEVICE_STATE if sub == 3 else 0

    def _refuse_mapping(self, index: int, sub: int, value: int) -> int:
        comm = index - 0x200
        if self._valid(comm):
            return ABORT_DEVICE_STATE
        if sub == 0:
            if value > 8:
                return ABORT_VALUE_RANGE
            bits = sum(self.get(index, s) & 0xFF for s in range(1, value + 1))
            return ABORT_PDO_LENGTH if bits > 64 else 0
        if self.get(index, 0):
            return ABORT_DEVICE_STATE
        mapped, mapped_sub, length = value >> 16, (value >> 8) & 0xFF, value & 0xFF
        mappable = RPDO_MAPPABLE if index < 0x1A00 else TPDO_MAPPABLE
        var = self.od.get_variable(mapped, mapped_sub) if mapped in self.od else None
        if mapped not in mappable or var is None or BITS.get(var.data_type) != length:
            return ABORT_CANNOT_MAP
        return 0

    # -- NMT: the PDOs take effect at the start ------------------------------------------------
    def _on_nmt(self, can_id, data, timestamp):
        if self.node.nmt.state == "OPERATIONAL":
            self.rpdos = self._pdos(0x1400, 0x1600)
            self.tpdos = self._pdos(0x1800, 0x1A00)

    def _pdos(self, comm: int, mapping: int) -> list[Pdo]:
        out = []
        for n in range(2):
            if not self._valid(comm + n):
                continue
            entries = tuple((v >> 16, (v >> 8) & 0xFF) for v in
                            (self.get(mapping + n, s) for s in range(1, self.get(mapping + n, 0) + 1)))
            fmt = "<" + "".join(FORMAT[self.od.get_variable(i, s).data_type] for i, s in entries)
            out.append(Pdo(self.get(comm + n, 1) & 0x7FF, entries, struct.Struct(fmt),
                           self.get(comm + n, 2)))
        return out

    def tpdo_frames(self, sync_count: int) -> list[can.Message]:
        if self.node.nmt.state != "OPERATIONAL":
            return []
        return [can.Message(arbitration_id=p.cob_id, is_extended_id=False,
                            data=p.layout.pack(*(self.values[e] for e in p.entries)))
                for p in self.tpdos if 1 <= p.trans_type <= 240 and sync_count % p.trans_type == 0]


class StrictDrive(StrictNode):
    """A cyclic-synchronous torque drive: RPDO data latched at SYNC, the 402 state machine,
    the quick-stop ramp, 0x1016 consumer with the 0x6007 reaction, faults with EMCY."""

    def __init__(self, network, node_id: int, rated_torque_mNm: int) -> None:
        super().__init__(network, node_id, dictionary(node_id, 0x00020192,
                                                      drive_objects(rated_torque_mNm)))
        self.state = DISABLED
        self.pending: dict[tuple[int, int], int] = {}  # RPDO data since the last SYNC
        self.torque = 0            # latched [per mille]: acts until the next SYNC
        self.ramp_from, self.ramp_s = 0, 0.0
        self.master_seen: float | None = None
        self.master_lost = False
        self.transitions: list[tuple[str, int, str]] = []  # (from, controlword, to)
        self.pending_cw = False

    def _write(self, index, subindex, od, data):
        super()._write(index, subindex, od, data)
        if index == 0x6060:
            self.values[0x6061, 0] = self.get(0x6060)

    def _on_nmt(self, can_id, data, timestamp):
        super()._on_nmt(can_id, data, timestamp)
        for pdo in self.rpdos:
            self.network.subscribe(pdo.cob_id, self._on_rpdo)
        consumer = self.get(0x1016, 1)
        if self.node.nmt.state == "OPERATIONAL" and consumer & 0xFFFF and self.master_seen is None:
            self.master_seen = time.monotonic()  # armed by the start
            self.network.subscribe(HEARTBEAT_BASE + ((consumer >> 16) & 0x7F), self._on_master)

    def _on_master(self, can_id, data, timestamp):
        self.master_seen = time.monotonic()

    def _on_rpdo(self, can_id, data, timestamp):
        pdo = next(p for p in self.rpdos if p.cob_id == can_id)
        if len(data) < pdo.layout.size:
            return
        self.pending.update(zip(pdo.entries, pdo.layout.unpack_from(data)))

    # -- per SYNC ------------------------------------------------------------------------------
    def on_sync(self, dt_s: float) -> None:
        """Apply the controlword received since the last SYNC, then latch the torque."""
        if (0x6040, 0) in self.pending:
            self.values[0x6040, 0] = self.pending[0x6040, 0]
            self.apply(self.get(0x6040))
        if (0x6071, 0) in self.pending:
            self.values[0x6071, 0] = self.pending[0x6071, 0]
        self.pending = {}
        if self.state == QUICK_STOP:
            self.ramp_s += dt_s
            self.torque = self._ramped()
        else:
            self.torque = self.get(0x6071) if self.state == ENABLED else 0

    def apply(self, cw: int) -> None:
        before, command = self.state, device_command(cw)
        if self.state == FAULT_REACTION:
            self.state = FAULT
        if self.state == FAULT:
            if command == "fault reset":
                self.state = DISABLED
                self.values[0x603F, 0] = 0
        else:
            self.state = TRANSITIONS.get((self.state, command), self.state)
        if before == ENABLED and self.state == QUICK_STOP:
            self.ramp_from, self.ramp_s = self.torque, 0.0
        self.transitions.append((before, cw, self.state))
        self.values[0x6041, 0] = STATUSWORD[self.state]

    def _ramped(self) -> int:
        option = self.get(0x605A)
        left = 0.0 if option == 0 else max(0.0, abs(self.ramp_from) - self.get(0x6085) * self.ramp_s)
        torque = int(math.copysign(math.floor(left + 1e-9), self.ramp_from))
        if torque == 0 and option in (0, 1, 2):
            self.state = DISABLED
            self.values[0x6041, 0] = STATUSWORD[DISABLED]
        return torque

    def fault(self, code: int) -> None:
        """An internal error: FAULT REACTION ACTIVE, torque off, 0x603F, EMCY."""
        self.state = FAULT_REACTION
        self.torque = 0
        self.values[0x6041, 0] = STATUSWORD[FAULT_REACTION]
        self.values[0x603F, 0] = code
        self.node.emcy.send(code, 0x01)

    def check_master(self, now: float) -> None:
        """0x1016: the master's heartbeat older than its consumer time -> the 0x6007 reaction."""
        timeout_s = (self.get(0x1016, 1) & 0xFFFF) / 1000
        if (self.master_lost or self.master_seen is None or not timeout_s
                or self.node.nmt.state != "OPERATIONAL" or now - self.master_seen <= timeout_s):
            return
        self.master_lost = True
        option = self.get(0x6007)
        if option == 1:
            self.fault(0x8130)
        elif option == 2:
            self.state = DISABLED
        elif option == 3 and self.state == ENABLED:
            self.state, self.ramp_from, self.ramp_s = QUICK_STOP, self.torque, 0.0
        self.values[0x6041, 0] = STATUSWORD[self.state]


class StrictSensor(StrictNode):
    def __init__(self, network, node_id: int) -> None:
        super().__init__(network, node_id, dictionary(
            node_id, 0x00000194, ((0x2000, "Force value", I32, "ro", 0),)))


@dataclass(frozen=True)
class Axis:
    """The bench's mechanics of one axis (the page's "Scaling")."""

    rated_torque_mNm: int
    gear_ratio: float
    lead_m: float
    counts_per_rev: float
    velocity_factor: float = 1.0

    @property
    def rated_force_N(self) -> float:
        return self.rated_torque_mNm / 1000 * self.gear_ratio * 2 * math.pi / self.lead_m

    @property
    def m_per_count(self) -> float:
        return self.lead_m / (self.counts_per_rev * self.gear_ratio)


class StrictBench:
    """Drives x, y and the sensor around ``plant`` on ``bus``; canopen's notifier thread
    delivers the frames in bus order, SYNC handled by :meth:`_on_sync`."""

    def __init__(self, bus: can.BusABC, plant, gamma: float, axes: dict[str, Axis],
                 node_ids=(1, 2, 3), counts_per_N: float = 1000.0, dt_s: float = 1e-3) -> None:
        self.network = canopen.Network(bus)
        self.network.notifier = can.Notifier(bus, self.network.listeners, 0.05)
        self.plant, self.gamma, self.axes, self.dt_s = plant, gamma, axes, dt_s
        self.k_norm = math.sqrt(1 + gamma * gamma)
        self.drives = {"x": StrictDrive(self.network, node_ids[0], axes["x"].rated_torque_mNm),
                       "y": StrictDrive(self.network, node_ids[1], axes["y"].rated_torque_mNm)}
        self.sensor = StrictSensor(self.network, node_ids[2])
        self.counts_per_N = counts_per_N
        self.k = self.syncs = 0
        self.released = False
        self.rows: list[dict] = []
        self.at_sync = None  # a test's hook: called with the bench at every SYNC
        self.network.subscribe(SYNC_ID, self._on_sync)
        self._stop = threading.Event()
        self._watch = threading.Thread(target=self._watch_master, daemon=True)
        self._watch.start()

    def _watch_master(self) -> None:
        while not self._stop.wait(0.005):
            for drive in self.drives.values():
                drive.check_master(time.monotonic())

    def close(self) -> None:
        self._stop.set()
        self._watch.join()
        for node in (*self.drives.values(), self.sensor):
            node.node.nmt.stop_heartbeat()
        self.network.notifier.stop()
        self.network.bus = None

    def _on_sync(self, can_id, data, timestamp) -> None:
        self.syncs += 1
        if self.released:  # the torques latched at the last SYNC, over [t_k, t_k+1)
            tau = {a: d.torque / 1000 * self.axes[a].rated_force_N for a, d in self.drives.items()}
            u = {"u1": (tau["x"] + self.gamma * tau["y"]) / self.k_norm,
                 "u2": (-self.gamma * tau["x"] + tau["y"]) / self.k_norm}
            self.rows.append({"k": self.k, "t": self.k * self.dt_s, **self.plant.outputs(), **u})
            self.plant.step(self.k * self.dt_s, self.dt_s, u)
            self.k += 1
        acted = {a: d.torque for a, d in self.drives.items()}
        for drive in self.drives.values():
            drive.on_sync(self.dt_s)
        if self.at_sync is not None:
            self.at_sync(self)
        if not self.released and all(d.state == ENABLED for d in self.drives.values()):
            self.released = True  # t0: this SYNC
        self._sample(acted)
        for node in (*self.drives.values(), self.sensor):
            for msg in node.tpdo_frames(self.syncs):
                self.network.bus.send(msg)

    def _sample(self, acted: dict[str, int]) -> None:
        y = self.plant.outputs()
        position = {"x": y["q1"], "y": y["q2"]}
        velocity = {"x": y["q1_dot"], "y": self.gamma * y["q1_dot"]}
        for axis, drive in self.drives.items():
            m = self.axes[axis]
            drive.values[0x6064, 0] = round(position[axis] / m.m_per_count)
            drive.values[0x606C, 0] = round(velocity[axis] * m.velocity_factor / m.m_per_count)
            drive.values[0x6077, 0] = acted[axis]
        self.sensor.values[0x2000, 0] = round(y["lambda"] * self.counts_per_N)

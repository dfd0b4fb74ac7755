"""Object dictionaries of a generic CiA 402 torque drive and of a CANopen force sensor.

Both sides use them: the simulated nodes serve them (``LocalNode``) and the master reads and
writes through them (``BaseNode402``/``RemoteNode``). A real drive is described by its vendor's
EDS instead (config key ``eds``); it must contain at least the objects listed in
``REQUIRED_DRIVE_OBJECTS`` (see docs/deploying.md).
"""

from __future__ import annotations

from canopen import objectdictionary as odm
from canopen.objectdictionary import ObjectDictionary, ODRecord, ODVariable

U8, U16, U32 = odm.UNSIGNED8, odm.UNSIGNED16, odm.UNSIGNED32
I8, I16, I32 = odm.INTEGER8, odm.INTEGER16, odm.INTEGER32

#: CiA 402 objects the master uses: index -> name (docs/deploying.md lists them for users).
REQUIRED_DRIVE_OBJECTS = {
    0x1016: "Consumer heartbeat time",
    0x1017: "Producer heartbeat time",
    0x6007: "Abort connection option code",
    0x603F: "Error code",
    0x6040: "Controlword",
    0x6041: "Statusword",
    0x605A: "Quick stop option code",
    0x6060: "Modes of operation",
    0x6061: "Modes of operation display",
    0x6064: "Position actual value",
    0x6085: "Quick stop deceleration",
    0x606C: "Velocity actual value",
    0x6071: "Target torque",
    0x6077: "Torque actual value",
    0x6502: "Supported drive modes",
}

#: Bits of 0x6502 for profile torque (mode 4) and cyclic synchronous torque (mode 10).
SUPPORTED_TORQUE_MODES = 0x0008 | 0x0200

#: Manufacturer-specific object of the simulated force sensor: force in sensor counts.
FORCE_OBJECT = 0x2000

#: CiA 301 predefined connection set: COB-IDs (function code, + node-ID where per node).
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
TPDO1_BASE = 0x180   # TPDO n: TPDO1_BASE + 0x100 (n - 1) + node-ID
RPDO1_BASE = 0x200   # RPDO n: RPDO1_BASE + 0x100 (n - 1) + node-ID
HEARTBEAT_BASE = 0x700

N_PDO = 2  # two RPDOs and two TPDOs are enough for 402 torque control


def _var(name: str, index: int, sub: int, dtype: int, default: int = 0,
         access: str = "rw") -> ODVariable:
    var = ODVariable(name, index, sub)
    var.data_type, var.default, var.access_type = dtype, default, access
    return var


def _add_var(od: ObjectDictionary, name: str, index: int, dtype: int, default: int = 0,
             access: str = "rw") -> None:
    od.add_object(_var(name, index, 0, dtype, default, access))


def _add_pdo_records(od: ObjectDictionary, node_id: int, comm: int, mapping: int,
                     cob_base: int, label: str) -> None:
    for n in range(N_PDO):
        rec = ODRecord(f"{label} communication parameter {n + 1}", comm + n)
        rec.add_member(_var("Highest sub-index supported", comm + n, 0, U8, 5, "ro"))
        # Disabled (bit 31) until the master configures it, as after a drive's power-on.
        cob = (cob_base + 0x100 * n + node_id) | (1 << 31)
        rec.add_member(_var("COB-ID", comm + n, 1, U32, cob))
        rec.add_member(_var("Transmission type", comm + n, 2, U8, 255))
        rec.add_member(_var("Inhibit time", comm + n, 3, U16, 0))
        rec.add_member(_var("Event timer", comm + n, 5, U16, 0))
        od.add_object(rec)
        rec = ODRecord(f"{label} mapping parameter {n + 1}", mapping + n)
        rec.add_member(_var("Number of mapped objects", mapping + n, 0, U8, 0))
        for sub in range(1, 9):
            rec.add_member(_var(f"Mapped object {sub}", mapping + n, sub, U32, 0))
        od.add_object(rec)


def _communication_profile(node_id: int, device_type: int) -> ObjectDictionary:
    od = ObjectDictionary()
    od.node_id = node_id
    _add_var(od, "Device type", 0x1000, U32, device_type, "ro")
    _add_var(od, "Error register", 0x1001, U8, 0, "ro")
    _add_var(od, "Communication cycle period", 0x1006, U32, 0)  # [us], 0: not used
    _add_var(od, "Synchronous window length", 0x1007, U32, 0)   # [us], 0: not used
    _add_var(od, "Synchronous counter overflow value", 0x1019, U8, 0)
    _add_var(od, "Producer heartbeat time", 0x1017, U16, 0)
    rec = ODRecord("Consumer heartbeat time", 0x1016)  # one entry: the master's heartbeat
    rec.add_member(_var("Highest sub-index supported", 0x1016, 0, U8, 1, "ro"))
    rec.add_member(_var("Consumer heartbeat time 1", 0x1016, 1, U32, 0))
    od.add_object(rec)
    _add_pdo_records(od, node_id, 0x1400, 0x1600, RPDO1_BASE, "RPDO")
    _add_pdo_records(od, node_id, 0x1800, 0x1A00, TPDO1_BASE, "TPDO")
    return od


def drive_od(node_id: int) -> ObjectDictionary:
    """Object dictionary of a generic CiA 402 servo drive with torque modes.

    Units follow CiA 402: torques in per mille of the motor rated torque (0x6076), position in
    increments, velocity in increments per second.
    """
    od = _communication_profile(node_id, 0x00020192)  # 402 profile, servo drive
    for index, name, dtype, access in (
        (0x6007, "Abort connection option code", I16, "rw"),
        (0x603F, "Error code", U16, "ro"),
        (0x6040, "Controlword", U16, "rw"),
        (0x6041, "Statusword", U16, "ro"),
        (0x605A, "Quick stop option code", I16, "rw"),
        (0x6060, "Modes of operation", I8, "rw"),
        (0x6061, "Modes of operation display", I8, "ro"),
        (0x6064, "Position actual value", I32, "ro"),
        (0x606C, "Velocity actual value", I32, "ro"),
        (0x6071, "Target torque", I16, "rw"),
        (0x6072, "Max torque", U16, "rw"),
        (0x6076, "Motor rated torque", U32, "rw"),
        (0x6077, "Torque actual value", I16, "ro"),
        (0x6085, "Quick stop deceleration", U32, "rw"),
    ):
        _add_var(od, name, index, dtype, 0, access)
    od[0x6072].default = 1000
    _add_var(od, "Supported drive modes", 0x6502, U32, SUPPORTED_TORQUE_MODES, "ro")
    return od


def sensor_od(node_id: int) -> ObjectDictionary:
    """Object dictionary of a force sensor node: one INTEGER32 force value at 0x2000."""
    od = _communication_profile(node_id, 0x00000194)  # measuring device
    _add_var(od, "Force value", FORCE_OBJECT, I32, 0, "ro")
    return od

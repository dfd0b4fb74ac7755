"""The CiA 402 cycle's own bus load: the frames one SYNC period carries, on the wire.

Per cycle (docs/protocol-cia402.md, "One cycle"): one SYNC (no data, or the 0x1019 counter
byte), RPDO 1 of each drive (0x6040 controlword, 0x6071 target torque), TPDO 1 (0x6041
statusword, 0x6077 torque actual) and TPDO 2 (0x6064 position, 0x606C velocity) of each drive,
and the force sensor's TPDO 1 or own frame. The lengths follow from the data types of the
mapped objects in the nodes' dictionaries (the EDS where configured, else the generic ones of
:mod:`bridge.protocols.cia402.od`, which have CiA 402's types). Heartbeats, EMCY and SDO are not cyclic
and not counted. Pure arithmetic over :func:`bridge.can.wire_time.frame_time_s` (classic CAN:
the CANopen path does not use CAN FD).
"""

from __future__ import annotations

from pathlib import Path

from canopen.objectdictionary import ODVariable

from bridge.can.wire_time import frame_time_s
from bridge.protocols.cia402 import od as odefs
from bridge.protocols.cia402.master import _load_od
from bridge.protocols.cia402.schema import Cia402Settings

#: The objects each cyclic PDO of a drive carries (the master maps exactly these).
DRIVE_PDOS = {"RPDO1": (0x6040, 0x6071), "TPDO1": (0x6041, 0x6077), "TPDO2": (0x6064, 0x606C)}


def _size(od, index: int) -> int:
    """Bytes of object ``index`` (sub 0) in a PDO."""
    var = od.get_variable(index, 0)
    return ODVariable.STRUCT_TYPES[var.data_type].size


def _dictionary(eds: str | None, node_id: int, default):
    """The node's dictionary as the master will use it: its EDS, else (none configured, or
    not there yet: the run checks the file) the generic one."""
    if eds and Path(eds).is_file():
        return _load_od(node_id, eds, default, "eds")
    return default(node_id)


def cycle_frames(c: Cia402Settings) -> list[tuple[str, int]]:
    """(name, data bytes) of every frame of one cycle of the ``[cia402]`` settings ``c``."""
    frames = [("SYNC", 1 if c.sync_counter_overflow else 0)]
    for axis in ("x", "y"):
        drive = c.drives[axis]
        od = _dictionary(drive.eds, drive.node_id, odefs.drive_od)
        for pdo, indices in DRIVE_PDOS.items():
            frames.append((f"{pdo}.{axis}", sum(_size(od, i) for i in indices)))
    s = c.sensor
    if s.mode == "tpdo":
        od = _dictionary(s.eds, s.node_id, odefs.sensor_od)
        frames.append(("TPDO1.sensor", _size(od, s.object_index)))
    else:
        frames.append(("sensor frame", 4))  # INTEGER32 in bytes 0-3
    return frames


def cycle_time_s(frames: list[tuple[str, int]], bitrate: float, stuffed: bool) -> float:
    """Time [s] the frames of one cycle hold a classic bus at ``bitrate`` [bit/s]."""
    return sum(frame_time_s(length, bitrate, stuffed=stuffed) for _, length in frames)

"""PDO and SYNC frames as raw bytes: packers compiled once from canopen's configured PDO maps.

canopen describes the PDOs (object dictionary or EDS, the mapping written by SDO); the cyclic
path only packs and unpacks bytes. A :class:`PdoCodec` is built from one enabled ``PdoMap``
(its COB-ID and mapped variables, each with the ``struct`` format of its data type), so the
realtime loops of the master and of the simulated drives never call canopen per frame.

SYNC (CiA 301): no data, or -- when the synchronous counter overflow value 0x1019 is 2..240 --
one byte counting 1, 2, ..., 0x1019, 1, ... so every node can tell one SYNC from the next.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass

from canopen.objectdictionary import ODVariable

#: CiA 301 limits of 0x1019: 0 no counter, 1 reserved, 2..240 counter overflow value.
SYNC_COUNTER_MIN, SYNC_COUNTER_MAX = 2, 240


@dataclass(frozen=True)
class PdoCodec:
    """One PDO's frame: ``cob_id``, the mapped ``(index, subindex)`` entries, one ``struct``."""

    cob_id: int
    entries: tuple[tuple[int, int], ...]
    layout: struct.Struct

    @classmethod
    def from_map(cls, pdo_map) -> PdoCodec:
        """Compile from a configured canopen ``PdoMap`` (integers of whole bytes only)."""
        formats = []
        for var in pdo_map:
            fmt = ODVariable.STRUCT_TYPES.get(var.od.data_type)
            if fmt is None:
                raise ValueError(f"PDO 0x{pdo_map.cob_id:03X}: object 0x{var.index:04X} has a "
                                 f"data type ({var.od.data_type}) without a byte layout")
            formats.append(fmt.format.lstrip("<"))
        entries = tuple((var.index, var.subindex) for var in pdo_map)
        return cls(pdo_map.cob_id & 0x7FF, entries, struct.Struct("<" + "".join(formats)))

    @property
    def indices(self) -> tuple[int, ...]:
        return tuple(index for index, _ in self.entries)

    def pack(self, *values: int) -> bytes:
        return self.layout.pack(*values)

    def unpack(self, data: bytes) -> tuple:
        """Values of a received frame; a short frame raises ``struct.error``."""
        return self.layout.unpack_from(data)


def sync_payload(counter: int) -> bytes:
    """Data of a SYNC frame: empty without a counter (0), else the counter byte."""
    return bytes((counter,)) if counter else b""


def next_sync_counter(counter: int, overflow: int) -> int:
    """The counter of the next SYNC: 1 .. ``overflow`` and around; 0 when there is none."""
    return counter % overflow + 1 if overflow else 0


def sync_counter_of(data: bytes) -> int:
    """Counter of a received SYNC (0: the SYNC carries none)."""
    return data[0] if data else 0


#: A transport time stamp further than this from the host clock is not on it (some hardware
#: interfaces stamp with their own clock): the time the frame is handled is used instead [s].
STAMP_TRUST_S = 1.0


def host_stamp(timestamp: float) -> float:
    """A frame's bus time on the host clock (``time.time``) [s]: the transport's stamp (the
    kernel's for socketcan, the hub's for the embedded bus, the sender's for python-can's
    virtual bus) where it is on that clock, else now."""
    now = time.time()
    return timestamp if abs(timestamp - now) < STAMP_TRUST_S else now

"""The raw-frame path of the cycle: CAN frames as (identifier, bytes), no ``can.Message``.

A cycle exchanges a few frames per period; building a ``can.Message`` for each costs more CPU
than the codec that fills it. A bus that can hand over frames as bytes implements
:class:`RawFrameBus` (the embedded ``unix_dgram`` bus, a raw ``AF_CAN`` socket); every other
python-can bus (PCAN, Kvaser, virtual, the fault-injecting transport) is reached through
:class:`MessageFrames`, which converts at the edge. A cycle calls :func:`raw_path` once and
then only ``send_raw``/``recv_raw``: one codec, two paths, the same bytes on the wire.

What the raw path does *not* do: python-can's ``can_filters`` are not applied (the cycle
dispatches by identifier itself) and no listener or ``Notifier`` sees the frames (a trace is
written by a passive node of its own, never by the cycle's node).
"""

from __future__ import annotations

from typing import NamedTuple, Protocol, runtime_checkable

import can


class RawFrame(NamedTuple):
    """One received frame: identifier (11 or 29 bit, no flag bits), payload, CAN FD or not,
    29-bit identifier or not, and the receive stamp [s, epoch] as python-can's ``timestamp``."""

    arbitration_id: int
    data: bytes
    is_fd: bool
    is_extended_id: bool
    timestamp: float


@runtime_checkable
class RawFrameBus(Protocol):
    """A bus that sends and receives frames as bytes (see the module docstring)."""

    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        """Put one data frame on the bus (``len(data)`` a valid classic or FD length)."""

    def recv_raw(self, timeout: float | None) -> RawFrame | None:
        """The next data frame of another node (or this node's own, where the bus was opened
        with ``receive_own_messages``), or None after ``timeout`` [s] (None: wait forever)."""


class MessageFrames:
    """:class:`RawFrameBus` over any python-can bus: one ``can.Message`` per frame."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus

    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=bytes(data), is_fd=is_fd,
                                  is_extended_id=is_extended_id, bitrate_switch=bitrate_switch,
                                  check=False))

    def recv_raw(self, timeout: float | None) -> RawFrame | None:
        while True:
            msg = self.bus.recv(timeout)
            if msg is None:
                return None
            if not (msg.is_error_frame or msg.is_remote_frame):
                return RawFrame(msg.arbitration_id, bytes(msg.data), msg.is_fd,
                                msg.is_extended_id, msg.timestamp)
            # error and remote frames carry no cycle data: wait on (timeout restarts; a cycle
            # always passes its own short timeout)


def raw_path(bus: can.BusABC) -> RawFrameBus:
    """The bus itself where it implements the raw path, else :class:`MessageFrames` over it."""
    if isinstance(bus, RawFrameBus):
        return bus
    return MessageFrames(bus)

"""The raw-frame path of the cycle: CAN frames as (identifier, bytes), no ``can.Message``.

A cycle exchanges a few frames per period; building a ``can.Message`` for each costs more CPU
than the codec that fills it. A bus that can hand over frames as bytes implements
:class:`RawFrameBus` (the embedded ``unix_dgram`` bus, a raw ``AF_CAN`` socket); every other
python-can bus (PCAN, Kvaser, virtual, the fault-injecting transport) is reached through
:class:`MessageFrames`, which converts at the edge. A cycle calls :func:`raw_path` once and
then only ``send_raw``/``recv_raw``: one codec, two paths, the same bytes on the wire.

Over SocketCAN (``interface="socketcan"``) the raw path is :class:`SocketcanRawFrames`: the
python-can bus's own ``CAN_RAW`` socket, read and written as ``struct can_frame`` (16 bytes,
classic) / ``struct canfd_frame`` (72 bytes, FD) -- python-can opened and bound it
(``CAN_RAW_FD_FRAMES`` with ``fd=True``, error frames on, ``SO_TIMESTAMPNS`` on); a receive is
``select`` (microsecond timeouts), then ``recvmsg`` with room for the kernel's stamp. The
python-can bus stays usable as such, but a cycle reads through one or the other, not both.

Error and remote frames carry no cycle data: every path passes over them and counts them in its
``skipped_frames`` (:func:`skipped_frames`), so a receiver can still report them.

What the raw path does *not* do: python-can's ``can_filters`` are not applied (the cycle
dispatches by identifier itself) and no listener or ``Notifier`` sees the frames (a trace is
written by a passive node of its own, never by the cycle's node).
"""

from __future__ import annotations

import select
import socket
import struct
import time
from typing import NamedTuple, Protocol, runtime_checkable

import can

try:  # python-can's socketcan module imports only where Python has AF_CAN (Linux)
    from can.interfaces.socketcan import SocketcanBus
except ImportError:  # pragma: no cover
    SocketcanBus = None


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
        #: Error and remote frames received and passed over.
        self.skipped_frames = 0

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
            self.skipped_frames += 1
            # error and remote frames carry no cycle data: wait on (timeout restarts; a cycle
            # always passes its own short timeout)


# -- SocketCAN ---------------------------------------------------------------------------------
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
CANFD_BRS, CANFD_FDF = 0x01, 0x04
#: ``struct can_frame`` (16 bytes, CAN_MTU) and ``struct canfd_frame`` (72 bytes, CANFD_MTU).
CAN_FRAME = struct.Struct("=IBBBB8s")
CANFD_FRAME = struct.Struct("=IBBBB64s")
#: ``struct timespec`` of SO_TIMESTAMPNS (two longs).
TIMESPEC = struct.Struct("@ll")
#: ``CMSG_SPACE(sizeof(struct timespec))``: room for the one control message asked for.
ANCILLARY_BYTES = socket.CMSG_SPACE(TIMESPEC.size)
SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


def pack_can_frame(arbitration_id: int, data: bytes, is_fd: bool, is_extended_id: bool,
                   bitrate_switch: bool) -> bytes:
    """The bytes the kernel takes for one data frame (CAN_MTU classic, CANFD_MTU FD), byte for
    byte what python-can's socketcan ``send`` writes for the same frame (it puts the length in
    the last header byte too: ``len8_dlc``, meaningful to the kernel only for 9..15)."""
    can_id = (arbitration_id & CAN_EFF_MASK) | CAN_EFF_FLAG if is_extended_id else arbitration_id
    flags = (CANFD_FDF if is_fd else 0) | (CANFD_BRS if bitrate_switch else 0)
    return (CANFD_FRAME if is_fd else CAN_FRAME).pack(can_id, len(data), flags, 0, len(data), data)


def unpack_can_frame(frame: bytes, stamp: float) -> RawFrame | None:
    """The data frame in ``frame`` (16 or 72 bytes), or None for an error or remote frame."""
    can_id, length, flags, _r0, _r1, payload = (CANFD_FRAME if len(frame) == CANFD_FRAME.size
                                                 else CAN_FRAME).unpack(frame)
    if can_id & (CAN_RTR_FLAG | CAN_ERR_FLAG):
        return None
    extended = bool(can_id & CAN_EFF_FLAG)
    return RawFrame(can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK), payload[:length],
                    len(frame) == CANFD_FRAME.size, extended, stamp)


def kernel_stamp(ancillary: list) -> float:
    """The SO_TIMESTAMPNS stamp of one ``recvmsg`` [s, epoch]; the time of reading if the
    kernel gave none."""
    for level, kind, data in ancillary:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= TIMESPEC.size:
            seconds, nanoseconds = TIMESPEC.unpack_from(data)
            return seconds + nanoseconds * 1e-9
    return time.time()


class SocketcanRawFrames:
    """:class:`RawFrameBus` over the socket of ``bus`` (python-can's
    ``SocketcanBus``, or anything with a bound ``CAN_RAW`` ``socket`` attribute)."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.socket: socket.socket = bus.socket
        #: Error and remote frames received and passed over.
        self.skipped_frames = 0

    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        frame = pack_can_frame(arbitration_id, data if type(data) is bytes else bytes(data),
                               is_fd, is_extended_id, bitrate_switch)
        try:
            self.socket.send(frame)
        except OSError as exc:
            raise can.CanOperationError(f"socketcan {self.bus.channel_info}: send failed: {exc}",
                                        exc.errno) from exc

    def recv_raw(self, timeout: float | None) -> RawFrame | None:
        deadline = None if timeout is None else time.monotonic() + timeout
        wait = timeout
        while True:
            try:
                if not select.select([self.socket], [], [], wait)[0]:
                    return None
                frame, ancillary, _flags, _addr = self.socket.recvmsg(CANFD_FRAME.size,
                                                                      ANCILLARY_BYTES)
            except (OSError, ValueError) as exc:  # ValueError: select() on a closed socket
                raise can.CanOperationError(f"socketcan {self.bus.channel_info}: receive "
                                            f"failed: {exc}", getattr(exc, "errno", None)) from exc
            got = unpack_can_frame(frame, kernel_stamp(ancillary))
            if got is not None:
                return got
            self.skipped_frames += 1
            if deadline is not None:
                wait = max(0.0, deadline - time.monotonic())

    def fileno(self) -> int:
        return self.socket.fileno()


def raw_path(bus: can.BusABC) -> RawFrameBus:
    """The bus itself where it implements the raw path; python-can's socketcan bus through
    :class:`SocketcanRawFrames`; else :class:`MessageFrames` over it."""
    if isinstance(bus, RawFrameBus):
        return bus
    if SocketcanBus is not None and isinstance(bus, SocketcanBus):
        return SocketcanRawFrames(bus)
    return MessageFrames(bus)


#: Frames one ``send_raw_frames`` call takes at most: the unix bus's ``MAX_BATCH_FRAMES`` (it
#: imports this module, so it cannot be imported here; a contract test holds the two equal).
BATCH_FRAMES = 8


def send_frames(path: RawFrameBus, frames) -> None:
    """Data frames ``(arbitration_id, data, is_fd, bitrate_switch)`` (11-bit identifiers) in
    order: in one go where ``path`` can (``send_raw_frames``: the unix bus puts them into one
    datagram per peer; more than :data:`BATCH_FRAMES` go in as many datagrams as it takes),
    else one :meth:`~RawFrameBus.send_raw` each."""
    send_all = getattr(path, "send_raw_frames", None)
    if send_all is not None and len(frames) > 1:
        for first in range(0, len(frames), BATCH_FRAMES):
            send_all(frames[first:first + BATCH_FRAMES])
        return
    for arbitration_id, data, is_fd, bitrate_switch in frames:
        path.send_raw(arbitration_id, data, is_fd=is_fd, is_extended_id=False,
                      bitrate_switch=bitrate_switch)


def recv_frames(path: RawFrameBus, timeout: float | None) -> list[RawFrame] | None:
    """The frames of the next datagram in order where ``path`` can hand them over in one go
    (``recv_raw_batch``: the unix bus; the list may be empty when it held none for this node),
    else the next frame as a list of one; None after ``timeout`` [s]."""
    batch = getattr(path, "recv_raw_batch", None)
    if batch is not None:
        return batch(timeout)
    frame = path.recv_raw(timeout)
    return None if frame is None else [frame]


class FrameReader:
    """The frames of ``path`` one at a time, each datagram's taken in one receive where the
    path can (:func:`recv_frames`: the unix bus); the frames of a datagram not handed over yet
    wait here (a PDU's frames, the drives' answer to a SYNC)."""

    def __init__(self, path: RawFrameBus) -> None:
        self.path = path
        self._inbox: list[RawFrame] = []  # last first

    def next(self, timeout: float | None) -> RawFrame | None:
        """The next frame within ``timeout`` [s], or None (also for a datagram that held no
        frame for this node: the caller's wait loop asks again)."""
        inbox = self._inbox
        if not inbox:
            frames = recv_frames(self.path, timeout)
            if not frames:
                return None
            inbox.extend(reversed(frames))
        return inbox.pop()


def skipped_frames(path: RawFrameBus) -> int:
    """Error and remote frames ``path`` passed over (0 where it does not count them)."""
    return getattr(path, "skipped_frames", 0)

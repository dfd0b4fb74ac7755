"""The embedded CAN bus without a hub: a python-can interface over AF_UNIX datagram sockets.

``can.Bus(interface="unix_dgram", channel=DIR)`` (registered through the ``can.interface`` entry
point, so any python-can program -- canopen's ``Network`` included -- can join) makes this
process one *node* of the bus whose channel is the directory DIR:

- DIR is created 0700 if absent and refused if anybody but its owner may enter it: a path socket
  in it is reachable by its owner only (an abstract-namespace socket would be reachable by every
  local process);
- each node binds one ``SOCK_DGRAM`` socket ``DIR/<pid>-<node id, 8 hex digits>.node`` and sends
  every frame to every other node -- first to the silent ones (a trace, a monitor: nodes it has
  never received a frame from), then to those it has heard from (its cycle partners): a partner
  that answers at once cannot overtake the frame it answers at a listener, so a listener sees
  the frames in the order a CAN bus would give them (the partner's wait for the listener's
  wake-up is the price) --, one datagram each (:data:`DATAGRAM`): a Linux ``struct canfd_frame`` (72
  bytes, ``can_id`` with ``CAN_EFF_FLAG``/``CAN_RTR_FLAG``/``CAN_ERR_FLAG`` as SocketCAN encodes
  them, ``len``, ``flags`` ``CANFD_BRS``/``CANFD_ESI``/``CANFD_FDF``, classic frames in the same
  layout without ``CANFD_FDF``) followed by the sender's stamp (epoch seconds, as SocketCAN's
  software stamps), its node id and its frame sequence number; a node may also put several
  frames, in order, into one datagram (:data:`MAX_BATCH_FRAMES` datagrams back to back,
  :meth:`UnixDatagramBus.send_raw_frames`: one send per peer for a PDU of two classic frames),
  which every receiver takes apart and hands over one frame at a time, as if sent apart;
- joining without a race: a node binds its socket *first*, then bumps the bus's generation
  counter (8 bytes of ``DIR/.generation``, shared by ``mmap``); a sender compares the counter
  with the one it last saw before every frame (a memory read, no system call) and rescans DIR
  when it moved. A frame sent after a node's constructor returned therefore reaches that node;
- a peer's receive queue is short: Linux bounds it at ``net.unix.max_dgram_qlen`` datagrams
  (10 by default; SO_RCVBUF does not apply to AF_UNIX datagrams, and only root may raise it). A
  sender waits at most ``send_timeout`` [s] for a full peer (default 0: never -- a realtime
  cycle must not wait for a slow listener; lockstep runs give it time, so that the trace keeps
  every frame); then that peer misses the frame, counted in
  :attr:`UnixDatagramBus.tx_dropped`, and is sent to without waiting until it takes a frame
  again. A receiver counts the frames it missed from the gaps in each sender's sequence
  (:attr:`UnixDatagramBus.rx_lost`); a node numbers and sends each frame under one lock, so
  that the frames of its threads (canopen's heartbeat tasks beside a cyclic loop) reach every
  peer in the order of their numbers -- else a frame that overtook another would count as a gap;
- a peer that died (its socket refuses, ``ECONNREFUSED``, or its file is gone, ``ENOENT``) is
  removed and its stale file unlinked; a node that shuts down unlinks its own and bumps the
  counter;
- with a *wire node* (``DIR/wire.node``, :mod:`bridge.can.unix_wire`, ``bus.emulate_timing``)
  every node sends to the wire only, which holds each frame for its bit time, arbitrates by
  identifier and forwards it to every node, the sender too (a node drops its own frames unless
  it asked for ``receive_own_messages``), stamped when the frame left the wire.

Filtering (``can_filters``) is python-can's, in :class:`can.BusABC`.
"""

from __future__ import annotations

import fcntl
import mmap
import os
import secrets
import select
import socket
import stat
import struct
import threading
import time
from collections import Counter
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import can

from bridge.can.raw_frames import RawFrame

#: python-can interface name (pyproject.toml ``[project.entry-points."can.interface"]``).
INTERFACE = "unix_dgram"
CAN_EFF_FLAG, CAN_RTR_FLAG, CAN_ERR_FLAG = 0x80000000, 0x40000000, 0x20000000
CAN_EFF_MASK, CAN_SFF_MASK = 0x1FFFFFFF, 0x7FF
CANFD_BRS, CANFD_ESI, CANFD_FDF = 0x01, 0x02, 0x04
#: ``struct canfd_frame`` (72 bytes), then the sender's stamp [s], node id and sequence number.
CANFD_FRAME = struct.Struct("=IBBBB64s")
TRAILER = struct.Struct("=dII")
DATAGRAM = struct.Struct("=IBBBB64sdII")
NODE_SUFFIX = ".node"
#: File name of the wire node (``bus.emulate_timing``): when present, nodes send to it only.
WIRE_NODE = "wire" + NODE_SUFFIX
GENERATION_FILE = ".generation"
_GENERATION = struct.Struct("=Q")
#: Frames one datagram may carry (send_raw_frames); a receiver takes them one by one.
MAX_BATCH_FRAMES = 8
#: One receive's buffer: a full batch and one byte more (a longer datagram is refused).
RECV_BYTES = MAX_BATCH_FRAMES * DATAGRAM.size + 1
#: Send buffer of a node [bytes]: the frames it has queued at its peers are charged to it.
SEND_BUFFER_BYTES = 1 << 20



def frames_of_datagram(data: bytes) -> list[bytes] | None:
    """The frames (:data:`DATAGRAM` each) of one received datagram, in order: one, or up to
    :data:`MAX_BATCH_FRAMES` of :meth:`UnixDatagramBus.send_raw_frames`; None if it is no bus
    node's (a size that is no whole number of frames, or too many)."""
    size = DATAGRAM.size
    n, rest = divmod(len(data), size)
    if rest or not 0 < n <= MAX_BATCH_FRAMES:
        return None
    return [data] if n == 1 else [data[i * size:(i + 1) * size] for i in range(n)]

def _sender_socket(send_timeout: float) -> socket.socket:
    """The unbound socket a node sends from (its frames name their sender themselves)."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, SEND_BUFFER_BYTES)
    if send_timeout > 0:
        seconds = int(send_timeout)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDTIMEO,
                        struct.pack("ll", seconds, int((send_timeout - seconds) * 1e6)))
    return sock


class BusDirectoryError(can.CanInitializationError):
    """The bus directory cannot be used (not a directory, not ours, reachable by others)."""


def prepare_directory(channel: str | os.PathLike) -> Path:
    """The bus directory ``channel``, created 0700 if absent; refused (BusDirectoryError) if it
    is not a directory of this user that only this user may enter."""
    directory = Path(channel)
    if not str(channel):
        raise BusDirectoryError("unix_dgram bus: channel is empty (a directory is needed)")
    try:
        directory.mkdir(mode=0o700)
    except FileExistsError:
        pass
    except OSError as exc:
        raise BusDirectoryError(f"unix_dgram bus {directory}: cannot create it: {exc}") from exc
    info = directory.lstat()
    if not stat.S_ISDIR(info.st_mode):
        raise BusDirectoryError(f"unix_dgram bus {directory}: not a directory")
    if info.st_uid != os.getuid() or info.st_mode & 0o077:
        raise BusDirectoryError(
            f"unix_dgram bus {directory}: mode {stat.filemode(info.st_mode)} owner uid "
            f"{info.st_uid}: the bus directory must be this user's (uid {os.getuid()}) and 0700 "
            "(any other local user could reach its nodes)")
    return directory


class Generation:
    """The bus's join/leave counter: 8 bytes of ``DIR/.generation`` mapped into every node."""

    def __init__(self, dir_fd: int) -> None:
        fd = os.open(GENERATION_FILE, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600, dir_fd=dir_fd)
        try:
            with _locked(fd):
                if os.fstat(fd).st_size < _GENERATION.size:
                    os.ftruncate(fd, _GENERATION.size)
            self._map = mmap.mmap(fd, _GENERATION.size)
        finally:
            os.close(fd)
        self._fd_dir = dir_fd

    def value(self) -> int:
        return _GENERATION.unpack_from(self._map)[0]

    def bump(self) -> None:
        """Tell every sender to rescan (increments under a lock: joins may race)."""
        fd = os.open(GENERATION_FILE, os.O_RDWR | os.O_CLOEXEC, dir_fd=self._fd_dir)
        try:
            with _locked(fd):
                _GENERATION.pack_into(self._map, 0, self.value() + 1)
        finally:
            os.close(fd)

    def close(self) -> None:
        self._map.close()


@contextmanager
def _locked(fd: int) -> Iterator[None]:
    fcntl.flock(fd, fcntl.LOCK_EX)
    try:
        yield
    finally:
        fcntl.flock(fd, fcntl.LOCK_UN)


# -- frames ----------------------------------------------------------------------------------
def pack_frame(msg: can.Message) -> bytes:
    """``struct canfd_frame`` of a python-can message (SocketCAN's encoding of the flags)."""
    can_id = msg.arbitration_id
    if msg.is_extended_id:
        can_id = (can_id & CAN_EFF_MASK) | CAN_EFF_FLAG
    if msg.is_remote_frame:
        can_id |= CAN_RTR_FLAG
    if msg.is_error_frame:
        can_id |= CAN_ERR_FLAG
    flags = CANFD_FDF if msg.is_fd else 0
    if msg.bitrate_switch:
        flags |= CANFD_BRS
    if msg.error_state_indicator:
        flags |= CANFD_ESI
    length = msg.dlc if msg.is_remote_frame else len(msg.data)
    return CANFD_FRAME.pack(can_id, length, flags, 0, 0, bytes(msg.data))


def unpack_datagram(data: bytes) -> tuple[can.Message, int, int]:
    """(message, sender node id, sequence number) of one bus datagram."""
    can_id, length, flags, _res0, _res1, payload, stamp, origin, seq = DATAGRAM.unpack(data)
    extended, remote = bool(can_id & CAN_EFF_FLAG), bool(can_id & CAN_RTR_FLAG)
    msg = can.Message(
        timestamp=stamp, arbitration_id=can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK),
        is_extended_id=extended, is_remote_frame=remote, is_error_frame=bool(can_id & CAN_ERR_FLAG),
        is_fd=bool(flags & CANFD_FDF), bitrate_switch=bool(flags & CANFD_BRS),
        error_state_indicator=bool(flags & CANFD_ESI),
        dlc=length, data=b"" if remote else payload[:length],
        check=False)
    return msg, origin, seq


def frame_fields(data: bytes) -> tuple[int, int, int]:
    """(can_id with flags, len, flags) of a datagram, for the wire node (no Message built)."""
    can_id, length, flags = struct.unpack_from("=IBB", data)
    return can_id, length, flags


# -- the bus ---------------------------------------------------------------------------------
class UnixDatagramBus(can.BusABC):
    """One node of the AF_UNIX datagram bus in directory ``channel`` (see the module docstring).

    Parameters
    ----------
    channel : the bus directory (created 0700 if absent)
    can_filters : python-can filters (applied by :class:`can.BusABC`)
    receive_own_messages : also receive this node's own frames
    fd : report the CAN FD protocol (frames of both kinds pass either way)
    node_name : file name of this node's socket (default ``<pid>-<node id in hex>.node``;
        :data:`WIRE_NODE` for the wire)
    send_timeout : longest wait for a peer whose receive queue is full [s] (0: none)
    """

    def __init__(self, channel: str, can_filters=None, receive_own_messages: bool = False,
                 fd: bool = True, node_name: str | None = None, send_timeout: float = 0.0,
                 **kwargs) -> None:
        directory = prepare_directory(channel)
        self.directory = self.channel = str(directory.resolve())
        self.receive_own_messages = receive_own_messages
        self.node_id = secrets.randbits(32)
        self.name = node_name or f"{os.getpid()}-{self.node_id:08x}{NODE_SUFFIX}"
        self.is_wire = self.name == WIRE_NODE
        self._dir_fd = os.open(self.directory, os.O_PATH | os.O_DIRECTORY | os.O_CLOEXEC)
        self._prefix = f"/proc/self/fd/{self._dir_fd}/"  # short socket paths in any directory
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.setblocking(False)  # waits are select()'s (recv_datagram)
        #: (name, socket connected to it) per target, blocking with SO_SNDTIMEO (the kernel
        #: waits); made per rescan (:meth:`_address_targets`): no path lookup per frame
        self._peers: list[tuple[str, socket.socket]] = []
        self.send_timeout = send_timeout
        self._lagging: set[str] = set()  # peers that made this node wait in vain
        try:
            self._sock.bind(self._prefix + self.name)  # bound first: then announced
        except OSError as exc:
            self._close_fds()
            raise can.CanInitializationError(f"unix_dgram bus {self.directory}: cannot bind "
                                             f"{self.name}: {exc}") from exc
        self._generation = Generation(self._dir_fd)
        self._generation.bump()
        self._seen_generation = -1
        self._targets: list[str] = []
        self._addresses: list[tuple[str, bytes]] = []  # (name, socket path), made per rescan
        self._seq = 0
        self._send_lock = threading.Lock()  # a frame's number and its sends: one step (module text)
        self._last_seq: dict[int, int] = {}
        self._batched: list[bytes] = []  # frames of a received batch not handed over yet
        self._rx = bytearray(RECV_BYTES)  # recv_raw_batch reads into this
        #: Frames a full peer queue refused, by peer file name.
        self.tx_dropped: Counter[str] = Counter()
        #: Frames this node missed, by sender node id (gaps in its sequence numbers).
        self.rx_lost: Counter[int] = Counter()
        #: Error and remote frames :meth:`recv_raw` passed over (they carry no cycle data).
        self.skipped_frames = 0
        self.channel_info = f"unix_dgram {self.directory}"
        self._can_protocol = can.CanProtocol.CAN_FD if fd else can.CanProtocol.CAN_20
        super().__init__(channel, can_filters, **kwargs)

    # -- sending -----------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus: one datagram to every other node (or to the wire node);
        never blocks (``timeout`` is accepted and unused: a full peer misses the frame)."""
        frame = pack_frame(msg)
        with self._send_lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            self.send_datagram(frame + TRAILER.pack(time.time(), self.node_id, self._seq))

    def send_datagram(self, data: bytes) -> None:
        """Send one ready datagram to the current targets (the wire node's: every other node)."""
        generation = self._generation.value()
        if generation != self._seen_generation:
            self._rescan(generation)
        dead = None
        for name, peer in self._peers:
            wait = self.send_timeout and name not in self._lagging
            try:
                peer.send(data, 0 if wait else socket.MSG_DONTWAIT)
                self._lagging.discard(name)
            except BlockingIOError:  # its queue stayed full (send_timeout) or was full
                self.tx_dropped[name] += 1
                if self.send_timeout:
                    self._lagging.add(name)
            except (ConnectionRefusedError, FileNotFoundError):
                dead = [*(dead or ()), name]  # removed after the loop: the others get it too
        for name in dead or ():
            self._remove_dead(name)

    def _rescan(self, generation: int) -> None:
        self._seen_generation = generation
        names = sorted(n for n in os.listdir(self.directory) if n.endswith(NODE_SUFFIX))
        if WIRE_NODE in names and not self.is_wire:
            self._targets = [WIRE_NODE]
        elif self.is_wire:
            self._targets = [n for n in names if n != WIRE_NODE]
        else:
            self._targets = [n for n in names if n != self.name or self.receive_own_messages]
        self._address_targets()

    def _address_targets(self) -> None:
        """The socket path of every target, encoded once (not per frame), the silent nodes
        first, then the nodes heard from (the module text), each group in name order; and a
        sending socket connected to each: ``sendto`` resolves the path (through /proc/self/fd)
        on every frame, a connected ``send`` does not (about 5 us of CPU less per frame and peer
        here). A target that refuses the connection (died, its file gone) is removed as dead."""
        heard = self._last_seq
        order = sorted(self._targets, key=lambda n: _node_id_of(n) in heard)
        self._addresses = [(n, os.fsencode(self._prefix + n)) for n in order]
        kept = dict(self._peers)
        self._peers, dead = [], []
        for name, address in self._addresses:
            peer = kept.pop(name, None)
            if peer is None:
                peer = _sender_socket(self.send_timeout)
                try:
                    peer.connect(address)
                except (ConnectionRefusedError, FileNotFoundError):
                    peer.close()
                    dead.append(name)
                    continue
            self._peers.append((name, peer))
        for peer in kept.values():  # targets that left
            peer.close()
        for name in dead:
            self._remove_dead(name)

    def _remove_dead(self, name: str) -> None:
        """A peer that refused (died without unlinking) or vanished: no more frames to it."""
        self._targets.remove(name)
        self._address_targets()
        try:
            os.unlink(name, dir_fd=self._dir_fd)
        except FileNotFoundError:
            pass

    # -- receiving ---------------------------------------------------------------------------
    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            data = self.recv_datagram(None if deadline is None
                                      else max(0.0, deadline - time.monotonic()))
            if data is None:
                return None, False
            msg = self.message_of(data)
            if msg is not None:
                return msg, False

    def message_of(self, data: bytes) -> can.Message | None:
        """The message of a datagram :meth:`recv_datagram` returned, its sequence gap counted
        (:attr:`rx_lost`); None for this node's own frame (unless ``receive_own_messages``).
        A reader that drains the socket in one thread and decodes in another calls this in
        order (bridge/can/drain.py)."""
        msg, origin, seq = unpack_datagram(data)
        self._count_gap(origin, seq)
        if origin != self.node_id or self.receive_own_messages:
            msg.channel = self.channel
            return msg
        return None

    # -- the raw-frame path (bridge/can/raw_frames.py): no can.Message --------------------------
    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        """One data frame as :meth:`send` puts it on the bus, packed straight from its bytes
        (the datagram is byte for byte the one :meth:`send` makes of the same frame)."""
        can_id = (arbitration_id & CAN_EFF_MASK) | CAN_EFF_FLAG if is_extended_id \
            else arbitration_id
        with self._send_lock:
            self.send_datagram(self._raw_datagram(can_id, data, is_fd, bitrate_switch, time.time()))

    def _raw_datagram(self, can_id: int, data: bytes | bytearray | memoryview, is_fd: bool,
                      bitrate_switch: bool, stamp: float) -> bytes:
        """One data frame's datagram, with this node's next sequence number (the caller
        holds ``_send_lock`` until it is sent)."""
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        flags = (CANFD_FDF if is_fd else 0) | (CANFD_BRS if bitrate_switch else 0)
        payload = data if type(data) is bytes else bytes(data)  # struct's "s" takes bytes only
        return DATAGRAM.pack(can_id, len(payload), flags, 0, 0, payload, stamp, self.node_id,
                             self._seq)

    def send_raw_frames(self, frames: Sequence[tuple[int, bytes, bool, bool]]) -> None:
        """Data frames ``(arbitration_id, data, is_fd, bitrate_switch)`` (11-bit identifiers),
        in order, as one datagram per peer (at most :data:`MAX_BATCH_FRAMES`): each frame
        byte for byte the datagram :meth:`send_raw` makes of it, with its own sequence number;
        one stamp for all (they leave together). A realtime sender of a two-frame PDU pays one
        send -- one wake-up of each peer -- instead of two."""
        if not 0 < len(frames) <= MAX_BATCH_FRAMES:
            raise ValueError(f"unix_dgram bus: {len(frames)} frames in one datagram "
                             f"(1..{MAX_BATCH_FRAMES} allowed)")
        stamp = time.time()
        with self._send_lock:
            self.send_datagram(b"".join(self._raw_datagram(arbitration_id, data, is_fd, brs, stamp)
                                        for arbitration_id, data, is_fd, brs in frames))

    def recv_raw(self, timeout: float | None) -> RawFrame | None:
        """The next data frame of another node (own frames only with ``receive_own_messages``)
        as :class:`~bridge.can.raw_frames.RawFrame`, or None after ``timeout`` [s]. Sequence
        gaps are counted as :meth:`recv` counts them; error and remote frames carry no cycle
        data: counted in :attr:`skipped_frames` and passed over. No ``can_filters``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        wait = timeout
        while True:
            data = self.recv_datagram(wait)
            if data is None:
                return None
            frame = self._raw_frame(DATAGRAM.unpack(data))
            if frame is not None:
                return frame
            if deadline is not None:
                wait = max(0.0, deadline - time.monotonic())

    def _raw_frame(self, fields: tuple) -> RawFrame | None:
        """The frame of one datagram's unpacked :data:`DATAGRAM` fields, its sequence gap
        counted; None for an error or remote frame (counted in :attr:`skipped_frames`) and
        for this node's own frame (unless ``receive_own_messages``)."""
        can_id, length, flags, _r0, _r1, payload, stamp, origin, seq = fields
        self._count_gap(origin, seq)
        if origin != self.node_id or self.receive_own_messages:
            if not can_id & (CAN_RTR_FLAG | CAN_ERR_FLAG):
                extended = bool(can_id & CAN_EFF_FLAG)
                return RawFrame(can_id & (CAN_EFF_MASK if extended else CAN_SFF_MASK),
                                payload[:length], bool(flags & CANFD_FDF), extended, stamp)
            self.skipped_frames += 1
        return None

    def recv_raw_batch(self, timeout: float | None) -> list[RawFrame] | None:
        """The data frames of the next datagram, in order (one, or a batch of
        :meth:`send_raw_frames`), counted and passed over as :meth:`recv_raw` counts and
        passes them one by one (so the list may be empty), or None after ``timeout`` [s].

        For a cycle that takes a PDU of two frames in one go: one call, and it waits in
        select() first (a cycle's first receive is nearly always a wait: no failed
        non-blocking recv and its exception) and reads into one buffer, unpacked in place."""
        if self._batched:  # frames of a datagram recv_raw began to hand over
            pending, self._batched = self._batched[::-1], []
            return [f for f in (self._raw_frame(DATAGRAM.unpack(d)) for d in pending) if f]
        try:
            if timeout != 0 and not select.select([self._sock], [], [], timeout)[0]:
                return None
            size = self._sock.recv_into(self._rx)
        except BlockingIOError:
            return None
        except (OSError, ValueError) as exc:  # ValueError: select() on a closed socket
            self._receive_failed(exc)
            return None
        n, rest = divmod(size, DATAGRAM.size)
        if rest or not 0 < n <= MAX_BATCH_FRAMES:
            raise self._foreign(size)
        frames = [self._raw_frame(DATAGRAM.unpack_from(self._rx, i * DATAGRAM.size))
                  for i in range(n)]
        return [f for f in frames if f is not None]

    # -- a compiled cycle's access (bridge/protocols/smc_dbc/cycle_kernel.py) ------------------
    def raw_frames_in(self, buffer, size: int) -> list[RawFrame]:
        """The data frames of a datagram of ``size`` bytes a caller received into ``buffer``
        from this node's socket (a dup of :meth:`fileno`), counted and passed over exactly as
        :meth:`recv_raw_batch` does with the datagrams it receives itself."""
        n, rest = divmod(size, DATAGRAM.size)
        if rest or not 0 < n <= MAX_BATCH_FRAMES:
            raise self._foreign(size)
        frames = [self._raw_frame(DATAGRAM.unpack_from(buffer, i * DATAGRAM.size)) for i in range(n)]
        return [f for f in frames if f is not None]

    def last_sequence(self, origin: int) -> int | None:
        """The last sequence number received from node ``origin`` (None: never heard)."""
        return self._last_seq.get(origin)

    def resume_sequence(self, origin: int, seq: int) -> None:
        """Frames of ``origin`` up to ``seq`` were taken by the caller, in sequence."""
        self._last_seq[origin] = seq

    def send_frame_datagram(self, datagram) -> None:
        """Send one data frame's :data:`DATAGRAM` whose ``struct canfd_frame`` a caller wrote
        (its first 72 bytes); the trailer -- stamp, node id, next sequence number -- is
        written here, into ``datagram`` (a writable buffer of DATAGRAM.size bytes)."""
        with self._send_lock:
            self._seq = (self._seq + 1) & 0xFFFFFFFF
            TRAILER.pack_into(datagram, CANFD_FRAME.size, time.time(), self.node_id, self._seq)
            self.send_datagram(datagram)

    def _receive_failed(self, exc: OSError | ValueError) -> None:
        """A receive that failed: nothing to hand over on a bus shut down meanwhile (another
        thread closed it), else the bus's error."""
        if not self._is_shutdown:
            raise can.CanOperationError(f"unix_dgram bus {self.directory}: {exc}",
                                        getattr(exc, "errno", None)) from exc

    def recv_datagram(self, timeout: float | None) -> bytes | None:
        """The next raw datagram, or None after ``timeout`` [s]. Waits in select(), whose
        timeout has microseconds: a socket timeout waits in poll(), rounded up to whole
        milliseconds -- a realtime cycle waiting for 0.3 ms would sleep 1 ms. A datagram of
        several frames (:meth:`send_raw_frames`) is handed over one frame per call."""
        if self._batched:
            return self._batched.pop()
        try:
            try:
                data = self._sock.recv(RECV_BYTES)  # non-blocking: often it is there
            except BlockingIOError:
                if timeout == 0 or not select.select([self._sock], [], [], timeout)[0]:
                    return None
                data = self._sock.recv(RECV_BYTES)
        except BlockingIOError:
            return None
        except (OSError, ValueError) as exc:  # ValueError: select() on a closed socket
            self._receive_failed(exc)
            return None
        if len(data) != DATAGRAM.size:
            return self._unbatch(data)
        return data

    def _unbatch(self, data: bytes) -> bytes:
        """The first frame of a datagram of several; the others wait in ``_batched``."""
        frames = frames_of_datagram(data)
        if frames is None:
            raise self._foreign(len(data))
        self._batched = frames[:0:-1]
        return frames[0]

    def _foreign(self, size: int) -> can.CanOperationError:
        """The error of a received datagram of ``size`` bytes that no bus node sent."""
        return can.CanOperationError(
            f"unix_dgram bus {self.directory}: a datagram of {size} bytes (not 1 to "
            f"{MAX_BATCH_FRAMES} frames of {DATAGRAM.size}): not a bus node")

    def _count_gap(self, origin: int, seq: int) -> None:
        last = self._last_seq.get(origin)
        self._last_seq[origin] = seq
        if last is not None:
            gap = (seq - last - 1) & 0xFFFFFFFF
            if 0 < gap < 0x80000000:
                self.rx_lost[origin] += gap
        elif origin != self.node_id:
            self._address_targets()  # a node first heard from: sent to after the silent ones

    def fileno(self) -> int:
        return self._sock.fileno()

    # -- leaving -----------------------------------------------------------------------------
    def shutdown(self) -> None:
        """Leave the bus: the socket file is removed and every sender told to rescan."""
        if self._is_shutdown:
            return
        super().shutdown()
        try:
            os.unlink(self.name, dir_fd=self._dir_fd)
            self._generation.bump()
        except FileNotFoundError:  # removed as dead by a peer, or the directory is gone
            pass
        self._generation.close()
        self._close_fds()

    def _close_fds(self) -> None:
        self._sock.close()
        for _name, peer in self._peers:
            peer.close()
        self._peers = []
        os.close(self._dir_fd)

    def stats(self) -> dict:
        """What this node lost: frames peers refused (full queue) and frames it missed."""
        return {"tx_dropped": sum(self.tx_dropped.values()),
                "rx_lost": sum(self.rx_lost.values())}


def _node_id_of(name: str) -> int | None:
    """The node id in a default socket file name (``<pid>-<id hex>.node``), else None."""
    try:
        return int(name.removesuffix(NODE_SUFFIX).rpartition("-")[2], 16)
    except ValueError:
        return None


def node_names(directory: str | os.PathLike) -> list[str]:
    """Socket files of the bus in ``directory`` (the nodes that joined and have not left)."""
    return sorted(n for n in os.listdir(directory) if n.endswith(NODE_SUFFIX))

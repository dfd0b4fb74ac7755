"""A passive node's receive path: a relay process drains the bus into a bounded buffer.

A node of the unix bus (:mod:`bridge.can.unix_bus`) has a receive queue of
``net.unix.max_dgram_qlen`` = 10 datagrams, about 3 ms of a 1 kHz smc-dbc bus (3 frames a
cycle), and in realtime no sender waits for it. A listener that reads in the thread that does
its work -- the trace writer compressing a 128 KiB BLF container, the monitor decoding and
serving its page -- misses frames whenever that work, or a stall of its process, takes
longer. A reader *thread* does not cure it: it needs the GIL, and another thread of the
process that is preempted while it holds the GIL stalls the reader as long as that thread
waits for a core (measured on the loaded 2-core machine: a monitor with a SCHED_FIFO reader
thread still lost thousands of frames in 15 s). So :class:`DrainedBus` hands the node's socket
to a relay, ``python -m bridge.can.drain``: one single-threaded process (SCHED_FIFO at the
loops' priority in realtime) that only moves datagrams from the socket into a deque of at most
``max_frames`` and from there into a pipe to its parent, whenever the parent reads. A full
deque drops the newest frame, counted (``buffer_dropped``); every loss shows in the parent as
a gap in its sender's sequence numbers (the bus's ``rx_lost``): :meth:`DrainedBus.stats`.

The parent reads through the ordinary python-can ``recv`` (a :class:`can.Notifier` takes it as
any bus); :meth:`DrainedBus.finish` makes the relay deliver what it holds and the socket still
has, then end its pipe, so that a trace closed after it has every frame the node received.
Other buses pass through unchanged: the hub buffers 4 MiB per client, SocketCAN its socket's
receive buffer.
"""

from __future__ import annotations

import argparse
import fcntl
import itertools
import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from pathlib import Path

import can

from bridge.can.unix_bus import DATAGRAM, RECV_BYTES, frames_of_datagram
from bridge.core.cycle_engine import set_realtime_priority

#: Frames a passive node buffers when its config says nothing (about 33 s of a 1 kHz smc-dbc
#: bus; about 120 bytes each in the relay's memory: some 12 MB when full).
DEFAULT_BUFFER_FRAMES = 100_000
#: The relay's longest wait [s]: it looks at its stop flag this often.
POLL_S = 0.05
#: Datagrams per write to the pipe: at most PIPE_BUF (4096) bytes, so a write is whole or not.
RECORDS_PER_WRITE = 4096 // DATAGRAM.size
#: Pipe capacity asked for [bytes] (Linux's default limit for a user: 1 MiB).
PIPE_BYTES = 1 << 20
#: The relay must be reading within this time [s] (an interpreter start on a loaded machine).
START_TIMEOUT_S = 60.0
#: :meth:`DrainedBus.finish` waits this long for the relay's last frames [s].
FINISH_TIMEOUT_S = 30.0
#: The socket's receive queue [datagrams] where /proc does not say (Linux's default).
DEFAULT_QUEUE_DATAGRAMS = 10
#: On a timer, the relay's next tick is timed to find this share of the queue filled at the
#: rate it measured: the rest is its slack for a late tick (CiA 402: 8-9 datagrams a ms, 10 fit).
QUEUE_SHARE = 0.5
#: The shortest wake period it shortens to [s].
MIN_WAKE_S = 0.0001


class DrainedBus(can.BusABC):
    """``bus`` read through a relay process (the unix bus; see the module doc) with a buffer of
    ``max_frames``; any other bus is read directly. ``priority``: SCHED_FIFO priority of the
    relay (0: the normal scheduler). ``wake_s`` [s]: 0, the relay waits on the socket and is
    woken by every datagram (lockstep: the loops run as fast as they can); above 0, it empties
    the socket on a timer of that period (realtime: one control period) -- a reader asleep on
    the socket costs each sender the wake-up, some 20 us of its cycle per datagram here, a
    reader on a timer costs it nothing, and a cycle's few datagrams fit the queue of 10 (denser
    traffic shortens the period, so that a tick finds :data:`QUEUE_SHARE` of it filled:
    :func:`next_wake_s`). The inner bus stays its owner's: :meth:`shutdown` ends the relay only."""

    def __init__(self, bus: can.BusABC, max_frames: int = DEFAULT_BUFFER_FRAMES,
                 priority: int = 0, wake_s: float = 0.0) -> None:
        if max_frames < 1:
            raise ValueError(f"max_frames {max_frames}: at least 1")
        self.bus, self.max_frames = bus, max_frames
        self.channel_info = getattr(bus, "channel_info", "drained")
        self._can_protocol = bus.protocol
        self._relay: Relay | None = None
        if hasattr(bus, "recv_datagram") and hasattr(bus, "message_of"):
            self._relay = Relay(bus.fileno(), max_frames, priority, wake_s)
        super().__init__(getattr(bus, "channel", None))

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if self._relay is None:
            return self.bus.recv(timeout), False
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            data = self._relay.read(None if deadline is None
                                    else max(0.0, deadline - time.monotonic()))
            if data is None:
                return None, False
            msg = self.bus.message_of(data)
            if msg is not None:  # None: the node's own frame, passed over
                return msg, False

    def finish(self) -> None:
        """Have the relay deliver every frame it holds and the socket has, then end its pipe
        (returns at once; the reader meets the end after the last frame: :meth:`done`)."""
        if self._relay is not None:
            self._relay.finish()

    def done(self) -> bool:
        """True once the reader has read every frame the relay delivered after :meth:`finish`
        (a bus without relay: at once)."""
        return self._relay is None or self._relay.ended.is_set()

    def wait_done(self, timeout_s: float = FINISH_TIMEOUT_S) -> bool:
        """Wait (up to ``timeout_s``) until another thread read everything (:meth:`done`)."""
        return self._relay is None or self._relay.ended.wait(timeout_s)

    def stats(self) -> dict:
        """The inner bus's counts (the unix bus: ``tx_dropped``, ``rx_lost``: every frame
        this node missed) and the relay's: ``buffer_dropped`` (its buffer was full, also in
        ``rx_lost``), ``buffer_high_water``, and on a timer ``shortest_wake_s`` (its shortest
        period [s]) and ``tick_high_water`` (most datagrams one tick found)."""
        inner = getattr(self.bus, "stats", dict)()
        return {**inner, **(self._relay.stats() if self._relay else {})}

    def lost(self) -> int:
        """Frames this node missed so far (sequence gaps: the relay's drops included)."""
        return getattr(self.bus, "stats", dict)().get("rx_lost", 0)

    def fileno(self) -> int:
        return -1  # no descriptor to poll: a Notifier calls recv

    def shutdown(self) -> None:
        """End the relay (the inner bus stays open: its owner closes it)."""
        if self._is_shutdown:
            return
        if self._relay is not None:
            self._relay.close()
        super().shutdown()


class Relay:
    """The parent's side of ``python -m bridge.can.drain``: the child reads socket ``fd``."""

    def __init__(self, fd: int, max_frames: int, priority: int, wake_s: float = 0.0) -> None:
        read_fd, write_fd = os.pipe()
        try:
            fcntl.fcntl(write_fd, fcntl.F_SETPIPE_SZ, PIPE_BYTES)
        except OSError:  # above the user's limit: the default 64 KiB still works
            pass
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "bridge.can.drain", str(fd), str(write_fd), str(max_frames),
             str(priority), repr(float(wake_s))], pass_fds=(fd, write_fd), stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE, text=True)
        os.close(write_fd)
        self._fd, self._buf, self._final = read_fd, bytearray(), {}
        self.ended = threading.Event()  # the reader met the end of the pipe
        self._wait_ready()

    def _wait_ready(self) -> None:
        ready, _, _ = select.select([self.proc.stdout], [], [], START_TIMEOUT_S)
        if not ready or self.proc.stdout.readline().strip() != "ready":
            self.close()
            raise can.CanInitializationError(f"the bus relay did not start within "
                                             f"{START_TIMEOUT_S} s (exit {self.proc.poll()})")

    def read(self, timeout: float | None) -> bytes | None:
        """The next datagram, or None after ``timeout`` [s] or at the end of the pipe."""
        size = DATAGRAM.size
        if len(self._buf) < size and not self.ended.is_set():
            if select.select([self._fd], [], [], timeout)[0]:
                chunk = os.read(self._fd, 1 << 16)
                self._buf += chunk
                if not chunk:
                    self.ended.set()
        if len(self._buf) < size:
            if self.ended.is_set() and timeout:  # nothing will come: no busy loop
                time.sleep(min(timeout, POLL_S))
            return None
        data = bytes(self._buf[:size])
        del self._buf[:size]
        return data

    def finish(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)

    def stats(self) -> dict:
        if not self._final and self.ended.is_set():  # its counts follow the end of the pipe
            try:
                self.proc.wait(FINISH_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                pass
        if not self._final and self.proc.poll() is not None:
            line = self.proc.stdout.read().strip().splitlines()
            self._final = json.loads(line[-1]) if line else {"relay_exit": self.proc.returncode}
        return dict(self._final)

    def close(self) -> None:
        if self._fd >= 0:  # first: the relay's last writes fail (EPIPE) rather than wait
            os.close(self._fd)
            self._fd = -1
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(FINISH_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.stats()
        self.proc.stdout.close()


# -- the relay process -----------------------------------------------------------------------
class _Buffer:
    """Datagrams between the socket and the pipe, at most ``max_frames``."""

    def __init__(self, max_frames: int) -> None:
        self.frames: deque[bytes] = deque()
        self.max_frames, self.dropped, self.high_water = max_frames, 0, 0

    def take(self, sock: socket.socket) -> int:
        """Every frame the socket holds, a datagram of several frames taken apart (a datagram
        that is no bus node's is dropped); returns the datagrams taken."""
        for taken in itertools.count():
            try:
                data = sock.recv(RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return taken
            for frame in frames_of_datagram(data) or ():
                if len(self.frames) >= self.max_frames:
                    self.dropped += 1
                    continue
                self.frames.append(frame)
            self.high_water = max(self.high_water, len(self.frames))

    def give(self, pipe_fd: int) -> None:
        """As many datagrams as the pipe takes now, whole writes of at most PIPE_BUF."""
        while self.frames:
            n = min(RECORDS_PER_WRITE, len(self.frames))
            try:
                os.write(pipe_fd, b"".join(itertools.islice(self.frames, n)))
            except (BlockingIOError, InterruptedError):
                return
            for _ in range(n):
                self.frames.popleft()


def queue_datagrams() -> int:
    """Datagrams a unix socket's receive queue holds: ``net.unix.max_dgram_qlen``."""
    try:
        return int(Path("/proc/sys/net/unix/max_dgram_qlen").read_text())
    except (OSError, ValueError):
        return DEFAULT_QUEUE_DATAGRAMS


def next_wake_s(base_s: float, elapsed_s: float, taken: int, queue: int) -> float:
    """The relay's next period [s] on a timer: the ``taken`` datagrams that came in the
    ``elapsed_s`` since the last tick, at that rate, fill :data:`QUEUE_SHARE` of a queue of
    ``queue`` (the rest is slack for a late tick); at most ``base_s`` (the configured period:
    sparse traffic keeps it), at least :data:`MIN_WAKE_S`. A late tick measures the same rate,
    so one stall does not shorten the period for good."""
    if taken <= 0:
        return base_s
    return max(MIN_WAKE_S, min(base_s, queue * QUEUE_SHARE * elapsed_s / taken))


def relay(sock_fd: int, pipe_fd: int, max_frames: int, priority: int, wake_s: float = 0.0) -> dict:
    """Move datagrams from ``sock_fd`` to ``pipe_fd`` until SIGTERM, then deliver the rest;
    ``wake_s`` > 0: on a timer of that period [s] instead of on every datagram (DrainedBus)."""
    set_realtime_priority(priority)
    stopping = []
    signal.signal(signal.SIGTERM, lambda *_: stopping.append(True))
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle
    sock = socket.socket(fileno=sock_fd)
    sock.setblocking(False)
    os.set_blocking(pipe_fd, False)
    buffer = _Buffer(max_frames)
    queue, tick_high_water, period_s, last = queue_datagrams(), 0, wake_s, time.monotonic()
    shortest_s = period_s
    print("ready", flush=True)
    while not stopping:
        if wake_s > 0:
            time.sleep(period_s)
            taken, now = buffer.take(sock), time.monotonic()
            tick_high_water = max(tick_high_water, taken)
            period_s, last = next_wake_s(wake_s, now - last, taken, queue), now
            shortest_s = min(shortest_s, period_s)
            buffer.give(pipe_fd)  # what the pipe takes now; the rest at the next tick
            continue
        readable, writable, _ = select.select([sock], [pipe_fd] if buffer.frames else [], [],
                                              POLL_S)
        if readable:
            buffer.take(sock)
        if writable:
            buffer.give(pipe_fd)
    buffer.take(sock)  # what reached the socket before the parent asked for the end
    os.set_blocking(pipe_fd, True)
    try:
        buffer.give(pipe_fd)
    except BrokenPipeError:  # the parent stopped reading
        pass
    os.close(pipe_fd)
    timer = {"shortest_wake_s": shortest_s, "tick_high_water": tick_high_water} if wake_s > 0 else {}
    return {"buffer_dropped": buffer.dropped, "buffer_high_water": buffer.high_water, **timer}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bridge.can.drain",
                                     description="relay of a passive unix-bus node (see the "
                                                 "module doc of bridge/can/drain.py)")
    for name in ("sock_fd", "pipe_fd", "max_frames", "priority"):
        parser.add_argument(name, type=int)
    parser.add_argument("wake_s", type=float, nargs="?", default=0.0)
    args = parser.parse_args(argv)
    stats = relay(args.sock_fd, args.pipe_fd, args.max_frames, args.priority, args.wake_s)
    print(json.dumps(stats), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

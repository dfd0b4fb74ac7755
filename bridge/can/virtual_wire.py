"""The embedded hub's virtual wire (``bus.emulate_timing``): one frame on the bus at a time.

Pure scheduling, no I/O and no clock of its own (times are passed in, monotonic seconds): a
frame offered by a sender waits in that sender's transmit queue (first in, first out, as a
SocketCAN or python-can queue sends); when the wire is free, the frame that could start first
takes it -- among frames already waiting, the one that wins CAN arbitration (the lowest
:func:`bridge.can.can_hub.arbitration_key`) -- and holds it for its wire time; it is delivered
when it ends. Back-to-back frames follow each other exactly: the next one starts at the end of
the previous one in virtual time, however late the hub gets to it.

    >>> w = VirtualWire()
    >>> w.offer("a", (0x300,), 1e-4, b"A", now_s=0.0), w.offer("b", (0x100,), 1e-4, b"B", 0.0)
    (True, True)
    >>> w.offer("c", (0x200,), 1e-4, b"C", 0.0)
    True
    >>> [(s, p) for s, p, _end in w.pop_due(1.0)]  # A took the idle wire; then B beat C
    [('a', b'A'), ('b', b'B'), ('c', b'C')]
"""

from __future__ import annotations

from collections import deque
from collections.abc import Hashable

#: Frames one sender may have waiting for the wire (a CAN controller's queue is finite).
MAX_QUEUED_FRAMES = 1024

#: One waiting frame: (offered at [s], arbitration key, wire time [s], payload).
Waiting = tuple[float, tuple, float, bytes]


class VirtualWire:
    """The bus as a resource held by one frame at a time (see the module docstring)."""

    def __init__(self, max_queued: int = MAX_QUEUED_FRAMES) -> None:
        self.max_queued = max_queued
        self.queues: dict[Hashable, deque[Waiting]] = {}
        self.current: tuple[float, Hashable, bytes] | None = None  # (end [s], sender, payload)
        self.free_s = float("-inf")  # when the last frame started ends [s]

    def offer(self, sender: Hashable, key: tuple, duration_s: float, payload: bytes,
              now_s: float, start: bool = True) -> bool:
        """Queue a frame offered at ``now_s``; False (frame dropped) if the sender's queue is
        full. ``start=False``: more frames offered at the same instant follow, and an idle wire
        goes to the winner among them (call :meth:`start`)."""
        queue = self.queues.setdefault(sender, deque())
        if len(queue) >= self.max_queued:
            return False
        queue.append((now_s, key, duration_s, payload))
        if start:
            self.start()
        return True

    def start(self) -> None:
        """An idle wire takes the frame that can start first (ties: arbitration)."""
        if self.current is None:
            self._start()

    def due_s(self) -> float | None:
        """When the frame on the wire ends [s], or None if the wire is idle."""
        return self.current[0] if self.current else None

    def pop_due(self, now_s: float) -> list[tuple[Hashable, bytes, float]]:
        """(sender, payload, end [s]) of every frame that ended by ``now_s``, in wire order."""
        done = []
        while self.current is not None and self.current[0] <= now_s:
            end_s, sender, payload = self.current
            done.append((sender, payload, end_s))
            self.current = None
            self._start()
        return done

    def forget(self, sender: Hashable) -> None:
        """Drop the frames a departed sender still had waiting (one on the wire ends)."""
        self.queues.pop(sender, None)

    def _start(self) -> None:
        """Put the frame that can start first on the wire (ties: arbitration)."""
        heads = [(max(q[0][0], self.free_s), q[0][1], sender)
                 for sender, q in self.queues.items() if q]
        if not heads:
            return
        start_s, _key, sender = min(heads, key=lambda h: h[:2])
        queue = self.queues[sender]
        _offered, _key, duration_s, payload = queue.popleft()
        if not queue:
            del self.queues[sender]
        self.free_s = start_s + duration_s
        self.current = (self.free_s, sender, payload)


def arbitration_key_of(arb_id: int, extended: bool, remote: bool, fd: bool) -> tuple[int, ...]:
    """Order in which CAN arbitration lets frames win (dominant 0 wins, bit by bit): base ID,
    then RTR (classic data frame) or SRR (recessive, extended), IDE, the 18 extension bits, RTR.
    A base data frame beats a base remote frame, which beats every extended frame of the same
    base ID; FD frames have no remote form (RRS dominant)."""
    rtr = 1 if remote and not fd else 0
    if extended:
        return arb_id >> 18, 1, 1, arb_id & 0x3FFFF, rtr
    return arb_id, rtr, 0, 0, 0

"""Bus faults in real HIL runs: a fault-injecting layer on the send path of a side's transport.

``[faults]`` in a HIL config (smc-dbc only) wraps the transport of the plant and/or the
controller (``faults.sides``) in a :class:`FaultyTransport` between the codec and the bus. It
works on the side's cyclic PDUs -- the plant's measurement PDU (classic: HIL_MEAS_EXT +
HIL_MEAS, FD: HIL_MEAS_FD), the controller's HIL_CMD -- after they were encoded and E2E-protected,
so the *receiver's* real E2E check sees each fault. Status frames pass untouched (the life cycle
is not under test). Each PDU of the cycles ``[from_cycle, until_cycle)`` (its cycle k unwrapped
from its counter by :mod:`bridge.core.cycle`) gets at most one fault, drawn once with the side's
seeded generator (one uniform draw
against the cumulative rates; ``guard_cycles`` PDUs after a fault stay clean):

===========  ======================================  ============================================
kind         what the layer does                     what the receiver's E2E check sees
===========  ======================================  ============================================
drop         the PDU is not sent                     nothing: a missing cycle (not detectable by
                                                     E2E by design; see lockstep below)
corrupt      ``corrupt_bits`` (1-3) bits flipped     ``corrupted`` (CRC-16/AUTOSAR has Hamming
             in its frames, after the CRC            distance 4 here: every 1-3 bit error found)
duplicate    sent twice                              ``repeated`` (the copy)
delay        held, sent after the PDU                ``stale`` (a newer PDU was accepted first)
             ``delay_cycles`` later
reorder      held, sent after the next PDU           ``stale``
burst        ``burst_cycles`` PDUs in a row dropped  nothing: missing cycles
babble       ``babble_frames`` frames of the         ``unknown`` (one per frame)
             foreign ``babble_id`` after the PDU
===========  ======================================  ============================================

Lockstep, measurement side: the controller expects the next counter; the first PDU after one
that never arrived intact (drop, burst, corrupt, delay) is ``out_of_sequence`` (the receiver
re-synchronises on it), one per fault when ``guard_cycles`` >= 1; a PDU sent one PDU late
(reorder, or delay with ``delay_cycles`` = 1) is still the one the controller expects: accepted
late between two ``out_of_sequence`` PDUs, and the late command answering it is ``stale`` at
the plant. Lockstep, command side: the plant expects its own cycle's counter, a dropped command
is a cycle without command. With ``guard_cycles`` >= ``delay_cycles`` the PDU a held one is sent
after is intact, so every delayed or reordered PDU is ``stale`` as the table says (but for that
lockstep case). A PDU still held when the side closes is counted in
``undelivered``. ``latency_cycles`` delays every measurement PDU (after the faults), as a
transport delay: in order, so no E2E reject -- the controller answers y(t_k-N) (realtime: the
command is N cycles old at the plant; lockstep: stale, the plant expects its own cycle's).
Every fault is one event in the side's events jsonl and one count per kind in
its stats (``faults``), metrics.json ``timing.faults``.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass

import can
import numpy as np

from bridge.can import codec as cc
from bridge.can.bus_config import BusConfig
from bridge.can.e2e import COUNTER_BYTE
from bridge.can.transport import OPEN_TRANSPORTS, Transport, open_transport
from bridge.core.cycle import HALF_WINDOW, unwrap_next
from smc_hil.config import Field
from smc_hil.errors import ConfigError

#: Fault kinds of one PDU, in the order of the cumulative draw, then the babbling node.
PDU_KINDS = ("drop", "corrupt", "duplicate", "delay", "reorder", "burst")
KINDS = (*PDU_KINDS, "babble")
SIDES = {"plant": ("plant",), "controller": ("controller",), "both": ("plant", "controller")}

_RATE = dict(lo=0.0, hi=1.0, optional=True)
#: The ``[faults]`` table of a HIL config (optional as a whole; bridge/config/hil_config.py SCHEMA).
FAULTS = {
    "seed": Field(int, lo=0, doc="seed of the fault draws (each side its own stream)"),
    "sides": Field(str, choices=tuple(SIDES), doc="whose send path is faulty"),
    "from_cycle": Field(int, lo=0, optional=True, unit="cycles",
                        doc="first cycle whose PDUs may be faulted (absent: 0)"),
    "until_cycle": Field(int, lo=0, optional=True, unit="cycles",
                         doc="PDUs of this cycle on are clean (absent: the whole run)"),
    "guard_cycles": Field(int, lo=0, hi=1000, optional=True, unit="PDUs",
                          doc="clean PDUs after each fault (absent: 0)"),
    **{f"{kind}_rate": Field(float, **_RATE, doc=f"probability of a {kind} per PDU (absent: 0)")
       for kind in PDU_KINDS},
    "corrupt_bits": Field(int, lo=1, hi=3, optional=True, doc="bits flipped (absent: 1)"),
    "delay_cycles": Field(int, lo=1, hi=HALF_WINDOW - 1, optional=True, unit="PDUs",
                          doc="a delayed PDU is sent after this many of the side's PDUs (absent: 1)"),
    "burst_cycles": Field(int, lo=1, hi=1000, optional=True, unit="PDUs",
                          doc="PDUs lost in a row by one burst (absent: 5)"),
    "latency_cycles": Field(int, lo=0, hi=HALF_WINDOW - 1, optional=True, unit="PDUs",
                            doc="plant side: every measurement PDU is sent this many PDUs late, "
                                "after the faults (a transport delay; absent: 0)"),
    "babble_rate": Field(float, **_RATE, doc="probability per PDU that the babbling node sends "
                         "(absent: 0)"),
    "babble_frames": Field(int, lo=1, hi=100, optional=True, doc="frames per babble (absent: 1)"),
    "babble_id": Field(int, lo=0, hi=0x7FF, optional=True,
                       doc="the babbling node's frame ID, not one of the DBC (absent: 0x7FF)"),
}


@dataclass(frozen=True)
class FaultPlan:
    """A checked ``[faults]`` table with its defaults (rates per PDU, lengths in PDUs)."""

    seed: int
    sides: tuple[str, ...]
    rates: tuple[float, ...]          # of PDU_KINDS
    from_cycle: int = 0
    until_cycle: int | None = None
    guard_cycles: int = 0
    corrupt_bits: int = 1
    delay_cycles: int = 1
    burst_cycles: int = 5
    latency_cycles: int = 0
    babble_rate: float = 0.0
    babble_frames: int = 1
    babble_id: int = 0x7FF

    @classmethod
    def from_table(cls, table: Mapping) -> FaultPlan:
        optional = ("from_cycle", "until_cycle", "guard_cycles", "corrupt_bits", "delay_cycles",
                    "burst_cycles", "latency_cycles", "babble_rate", "babble_frames", "babble_id")
        return cls(table["seed"], SIDES[table["sides"]],
                   tuple(table.get(f"{k}_rate", 0.0) for k in PDU_KINDS),
                   **{k: table[k] for k in optional if k in table})


def check_faults(table: Mapping | None, bus: BusConfig, source: str) -> None:
    """Rules of ``[faults]`` (``table``, None: absent) beyond the schema: smc-dbc only, the PDU
    rates are probabilities of disjoint outcomes (sum <= 1), a babbling node's ID is foreign to
    the DBC."""
    if table is None:
        return
    if bus.protocol != "smc-dbc":
        raise ConfigError(source, "faults", f"a [faults] table with bus.protocol = "
                          f"{bus.protocol!r}", 'bus.protocol = "smc-dbc"')
    total = sum(table.get(f"{k}_rate", 0.0) for k in PDU_KINDS)
    if total > 1.0:
        raise ConfigError(source, "faults", f"the rates of {', '.join(PDU_KINDS)} add up to "
                          f"{total:g}", "a sum <= 1 (one fault per PDU at most)")
    if table.get("latency_cycles", 0) and "plant" not in SIDES[table["sides"]]:
        raise ConfigError(source, "faults.latency_cycles", f"value {table['latency_cycles']} "
                          f"with faults.sides = {table['sides']!r}: it delays measurements",
                          'faults.sides = "plant" or "both" (or latency_cycles = 0)')
    babble_id = table.get("babble_id", 0x7FF)
    if babble_id in {m.frame_id for m in cc.Codec(bus.dbc_path).db.messages}:
        raise ConfigError(source, "faults.babble_id", f"value {babble_id:#x} is a frame of the "
                          "DBC", "an ID the DBC does not define (e.g. 0x7FF)")


def flip_bits(data: bytearray, rng: np.random.Generator, n: int = 1) -> list[int]:
    """Flip ``n`` distinct random bits of ``data`` in place; returns their positions (bit i is
    bit i % 8 of byte i // 8). The one bit-flip draw of the fault channel and the fault layer."""
    bits = [int(rng.integers(8 * len(data)))] if n == 1 else \
        [int(b) for b in rng.choice(8 * len(data), size=n, replace=False)]
    for bit in bits:
        data[bit // 8] ^= 1 << (bit % 8)
    return bits


def side_rng(seed: int, side: str) -> np.random.Generator:
    """The generator of one side: independent streams from one seed."""
    return np.random.default_rng([seed, tuple(SIDES["both"]).index(side)])


class FaultyTransport(Transport):
    """``inner`` with faults on the send path of the PDUs ``pdu_ids`` (send order; the last is
    the head that completes a PDU). ``log`` (``EventLog.event``-like) gets one event per fault;
    set it with :func:`attach_fault_log` (events before that are kept and passed on then)."""

    def __init__(self, inner: Transport, plan: FaultPlan, side: str,
                 pdu_ids: tuple[int, ...]) -> None:
        super().__init__(inner.bus, inner.kind, inner.channel)
        OPEN_TRANSPORTS.discard(inner)  # this one owns it now
        self.inner, self.plan, self.side = inner, plan, side
        self.pdu_ids, self.head_id = frozenset(pdu_ids), pdu_ids[-1]
        self.rng = side_rng(plan.seed, side)
        self.cumulative = np.cumsum(plan.rates)
        self.counts = {k: 0 for k in KINDS}
        self.frames_lost = 0          # PDUs not sent: drops and every PDU of a burst
        self.pending: list[can.Message] = []
        self.held: list[tuple[int, list[can.Message]]] = []   # (release after PDU, frames)
        self.latency = plan.latency_cycles if side == "plant" else 0
        self.line: list[tuple[int, list[can.Message]]] = []   # the transport delay, in order
        self.index = 0                # PDUs seen so far
        self.cycle = -1               # the cycle k of the last PDU (its counter, unwrapped)
        self.burst_left = 0
        self.clean_until = 0          # guard: PDUs before this index are not faulted
        self.log: Callable[..., None] | None = None
        self._early: list[tuple[str, dict]] = []

    # -- send path --------------------------------------------------------------------------
    def send(self, msg: can.Message, timeout_s: float | None = None) -> None:
        if msg.arbitration_id not in self.pdu_ids:
            return self.inner.send(msg, timeout_s)
        self.pending.append(copy_frame(msg))
        if msg.arbitration_id == self.head_id:
            frames, self.pending = self.pending, []
            self._on_pdu(frames, timeout_s)
            self.index += 1

    def send_raw(self, arbitration_id: int, data: bytes | bytearray | memoryview, *,
                 is_fd: bool, is_extended_id: bool, bitrate_switch: bool = False) -> None:
        """The raw path goes through :meth:`send` (faults work on frames as messages: a held
        or duplicated frame needs one of its own anyway)."""
        self.send(can.Message(arbitration_id=arbitration_id, data=bytearray(data), is_fd=is_fd,
                              is_extended_id=is_extended_id, bitrate_switch=bitrate_switch,
                              check=False))

    def send_raw_frames(self, frames) -> None:
        """Frame by frame through :meth:`send_raw` (a fault acts on the PDU's frames)."""
        for arbitration_id, data, is_fd, bitrate_switch in frames:
            self.send_raw(arbitration_id, data, is_fd=is_fd, is_extended_id=False,
                          bitrate_switch=bitrate_switch)

    def _on_pdu(self, frames: list[can.Message], timeout_s: float | None) -> None:
        i = self.index
        counter = frames[-1].data[COUNTER_BYTE]
        self.cycle = unwrap_next(counter, self.cycle)
        kind = self._draw(i)
        if kind is not None:
            self._record(kind, i)
        if kind in ("drop", "burst") or self.burst_left:
            self.frames_lost += 1
            self.burst_left = max(self.burst_left - 1, 0)
        elif kind in ("delay", "reorder"):
            self.held.append((i + (self.plan.delay_cycles if kind == "delay" else 1), frames))
        else:
            if kind == "corrupt":
                self._corrupt(frames)
            self._put(frames, timeout_s)
            if kind == "duplicate":
                self._put(frames, timeout_s)
        self._release(i, timeout_s)
        self._drain_line(i, timeout_s)
        if self.in_window() and self.rng.random() < self.plan.babble_rate:
            self._babble(i, timeout_s)

    def in_window(self) -> bool:
        """Is the current PDU's cycle in ``[from_cycle, until_cycle)``?"""
        until = self.plan.until_cycle
        return self.cycle >= self.plan.from_cycle and (until is None or self.cycle < until)

    def _draw(self, i: int) -> str | None:
        """The fault of PDU i, or None (one uniform draw per PDU of the window)."""
        if self.burst_left or not self.in_window() or i < self.clean_until:
            return None
        u = self.rng.random()
        pick = int(np.searchsorted(self.cumulative, u, side="right"))
        if pick >= len(PDU_KINDS):
            return None
        kind = PDU_KINDS[pick]
        if kind == "burst":
            self.burst_left = self.plan.burst_cycles  # this PDU and the next ones
        lost = self.plan.burst_cycles if kind == "burst" else 1
        self.clean_until = i + lost + self.plan.guard_cycles
        return kind

    def _corrupt(self, frames: list[can.Message]) -> None:
        """Flip the bits in the PDU's bytes as one buffer (extension and head)."""
        data = bytearray(b"".join(bytes(f.data) for f in frames))
        flip_bits(data, self.rng, self.plan.corrupt_bits)
        at = 0
        for f in frames:
            f.data[:] = data[at:at + len(f.data)]
            at += len(f.data)

    def _release(self, i: int, timeout_s: float | None) -> None:
        due = [h for h in self.held if h[0] <= i]
        if due:
            self.held = [h for h in self.held if h[0] > i]
            for _at, frames in due:
                self._put(frames, timeout_s)

    def _babble(self, i: int, timeout_s: float | None) -> None:
        for _ in range(self.plan.babble_frames):
            data = bytes(self.rng.integers(0, 256, 8, dtype=np.uint8))
            self.inner.send(can.Message(arbitration_id=self.plan.babble_id, data=data,
                                        is_extended_id=False), timeout_s)
        self._record("babble", i, frames=self.plan.babble_frames)

    def _put(self, frames: list[can.Message], timeout_s: float | None) -> None:
        if self.latency:
            self.line.append((self.index + self.latency, frames))
            return
        for f in frames:
            self.inner.send(f, timeout_s)

    def _drain_line(self, i: int, timeout_s: float | None) -> None:
        """Send what the transport delay holds for PDU i or earlier, in order."""
        while self.line and self.line[0][0] <= i:
            for f in self.line.pop(0)[1]:
                self.inner.send(f, timeout_s)

    def _record(self, kind: str, i: int, **extra) -> None:
        self.counts[kind] += 1
        event = {"side": self.side, "fault": kind, "k": self.cycle, "pdu": i, **extra}
        if self.log is None:
            self._early.append(("fault", event))
        else:
            self.log("fault", **event)

    # -- the rest of Transport (receiving is its own: the same python-can bus) ---------------
    def _close_link(self) -> None:
        self.inner.close()

    def stats(self) -> dict:
        """Injected faults by kind, PDUs lost (drops and burst PDUs), babble frames sent, and
        held PDUs never sent (the run ended first)."""
        return {"injected": dict(self.counts), "pdus_lost": self.frames_lost,
                "babble_frames": self.counts["babble"] * self.plan.babble_frames,
                "undelivered": len(self.held), "pdus": self.index,
                "in_transport_delay": len(self.line)}


def pdu_ids_of(codec: cc.Codec, side: str) -> tuple[int, ...]:
    """Frame IDs of the cyclic PDU ``side`` sends, in send order (extension first)."""
    head = codec.measurement_pdu if side == "plant" else cc.COMMAND
    return tuple(codec.frame(n).frame_id for n in codec.pdu_frames(head))


def open_side(bus: BusConfig, plan: FaultPlan | None, side: str) -> Transport:
    """The transport of ``side`` ("plant" or "controller"): ``bus``'s, behind a
    :class:`FaultyTransport` when the fault plan (``[faults]``, None: absent) names this side."""
    transport = open_transport(bus)
    if plan is None or side not in plan.sides:
        return transport
    codec = cc.Codec(bus.dbc_path, fd=bus.fd)
    return FaultyTransport(transport, plan, side, pdu_ids_of(codec, side))


def attach_fault_log(transport, log: Callable[..., None]) -> None:
    """Send the fault events of ``transport`` (if it is faulty) to ``log`` from now on."""
    if isinstance(transport, FaultyTransport):
        transport.log = log
        for kind, event in transport._early:
            log(kind, **event)
        transport._early.clear()


def fault_stats(transport) -> dict | None:
    """:meth:`FaultyTransport.stats`, or None for a transport without faults."""
    return transport.stats() if isinstance(transport, FaultyTransport) else None


def copy_frame(msg: can.Message) -> can.Message:
    """A frame of its own: the codec reuses one Message per frame ID, and a frame in flight
    (held, duplicated) must not change when the next cycle is encoded."""
    return can.Message(arbitration_id=msg.arbitration_id, data=bytearray(msg.data),
                       is_extended_id=msg.is_extended_id, is_fd=msg.is_fd,
                       bitrate_switch=msg.bitrate_switch)

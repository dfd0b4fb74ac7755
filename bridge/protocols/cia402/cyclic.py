"""The master's cyclic exchange as raw frames on its own loop: SYNC, RPDOs, TPDOs.

canopen configures the nodes (SDO, NMT) with its notifier thread; once the nodes are started
the master's loop is the only reader of the bus (:meth:`CyclicMaster.attach` stops the
notifier): it sends the RPDOs and the SYNC, reads the TPDOs itself and hands every other frame
(heartbeat, EMCY, SDO) to canopen's listeners (``network.notify``) in the same thread. No
python-can Notifier thread and no canopen SYNC thread compete with the cycle.

The cycle's frames go through the raw-frame path of the network's bus
(:func:`bridge.can.raw_frames.raw_path`): identifier and bytes, no ``can.Message`` per frame
where the transport has it (the embedded unix bus, SocketCAN), python-can's ``Message`` at the
edge everywhere else. canopen keeps SDO, NMT, heartbeat and EMCY: its sends go through the bus
as ever, and what this loop receives for it is passed on by identifier. Remote and error frames
never reach the loop (the raw path passes over them; CANopen's cycle has none).

Cycle identity. A TPDO carries no cycle number, so a late one could pass for the next SYNC's.
Each SYNC opens an arrival window that closes ``window_s`` later or when the next SYNC goes out;
a TPDO is accepted only for the SYNC it answers: its bus time stamp (the transport's receive
time on the host clock: the kernel's for socketcan, the hub's for the embedded bus, the
sender's for python-can's virtual bus) must lie inside the open window, and only its first
answer in a window counts. Anything else -- a frame stamped before the SYNC (delivered late, e.g.
after the master's loop was descheduled), after the window, or a second answer -- is counted in
``late_tpdos`` and never decoded into the measurement.

An answer sent after the next SYNC is stamped inside that SYNC's window, and a TPDO carries no
counter. A drive answers every SYNC once and in order (transmission type 1), so a COB-ID whose
answer was missing at the end of the last window is *owed*: in the next window its first frame
may be the stale answer. It is held, not taken: a second frame of that COB-ID in the window is
the fresh answer (the held one is counted in ``late_tpdos``); a frame stamped before the window
(the stale one, delivered late) settles the debt and the held frame is taken; at the close of
the window a lone held frame is taken (a drive that skipped the last SYNC sends one frame; a
stale frame whose fresh successor comes only after the window cannot be told from it). The
cycle after a miss thus waits for its window to close unless both frames come. The drives are
told the same window
(0x1007, synchronous window length) and the SYNC counter (0x1019), so a drive does not send an
answer it could not send in time (see docs/deploying.md). One handler per COB-ID: the force
sensor's own frame is a TPDO like the drives', decoded and counted in one place.

One datagram a cycle. On a bus that takes several frames in one go (the unix bus's
``send_raw_frames``) the RPDOs wait for the next SYNC of this loop and leave with it, RPDOs
first (the order of a CAN bus): the drives, which latch an RPDO only at the SYNC anyway, are
woken once a cycle instead of twice, and the master pays one send per peer. The answer is read
the same way (``recv_raw_batch``): one wait in select() and one receive for the datagram of
the drives' TPDOs, no failed non-blocking receive before it. Elsewhere (SocketCAN, python-can
buses, the BCM producer) the RPDOs go out at once and frames are read one by one.

SYNC producer. ``"loop"``: this loop sends every SYNC (paced by the caller). ``"bcm"``
(socketcan), from :meth:`CyclicMaster.use_bcm` on (the control cycles; the state walks keep
loop SYNCs, so that the SYNC that enabled the drives -- t0 -- is known exactly): the kernel's
broadcast manager sends them (python-can ``send_periodic``, one task
holding the SYNC of every counter value, one frame per period); the frames come back to this
loop's raw socket (CAN loopback) and each one opens its window at its kernel time stamp. When
several are found waiting, the newest counts and the others were passed over (the plant stepped
on them all). The kernel re-arms its timer relative to when its handler ran, so the SYNC phase
drifts against the ideal grid; ``sync_phase_ns`` records it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import canopen

from bridge.can.raw_frames import BATCH_FRAMES, FrameReader, RawFrame, raw_path, send_frames
from bridge.core.lifecycle import DurationLog
from bridge.protocols.cia402.od import SYNC_COB_ID
from bridge.protocols.cia402.pdo import STAMP_TRUST_S, PdoCodec, host_stamp, next_sync_counter, sync_payload

Sink = Callable[[tuple], None]


@dataclass
class CyclicStats:
    """Counts of the cyclic exchange (controller_stats.json ``cia402``)."""

    syncs: int = 0           # SYNCs on the bus (sent by this loop, or seen from the BCM)
    passed_over: int = 0     # bcm: SYNCs the loop was too late to serve
    late_tpdos: int = 0      # TPDOs outside the window of the SYNC they answer: discarded
    missing_tpdos: int = 0   # expected TPDOs that did not come within their window
    #: SYNC sent -> last TPDO of a complete cycle handled [ns], one per complete cycle
    round_trip_ns: DurationLog = field(default_factory=DurationLog)  # constant memory
    #: bcm: kernel time stamp of each SYNC minus first + n periods [ns] (the BCM's drift)
    sync_phase_ns: list[int] = field(default_factory=list)


class CyclicError(RuntimeError):
    """The cyclic exchange cannot go on (no SYNC from the broadcast manager)."""


class CyclicMaster:
    """SYNC producer and TPDO consumer of one master on ``network``'s bus (module doc)."""

    def __init__(self, network: canopen.Network, window_s: float, counter_overflow: int,
                 period_s: float | None = None) -> None:
        self.network = network
        self.frames = raw_path(network.bus)  # the cycle's frames as bytes (module doc)
        #: A bus that takes frames in one go (the unix bus): the RPDOs wait for the SYNC and
        #: leave with it, one datagram per peer -- one wake-up of the drives per cycle, not two
        #: (module doc, "One datagram a cycle").
        self._rpdos_with_sync = hasattr(self.frames, "send_raw_frames")
        self._queued: list[tuple[int, bytes, bool, bool]] = []  # RPDOs waiting for the SYNC
        #: The frames one at a time; where the bus hands over a whole datagram per call (the
        #: unix bus: ``recv_raw_batch``, a wait in select() first, one receive) in one go.
        self._reader = FrameReader(self.frames)
        #: The unix bus: :meth:`collect` takes the drives' answer datagram whole and handles its
        #: frames in one pass (:meth:`_dispatch_all`), no per-frame reader call.
        self._recv_batch = getattr(self.frames, "recv_raw_batch", None)
        self._left: list[RawFrame] = []  # frames of a datagram after the window was complete
        self.window_s = window_s
        self.counter_overflow = counter_overflow
        self.producer, self.period_s = "loop", period_s
        self._bcm_task = None
        self._bcm_origin: float | None = None
        self._waiting: list[RawFrame] = []  # bcm: SYNCs read while a window was open
        self.counter = 0
        self.stats = CyclicStats()
        self._tpdos: dict[int, tuple[PdoCodec, Sink]] = {}
        self._fresh: set[int] = set()
        self._owed: set[int] = set()                 # missing at the end of the last window
        self._held: dict[int, tuple] = {}            # owed COB-ID -> its first frame's values
        self._open = False
        self._opened_at = 0.0          # host clock (time.time) just before the SYNC was sent [s]
        self._closes_at = 0.0          # monotonic end of the window [s]
        self._attached = False
        self._sent_ns = 0
        #: The TPDOs are read only before the next SYNC (``cia402.tpdo_read = "before_sync"``):
        #: the round trip is then the last answer's bus stamp minus the SYNC's, not the time
        #: it was read.
        self.read_before_sync = False
        self._last_stamp = 0.0  # bus stamp of the last TPDO taken or held [s, host clock]
        #: SYNC data per counter value, made once (not a bytes object per SYNC)
        self._sync_data = [sync_payload(c) for c in range(counter_overflow + 1)]

    # -- set-up ------------------------------------------------------------------------------
    def add_tpdo(self, codec: PdoCodec, sink: Sink) -> None:
        """Expect ``codec``'s frame after every SYNC; accepted values go to ``sink``."""
        if codec.cob_id in self._tpdos:
            raise ValueError(f"COB-ID 0x{codec.cob_id:03X} is mapped twice")
        self._tpdos[codec.cob_id] = (codec, sink)

    @property
    def sent_ns(self) -> int:
        """perf_counter [ns] when the last SYNC went on the bus."""
        return self._sent_ns

    @property
    def expected(self) -> set[int]:
        return set(self._tpdos)

    def attach(self) -> None:
        """From now on this loop reads the bus: canopen's notifier thread is stopped (SDO
        configuration is over; heartbeat and EMCY frames are passed on by :meth:`_dispatch`)."""
        if self._attached:
            return
        if self.network.notifier is not None:
            self.network.notifier.stop()
            self.network.notifier = None
        self._attached = True

    # -- one cycle -----------------------------------------------------------------------------
    def send(self, cob_id: int, data: bytes) -> None:
        """One classic 11-bit data frame of the cycle (SYNC, RPDO) on the raw path."""
        self.frames.send_raw(cob_id, data, is_fd=False, is_extended_id=False)

    def send_all(self, frames: list[tuple[int, bytes]]) -> None:
        """Classic 11-bit data frames ``(cob_id, data)`` of the cycle (the RPDOs), in order: on a
        bus that takes frames in one go (the unix bus) they wait for the next :meth:`sync` of
        this loop and go out with it, before the SYNC, in one datagram per peer; else (and
        while the kernel sends the SYNCs) at once, one :meth:`send` each
        (:func:`bridge.can.raw_frames.send_frames`)."""
        queued = [(cob_id, data, False, False) for cob_id, data in frames]
        if self._rpdos_with_sync and self.producer == "loop":
            self._queued.extend(queued)
            return
        send_frames(self.frames, queued)

    def flush(self) -> None:
        """Send the RPDOs waiting for a SYNC now (the kernel takes over the SYNCs)."""
        if self._queued:
            queued, self._queued = self._queued, []
            send_frames(self.frames, queued)

    def sync(self, window_s: float | None = None) -> None:
        """Send one SYNC (with the next counter value) -- or, bcm, wait for the kernel's next
        one -- and open its arrival window of ``window_s`` [s] (default: the cycle's)."""
        window = self.window_s if window_s is None else window_s
        if self.producer == "bcm":
            self._await_bcm_sync(window)
            return
        self.counter = next_sync_counter(self.counter, self.counter_overflow)
        self._open_window_now(window)
        if self._queued:  # the RPDOs first, then the SYNC: the order on a CAN bus
            frames, self._queued = self._queued, []
            frames.append((SYNC_COB_ID, self._sync_data[self.counter], False, False))
            if len(frames) <= BATCH_FRAMES:  # one datagram (the cycle's 2 RPDOs and the SYNC)
                self.frames.send_raw_frames(frames)  # type: ignore[attr-defined]
            else:
                send_frames(self.frames, frames)
        else:
            self.frames.send_raw(SYNC_COB_ID, self._sync_data[self.counter], is_fd=False,
                                 is_extended_id=False)
        self.stats.syncs += 1

    def _open_window_now(self, window_s: float) -> None:
        """The window of the SYNC this loop sends next (:meth:`_open_window` at age 0: the
        clocks read once each, just before the send)."""
        self._fresh.clear()
        self._held.clear()
        self._opened_at = time.time()
        self._closes_at = time.monotonic() + window_s
        self._sent_ns = time.perf_counter_ns()
        self._open = True

    def _open_window(self, stamp: float, window_s: float) -> None:
        """The window of the SYNC put on the bus at host time ``stamp`` [s]."""
        age_s = max(0.0, time.time() - stamp)
        self._fresh.clear()
        self._held.clear()
        self._opened_at = stamp
        self._closes_at = time.monotonic() - age_s + window_s
        self._sent_ns = time.perf_counter_ns() - round(age_s * 1e9)
        self._open = True

    # -- bcm -----------------------------------------------------------------------------------
    def _start_bcm(self) -> None:
        counters = range(1, self.counter_overflow + 1) if self.counter_overflow else (0,)
        frames = [can.Message(arbitration_id=SYNC_COB_ID, data=sync_payload(c),
                              is_extended_id=False) for c in counters]
        self._bcm_task = self.network.bus.send_periodic(frames, self.period_s)

    def use_bcm(self) -> None:
        """From the next SYNC on, the kernel's broadcast manager sends them (module doc)."""
        self.flush()
        self.producer = "bcm"

    def stop_producer(self) -> None:
        """Back to loop SYNCs (the shutdown walk): the broadcast manager's task stops."""
        self.producer = "loop"
        if self._bcm_task is not None:
            self._bcm_task.stop()
            self._bcm_task = None

    def _await_bcm_sync(self, window_s: float) -> None:
        """Until a SYNC of the broadcast manager is in; then take what else waits (a newer
        SYNC replaces it: the older one was passed over)."""
        if self._bcm_task is None:
            self._start_bcm()
        wait_s = max(window_s, 10 * self.period_s)
        give_up = time.monotonic() + wait_s
        seen = False
        for msg in self._waiting:
            self.stats.passed_over += seen
            seen = True
            self._bcm_sync_seen(host_stamp(msg.timestamp), window_s)
        self._waiting.clear()
        while True:
            msg = self._next_frame(0 if seen else max(0.0, give_up - time.monotonic()))
            if msg is None:
                if seen:
                    return
                if time.monotonic() >= give_up:
                    raise CyclicError("no SYNC from the kernel's broadcast manager within "
                                      f"{wait_s:.3g} s")
                continue
            if msg.arbitration_id != SYNC_COB_ID or msg.is_extended_id:
                self._dispatch(msg)
                continue
            self.stats.passed_over += seen  # a newer SYNC waits: the loop was late for this one
            seen = True
            self._bcm_sync_seen(host_stamp(msg.timestamp), window_s)

    def _bcm_sync_seen(self, stamp: float, window_s: float) -> None:
        if self._bcm_origin is None:
            self._bcm_origin = stamp
        ideal = self._bcm_origin + self.stats.syncs * self.period_s
        self.stats.sync_phase_ns.append(round((stamp - ideal) * 1e9))
        self.stats.syncs += 1
        self._open_window(stamp, window_s)

    def collect(self) -> bool:
        """Read the bus until every expected TPDO of this SYNC is in or the window closes;
        False (and the missing ones counted) if one did not come."""
        n_expected, fresh, monotonic = len(self._tpdos), self._fresh, time.monotonic
        if self._recv_batch is not None:  # a datagram at a time (module doc)
            recv_batch, dispatch_all = self._recv_batch, self._dispatch_all
            while self._open and len(fresh) < n_expected:
                remaining = self._closes_at - monotonic()
                if remaining <= 0:
                    break
                if self._left:  # handed over next, as the frame-by-frame reader would
                    frames, self._left = self._left, []
                else:
                    frames = recv_batch(remaining)
                if frames:
                    dispatch_all(frames, n_expected)
        else:
            recv, dispatch = self._next_frame, self._dispatch
            while self._open and len(fresh) < n_expected:
                remaining = self._closes_at - monotonic()
                if remaining <= 0:
                    break
                msg = recv(remaining)
                if msg is not None:
                    dispatch(msg)
        self._open = False
        if self._held:  # a lone frame of an owed COB-ID (module doc)
            for cob in list(self._held):
                self._take(cob, self._held.pop(cob))
        missing = n_expected - len(fresh)
        if not missing:
            self._owed.clear()  # the same set, emptied: nothing owed after a complete window
            if self.read_before_sync:
                answered_s = host_stamp(self._last_stamp) - self._opened_at
                self.stats.round_trip_ns.append(max(0, round(answered_s * 1e9)))
            else:
                self.stats.round_trip_ns.append(time.perf_counter_ns() - self._sent_ns)
            return True
        self._owed = set(self._tpdos) - fresh
        self.stats.missing_tpdos += missing
        return False

    def _next_frame(self, timeout_s: float) -> RawFrame | None:
        """The next frame of the bus within ``timeout_s`` [s], one at a time; where the bus
        has it, every frame of the next datagram in one receive (the drives' answer to a SYNC)."""
        return self._reader.next(timeout_s)

    def _dispatch_all(self, frames: list[RawFrame], n_expected: int) -> None:
        """The frames of one datagram, in order, as :meth:`_dispatch` handles them one by one;
        the window and the host clock are read once for all (the frames arrived together, one
        stamp). The common frame -- the first answer of a COB-ID nothing is owed on, on the
        bus inside the open window -- is taken here; every other goes to :meth:`_dispatch`.
        Once the window is complete (``n_expected`` answers) or closed, the frames left wait
        for the next :meth:`collect`, as they would in the frame-by-frame reader."""
        tpdos, fresh, owed, opened_at = self._tpdos, self._fresh, self._owed, self._opened_at
        in_window = self._open and time.monotonic() <= self._closes_at
        now = time.time()
        for i, msg in enumerate(frames):
            if len(fresh) >= n_expected or not self._open:
                self._left = frames[i:]
                return
            entry = None if msg.is_extended_id else tpdos.get(msg.arbitration_id)
            stamp = msg.timestamp
            if (entry is None or not in_window or owed or msg.arbitration_id in fresh
                    or (stamp if abs(stamp - now) < STAMP_TRUST_S else now) < opened_at):
                self._dispatch(msg)
                continue
            try:
                values = entry[0].layout.unpack_from(msg.data)
            except Exception:  # a short frame: counted where every frame is (struct.error)
                self._dispatch(msg)
                continue
            self._last_stamp = stamp
            fresh.add(msg.arbitration_id)
            entry[1](values)

    def _dispatch(self, msg: RawFrame) -> None:
        cob = msg.arbitration_id
        # A 29-bit frame is never CANopen's: canopen gets it (as its own listener would)
        entry = None if msg.is_extended_id else self._tpdos.get(cob)
        if entry is None:
            if cob == SYNC_COB_ID and self.producer == "bcm" and not msg.is_extended_id:
                self._waiting.append(msg)  # the next SYNC closes this window
                self._open = False
                return
            self.network.notify(cob, msg.data, msg.timestamp)
            return
        if cob in self._fresh or not self._answers_open_sync(msg):
            self.stats.late_tpdos += 1
            self._settled(cob)
            return
        codec, sink = entry
        try:
            values = codec.layout.unpack_from(msg.data)  # codec.unpack without its call
        except Exception:  # a short frame is no answer; struct.error
            self.stats.late_tpdos += 1
            return
        self._last_stamp = msg.timestamp
        if self._owed and cob in self._owed:
            if cob not in self._held:  # the stale answer or the fresh one: wait and see
                self._held[cob] = values
                return
            del self._held[cob]  # a second frame: the held one answered the last SYNC
            self.stats.late_tpdos += 1
        self._take(cob, values)

    def _take(self, cob: int, values: tuple) -> None:
        """The answer of ``cob`` to the open SYNC: into its sink."""
        if self._owed:
            self._owed.discard(cob)
        self._fresh.add(cob)
        self._tpdos[cob][1](values)

    def _settled(self, cob: int) -> None:
        """A stale frame of an owed COB-ID came: the debt is paid, a held frame is fresh."""
        if cob in self._owed:
            self._owed.discard(cob)
            if cob in self._held:
                self._take(cob, self._held.pop(cob))

    def _answers_open_sync(self, msg: RawFrame) -> bool:
        """The frame was on the bus inside the open window (module doc)."""
        if not self._open or time.monotonic() > self._closes_at:
            return False
        return host_stamp(msg.timestamp) >= self._opened_at

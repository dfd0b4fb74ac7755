"""The CiA 402 master's TPDO window read a datagram at a time (the unix bus's
``recv_raw_batch``: :meth:`CyclicMaster._dispatch_all`) decides every frame as the frame-by-frame
path does: the same answers taken, the same values in the sinks, the same frames counted late
or missing, the same frames passed on to canopen -- for any script of datagrams (first answers,
second answers, stale frames stamped before the window, short frames, 29-bit frames, foreign
frames, answers that never come). Time is a simulated clock: the script bus moves it past the
window when a window's datagrams are used up."""

from __future__ import annotations

import struct
from types import SimpleNamespace

import pytest
from hypothesis import example, given, settings
from hypothesis import strategies as st

from bridge.can.raw_frames import RawFrame
from bridge.protocols.cia402 import cyclic, pdo
from bridge.protocols.cia402.cyclic import CyclicMaster
from bridge.protocols.cia402.pdo import PdoCodec

WINDOW_S = 0.5
#: The cycle's TPDOs as the master maps them (drives x, y: TPDO 1-2; the sensor: TPDO 1).
TPDOS = {0x181: "<Hh", 0x281: "<ii", 0x182: "<Hh", 0x282: "<ii", 0x183: "<i"}
HEARTBEAT = 0x701


class Clock:
    """Simulated monotonic, wall and perf clocks of the cyclic module (one time line)."""

    def __init__(self) -> None:
        self.t = 0.0

    def monotonic(self) -> float:
        return self.t

    def time(self) -> float:
        return 1_000_000.0 + self.t

    def perf_counter_ns(self) -> int:
        return round(self.t * 1e9)


class ScriptBus:
    """The master's raw path, fed a script: per window, datagrams of (COB-ID, data, extended,
    stamped before the window or inside it). ``batches``: hand a datagram over whole."""

    def __init__(self, clock: Clock, script, batches: bool) -> None:
        self.clock, self.script, self.window = clock, [list(w) for w in script], -1
        self.master: CyclicMaster | None = None
        self._frames: list[RawFrame] = []
        if batches:
            self.recv_raw_batch = self._recv_batch

    def send_raw(self, arbitration_id, data, *, is_fd, is_extended_id, bitrate_switch=False):
        if arbitration_id == 0x080:
            self.window += 1  # the SYNC opens the next window of the script

    def _datagram(self) -> list[RawFrame] | None:
        datagrams = self.script[self.window] if self.window < len(self.script) else []
        if not datagrams:
            self.clock.t += WINDOW_S * 2  # nothing more this window: time runs past it
            return None
        opened = self.master._opened_at
        self.clock.t += 1e-5
        return [RawFrame(cob, data, False, ext, opened + (-1e-4 if before else 1e-4))
                for cob, data, ext, before in datagrams.pop(0)]

    def _recv_batch(self, timeout):
        return self._datagram()

    def recv_raw(self, timeout):
        if not self._frames:
            self._frames = self._datagram() or []
        return self._frames.pop(0) if self._frames else None


def frame_of(cob: int, short: bool) -> bytes:
    data = struct.pack(TPDOS.get(cob, "<i"), *([7] * len(TPDOS.get(cob, "<i")[1:])))
    return data[:1] if short else data


frames = st.builds(lambda cob, short, ext, before: (cob, frame_of(cob, short), ext, before),
                   st.sampled_from([*TPDOS, HEARTBEAT]), st.booleans(), st.booleans(), st.booleans())
common = st.builds(lambda cob, before: (cob, frame_of(cob, False), False, before),
                   st.sampled_from(list(TPDOS)), st.booleans())
datagram = st.lists(st.one_of(common, common, frames), min_size=1, max_size=7)
scripts = st.lists(st.lists(datagram, max_size=3), min_size=1, max_size=6)


def run(script, batches: bool) -> dict:
    clock = Clock()
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(cyclic, "time", clock)  # both modules' clocks: host_stamp reads pdo's
        mp.setattr(pdo, "time", clock)
        return _run(clock, script, batches)


def _run(clock: Clock, script, batches: bool) -> dict:
    bus = ScriptBus(clock, script, batches)
    notified, taken = [], []
    network = SimpleNamespace(bus=bus, notifier=None,
                              notify=lambda cob, data, stamp: notified.append((cob, data)))
    master = bus.master = CyclicMaster(network, WINDOW_S, 240, 1e-3)
    assert (master._recv_batch is not None) == batches
    for cob, layout in TPDOS.items():
        master.add_tpdo(PdoCodec(cob, (), struct.Struct(layout)),
                        lambda values, cob=cob: taken.append((master.stats.syncs, cob, values)))
    complete = []
    for _ in script:
        master.sync()
        complete.append(master.collect())
    st_ = master.stats
    return {"complete": complete, "taken": taken, "notified": notified,
            "late": st_.late_tpdos, "missing": st_.missing_tpdos, "owed": set(master._owed)}


#: Every answer, then a second one of 0x181 in the same datagram: the frames after the
#: complete window wait for the next one (found by this test).
SURPLUS = [[[(cob, frame_of(cob, False), False, False) for cob in TPDOS]
            + [(0x181, frame_of(0x181, False), False, False)]]]


@settings(max_examples=200, deadline=None)
@given(scripts)
@example(SURPLUS)
@example(SURPLUS + [[]])
def test_a_datagram_at_a_time_decides_every_frame_as_frame_by_frame(script):
    assert run(script, True) == run(script, False)


def test_the_common_answer_is_taken_whole_and_a_stale_or_second_frame_counted_late():
    answer = [(cob, frame_of(cob, False), False, False) for cob in TPDOS]
    stale = [(0x181, frame_of(0x181, False), False, True)]
    second = [(0x281, frame_of(0x281, False), False, False)]
    got = run([[stale + answer[:2] + second + answer[2:]]], True)
    assert got["complete"] == [True]
    assert [cob for _k, cob, _v in got["taken"]] == list(TPDOS)
    assert got["late"] == 2 and got["missing"] == 0

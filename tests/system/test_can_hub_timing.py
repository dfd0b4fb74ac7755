"""``bus.emulate_timing`` (issue 9 item 5): the embedded hub holds each frame on a virtual wire
for its bit time (worst-case stuffing), one at a time, arbitration by identifier. The wire
(bridge/can/virtual_wire.py) is tested on its own with given times; through the hub, a trace's frame
spacing is compared with the computed wire time. Hub stamps are epoch floats of about 1.8e9 s,
resolved to 0.24 us: spacings are compared within 1 us."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import threading
import time

import can
import pytest
from can_hub_helpers import BINARY, WAIT_S, RawClient, binary_can, masked, remote_bus, running_hub
from fixtures_bridge import assert_equals_simulate

from bridge.can import codec as cc
from bridge.can import wire_time
from bridge.can.bus_config import BusConfig
from bridge.can.can_hub import WireTiming, arbitration_key
from bridge.can.transport import EmbeddedServer
from bridge.can.virtual_wire import VirtualWire
from bridge.config.hil_config import load_hil_config
from smc_hil.errors import ConfigError

#: serial: timing-sensitive, `make test` runs it after the parallel phase, alone
pytestmark = [pytest.mark.usefixtures("bridge_leak_check"), pytest.mark.serial]

#: Float resolution of an epoch stamp, and then some [s].
STAMP_TOL_S = 1e-6
FD, BRS, EXT, RTR = 0x8, 0x10, 0x1, 0x2


# -- the wire on its own -----------------------------------------------------------------------
def test_back_to_back_frames_follow_each_other_exactly():
    wire = VirtualWire()
    for i, d in enumerate([1e-4, 2e-4, 5e-5]):
        wire.offer("a", (0x100 + i,), d, bytes([i]), now_s=10.0)
    assert wire.pop_due(10.0001 - 1e-9) == []  # the first one holds the wire until 10.0001
    done = wire.pop_due(11.0)
    assert [p for _s, p, _e in done] == [b"\x00", b"\x01", b"\x02"]
    assert [e for _s, _p, e in done] == pytest.approx([10.0001, 10.0003, 10.00035], abs=1e-12)


def test_arbitration_lowest_id_wins_among_waiting_each_sender_in_order():
    wire = VirtualWire()
    wire.offer("a", (0x700,), 1.0, b"blocker", 0.0)
    wire.offer("a", (0x500,), 1.0, b"a 0x500", 0.1)
    wire.offer("b", (0x100,), 1.0, b"b 0x100", 0.2)
    wire.offer("b", (0x050,), 1.0, b"b 0x050", 0.3)  # behind b's own 0x100
    wire.offer("c", (0x600,), 1.0, b"c 0x600", 0.4)
    assert [p for _s, p, _e in wire.pop_due(99.0)] == \
        [b"blocker", b"b 0x100", b"b 0x050", b"a 0x500", b"c 0x600"]


def test_an_idle_wire_takes_a_frame_when_it_is_offered():
    wire = VirtualWire()
    wire.offer("a", (1,), 1.0, b"x", 0.0)
    assert wire.pop_due(5.0)[0][2] == 1.0
    wire.offer("a", (1,), 1.0, b"y", 7.0)  # the wire was idle from 1 to 7
    assert wire.due_s() == 8.0


def test_a_full_transmit_queue_refuses_the_frame():
    wire = VirtualWire(max_queued=2)
    assert [wire.offer("a", (1,), 1.0, b"", 0.0) for _ in range(4)] == [True, True, True, False]


def test_a_departed_sender_has_its_waiting_frames_dropped():
    wire = VirtualWire()
    for sender in "aab":
        wire.offer(sender, (1,), 1.0, sender.encode(), 0.0)
    wire.forget("a")
    assert [p for _s, p, _e in wire.pop_due(9.0)] == [b"a", b"b"]  # the first was on the wire


def test_arbitration_key_orders_as_the_bits_on_the_wire():
    frames = {"ext 0x100<<18": binary_can(0x100 << 18, bytes(8), EXT),
              "base remote 0x100": binary_can(0x100, b"", RTR, dlc=8),
              "base data 0x100": binary_can(0x100, bytes(8)),
              "base data 0x0FF": binary_can(0x0FF, bytes(8)),
              "ext 0x0FF<<18 | 1": binary_can((0x0FF << 18) | 1, bytes(8), EXT)}
    assert sorted(frames, key=lambda k: arbitration_key(frames[k])) == [
        "base data 0x0FF", "ext 0x0FF<<18 | 1", "base data 0x100", "base remote 0x100",
        "ext 0x100<<18"]


@pytest.mark.parametrize("payload, bits", [
    (binary_can(0x100, bytes(8)), 135),  # classic 8 bytes worst case (docs: 135 us at 1 Mbit/s)
    (binary_can(0x100, b""), 55),
    (binary_can(0x100, b"", RTR, dlc=8), 55),  # a remote frame carries no data
    (binary_can(0x1ABCDEF, bytes(8), EXT), 160)])
def test_classic_wire_times(payload, bits):
    assert WireTiming(1e6, 5e6).frame_time_s(payload) == pytest.approx(bits * 1e-6, abs=1e-12)


def test_fd_wire_time_switches_to_the_data_rate_only_with_brs():
    fd64 = binary_can(0x100, bytes(64), FD)
    nominal, data = wire_time.fd_frame_bits(64)
    timing = WireTiming(1e6, 5e6)
    assert timing.frame_time_s(fd64) == pytest.approx((nominal + data) / 1e6, abs=1e-12)
    assert timing.frame_time_s(binary_can(0x100, bytes(64), FD | BRS)) == \
        pytest.approx(nominal / 1e6 + data / 5e6, abs=1e-12)


# -- through the hub ---------------------------------------------------------------------------
BURST = [binary_can(0x100, bytes(8)), binary_can(0x101, b""), binary_can(0x1ABCDEF, bytes(8), EXT),
         binary_can(0x102, bytes(64), FD | BRS), binary_can(0x103, bytes(12), FD),
         binary_can(0x104, b"", RTR, dlc=8), binary_can(0x105, bytes(3))]


def received(bus: can.BusABC, n: int) -> list[can.Message]:
    got = [bus.recv(WAIT_S) for _ in range(n)]
    assert None not in got
    return got


def test_a_burst_is_spaced_by_each_frames_wire_time():
    timing = WireTiming(1e6, 5e6)
    with running_hub(timing=timing) as hub:
        rx = remote_bus(hub.port)
        try:
            with RawClient(hub.port) as tx:
                tx.join()
                tx.send(b"".join(masked(BINARY, p) for p in BURST))  # all waiting at once
                got = received(rx, len(BURST))
        finally:
            rx.shutdown()
    spacing = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert [m.arbitration_id for m in got] == [HEADER_ID(p) for p in BURST]
    assert spacing == pytest.approx([timing.frame_time_s(p) for p in BURST[1:]], abs=STAMP_TOL_S)


def HEADER_ID(payload: bytes) -> int:  # noqa: N802 -- reads like the field it is
    return struct.unpack_from(">I", payload, 9)[0]


class HeldWire(VirtualWire):
    """The hub's wire on a clock the test holds: every frame is offered at t = 0 s and none
    ends until :attr:`released` is set; then every frame ends in wire order (their times are
    the wire's, from t = 0). So the frames are all waiting, whatever the machine's load."""

    def __init__(self) -> None:
        super().__init__()
        self.released = threading.Event()

    def offer(self, sender, key, duration_s, payload, now_s, start=True) -> bool:
        return super().offer(sender, key, duration_s, payload, 0.0, start)

    def due_s(self) -> float | None:  # held: the hub looks again in a while, not at once
        due = super().due_s()
        return due if due is None or self.released.is_set() else time.monotonic() + 0.01

    def pop_due(self, now_s: float):
        return super().pop_due(math.inf) if self.released.is_set() else []

    def waiting(self) -> int:
        return sum(len(q) for q in self.queues.values())


def wait_until(condition, what: str) -> None:
    deadline = time.monotonic() + WAIT_S
    while not condition():
        assert time.monotonic() < deadline, what
        time.sleep(0.005)


def test_frames_of_two_senders_waiting_for_the_wire_go_by_identifier():
    """a's 0x700 holds the wire; a's 0x500 and b's 0x100, 0x050 are offered while it does (the
    hub's wire is held until all three wait: the precondition by construction, not by a 71 ms
    frame outlasting the machine's stalls); then the lowest waiting identifier wins each time,
    each sender's frames in their order, back to back."""
    timing = WireTiming(10_000, 10_000)
    with running_hub(timing=timing) as hub:
        hub.wire = wire = HeldWire()
        rx = remote_bus(hub.port)
        try:
            with RawClient(hub.port) as a, RawClient(hub.port) as b:
                a.join(), b.join()
                a.send(masked(BINARY, binary_can(0x700, bytes(64), FD))
                       + masked(BINARY, binary_can(0x500, b"a")))
                wait_until(lambda: wire.current is not None and wire.waiting() == 1,
                           "a's frames did not reach the hub's wire")
                b.send(masked(BINARY, binary_can(0x100, b"b")) + masked(BINARY, binary_can(0x050, b"b")))
                wait_until(lambda: wire.waiting() == 3, "b's frames did not reach the hub's wire")
                wire.released.set()
                got = received(rx, 4)
        finally:
            rx.shutdown()
    assert [m.arbitration_id for m in got] == [0x700, 0x100, 0x050, 0x500]
    spacing = [y.timestamp - x.timestamp for x, y in zip(got, got[1:])]
    assert spacing == pytest.approx([wire_time.frame_time_s(1, 10_000)] * 3, abs=STAMP_TOL_S)


def test_a_sender_that_leaves_still_has_its_frames_delivered():
    """Issue 16 item 6: three frames of 71 ms are waiting for the wire when their sender
    closes its connection; all three still go out."""
    with running_hub(timing=WireTiming(10_000, 10_000)) as hub:
        rx = remote_bus(hub.port)
        try:
            with RawClient(hub.port) as tx:
                tx.join()
                tx.send(b"".join(masked(BINARY, binary_can(0x10 + i, bytes(64), FD))
                                 for i in range(3)))
            got = received(rx, 3)
        finally:
            rx.shutdown()
    assert [m.arbitration_id for m in got] == [0x10, 0x11, 0x12]


def test_emulation_is_off_by_default():
    cfg = load_hil_config(None, ["bus.embedded_server=hub"])["bus"]
    assert "--emulate-timing" not in EmbeddedServer.for_bus(BusConfig.from_table(cfg)).hub_args
    with running_hub() as hub:
        assert hub.wire is None


def test_config_passes_the_bit_rates_to_the_hub():
    cfg = load_hil_config(None, ["bus.emulate_timing=true", "bus.bitrate=500000",
                                 "bus.data_bitrate=4000000", "bus.port=5",
                                 "bus.embedded_server=hub"])["bus"]
    assert EmbeddedServer.for_bus(BusConfig.from_table(cfg)).hub_args == ("--emulate-timing", "500000", "4000000")


@pytest.mark.parametrize("items", [["bus.transport=virtual"],
                                   ["bus.embedded_server=can-remote"]])
def test_config_refuses_emulation_where_no_hub_emulates(items):
    with pytest.raises(ConfigError, match="bus.emulate_timing: value True: only the embedded"):
        load_hil_config(None, ["bus.emulate_timing=true", *items])


def test_hub_command_line_refuses_a_zero_bit_rate():
    proc = subprocess.run([sys.executable, "-m", "bridge.can.can_hub", "--emulate-timing", "0", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "must be > 0" in proc.stderr


@pytest.mark.parametrize("server", ["unix", "hub"])
def test_hil_trace_on_the_emulated_wire_has_no_overlapping_frames(tmp_path, server):
    """A lockstep HIL run with bus.emulate_timing (the unix bus's wire node, the hub's wire): in
    its CAN trace no frame starts before the previous one ended (spacing >= the later frame's
    wire time, 1 Mbit/s, worst-case stuffing), each side's last status frame is on it (issue
    16 item 6: a side that finishes leaves its last frames on the bus), and lockstep still
    equals simulate bit for bit."""
    proc = subprocess.run([sys.executable, "-m", "smc_hil.cli", "hil", "--out", str(tmp_path),
                           "--duration", "0.1", "--set", "bus.emulate_timing=true",
                           "--set", f"bus.embedded_server={server}"],
                          capture_output=True, text=True, timeout=600)
    assert "frames rejected 0" in proc.stdout, proc.stderr[-2000:]
    msgs = list(can.BLFReader(str(tmp_path / "trace.blf")))
    timing = WireTiming(1e6, 2e6)
    short = [(hex(b.arbitration_id), b.timestamp - a.timestamp) for a, b in zip(msgs, msgs[1:])
             if b.timestamp - a.timestamp < timing.frame_time_s(_payload(b)) - STAMP_TOL_S]
    assert len(msgs) > 300 and short == []
    codec = cc.Codec()
    for side, name in (("plant", cc.PLANT_STATUS), ("controller", cc.CTRL_STATUS)):
        frame_id = codec.frame(name).frame_id
        last = [m for m in msgs if m.arbitration_id == frame_id][-1]
        state = str(codec.db.decode_message(frame_id, bytes(last.data))["state"])
        final = json.loads((tmp_path / f"{side}_stats.json").read_text())["final_state"]
        assert state == final, (side, state, final)
    assert_equals_simulate(tmp_path, None, 0.1)


def _payload(msg: can.Message) -> bytes:
    flags = (EXT if msg.is_extended_id else 0) | (FD if msg.is_fd else 0) \
        | (BRS if msg.bitrate_switch else 0) | (RTR if msg.is_remote_frame else 0)
    return binary_can(msg.arbitration_id, bytes(msg.data), flags, dlc=msg.dlc)

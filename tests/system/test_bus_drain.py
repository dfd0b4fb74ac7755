"""A passive node's relay (bridge/can/drain.py, issue 21 items 1-2): every frame its socket got
reaches the reader in order, however long the reader does not read (within the buffer); a
full buffer drops frames and says how many; ``finish`` delivers what the relay and the socket
still hold. The senders here wait for a full queue (``send_timeout``), so that nothing is
lost before the relay: the counts below are exact, not timing-dependent."""

from __future__ import annotations

import can
import pytest

from bridge.can.drain import MIN_WAKE_S, QUEUE_SHARE, DrainedBus, queue_datagrams
from bridge.can.transport import open_transport
from bridge.can.unix_bus import INTERFACE

pytestmark = pytest.mark.usefixtures("bridge_leak_check")
WAIT_S = 10.0


@pytest.fixture
def nodes(tmp_path):
    """(sender, the passive node's inner bus) of one unix bus; the drained bus is the test's."""
    channel = str(tmp_path / "bus")
    rx = can.Bus(interface=INTERFACE, channel=channel)
    tx = can.Bus(interface=INTERFACE, channel=channel, send_timeout=WAIT_S)
    yield tx, rx
    tx.shutdown(), rx.shutdown()


@pytest.fixture(params=[0.0, 0.001], ids=["woken-by-every-datagram", "on-a-1ms-timer"])
def wake_s(request) -> float:
    """The relay's two ways to read: lockstep's (waits on the socket), realtime's (a timer)."""
    return request.param


def frame(i: int) -> can.Message:
    return can.Message(arbitration_id=i & 0x7FF, data=i.to_bytes(4, "little"), is_extended_id=False)


def read_to_the_end(drained: DrainedBus) -> list[int]:
    """What the relay delivers after ``finish``, to the end of its pipe."""
    got = []
    while not drained.done():
        msg = drained.recv(WAIT_S)
        if msg is not None:
            got.append(int.from_bytes(msg.data, "little"))
    return got


def test_a_reader_that_does_not_read_loses_nothing_within_the_buffer(nodes, wake_s):
    tx, rx = nodes
    drained = DrainedBus(rx, max_frames=5000, wake_s=wake_s)
    try:
        for i in range(3000):  # 300 times the socket's queue, none read meanwhile
            tx.send(frame(i))
        got = [drained.recv(WAIT_S) for _ in range(3000)]
        assert [int.from_bytes(m.data, "little") for m in got] == list(range(3000))
        assert drained.recv(0.05) is None
        assert drained.lost() == 0 and tx.stats()["tx_dropped"] == 0
    finally:
        drained.shutdown()
    assert drained.stats()["buffer_dropped"] == 0


def test_a_full_buffer_drops_and_counts_what_does_not_fit(nodes, wake_s):
    """The pipe to the reader holds what it holds (about 1 MiB); beyond it and the buffer's
    100 frames every frame is dropped and counted by the relay; the reader gets the others in
    order (a drop before a frame it got is a gap it counts: ``rx_lost``)."""
    tx, rx = nodes
    drained = DrainedBus(rx, max_frames=100, wake_s=wake_s)
    n = 20_000  # more than a 1 MiB pipe (11915 datagrams) and the buffer hold
    try:
        for i in range(n):
            tx.send(frame(i))
        drained.finish()  # the relay delivers what it holds and ends
        got = read_to_the_end(drained)
        stats = drained.stats()
    finally:
        drained.shutdown()
    assert stats["buffer_dropped"] > 0 and stats["buffer_high_water"] == 100
    assert len(got) + stats["buffer_dropped"] == n
    assert got == sorted(got) and len(set(got)) == len(got)
    gaps = sum(b - a - 1 for a, b in zip(got, got[1:]))
    assert stats["rx_lost"] == gaps + got[0]


def test_finish_delivers_what_the_socket_still_holds(nodes, wake_s):
    tx, rx = nodes
    drained = DrainedBus(rx, max_frames=1000, wake_s=wake_s)
    try:
        for i in range(8):
            tx.send(frame(i))
        drained.finish()
        got = read_to_the_end(drained)
    finally:
        drained.shutdown()
    assert got == list(range(8))


def test_another_bus_is_read_directly(virtual_bus_cfg):
    a, b = open_transport(virtual_bus_cfg), open_transport(virtual_bus_cfg)
    drained = DrainedBus(b.bus)
    try:
        a.send(frame(7))
        assert drained.recv(WAIT_S).arbitration_id == 7
        assert drained.stats() == {} and drained.lost() == 0
    finally:
        drained.shutdown(), a.close(), b.close()


def test_a_relay_on_a_timer_wakes_more_often_when_its_ticks_fill_the_queue(nodes):
    """Traffic denser than the period allows (the sender waits for each full queue): the relay
    shortens its period to MIN_WAKE_S and says so (issue 16, item 6: a CiA 402 bus fills 8-9
    of the queue's 10 datagrams in each 1 ms tick)."""
    tx, rx = nodes
    drained = DrainedBus(rx, max_frames=5000, wake_s=0.001)
    try:
        for i in range(3000):
            tx.send(frame(i))
        got = [drained.recv(WAIT_S) for _ in range(3000)]
        drained.finish()
        read_to_the_end(drained)
        stats = drained.stats()
    finally:
        drained.shutdown()
    assert [int.from_bytes(m.data, "little") for m in got] == list(range(3000))
    assert stats["shortest_wake_s"] == MIN_WAKE_S and stats["tick_high_water"] > queue_datagrams() * QUEUE_SHARE

"""A unix-bus node's frames reach every peer in the order of their sequence numbers, also when
two threads of the node send (issue 16, item 6: the cia402 trace on the unix bus counted 16-52
frames lost per run). canopen's heartbeat is a python-can cyclic task, a thread of its own
beside the simulated cell's or the master's cyclic loop, on the same bus: a frame of one thread
that overtook the other's already numbered frame counted as a gap at every receiver
(``rx_lost``), though no frame was missing. The thread switch is injected, not waited for.
"""

from __future__ import annotations

import threading

import can
import pytest

from bridge.can.unix_bus import UnixDatagramBus

#: How long the stalled sender waits for the other thread's frame to go first [s].
STALL_S = 0.2
CYCLIC_ID, HEARTBEAT_ID = 0x181, 0x701


@pytest.fixture
def nodes(tmp_path):
    channel = str(tmp_path / "bus")
    rx = UnixDatagramBus(channel)
    tx = UnixDatagramBus(channel)
    yield rx, tx
    tx.shutdown()
    rx.shutdown()


def _frame(arbitration_id: int) -> can.Message:
    return can.Message(arbitration_id=arbitration_id, data=b"\x05", is_extended_id=False)


def test_a_frame_sent_by_another_thread_meanwhile_does_not_overtake_a_numbered_one(nodes):
    rx, tx = nodes
    send_datagram = tx.send_datagram
    stalls = []

    def stalled(data: bytes) -> None:
        # the cyclic thread is preempted after numbering its frame, before sending it
        if not stalls:
            stalls.append(True)
            numbered.set()
            heartbeat.join(STALL_S)  # the heartbeat thread's frame goes meanwhile, if it can
        send_datagram(data)

    numbered = threading.Event()
    heartbeat = threading.Thread(target=lambda: (numbered.wait(), tx.send(_frame(HEARTBEAT_ID))))
    tx.send(_frame(0x77F))  # a frame before: the receiver knows the sender's sequence
    tx.send_datagram = stalled
    heartbeat.start()
    tx.send_raw(CYCLIC_ID, b"\x01\x02", is_fd=False, is_extended_id=False)
    heartbeat.join()
    tx.send(_frame(0x77F))  # and one after
    received = [rx.recv(1.0) for _ in range(4)]
    assert [m.arbitration_id for m in received] == [0x77F, CYCLIC_ID, HEARTBEAT_ID, 0x77F]
    assert rx.stats()["rx_lost"] == 0


def test_a_real_gap_is_still_counted(nodes):
    rx, tx = nodes
    tx.send(_frame(0x77F))
    tx._seq += 2  # two frames numbered but never sent: what a full queue does to a listener
    tx.send(_frame(0x77F))
    assert rx.recv(1.0) is not None and rx.recv(1.0) is not None
    assert rx.stats()["rx_lost"] == 2

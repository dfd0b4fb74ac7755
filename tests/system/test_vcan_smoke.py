"""python-can over a real SocketCAN vcan0: the kernel features the HIL bridge relies on.

On a host without vcan these run inside the QEMU VM (see tests/system/test_vcan_in_vm.py).
Receives use generous timeouts because the VM's emulated CPU is 20-30x slower than the host;
a frame that arrives returns at once, so the timeouts never pace a passing test.
"""

from __future__ import annotations

import can
import pytest

pytestmark = pytest.mark.vcan

#: Upper bound for one frame to come back through the kernel, even under TCG emulation [s].
RECV_TIMEOUT_S = 5.0
#: How long to wait to conclude that a filtered frame was really dropped [s].
ABSENT_WAIT_S = 0.5


@pytest.fixture
def bus_pair(vcan_channel: str):
    """Two independent sockets on the same vcan: one sends, the other receives."""
    tx = can.Bus(interface="socketcan", channel=vcan_channel, receive_own_messages=False)
    rx = can.Bus(interface="socketcan", channel=vcan_channel, receive_own_messages=False)
    try:
        yield tx, rx
    finally:
        tx.shutdown()
        rx.shutdown()


def test_round_trip_preserves_id_and_data(bus_pair) -> None:
    tx, rx = bus_pair
    sent = can.Message(arbitration_id=0x123, data=bytes([1, 2, 3, 4, 5, 6, 7, 8]),
                       is_extended_id=False)
    tx.send(sent)
    got = rx.recv(timeout=RECV_TIMEOUT_S)
    assert got is not None, "frame sent on vcan0 never arrived"
    assert (got.arbitration_id, bytes(got.data), got.is_extended_id) == (0x123, sent.data, False)
    assert got.timestamp > 0.0  # kernel timestamp (epoch seconds)


def test_kernel_filter_drops_other_ids(bus_pair) -> None:
    tx, rx = bus_pair
    rx.set_filters([{"can_id": 0x200, "can_mask": 0x7FF, "extended": False}])
    tx.send(can.Message(arbitration_id=0x201, data=b"\x00", is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x200, data=b"\x2a", is_extended_id=False))
    got = rx.recv(timeout=RECV_TIMEOUT_S)
    assert got is not None and got.arbitration_id == 0x200 and bytes(got.data) == b"\x2a"
    # 0x201 was sent first: had the filter let it through, it would have arrived before 0x200.
    assert rx.recv(timeout=ABSENT_WAIT_S) is None


def test_injected_error_frame_is_received_as_error(vcan_channel: str) -> None:
    # vcan never produces error frames by itself (it cannot go bus-off), so inject one; a
    # receiver only sees error frames after enabling them with an error mask (python-can's
    # socketcan backend does so for every bus).
    tx = can.Bus(interface="socketcan", channel=vcan_channel)
    rx = can.Bus(interface="socketcan", channel=vcan_channel)
    try:
        tx.send(can.Message(arbitration_id=0x004, is_error_frame=True, is_extended_id=False,
                            data=bytes([0, 0x04, 0, 0, 0, 0, 0, 0])))  # controller problem: RX warning
        got = rx.recv(timeout=RECV_TIMEOUT_S)
    finally:
        tx.shutdown()
        rx.shutdown()
    assert got is not None, "injected error frame never arrived"
    assert got.is_error_frame
    assert got.arbitration_id & 0x004  # CAN_ERR_CRTL class bit kept

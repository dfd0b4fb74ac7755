"""The raw-frame path over a python-can bus without one: the same frames as can.Message."""

import can

from bridge.can.raw_frames import MessageFrames, RawFrame, RawFrameBus, raw_path


def _pair():
    channel = "raw-frames-test"
    return (can.Bus(interface="virtual", channel=channel),
            can.Bus(interface="virtual", channel=channel))


def test_a_bus_without_the_raw_path_gets_the_message_adapter():
    a, b = _pair()
    try:
        path = raw_path(a)
        assert isinstance(path, MessageFrames) and not isinstance(a, RawFrameBus)
    finally:
        a.shutdown()
        b.shutdown()


def test_frames_cross_the_adapter_byte_for_byte_both_ways():
    a, b = _pair()
    try:
        tx, rx = raw_path(a), raw_path(b)
        tx.send_raw(0x123, bytes(range(12)), is_fd=True, is_extended_id=False)
        tx.send_raw(0x18FF0001, b"\x01\x02", is_fd=False, is_extended_id=True)
        first, second = rx.recv_raw(1.0), rx.recv_raw(1.0)
        assert isinstance(first, RawFrame)
        assert first[:4] == (0x123, bytes(range(12)), True, False)
        assert second[:4] == (0x18FF0001, b"\x01\x02", False, True)
        assert rx.recv_raw(0.0) is None
        b.send(can.Message(arbitration_id=0x7, data=b"\xaa", is_extended_id=False))
        assert a.recv(1.0).data == b"\xaa"  # the adapter left the bus usable as a python-can bus
    finally:
        a.shutdown()
        b.shutdown()


def test_error_and_remote_frames_are_not_cycle_frames():
    a, b = _pair()
    try:
        a.send(can.Message(arbitration_id=0x1, is_remote_frame=True, is_extended_id=False))
        a.send(can.Message(arbitration_id=0x2, data=b"\x05", is_extended_id=False))
        frame = raw_path(b).recv_raw(1.0)
        assert frame is not None and frame.arbitration_id == 0x2 and frame.data == b"\x05"
    finally:
        a.shutdown()
        b.shutdown()

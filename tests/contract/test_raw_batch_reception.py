"""A datagram's frames in one receive (issue 21, the controller cycle's CPU): the unix bus's
``recv_raw_batch`` hands over exactly the frames, counts and skips that ``recv_raw`` hands over
one by one; ``recv_frames`` falls back to one frame where a path has no batch; the smc-dbc
link handles the frames behind the PDU that made its cycle in its next ``wait_cycle``."""

from __future__ import annotations

import socket

import can
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.can import codec as cc
from bridge.can import raw_frames as rf
from bridge.can import unix_bus as ub
from bridge.config.hil_config import load_hil_config
from bridge.config.run_config import RunConfig
from bridge.core.link import PlantFinished
from bridge.protocols.smc_dbc.link import DbcPlantLink

WAIT_S = 5.0
SETTINGS = settings(max_examples=40, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])


def _frames():
    length = st.integers(0, 8)
    return st.lists(st.tuples(st.integers(0, ub.CAN_SFF_MASK), length.flatmap(
        lambda n: st.binary(min_size=n, max_size=n))), min_size=1, max_size=ub.MAX_BATCH_FRAMES)


@SETTINGS
@given(batch=_frames())
def test_a_batch_arrives_in_one_receive_as_recv_raw_hands_it_over_frame_by_frame(unix_bus_trio, batch):
    tx, one_by_one, whole = unix_bus_trio
    tx.send_raw_frames([(ident, data, False, False) for ident, data in batch])
    singles = [one_by_one.recv_raw(WAIT_S) for _ in batch]
    got = whole.recv_raw_batch(WAIT_S)
    assert [(f.arbitration_id, f.data, f.is_fd, f.is_extended_id, f.timestamp) for f in got] == \
        [(f.arbitration_id, f.data, f.is_fd, f.is_extended_id, f.timestamp) for f in singles]
    assert [(f.arbitration_id, f.data) for f in got] == batch
    assert whole.recv_raw_batch(0.0) is None and one_by_one.recv_raw(0.0) is None
    assert whole.rx_lost == one_by_one.rx_lost == {}


def test_error_and_remote_frames_are_passed_over_and_counted(unix_bus_trio):
    tx, other, rx = unix_bus_trio
    tx.send(can.Message(arbitration_id=0x10, is_error_frame=True, data=bytes(8),
                        is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x11, is_remote_frame=True, dlc=8, is_extended_id=False))
    tx.send_raw(0x12, b"\x07", is_fd=False, is_extended_id=False)
    before = rx.skipped_frames
    assert rx.recv_raw_batch(WAIT_S) == [] and rx.recv_raw_batch(WAIT_S) == []
    assert [f[:2] for f in rx.recv_raw_batch(WAIT_S)] == [(0x12, b"\x07")]
    assert rx.skipped_frames == before + 2
    while other.recv_raw_batch(0.0) is not None:  # counted, as the others
        pass


def test_sequence_gaps_are_counted_as_recv_raw_counts_them(unix_bus_trio):
    tx, other, rx = unix_bus_trio
    tx.send_raw(0x20, b"", is_fd=False, is_extended_id=False)
    tx._seq += 3  # three frames the receivers never got
    tx.send_raw_frames([(0x21, b"", False, False), (0x22, b"", False, False)])
    assert [f.arbitration_id for f in rx.recv_raw_batch(WAIT_S)] == [0x20]
    assert [f.arbitration_id for f in rx.recv_raw_batch(WAIT_S)] == [0x21, 0x22]
    assert [other.recv_raw(WAIT_S).arbitration_id for _ in range(3)] == [0x20, 0x21, 0x22]
    assert rx.rx_lost[tx.node_id] == other.rx_lost[tx.node_id] == 3
    rx.rx_lost.clear(), other.rx_lost.clear()


def test_the_rest_of_a_batch_recv_raw_began_comes_next(unix_bus_trio):
    tx, other, rx = unix_bus_trio
    tx.send_raw_frames([(0x30 + i, bytes([i]), False, False) for i in range(3)])
    tx.send_raw(0x40, b"", is_fd=False, is_extended_id=False)
    assert rx.recv_raw(WAIT_S).arbitration_id == 0x30
    assert [f.arbitration_id for f in rx.recv_raw_batch(WAIT_S)] == [0x31, 0x32]
    assert [f.arbitration_id for f in rx.recv_raw_batch(WAIT_S)] == [0x40]
    while other.recv_raw_batch(0.0) is not None:  # counted, as the others
        pass


def test_own_frames_come_back_only_when_asked_for(tmp_path):
    own = can.Bus(interface=ub.INTERFACE, channel=str(tmp_path / "bus"), receive_own_messages=True)
    quiet = can.Bus(interface=ub.INTERFACE, channel=str(tmp_path / "bus"))
    try:
        own.send_raw(0x30, b"\x01", is_fd=False, is_extended_id=False)
        assert [f.arbitration_id for f in own.recv_raw_batch(WAIT_S)] == [0x30]
        assert [f.arbitration_id for f in quiet.recv_raw_batch(WAIT_S)] == [0x30]
        quiet.send_raw(0x31, b"", is_fd=False, is_extended_id=False)
        assert [f.arbitration_id for f in own.recv_raw_batch(WAIT_S)] == [0x31]
        assert quiet.recv_raw_batch(0.0) is None  # its own frame never came back
    finally:
        own.shutdown()
        quiet.shutdown()


class _OneByOne:
    """A raw path without a batch receive (python-can's buses through MessageFrames)."""

    def __init__(self, frames) -> None:
        self.frames = list(frames)

    def recv_raw(self, timeout):
        return self.frames.pop(0) if self.frames else None


def test_recv_frames_falls_back_to_one_frame_where_a_path_has_no_batch():
    frame = rf.RawFrame(0x12, b"\x01", False, False, 0.0)
    path = _OneByOne([frame])
    assert rf.recv_frames(path, 0.0) == [frame]
    assert rf.recv_frames(path, 0.0) is None


class _Batches:
    """A raw path that hands over scripted datagrams, each a list of frames."""

    def __init__(self, batches) -> None:
        self.batches, self.sent = list(batches), []

    def recv_raw_batch(self, timeout):
        return self.batches.pop(0) if self.batches else None

    def send_raw(self, arbitration_id, data, **flags):
        self.sent.append(arbitration_id)


def _raw(messages) -> list[rf.RawFrame]:
    return [rf.RawFrame(m.arbitration_id, bytes(m.data), m.is_fd, False, 0.0) for m in messages]


def test_the_link_handles_frames_behind_its_pdu_in_the_next_wait():
    cfg = RunConfig.of(load_hil_config(None, ["bus.transport=virtual"], 0.1))
    link = DbcPlantLink(cfg, ("q1", "q1_dot", "lambda"), ("u1", "u2"))
    plant = cc.Codec()
    values = {"q1": 0.5, "q1_dot": 0.1, "lambda": 6.0, cc.ECHO_CODE: plant.echo_code("INITIAL"),
              cc.ECHO_COUNTER: 0}
    pdu = _raw(plant.encode_pdu(plant.measurement_pdu, values, counter=0))
    finished = _raw([plant.encode_into(cc.PLANT_STATUS, {
        "state": plant.state_code(cc.PLANT_STATUS, "FINISHED"), "cycle_index": 1})])
    link.frames = _Batches([pdu + finished])  # one datagram: the PDU, then a status frame
    link._reader = rf.FrameReader(link.frames)  # as open() pairs them
    cycle = link.wait_cycle(1.0)
    assert (cycle.k, cycle.meas["q1"]) == (0, 0.5)
    with pytest.raises(PlantFinished):  # the status frame behind the PDU, not lost
        link.wait_cycle(1.0)

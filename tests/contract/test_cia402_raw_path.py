"""CiA 402 cycle on the raw-frame path (issue 21 item 5): the compiled PDO codecs against
canopen's own PDO map encoding, and the master's and the simulated drives' cycles on a bus
that implements :class:`bridge.can.raw_frames.RawFrameBus` -- the same frames on the wire as
through python-can's ``Message`` (:class:`~bridge.can.raw_frames.MessageFrames`)."""

from __future__ import annotations

import can
import canopen
import pytest
from cia402_helpers import hil_cfg, master_and_cell, new_channel
from hypothesis import given, settings
from hypothesis import strategies as st

from bridge.can.raw_frames import MessageFrames, RawFrame, raw_path
from bridge.protocols.cia402 import od as odefs
from bridge.protocols.cia402.pdo import PdoCodec
from bridge.protocols.cia402.sim_drive import SimCell

#: (min, max) of canopen's integer data types whose PDO layout is whole bytes.
RANGES = {odefs.U8: (0, 2**8 - 1), odefs.U16: (0, 2**16 - 1), odefs.U32: (0, 2**32 - 1),
          odefs.I8: (-2**7, 2**7 - 1), odefs.I16: (-2**15, 2**15 - 1),
          odefs.I32: (-2**31, 2**31 - 1)}
#: Every application object of the simulated drive's dictionary a PDO may carry (0x6000 on).
DRIVE = canopen.LocalNode(1, odefs.drive_od(1))
MAPPABLE = sorted(i for i in DRIVE.object_dictionary.keys()
                  if i >= 0x6000 and DRIVE.object_dictionary[i].data_type in RANGES)
DRIVE.rpdo.read(from_od=True)


def _size(index: int) -> int:
    return len(DRIVE.object_dictionary[index]) // 8


@st.composite
def mappings(draw):
    """Up to 8 bytes of distinct drive objects in any order, with a value in range for each."""
    chosen: list[int] = []
    for index in draw(st.permutations(MAPPABLE)):
        if sum(map(_size, chosen)) + _size(index) <= 8:
            chosen.append(index)
    chosen = chosen[:draw(st.integers(1, len(chosen)))]
    values = [draw(st.integers(*RANGES[DRIVE.object_dictionary[i].data_type])) for i in chosen]
    return chosen, values


def _map(indices) -> canopen.pdo.PdoMap:
    pdo_map = DRIVE.rpdo[1]
    pdo_map.clear()
    for index in indices:
        pdo_map.add_variable(index)
    return pdo_map


@settings(max_examples=150, deadline=None)
@given(mappings())
def test_compiled_codec_packs_the_bytes_canopens_pdo_map_encodes(mapping):
    indices, values = mapping
    pdo_map = _map(indices)
    for index, value in zip(indices, values):
        pdo_map[index].raw = value  # canopen's encode into the map's data
    codec = PdoCodec.from_map(pdo_map)
    assert codec.entries == tuple((i, 0) for i in indices)
    assert codec.pack(*values) == bytes(pdo_map.data)


@settings(max_examples=150, deadline=None)
@given(mappings(), st.data())
def test_compiled_codec_unpacks_what_canopens_pdo_map_decodes(mapping, data):
    indices, _ = mapping
    pdo_map = _map(indices)
    frame = data.draw(st.binary(min_size=len(pdo_map.data), max_size=len(pdo_map.data)))
    pdo_map.data = bytearray(frame)  # as canopen's on_message stores a received frame
    assert PdoCodec.from_map(pdo_map).unpack(frame) == tuple(pdo_map[i].raw for i in indices)


def test_a_short_frame_is_refused_not_padded():
    codec = PdoCodec.from_map(_map((0x6041, 0x6077)))
    with pytest.raises(Exception, match="unpack_from requires a buffer of at least 4 bytes"):
        codec.unpack(b"\x37\x02\x10")


# ---- the cycle on a RawFrameBus ------------------------------------------------------------
class RawDouble(can.BusABC):
    """Test double of a transport with the raw path (as the unix bus and SocketCAN have it)
    over an in-process virtual bus: ``send``/``recv`` for canopen, ``send_raw``/``recv_raw``
    for the cycle, each counted, so a test sees which path carried which frame."""

    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.message_sent: list[int] = []  # identifiers sent as can.Message (canopen)
        self.raw_sent: list[int] = []
        self.raw_received = 0
        super().__init__(channel=bus.channel_info)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.message_sent.append(msg.arbitration_id)
        self.bus.send(msg, timeout)

    def _recv_internal(self, timeout):
        return self.bus.recv(timeout), False

    def send_raw(self, arbitration_id, data, *, is_fd, is_extended_id, bitrate_switch=False):
        self.raw_sent.append(arbitration_id)
        self.bus.send(can.Message(arbitration_id=arbitration_id, data=bytes(data), is_fd=is_fd,
                                  is_extended_id=is_extended_id, bitrate_switch=bitrate_switch))

    def recv_raw(self, timeout):
        msg = self.bus.recv(timeout)
        if msg is None:
            return None
        self.raw_received += 1
        return RawFrame(msg.arbitration_id, bytes(msg.data), msg.is_fd, msg.is_extended_id,
                        msg.timestamp)

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


def _ramp(k: int) -> dict[str, float]:
    return {"u1": 0.5 + 0.2 * k, "u2": 1.0 - 0.1 * k}  # every cycle its own RPDO and TPDOs


#: The cycle's frames: SYNC, RPDO 1 and TPDO 1-2 of the drives, TPDO 1 of the sensor.
CYCLE_IDS = {0x080, *(0x200 + n for n in (1, 2)), *(0x180 + n for n in (1, 2, 3)),
             *(0x280 + n for n in (1, 2))}


def _run(wrap) -> tuple[list[tuple[int, bytes]], list, list]:
    """Bring-up, 30 cycles of a ramp and the shutdown, the master's and the cell's buses seen
    through ``wrap``; the cycle's frames in bus order (a third node listening), the
    measurements, the proxies."""
    channel, proxies = new_channel(), []
    cfg = hil_cfg([f"bus.channel={channel}"])
    observer = can.Bus(interface="virtual", channel=channel)
    keep = lambda bus: proxies.append(wrap(bus)) or proxies[-1]  # noqa: E731
    try:
        with master_and_cell(cfg, master_bus=keep, cell_bus=keep, channel=channel) as \
                (cell, link, plant):
            measured = [link.start()] + [link.exchange(_ramp(k)) for k in range(30)]
            link.stop()
            assert link.events.missed_cycles == 0 and link.cyclic.stats.late_tpdos == 0
        frames = []
        while (msg := observer.recv(0)) is not None:
            if msg.arbitration_id in CYCLE_IDS:
                frames.append((msg.arbitration_id, bytes(msg.data)))
    finally:
        observer.shutdown()
    return frames, measured, proxies


def test_cycle_on_a_raw_bus_puts_the_frames_of_the_message_path_on_the_wire():
    message_frames, message_meas, _ = _run(lambda bus: bus)
    raw_frames, raw_meas, (cell_bus, master_bus) = _run(RawDouble)
    assert all(isinstance(raw_path(b), RawDouble) for b in (cell_bus, master_bus))
    assert isinstance(raw_path(can.Bus(interface="virtual", channel=new_channel())),
                      MessageFrames)
    # bring-up and shutdown walks, 30 control cycles: every frame the same, in the same order
    assert len(message_frames) > 31 * 8
    assert raw_frames == message_frames
    assert raw_meas == message_meas
    # The cycle's frames went the raw way on both sides, canopen's (SDO, NMT, heartbeat, EMCY)
    # through python-can's send.
    assert set(master_bus.raw_sent) == {0x080, 0x201, 0x202}
    assert set(cell_bus.raw_sent) == {0x181, 0x182, 0x183, 0x281, 0x282}
    assert not CYCLE_IDS & set(master_bus.message_sent + cell_bus.message_sent)
    assert 0x000 in master_bus.message_sent  # NMT start and stop
    assert master_bus.raw_received and cell_bus.raw_received


# ---- the cycle's frames in one go (issue 21: fewer syscalls per SYNC) ----------------------
class BatchDouble(RawDouble):
    """:class:`RawDouble` that also takes frames in one go (as the unix bus's
    ``send_raw_frames``): each call's identifiers recorded, the frames put on the bus in order."""

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(bus)
        self.batches: list[list[int]] = []

    def send_raw_frames(self, frames) -> None:
        self.batches.append([arbitration_id for arbitration_id, *_ in frames])
        for arbitration_id, data, is_fd, bitrate_switch in frames:
            self.bus.send(can.Message(arbitration_id=arbitration_id, data=bytes(data),
                                      is_fd=is_fd, is_extended_id=False,
                                      bitrate_switch=bitrate_switch))


def test_a_bus_with_batches_carries_the_same_frames_in_one_go_per_sender_and_sync():
    message_frames, message_meas, _ = _run(lambda bus: bus)
    frames, measured, (cell_bus, master_bus) = _run(BatchDouble)
    assert frames == message_frames and measured == message_meas
    # the master: both RPDOs wait for the SYNC and leave with it, in one go (one wake-up of
    # the drives per cycle), RPDOs first as on a CAN bus
    assert master_bus.batches and all(b == [0x201, 0x202, 0x080] for b in master_bus.batches)
    assert master_bus.raw_sent == []
    # the cell: the whole answer to a SYNC in one go, in the order of the frames on the wire
    assert cell_bus.batches and all(b == [0x181, 0x281, 0x182, 0x282, 0x183]
                                    for b in cell_bus.batches)
    assert cell_bus.raw_sent == []


def test_the_cell_looks_for_a_newer_sync_once_per_answer(monkeypatch):
    looks = []
    newer = SimCell._newer_sync_waiting
    monkeypatch.setattr(SimCell, "_newer_sync_waiting",
                        lambda self: looks.append(1) or newer(self))
    _frames, _measured, (cell_bus, _master_bus) = _run(BatchDouble)
    assert len(looks) == len(cell_bus.batches) > 31


def test_an_answer_is_withheld_whole_when_a_newer_sync_waits():
    channel = new_channel()
    cfg = hil_cfg([f"bus.channel={channel}"])
    with master_and_cell(cfg, master_bus=lambda b: b, cell_bus=BatchDouble, channel=channel) as \
            (cell, link, plant):
        link.start()
        cell.close()  # its loop stopped: the test's calls are the cell's only ones
        cell_bus = cell.frames
        sent, withheld = len(cell_bus.batches), cell.withheld
        cell._backlog.append(RawFrame(odefs.SYNC_COB_ID, b"\x05", False, False, 0.0))
        cell._publish({"x": 0, "y": 0}, answer=True)
        assert (len(cell_bus.batches), cell.withheld) == (sent, withheld + 1)
        cell._backlog.clear()
        cell._publish({"x": 0, "y": 0}, answer=True)
        assert (len(cell_bus.batches), cell.withheld) == (sent + 1, withheld + 1)


class DatagramDouble(BatchDouble):
    """:class:`BatchDouble` that also hands over what has arrived in one call (as the unix
    bus's ``recv_raw_batch`` hands over a datagram): the first frame within the timeout, then
    every frame already waiting."""

    def __init__(self, bus: can.BusABC) -> None:
        super().__init__(bus)
        self.whole_receives = 0

    def recv_raw_batch(self, timeout):
        first = self.recv_raw(timeout)
        if first is None:
            return []
        self.whole_receives += 1
        got = [first]
        while (more := self.recv_raw(0)) is not None:
            got.append(more)
        return got


def test_the_master_reads_whole_datagrams_where_the_bus_hands_them_over():
    message_frames, message_meas, _ = _run(lambda bus: bus)
    frames, measured, (_cell_bus, master_bus) = _run(DatagramDouble)
    assert frames == message_frames and measured == message_meas
    # the master read through recv_raw_batch (the cell's answers come in one go each)
    assert master_bus.whole_receives > 31


def test_rpdos_waiting_for_the_sync_go_out_at_once_when_the_kernel_takes_the_syncs():
    channel = new_channel()
    cfg = hil_cfg([f"bus.channel={channel}"])
    with master_and_cell(cfg, master_bus=BatchDouble, channel=channel) as (cell, link, plant):
        link.start()
        master_bus = link.cyclic.frames
        before = len(master_bus.batches)
        link.command({"u1": 1.0, "u2": 0.5})
        assert len(master_bus.batches) == before  # waiting for the SYNC
        link.cyclic.use_bcm()
        assert master_bus.batches[before:] == [[0x201, 0x202]]
        link.cyclic.send_all([(0x201, bytes(4))])  # from now on at once
        assert master_bus.raw_sent[-1:] == [0x201]
        link.cyclic.stop_producer()

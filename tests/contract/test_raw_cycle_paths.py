"""One codec, two paths (issue 21 item 4): the raw-frame path (bytes straight into the compiled
codec and back, bridge/can/raw_frames.py) and the python-can Message path put the same bytes on
the bus and decode the same values, with the same rejects.

Randomized (hypothesis) over frames (11/29-bit identifiers, every classic and FD length, bit-rate
switch) and over the protocol's PDUs (every payload signal in, beyond and outside its range, a
random bit flipped or not), on the embedded unix bus; the SocketCAN packing against python-can's
own ``build_can_frame`` over a socket pair (the kernel path itself runs in the VM:
tests/system/test_socketcan_raw.py).
"""

from __future__ import annotations

import itertools
import math
import select
import socket

import can
import pytest
from can.interfaces.socketcan.socketcan import build_can_frame
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bridge.can import codec as cc
from bridge.can import raw_frames as rf
from bridge.can import unix_bus as ub

SETTINGS = settings(max_examples=80, deadline=None,
                    suppress_health_check=[HealthCheck.function_scoped_fixture])
CLASSIC_LENGTHS = tuple(range(9))
FD_LENGTHS = (*range(9), 12, 16, 20, 24, 32, 48, 64)
WAIT_S = 5.0


@st.composite
def frames(draw) -> tuple[int, bytes, bool, bool, bool]:
    """(identifier, payload, is_fd, is_extended_id, bitrate_switch) of one data frame."""
    extended = draw(st.booleans())
    fd = draw(st.booleans())
    ident = draw(st.integers(0, ub.CAN_EFF_MASK if extended else ub.CAN_SFF_MASK))
    data = draw(st.binary(min_size=0, max_size=64).map(
        lambda b, fd=fd: b[:max(n for n in (FD_LENGTHS if fd else CLASSIC_LENGTHS) if n <= len(b))]))
    return ident, data, fd, extended, fd and draw(st.booleans())


def _message(ident, data, fd, extended, brs) -> can.Message:
    return can.Message(arbitration_id=ident, data=data, is_fd=fd, is_extended_id=extended,
                       bitrate_switch=brs, check=False)


@SETTINGS
@given(frame=frames())
def test_a_raw_frame_is_the_datagram_of_its_message_and_reads_back_as_one(unix_bus_trio, frame):
    tx, listener, rx = unix_bus_trio
    ident, data, fd, extended, brs = frame
    tx.send(_message(*frame))
    tx.send_raw(ident, bytearray(data), is_fd=fd, is_extended_id=extended, bitrate_switch=brs)
    by_message, by_raw = listener.recv_datagram(WAIT_S), listener.recv_datagram(WAIT_S)
    assert by_raw[:ub.CANFD_FRAME.size] == by_message[:ub.CANFD_FRAME.size]
    msg, raw = rx.recv(WAIT_S), rx.recv_raw(WAIT_S)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_fd, msg.is_extended_id) == raw[:4] \
        == (ident, data, fd, extended)
    assert raw.timestamp >= msg.timestamp  # the sender's stamp, sent after the message
    assert rx.rx_lost == listener.rx_lost == {} and rx.recv_raw(0.0) is None


def test_raw_reception_skips_error_and_remote_frames_and_counts_them(unix_bus_trio):
    tx, listener, rx = unix_bus_trio
    tx.send(can.Message(arbitration_id=0x10, is_error_frame=True, data=bytes(8),
                        is_extended_id=False))
    tx.send(can.Message(arbitration_id=0x11, is_remote_frame=True, dlc=8, is_extended_id=False))
    tx.send_raw(0x12, b"\x07", is_fd=False, is_extended_id=False)
    before = rx.skipped_frames
    got = rx.recv_raw(WAIT_S)
    assert got[:2] == (0x12, b"\x07") and rx.skipped_frames == before + 2
    while listener.recv_datagram(0.0) is not None:
        pass


def test_raw_reception_counts_the_gaps_in_a_senders_sequence(unix_bus_trio):
    tx, listener, rx = unix_bus_trio
    tx.send_raw(0x20, b"", is_fd=False, is_extended_id=False)
    tx._seq += 3  # three frames this receiver never got
    tx.send_raw(0x21, b"", is_fd=False, is_extended_id=False)
    assert rx.recv_raw(WAIT_S).arbitration_id == 0x20
    assert rx.recv_raw(WAIT_S).arbitration_id == 0x21
    assert rx.rx_lost[tx.node_id] == 3
    rx.rx_lost.clear()
    for _ in range(2):
        listener.recv_datagram(WAIT_S)
    listener.rx_lost.clear()


@settings(SETTINGS, max_examples=30)
@given(batch=st.lists(frames().filter(lambda f: not f[3]), min_size=2, max_size=ub.MAX_BATCH_FRAMES))
def test_frames_sent_in_one_datagram_arrive_one_by_one_as_if_sent_apart(unix_bus_trio, batch):
    """send_raw_frames: one datagram per peer; every receive path (raw, Message, the datagrams
    the wire node and a passive node read) hands the frames over one at a time, in order, each
    byte for byte the datagram send_raw makes of it, with its own sequence number."""
    tx, listener, rx = unix_bus_trio
    tx.send_raw_frames([(ident, data, fd, brs) for ident, data, fd, _ext, brs in batch])
    datagrams = [listener.recv_datagram(WAIT_S) for _ in batch]
    got = [rx.recv_raw(WAIT_S) if i % 2 else rx.recv(WAIT_S) for i in range(len(batch))]
    assert listener.recv_datagram(0.0) is None and rx.recv_raw(0.0) is None
    seqs = [ub.DATAGRAM.unpack(d)[-1] for d in datagrams]
    assert seqs == list(range(seqs[0], seqs[0] + len(batch)))
    for (ident, data, fd, _ext, brs), datagram, frame in zip(batch, datagrams, got, strict=True):
        assert datagram[:ub.CANFD_FRAME.size] == ub.pack_frame(_message(ident, data, fd, False, brs))
        assert (frame.arbitration_id, bytes(frame.data), frame.is_fd) == (ident, data, fd)
    assert rx.rx_lost == listener.rx_lost == {}


@pytest.mark.parametrize("n", [0, ub.MAX_BATCH_FRAMES + 1])
def test_a_batch_of_no_frames_or_too_many_is_refused(unix_bus_trio, n):
    with pytest.raises(ValueError, match=f"{n} frames in one datagram"):
        unix_bus_trio[0].send_raw_frames([(0x40, b"", False, False)] * n)


@pytest.mark.parametrize("receive", ["recv_raw", "recv_raw_batch"])
def test_a_datagram_that_is_not_whole_frames_is_refused(unix_bus_trio, receive):
    _tx, _listener, rx = unix_bus_trio
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as stray:
        stray.sendto(bytes(ub.DATAGRAM.size + 3), f"{rx.directory}/{rx.name}")
    with pytest.raises(can.CanOperationError, match="not a bus node"):
        getattr(rx, receive)(WAIT_S)


# ---- recv_raw_batch waits first (its frames, counts and skips: test_raw_batch_reception.py) ----
def _drain(node) -> None:
    while _datagram(node, 0.0) is not None:
        pass


class CountingSocket:
    """A node's socket seen through its receives (select() still waits on the real one)."""

    def __init__(self, sock: socket.socket) -> None:
        self.sock, self.receives = sock, 0

    def fileno(self) -> int:
        return self.sock.fileno()

    def recv_into(self, buf) -> int:
        self.receives += 1
        return self.sock.recv_into(buf)


def test_whole_reception_waits_first_then_receives_once_a_datagram(unix_bus_trio, monkeypatch):
    tx, listener, rx = unix_bus_trio
    counting = CountingSocket(rx._sock)
    monkeypatch.setattr(rx, "_sock", counting)
    assert rx.recv_raw_batch(0.01) is None and counting.receives == 0  # nothing came: no receive
    tx.send_raw_frames([(0x80 + i, bytes(8), False, False) for i in range(5)])
    assert [f.arbitration_id for f in rx.recv_raw_batch(WAIT_S)] == [0x80 + i for i in range(5)]
    assert counting.receives == 1
    _drain(listener)


def test_send_frames_falls_back_to_one_send_each_where_a_path_has_no_batch():
    sent = []

    class OneByOne:
        def send_raw(self, arbitration_id, data, *, is_fd, is_extended_id, bitrate_switch=False):
            sent.append((arbitration_id, bytes(data), is_fd, is_extended_id, bitrate_switch))

    rf.send_frames(OneByOne(), [(0x1, b"\x01", False, False), (0x2, b"\x02" * 12, True, True)])
    assert sent == [(0x1, b"\x01", False, False, False), (0x2, b"\x02" * 12, True, False, True)]


def test_send_frames_takes_at_most_what_the_unix_bus_puts_into_one_datagram():
    assert rf.BATCH_FRAMES == ub.MAX_BATCH_FRAMES


@pytest.mark.parametrize("n", [2, ub.MAX_BATCH_FRAMES, ub.MAX_BATCH_FRAMES + 1,
                               2 * ub.MAX_BATCH_FRAMES + 3])
def test_send_frames_splits_more_than_a_datagram_holds_keeping_the_order(unix_bus_trio, n):
    tx, listener, rx = unix_bus_trio
    sent = [(0x100 + i, bytes([i]), False, False) for i in range(n)]
    rf.send_frames(tx, sent)
    expected = [min(ub.MAX_BATCH_FRAMES, n - i) for i in range(0, n, ub.MAX_BATCH_FRAMES)]
    datagrams = [len(ub.frames_of_datagram(_datagram(listener, WAIT_S))) for _ in expected]
    assert datagrams == expected and _datagram(listener, 0) is None  # and no more
    got = [rx.recv_raw(WAIT_S) for _ in range(n)]
    assert [(f.arbitration_id, f.data) for f in got] == [(i, d) for i, d, _fd, _brs in sent]


def _datagram(node, timeout_s: float) -> bytes | None:
    """The next whole datagram on ``node``'s socket (None after ``timeout_s``)."""
    if not select.select([node._sock], [], [], timeout_s)[0]:
        return None
    return node._sock.recv(ub.RECV_BYTES)


def test_frames_go_to_the_silent_nodes_first_then_to_the_nodes_heard_from(tmp_path, monkeypatch):
    """A listener (a trace) gets a frame before the partner that may answer it, so the answer
    cannot overtake it there (a CAN bus's order): the talker's name sorts before the
    listener's, yet once heard from it is sent to after it."""
    ids = iter([0x00000001, 0xFFFFFFF0, 0x00000002])  # talker, listener, sender
    monkeypatch.setattr(ub.secrets, "randbits", lambda _bits: next(ids))
    channel = str(tmp_path / "bus")
    talker, listener, sender = (can.Bus(interface=ub.INTERFACE, channel=channel) for _ in range(3))
    try:
        sender.send_raw(0x50, b"", is_fd=False, is_extended_id=False)
        assert [n for n, _a in sender._addresses] == [talker.name, listener.name]  # name order
        talker.send_raw(0x51, b"", is_fd=False, is_extended_id=False)
        assert sender.recv_raw(WAIT_S).arbitration_id == 0x51
        assert [n for n, _a in sender._addresses] == [listener.name, talker.name]
    finally:
        for node in (talker, listener, sender):
            node.shutdown()


def test_own_frames_come_back_only_when_asked_for(tmp_path):
    own = can.Bus(interface=ub.INTERFACE, channel=str(tmp_path / "bus"), receive_own_messages=True)
    quiet = can.Bus(interface=ub.INTERFACE, channel=str(tmp_path / "bus"))
    try:
        own.send_raw(0x30, b"\x01", is_fd=False, is_extended_id=False)
        quiet.send_raw(0x31, b"\x02", is_fd=False, is_extended_id=False)
        assert own.recv_raw(WAIT_S).arbitration_id == 0x30
        assert own.recv_raw(WAIT_S).arbitration_id == 0x31
        assert quiet.recv_raw(WAIT_S).arbitration_id == 0x30 and quiet.recv_raw(0.0) is None
    finally:
        own.shutdown()
        quiet.shutdown()


# -- the protocol's PDUs: the same bytes, values and rejects on both paths ---------------------
CODECS = {fd: {path: (cc.Codec(fd=fd), cc.Codec(fd=fd)) for path in ("raw", "message")}
          for fd in (False, True)}
COUNTER = itertools.count()


def _physical(sig) -> st.SearchStrategy:
    span = sig.maximum - sig.minimum
    return st.one_of(st.floats(sig.minimum - span, sig.maximum + span),
                     st.sampled_from([sig.minimum, sig.maximum, math.nan, math.inf]))


def _values(codec: cc.Codec, names) -> st.SearchStrategy:
    sigs = {s.name: s for n in names for s in codec.frame(n).signals if s.name not in cc.HEADER}
    return st.fixed_dictionaries({name: _physical(sig) for name, sig in sigs.items()})


def _exchange(path: str, fd: bool, tx, listener, rx, head: str, values: dict, k: int,
              flip: int | None) -> tuple[list[bytes], list[tuple[str | None, dict]], dict]:
    """Send the PDU of ``head`` on ``path``; the datagrams, what the receiver decoded, its rejects."""
    sender, receiver = CODECS[fd][path]
    wire, decoded = [], []
    pdu = sender.encode_pdu(head, values, counter=k)
    for i, msg in enumerate(pdu):
        data = bytearray(msg.data)
        if flip is not None and i == len(pdu) - 1:  # a bit of the head frame flipped
            bit = flip % (8 * len(data))
            data[bit // 8] ^= 1 << (bit % 8)
        if path == "raw":
            tx.send_raw(msg.arbitration_id, data, is_fd=msg.is_fd, is_extended_id=False,
                        bitrate_switch=msg.bitrate_switch)
        else:
            tx.send(can.Message(arbitration_id=msg.arbitration_id, data=data, is_fd=msg.is_fd,
                                is_extended_id=False, bitrate_switch=msg.bitrate_switch))
        wire.append(listener.recv_datagram(WAIT_S)[:ub.CANFD_FRAME.size])
        out: dict = {}
        if path == "raw":
            got = rx.recv_raw(WAIT_S)
            name = receiver.decode_raw_into(got.arbitration_id, got.data, out)
        else:
            name = receiver.decode_into(rx.recv(WAIT_S), out)
        decoded.append((name, out))
    return wire, decoded, receiver.rejected()


@SETTINGS
@given(data=st.data(), fd=st.booleans(), flip=st.none() | st.integers(0, 8 * 64 - 1))
def test_both_paths_put_the_same_bytes_on_the_bus_and_decode_the_same_values(unix_bus_trio, data, fd,
                                                                             flip):
    codec = CODECS[fd]["raw"][0]
    head = data.draw(st.sampled_from([codec.measurement_pdu, cc.COMMAND]))
    values = data.draw(_values(codec, codec.pdu_frames(head)))
    k = next(COUNTER)
    raw = _exchange("raw", fd, *unix_bus_trio, head, values, k, flip)
    message = _exchange("message", fd, *unix_bus_trio, head, values, k, flip)
    assert raw[0] == message[0]  # the datagrams' canfd_frame: the bytes on the bus
    assert repr(raw[1]) == repr(message[1])  # names and values (NaN-safe, bit for bit)
    assert raw[2] == message[2]  # rejects by reason
    assert CODECS[fd]["raw"][0].clamps == CODECS[fd]["message"][0].clamps


# -- SocketCAN: python-can's own packing is the reference ---------------------------------------
class _SocketPairBus:
    """What :class:`SocketcanRawFrames` needs of python-can's bus: its socket (one end of a
    datagram socket pair here) and a name."""

    def __init__(self, sock: socket.socket) -> None:
        self.socket, self.channel_info = sock, "socketpair"


@pytest.fixture
def pair():
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_DGRAM)
    yield rf.SocketcanRawFrames(_SocketPairBus(a)), b
    a.close()
    b.close()


@SETTINGS
@given(frame=frames())
def test_socketcan_raw_frames_are_the_bytes_python_can_writes(pair, frame):
    path, kernel = pair
    ident, data, fd, extended, brs = frame
    path.send_raw(ident, memoryview(data), is_fd=fd, is_extended_id=extended, bitrate_switch=brs)
    assert kernel.recv(100) == build_can_frame(_message(*frame))


@SETTINGS
@given(frame=frames())
def test_socketcan_raw_reception_reads_what_python_can_writes(pair, frame):
    path, kernel = pair
    kernel.send(build_can_frame(_message(*frame)))
    got = path.recv_raw(WAIT_S)
    ident, data, fd, extended, _brs = frame
    assert got[:4] == (ident, data, fd, extended)


def test_socketcan_raw_reception_skips_error_and_remote_frames(pair):
    path, kernel = pair
    kernel.send(build_can_frame(can.Message(arbitration_id=0x4, is_error_frame=True,
                                            data=bytes(8), is_extended_id=False)))
    kernel.send(build_can_frame(can.Message(arbitration_id=0x5, is_remote_frame=True, dlc=2,
                                            is_extended_id=False)))
    kernel.send(build_can_frame(can.Message(arbitration_id=0x6, data=b"\x09",
                                            is_extended_id=False)))
    assert path.recv_raw(WAIT_S)[:2] == (0x6, b"\x09") and path.skipped_frames == 2
    assert path.recv_raw(0.0) is None


def test_the_kernel_stamp_is_read_from_so_timestampns():
    stamp = rf.TIMESPEC.pack(1_700_000_000, 250_000_000)
    assert rf.kernel_stamp([(socket.SOL_SOCKET, rf.SO_TIMESTAMPNS, stamp)]) == 1_700_000_000.25

"""The embedded bus without a hub (bridge/can/unix_bus.py, issue 21 item 1): frames as SocketCAN
encodes them, python-can's filters and own-message rule, a sender that never blocks, dead and
joining peers, the bus directory's permissions, and canopen's Network on it across processes."""

from __future__ import annotations

import mmap
import os
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import can
import canopen
import pytest

from bridge.can import unix_bus as ub
from bridge.can.drain import DrainedBus

WAIT_S = 10.0


@pytest.fixture
def bus_dir(tmp_path) -> Path:
    return tmp_path / "bus"


@pytest.fixture
def nodes(bus_dir):
    """A factory of nodes on ``bus_dir``; every node is shut down after the test, and the
    directory must then hold no socket file."""
    made = []

    def make(**kwargs) -> ub.UnixDatagramBus:
        made.append(can.Bus(interface=ub.INTERFACE, channel=str(bus_dir), **kwargs))
        return made[-1]

    yield make
    for node in made:
        node.shutdown()
    assert ub.node_names(bus_dir) == []


def child(code: str, *args: str) -> subprocess.Popen:
    """A Python child running ``code`` (dedented) with ``args`` in sys.argv[1:]."""
    return subprocess.Popen([sys.executable, "-c", textwrap.dedent(code), *args],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


# -- frames ----------------------------------------------------------------------------------
def test_classic_frame_is_socketcans_canfd_frame_layout():
    msg = can.Message(arbitration_id=0x123, data=b"\x01\x02\x03", is_extended_id=False)
    assert ub.pack_frame(msg) == b"\x23\x01\x00\x00" + b"\x03\x00\x00\x00" + b"\x01\x02\x03" \
        + bytes(61)


@pytest.mark.parametrize("msg, can_id, length, flags", [
    (can.Message(arbitration_id=0x1ABCDEF, data=bytes(8)), 0x81ABCDEF, 8, 0),
    (can.Message(arbitration_id=0x7FF, is_remote_frame=True, dlc=4, is_extended_id=False),
     0x400007FF, 4, 0),
    (can.Message(arbitration_id=0x10, is_error_frame=True, data=bytes(8), is_extended_id=False),
     0x20000010, 8, 0),
    (can.Message(arbitration_id=0x100, data=bytes(64), is_fd=True, bitrate_switch=True,
                 is_extended_id=False), 0x100, 64, ub.CANFD_FDF | ub.CANFD_BRS),
    (can.Message(arbitration_id=0x100, data=bytes(12), is_fd=True, error_state_indicator=True,
                 is_extended_id=False), 0x100, 12, ub.CANFD_FDF | ub.CANFD_ESI)])
def test_flags_and_ids_as_socketcan_encodes_them(msg, can_id, length, flags):
    assert struct.unpack_from("=IBB", ub.pack_frame(msg)) == (can_id, length, flags)
    back, _origin, _seq = ub.unpack_datagram(ub.pack_frame(msg) + ub.TRAILER.pack(1.5, 7, 9))
    assert back.equals(msg, timestamp_delta=None, check_channel=False)


@pytest.mark.parametrize("msg", [
    can.Message(arbitration_id=0x123, data=b"hi", is_extended_id=False),
    can.Message(arbitration_id=0x1234567, data=bytes(range(12)), is_fd=True, bitrate_switch=True),
    can.Message(arbitration_id=0x12, is_remote_frame=True, dlc=4, is_extended_id=False),
    can.Message(arbitration_id=0x3, data=bytes(range(48)), is_fd=True, is_extended_id=False)])
def test_every_kind_of_frame_crosses_with_a_stamp(nodes, msg):
    a, b = nodes(), nodes()
    before = time.time()
    a.send(msg)
    got = b.recv(WAIT_S)
    assert got.equals(msg, timestamp_delta=None, check_channel=False)
    assert before <= got.timestamp <= time.time() and got.channel == b.channel


# -- python-can's rules ----------------------------------------------------------------------
def test_own_frames_only_when_asked(nodes):
    quiet, echo = nodes(), nodes(receive_own_messages=True)
    quiet.send(can.Message(arbitration_id=1, is_extended_id=False))
    echo.send(can.Message(arbitration_id=2, is_extended_id=False))
    assert quiet.recv(WAIT_S).arbitration_id == 2 and quiet.recv(0.05) is None
    assert [echo.recv(WAIT_S).arbitration_id for _ in range(2)] == [1, 2]


def test_filters_are_python_cans(nodes):
    a = nodes()
    b = nodes(can_filters=[{"can_id": 0x100, "can_mask": 0x7F0, "extended": False}])
    for arb_id in (0x0FF, 0x105, 0x200, 0x10F):
        a.send(can.Message(arbitration_id=arb_id, is_extended_id=False))
    assert [b.recv(WAIT_S).arbitration_id for _ in range(2)] == [0x105, 0x10F]
    assert b.recv(0.05) is None


def test_recv_times_out_and_zero_polls(nodes):
    a = nodes()
    t0 = time.monotonic()
    assert a.recv(0.05) is None and time.monotonic() - t0 >= 0.05
    assert a.recv(0) is None


def test_notifier_and_logger_work_on_it(nodes, tmp_path):
    a, b = nodes(), nodes()
    path, reader = tmp_path / "t.blf", can.BufferedReader()
    logger = can.Logger(str(path))
    notifier = can.Notifier(b, [logger, reader])
    try:
        got = []
        for i in range(50):  # one at a time: a receive queue holds 11 datagrams
            a.send(can.Message(arbitration_id=i, data=bytes([i]), is_extended_id=False))
            got.append(reader.get_message(WAIT_S))
    finally:
        notifier.stop()  # stops the logger too
    assert [m.arbitration_id for m in got] == list(range(50))
    assert [m.arbitration_id for m in can.BLFReader(str(path))] == list(range(50))


# -- a sender that never blocks --------------------------------------------------------------
def test_a_full_peer_is_counted_not_waited_for(nodes):
    a, deaf, listening = nodes(), nodes(), nodes()
    t0 = time.monotonic()
    for i in range(200):
        a.send(can.Message(arbitration_id=1, data=struct.pack("<I", i), is_extended_id=False))
        assert listening.recv(WAIT_S) is not None
    assert time.monotonic() - t0 < WAIT_S
    queued = 200 - a.tx_dropped[deaf.name]
    assert 0 < queued < 200 and a.tx_dropped[listening.name] == 0
    got = [struct.unpack("<I", deaf.recv(0).data)[0] for _ in range(queued)]
    assert deaf.recv(0) is None and got == list(range(queued))  # the oldest kept, in order
    a.send(can.Message(arbitration_id=2, is_extended_id=False))
    assert deaf.recv(WAIT_S).arbitration_id == 2
    assert deaf.rx_lost[a.node_id] == 200 - queued  # the receiver counts what it missed
    assert deaf.stats() == {"tx_dropped": 0, "rx_lost": 200 - queued}


def test_a_sender_with_a_send_timeout_waits_for_a_slow_reader(nodes):
    """Lockstep's setting: a listener that falls behind (the trace) slows the sender down
    instead of missing frames."""
    a, slow = nodes(send_timeout=WAIT_S), nodes()
    got = []
    reader = threading.Thread(target=lambda: (time.sleep(0.2), got.extend(
        slow.recv(WAIT_S) for _ in range(100))))
    reader.start()
    for i in range(100):
        a.send(can.Message(arbitration_id=1, data=struct.pack("<I", i), is_extended_id=False))
    reader.join()
    assert [struct.unpack("<I", m.data)[0] for m in got] == list(range(100))
    assert a.tx_dropped == {} and slow.rx_lost == {}


def test_a_peer_that_never_reads_costs_one_send_timeout_then_none(nodes):
    a, deaf = nodes(send_timeout=0.3), nodes()
    t0 = time.monotonic()
    for i in range(50):
        a.send(can.Message(arbitration_id=1, is_extended_id=False))
    elapsed = time.monotonic() - t0
    assert 0.3 <= elapsed < 0.6 + 0.3  # one wait of 0.3 s; slack for a loaded machine
    assert 0 < a.tx_dropped[deaf.name] < 50
    while deaf.recv(0) is not None:  # it reads again: the next frame waits for it again
        pass
    a.send(can.Message(arbitration_id=2, is_extended_id=False))
    assert deaf.recv(WAIT_S).arbitration_id == 2 and deaf.name not in a._lagging


# -- peers that die and peers that join -------------------------------------------------------
JOIN_AND_WAIT = """
    import sys, can
    bus = can.Bus(interface="unix_dgram", channel=sys.argv[1])
    print("joined", flush=True)
    msg = bus.recv(30)
    print(msg.arbitration_id if msg else "none", flush=True)
    bus.shutdown()
"""


def test_a_killed_peer_is_removed_and_the_sender_goes_on(nodes, bus_dir):
    a, b = nodes(), nodes()
    proc = child(JOIN_AND_WAIT, str(bus_dir))
    assert proc.stdout.readline() == "joined\n"
    assert len(ub.node_names(bus_dir)) == 3
    proc.send_signal(signal.SIGKILL)
    proc.wait(WAIT_S)
    proc.stdout.close(), proc.stderr.close()
    assert len(ub.node_names(bus_dir)) == 3  # its stale socket file stays until a send finds it
    a.send(can.Message(arbitration_id=5, is_extended_id=False))
    assert b.recv(WAIT_S).arbitration_id == 5
    assert sorted(ub.node_names(bus_dir)) == sorted([a.name, b.name])


def test_a_peer_killed_after_the_sender_connected_to_it_is_removed(nodes, bus_dir):
    """The sender keeps a socket connected to each peer (no path lookup per frame): a peer
    that dies after it was connected to refuses the next send and is removed, as a stale file."""
    a, b = nodes(), nodes()
    proc = child(JOIN_AND_WAIT, str(bus_dir))
    assert proc.stdout.readline() == "joined\n"
    a.send(can.Message(arbitration_id=4, is_extended_id=False))  # a connects to both peers
    assert b.recv(WAIT_S).arbitration_id == 4
    assert proc.stdout.readline() == "4\n"  # the child got it, then left: its file is gone
    proc.communicate(timeout=60)
    late = child(JOIN_AND_WAIT, str(bus_dir))
    assert late.stdout.readline() == "joined\n"
    a.send(can.Message(arbitration_id=5, is_extended_id=False))  # rescan: connects to it
    assert late.stdout.readline() == "5\n"
    late.communicate(timeout=60)
    killed = child(JOIN_AND_WAIT.replace("msg = bus.recv(30)", "import time; time.sleep(60)"),
                   str(bus_dir))
    assert killed.stdout.readline() == "joined\n"
    a.send(can.Message(arbitration_id=6, is_extended_id=False))  # connected to the sleeper
    killed.send_signal(signal.SIGKILL)
    killed.wait(WAIT_S)
    killed.stdout.close(), killed.stderr.close()
    a.send(can.Message(arbitration_id=7, is_extended_id=False))  # refused: removed, b still gets it
    assert [b.recv(WAIT_S).arbitration_id for _ in range(3)] == [5, 6, 7]
    assert sorted(ub.node_names(bus_dir)) == sorted([a.name, b.name])
    assert sorted(name for name, _ in a._peers) == sorted([b.name])


def test_the_socket_to_a_peer_that_left_is_closed(nodes):
    """One sending socket per peer: made when the peer is first sent to, closed when it has
    left (no descriptor kept per node that ever joined)."""
    a = nodes()
    before = len(os.listdir("/proc/self/fd"))
    for _ in range(5):
        b = can.Bus(interface=ub.INTERFACE, channel=a.channel)
        a.send(can.Message(arbitration_id=1, is_extended_id=False))
        assert b.recv(WAIT_S).arbitration_id == 1
        b.shutdown()
    a.send(can.Message(arbitration_id=2, is_extended_id=False))  # rescan: b's socket closed
    assert a._peers == [] and len(os.listdir("/proc/self/fd")) == before


def test_a_stale_socket_file_sorted_first_costs_the_others_nothing(nodes, bus_dir):
    """A dead node's file ahead of the live ones in the scan: it is removed, and every live node
    still gets the frame (the send loop must not skip the one after it)."""
    a, b = nodes(), nodes()
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    stale.bind(str(bus_dir / "0-stale.node"))
    stale.close()  # its file stays: as a SIGKILLed node's
    a.send(can.Message(arbitration_id=6, is_extended_id=False))
    assert b.recv(WAIT_S).arbitration_id == 6
    assert "0-stale.node" not in ub.node_names(bus_dir)


def test_a_node_that_left_cleanly_is_forgotten(nodes, bus_dir):
    a = nodes()
    proc = child(JOIN_AND_WAIT, str(bus_dir))
    assert proc.stdout.readline() == "joined\n"
    a.send(can.Message(arbitration_id=9, is_extended_id=False))
    out, err = proc.communicate(timeout=60)
    assert (out, proc.returncode) == ("9\n", 0), err
    assert ub.node_names(bus_dir) == [a.name]
    a.send(can.Message(arbitration_id=10, is_extended_id=False))  # to nobody: no error


def test_a_joiner_gets_the_next_frame_of_a_sender_that_already_sent(nodes):
    a = nodes()
    a.send(can.Message(arbitration_id=1, is_extended_id=False))  # a's peer list: nobody
    b = nodes()
    a.send(can.Message(arbitration_id=2, is_extended_id=False))
    assert b.recv(WAIT_S).arbitration_id == 2


STREAM = """
    import mmap, struct, sys, time, can
    bus = can.Bus(interface="unix_dgram", channel=sys.argv[1])
    with open(sys.argv[2], "r+b") as fh:
        started = mmap.mmap(fh.fileno(), 8)
    seq = 0
    print("streaming", flush=True)
    while struct.unpack_from("<Q", started)[0] != 2**64 - 1:
        seq += 1
        struct.pack_into("<Q", started, 0, seq)  # before send() looks at the bus's generation
        bus.send(can.Message(arbitration_id=0x100, data=struct.pack("<Q", seq),
                             is_extended_id=False))
        time.sleep(0.0005)
    bus.shutdown()
"""


def test_a_node_that_joined_gets_every_later_frame_of_a_streaming_sender(bus_dir, tmp_path):
    """A sender streams numbered frames and writes the number it is about to send into shared
    memory first. A node that has joined reads that number s: frame s may have looked at the
    bus before the join, every frame from s + 1 on must reach it. Twenty joins in a row."""
    started_path = tmp_path / "started"
    started_path.write_bytes(bytes(8))
    proc = child(STREAM, str(bus_dir), str(started_path))
    first_gaps = []
    try:
        assert proc.stdout.readline() == "streaming\n"
        with open(started_path, "r+b") as fh:
            started = mmap.mmap(fh.fileno(), 8)
        for _ in range(20):
            node = can.Bus(interface=ub.INTERFACE, channel=str(bus_dir))
            s = struct.unpack_from("<Q", started)[0]
            first = struct.unpack("<Q", node.recv(WAIT_S).data)[0]
            first_gaps.append(first - (s + 1))
            node.shutdown()
        struct.pack_into("<Q", started, 0, 2**64 - 1)
        assert proc.wait(WAIT_S) == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close(), proc.stderr.close()
    assert max(first_gaps) <= 0, first_gaps


# -- the bus directory -----------------------------------------------------------------------
def test_the_bus_directory_is_made_0700(nodes, bus_dir):
    nodes()
    assert bus_dir.stat().st_mode & 0o777 == 0o700


def test_a_directory_others_may_enter_is_refused(bus_dir):
    bus_dir.mkdir(mode=0o755)
    bus_dir.chmod(0o755)
    with pytest.raises(can.CanInitializationError,
                       match=r"bus .*: mode drwxr-xr-x .*must be this user's .* and 0700"):
        can.Bus(interface=ub.INTERFACE, channel=str(bus_dir))
    assert list(bus_dir.iterdir()) == []


def test_a_file_is_not_a_bus_directory(bus_dir):
    bus_dir.write_text("")
    with pytest.raises(can.CanInitializationError, match="not a directory"):
        can.Bus(interface=ub.INTERFACE, channel=str(bus_dir))


def test_a_long_directory_path_is_fine(tmp_path):
    deep = tmp_path / ("d" * 100) / ("e" * 100)  # beyond sockaddr_un's 108 bytes
    deep.parent.mkdir()
    a = can.Bus(interface=ub.INTERFACE, channel=str(deep))
    b = can.Bus(interface=ub.INTERFACE, channel=str(deep))
    try:
        a.send(can.Message(arbitration_id=3, is_extended_id=False))
        assert b.recv(WAIT_S).arbitration_id == 3
    finally:
        a.shutdown(), b.shutdown()


# -- canopen on it ---------------------------------------------------------------------------
SDO_SERVER = """
    import sys, canopen
    od = canopen.ObjectDictionary()
    var = canopen.objectdictionary.ODVariable("answer", 0x2000, 0)
    var.data_type, var.access_type, var.default = canopen.objectdictionary.UNSIGNED32, "rw", 42
    od.add_object(var)
    network = canopen.Network()
    network.connect(interface="unix_dgram", channel=sys.argv[1])
    node = canopen.LocalNode(5, od)
    network.add_node(node)
    print("serving", flush=True)
    sys.stdin.readline()
    print(node.sdo[0x2000].raw, flush=True)
    network.disconnect()
"""


def test_canopen_sdo_with_a_local_node_in_another_process(bus_dir):
    proc = subprocess.Popen([sys.executable, "-c", textwrap.dedent(SDO_SERVER), str(bus_dir)],
                            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    network = canopen.Network()
    try:
        assert proc.stdout.readline() == "serving\n", proc.stderr.read()
        network.connect(interface=ub.INTERFACE, channel=str(bus_dir))
        od = canopen.ObjectDictionary()
        var = canopen.objectdictionary.ODVariable("answer", 0x2000, 0)
        var.data_type, var.access_type = canopen.objectdictionary.UNSIGNED32, "rw"
        od.add_object(var)
        remote = network.add_node(5, od)
        assert remote.sdo[0x2000].raw == 42  # an expedited upload
        remote.sdo[0x2000].raw = 4711  # an expedited download
        out, err = proc.communicate("\n", timeout=60)
    finally:
        network.disconnect()
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert (out, proc.returncode) == ("4711\n", 0), err


def test_a_passive_node_behind_its_relay_takes_a_batch_apart(nodes):
    """The relay of a passive node (bridge/can/drain.py) takes a datagram of several frames
    (send_raw_frames: the plant's PDU) apart, in order, and loses none."""
    a, b = nodes(), nodes()
    drained = DrainedBus(b, max_frames=64)
    try:
        a.send_raw_frames([(0x10 + i, bytes([i]), False, False) for i in range(3)])
        a.send_raw(0x20, b"\x07", is_fd=False, is_extended_id=False)
        got = [drained.recv(5.0) for _ in range(4)]
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == [
            (0x10, b"\x00"), (0x11, b"\x01"), (0x12, b"\x02"), (0x20, b"\x07")]
        assert drained.lost() == 0
    finally:
        drained.shutdown()

"""python-can's bus contract, one suite subclassed for every transport (issue 21 item 2): each
is a ``can.BusABC`` that sends and receives classic, FD and extended frames in order, applies
``can_filters``, keeps its own frames to itself, times out with None, and carries python-can's
Notifier, listeners and Logger unchanged. vcan runs in tests/system/test_transport.py inside the VM."""

from __future__ import annotations

import itertools

import can
import pytest

from bridge.can.bus_config import BusConfig
from bridge.can.bus_faults import PDU_KINDS, FaultPlan, FaultyTransport
from bridge.can.drain import DrainedBus
from bridge.can.raw_frames import raw_path
from bridge.can.transport import EmbeddedServer, Transport, open_transport
from bridge.can.unix_bus import INTERFACE, UnixDatagramBus

pytestmark = pytest.mark.usefixtures("bridge_leak_check")
WAIT_S = 10.0
_names = itertools.count()


class BusContract:
    """Subclasses provide ``make_bus``: a fixture returning a factory of connected buses."""

    @pytest.fixture
    def pair(self, make_bus):
        a, b = make_bus(), make_bus()
        yield a, b
        a.shutdown(), b.shutdown()

    def test_is_a_python_can_bus(self, pair):
        assert all(isinstance(bus, can.BusABC) for bus in pair)

    def test_frames_arrive_in_order_with_data(self, pair):
        a, b = pair
        for i in range(8):  # the unix bus holds 11 datagrams per receiver
            a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8), is_extended_id=False))
        got = [b.recv(WAIT_S) for _ in range(8)]
        assert [m.arbitration_id for m in got] == [0x100 + i for i in range(8)]
        assert bytes(got[7].data) == bytes([7] * 8) and got[0].timestamp > 0

    @pytest.mark.parametrize("msg", [
        can.Message(arbitration_id=0x1ABCDEF, data=b"\x01\x02", is_extended_id=True),
        can.Message(arbitration_id=0x123, data=bytes(range(64)), is_fd=True, bitrate_switch=True,
                    is_extended_id=False)], ids=["extended", "fd-brs"])
    def test_frame_kinds_cross(self, pair, msg):
        a, b = pair
        a.send(msg)
        assert b.recv(WAIT_S).equals(msg, timestamp_delta=None, check_channel=False,
                                     check_direction=False)

    def test_sender_does_not_receive_its_own_frames(self, pair):
        a, b = pair
        a.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
        assert b.recv(WAIT_S) is not None
        assert a.recv(0.05) is None

    def test_recv_times_out_with_none(self, pair):
        assert pair[0].recv(0.02) is None

    def test_can_filters_are_applied(self, pair):
        a, b = pair
        b.set_filters([{"can_id": 0x200, "can_mask": 0x700, "extended": False}])
        for arb_id in (0x100, 0x2AB, 0x300, 0x201):
            a.send(can.Message(arbitration_id=arb_id, is_extended_id=False))
        assert [b.recv(WAIT_S).arbitration_id for _ in range(2)] == [0x2AB, 0x201]
        assert b.recv(0.05) is None

    def test_notifier_listener_and_logger(self, pair, tmp_path):
        a, b = pair
        reader, path = can.BufferedReader(), tmp_path / "trace.asc"
        notifier = can.Notifier(b, [reader, can.Logger(str(path))], timeout=0.05)
        try:
            got = []
            for i in range(5):
                a.send(can.Message(arbitration_id=0x10 + i, data=bytes([i]), is_extended_id=False))
                got.append(reader.get_message(WAIT_S))
        finally:
            notifier.stop()
        assert [m.arbitration_id for m in got] == [0x10 + i for i in range(5)]
        assert [m.arbitration_id for m in can.ASCReader(str(path))] == [0x10 + i for i in range(5)]

    @pytest.mark.parametrize("frame", [(0x1ABCDEF, b"\x01\x02", False, True, False),
                                       (0x123, bytes(range(64)), True, False, True),
                                       (0x7FF, b"", False, False, False)],
                             ids=["extended", "fd-brs", "empty"])
    def test_the_raw_path_carries_the_frame_its_message_would(self, pair, frame):
        """raw out, message in; message out, raw in (bridge/can/raw_frames.py)."""
        a, b = pair
        ident, data, fd, extended, brs = frame
        raw_path(a).send_raw(ident, bytearray(data), is_fd=fd, is_extended_id=extended,
                             bitrate_switch=brs)
        assert b.recv(WAIT_S).equals(can.Message(arbitration_id=ident, data=data, is_fd=fd,
                                                 is_extended_id=extended, bitrate_switch=brs),
                                     timestamp_delta=None, check_channel=False,
                                     check_direction=False)
        a.send(can.Message(arbitration_id=ident, data=data, is_fd=fd, is_extended_id=extended,
                           bitrate_switch=brs))
        got = raw_path(b).recv_raw(WAIT_S)
        assert got[:4] == (ident, data, fd, extended) and got.timestamp > 0
        assert raw_path(b).recv_raw(0.02) is None and raw_path(a).recv_raw(0.02) is None

    def test_shutdown_is_idempotent(self, make_bus):
        bus = make_bus()
        bus.shutdown()
        bus.shutdown()


class TestVirtual(BusContract):
    @pytest.fixture
    def make_bus(self, virtual_bus_cfg):
        return lambda: open_transport(virtual_bus_cfg)


class TestUnixBus(BusContract):
    """The interface itself, as any python-can program opens it."""

    @pytest.fixture
    def make_bus(self, tmp_path):
        return lambda: can.Bus(interface=INTERFACE, channel=str(tmp_path / "bus"))


class TestEmbeddedUnix(BusContract):
    """The embedded transport on the unix bus (``bus.embedded_server = "unix"``)."""

    @pytest.fixture
    def make_bus(self, tmp_path):
        bus = BusConfig("embedded", str(tmp_path / "b"), fd=True, embedded_server="unix")
        return lambda: open_transport(bus)

    def test_it_is_a_transport_over_the_unix_bus(self, pair):
        assert isinstance(pair[0], Transport) and isinstance(pair[0].bus, UnixDatagramBus)


class _OwnDrained(DrainedBus):
    """A drained node that also closes its inner bus (hil and the monitor close theirs)."""

    def shutdown(self) -> None:
        super().shutdown()
        self.bus.shutdown()


class TestDrainedUnixBus(BusContract):
    """A passive node's unix bus read through its relay process (bridge/can/drain.py)."""

    @pytest.fixture
    def make_bus(self, tmp_path):
        return lambda: _OwnDrained(can.Bus(interface=INTERFACE, channel=str(tmp_path / "bus")),
                                   max_frames=100)


class TestEmbeddedHub(BusContract):
    @pytest.fixture
    def make_bus(self, embedded_server):
        bus = BusConfig("embedded", "smc_hil", port=embedded_server.port, fd=True)
        return lambda: open_transport(bus)


@pytest.fixture(scope="module")
def remote_on_unix(tmp_path_factory):
    """python-can-remote's own server hosting a unix bus (``bus.remote_port``)."""
    directory = tmp_path_factory.mktemp("remote") / "bus"
    with EmbeddedServer(channel=str(directory), kind="can-remote-unix",
                        log_path=directory.parent / "server.log") as server:
        yield server


class TestRemoteClientsOfTheUnixBus(BusContract):
    """Foreign python-can-remote clients of the unix bus, through python-can-remote's server."""

    @pytest.fixture
    def make_bus(self, remote_on_unix):
        bus = BusConfig("embedded", "x", port=remote_on_unix.port, fd=True)
        return lambda: open_transport(bus)

    def test_a_remote_client_and_a_unix_node_share_the_bus(self, make_bus, remote_on_unix):
        node = can.Bus(interface=INTERFACE, channel=remote_on_unix.channel)
        client = make_bus()
        try:
            client.send(can.Message(arbitration_id=0x42, data=b"r", is_extended_id=False))
            assert node.recv(WAIT_S).arbitration_id == 0x42
            node.send(can.Message(arbitration_id=0x43, data=b"n", is_extended_id=False))
            assert client.recv(WAIT_S).arbitration_id == 0x43
        finally:
            client.shutdown(), node.shutdown()


class TestFaultyWrapper(BusContract):
    """``[faults]``'s wrapper with every rate 0 (its PDUs are not the frames sent here)."""

    @pytest.fixture
    def make_bus(self, virtual_bus_cfg):
        plan = FaultPlan(seed=1, sides=("plant",), rates=(0.0,) * len(PDU_KINDS))
        return lambda: FaultyTransport(open_transport(virtual_bus_cfg), plan, "plant",
                                       (0x7F0, 0x7F1))

"""python-can's own client-server tests of the remote interface (``test/remote_test.py``,
``RemoteBusTestCase``, on python-can's ``remote-protocol-update`` branch where the interface was
first written), adapted: there the "real bus" was the server's virtual bus, here it is a second
``remote`` client, and each test runs against the hub and against python-can-remote's server,
which must behave alike. The cyclic test counts frames of a task with a duration instead of
sleeping 2 s and asserting a wall-clock rate."""

from __future__ import annotations

import can
import pytest
from can_hub_helpers import WAIT_S, RawClient, remote_bus
from can_remote.protocol import RemoteError

from bridge.can.can_hub import CHANNEL_INFO
from bridge.can.transport import EmbeddedServer

pytestmark = pytest.mark.usefixtures("bridge_leak_check")


@pytest.fixture(scope="module", params=["hub", "can-remote"])
def server(request):
    with EmbeddedServer(kind=request.param) as srv:
        yield srv


@pytest.fixture
def buses(server):
    """(remote_bus, real_bus): the client under test (joined with a bitrate, as upstream's
    setUp does) and the bus it talks to."""
    remote, real = remote_bus(server.port, bitrate=125000), remote_bus(server.port)
    yield remote, real
    real.shutdown()
    remote.shutdown()


def equal(a: can.Message | None, b: can.Message) -> bool:
    return a is not None and a.equals(b, timestamp_delta=None, check_channel=False)


def test_initialization(server, buses):
    remote, _real = buses
    info = CHANNEL_INFO if server.kind == "hub" else "Virtual bus channel smc_hil"
    assert remote.channel_info == f"{info} on ws://127.0.0.1:{server.port}/"
    can_filters = [{"can_id": 0x12, "can_mask": 0xFF, "extended": False},
                   {"can_id": 0x13, "can_mask": 0xFF, "extended": True}]
    bus = remote_bus(server.port, bitrate=1000000, can_filters=can_filters)
    bus.shutdown()


def test_send(buses):
    remote, real = buses
    std_msg = can.Message(arbitration_id=0x100, is_extended_id=False, data=[1, 2, 3, 4])
    ext_msg = can.Message(arbitration_id=0xABCDEF, is_extended_id=True, data=[0xFF] * 8)
    remote.send(std_msg)
    remote.send(ext_msg)
    assert [equal(real.recv(WAIT_S), std_msg), equal(real.recv(WAIT_S), ext_msg)] == [True, True]


def test_recv(buses):
    remote, real = buses
    msg = can.Message(arbitration_id=0x123, data=[8, 7, 6, 5, 4, 3, 2, 1])
    empty_msg = can.Message()
    real.send(msg)
    real.send(empty_msg)
    assert equal(remote.recv(WAIT_S), msg)
    assert equal(remote.recv(WAIT_S), empty_msg)
    assert remote.recv(0.1) is None


def test_recv_failure(server):
    """An error on the server side reaches the client's recv as a CanError (upstream broke the
    server's bus.recv; here the hub's error is its answer to a bad message event)."""
    if server.kind != "hub":
        pytest.skip("python-can-remote's server drops an unparsable message without an answer")
    with RawClient(server.port) as raw:
        raw.join()
        raw.send_event("message", {"arbitration_id": 0x800, "is_extended_id": False})
        event = raw.read_event()
    assert event["type"] == "error" and "arbitration ID" in event["payload"]
    remote = remote_bus(server.port)
    try:
        remote.remote_protocol.send("message", {"arbitration_id": -1})
        with pytest.raises(RemoteError):
            remote.recv(WAIT_S)
    finally:
        remote.shutdown()


def test_cyclic(buses):
    remote, real = buses
    test_msg = can.Message(arbitration_id=0xABCDEF, data=[1, 2, 3, 4, 5, 6, 7, 8])
    task = remote.send_periodic(test_msg, 0.01, duration=0.5)
    msgs = []
    while (msg := real.recv(0.5)) is not None:
        msgs.append(msg)
    task.stop()
    assert 1 <= len(msgs) <= 51
    assert all(equal(m, test_msg) for m in msgs)

"""One send/receive contract suite, run on every transport (vcan inside the QEMU VM)."""

from __future__ import annotations

import time
from dataclasses import replace
from pathlib import Path

import can
import pytest
from can_remote.protocol import RemoteError

from bridge.can.bus_config import BusConfig
from bridge.can.can_hub import BINARY, parse_frame
from bridge.can.raw_frames import SocketcanRawFrames, raw_path
from bridge.can.transport import (
    EmbeddedServer,
    TransportClosedError,
    TransportOpenError,
    embedded_url,
    free_port,
    open_transport,
)

pytestmark = pytest.mark.usefixtures("bridge_leak_check")


class TransportContract:
    """Subclasses provide ``bus_cfg`` (a fixture returning a ``[bus]`` table)."""

    def _pair(self, bus_cfg):
        return open_transport(bus_cfg), open_transport(bus_cfg)

    def test_frames_arrive_in_order_with_data(self, bus_cfg):
        a, b = self._pair(bus_cfg)
        with a, b:
            for i in range(20):
                a.send(can.Message(arbitration_id=0x100 + i, data=bytes([i] * 8),
                                   is_extended_id=False))
            got = [b.recv(5.0) for _ in range(20)]
        assert [m.arbitration_id for m in got] == [0x100 + i for i in range(20)]
        assert bytes(got[7].data) == bytes([7] * 8)

    def test_sender_does_not_receive_its_own_frames(self, bus_cfg):
        a, b = self._pair(bus_cfg)
        with a, b:
            a.send(can.Message(arbitration_id=1, data=b"\x01", is_extended_id=False))
            assert b.recv(5.0) is not None
            assert a.recv(0.05) is None

    def test_the_raw_path_carries_frames_both_ways_with_the_receive_stamp(self, bus_cfg):
        """socketcan (in the VM): python-can's CAN_RAW socket read with recvmsg, its
        SO_TIMESTAMPNS stamp; elsewhere the bus's own raw path or the Message adapter."""
        a, b = self._pair(bus_cfg)
        with a, b:
            before = time.time()
            raw_path(a).send_raw(0x18FF0102, bytearray(b"\x0a\x0b"), is_fd=False,
                                 is_extended_id=True)
            a.send(can.Message(arbitration_id=0x0F0, data=bytes(range(8)), is_extended_id=False))
            first, second = raw_path(b).recv_raw(5.0), raw_path(b).recv_raw(5.0)
            raw_path(b).send_raw(0x0F1, b"\x01", is_fd=False, is_extended_id=False)
            back = a.recv(5.0)
            after = time.time()
        assert first[:4] == (0x18FF0102, b"\x0a\x0b", False, True)
        assert second[:4] == (0x0F0, bytes(range(8)), False, False)
        assert before - 0.01 <= first.timestamp <= second.timestamp <= after + 0.01
        assert (back.arbitration_id, bytes(back.data), back.is_extended_id) == (0x0F1, b"\x01", False)

    def test_recv_times_out_with_none(self, bus_cfg):
        with open_transport(bus_cfg) as a:
            assert a.recv(0.02) is None

    def test_closed_transport_refuses_use(self, bus_cfg):
        a = open_transport(bus_cfg)
        a.close()
        a.close()  # idempotent
        with pytest.raises(TransportClosedError):
            a.send(can.Message(arbitration_id=1, data=b"", is_extended_id=False))


class TestVirtual(TransportContract):
    @pytest.fixture
    def bus_cfg(self, virtual_bus_cfg):
        return virtual_bus_cfg


class TestEmbedded(TransportContract):
    @pytest.fixture
    def bus_cfg(self, embedded_server):
        return BusConfig("embedded", "smc_hil", port=embedded_server.port)


@pytest.fixture(scope="module")
def can_remote_server():
    with EmbeddedServer(kind="can-remote") as server:
        yield server


class TestEmbeddedCanRemote(TransportContract):
    """python-can-remote's own server (``bus.embedded_server = "can-remote"``)."""

    @pytest.fixture
    def bus_cfg(self, can_remote_server):
        return BusConfig("embedded", "smc_hil", port=can_remote_server.port)


def test_hub_forwards_to_every_other_client_with_a_timestamp(embedded_server):
    cfg = BusConfig("embedded", port=embedded_server.port)
    a, b, c = (open_transport(cfg) for _ in range(3))
    with a, b, c:
        before = time.time()
        a.send(can.Message(arbitration_id=0x181, data=b"\x01\x02", is_extended_id=False))
        got = [b.recv(5.0), c.recv(5.0)]
        assert a.recv(0.05) is None
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x181, b"\x01\x02")] * 2
    assert all(before <= m.timestamp <= time.time() for m in got)


def test_hub_answers_a_bad_event_with_an_error_and_keeps_serving(embedded_server):
    cfg = BusConfig("embedded", port=embedded_server.port)
    with open_transport(cfg) as a, open_transport(cfg) as b:
        a.bus.remote_protocol._ws.send("not json")
        with pytest.raises(RemoteError, match="not supported"):
            a.bus.recv(5.0)
        a.send(can.Message(arbitration_id=0x80, data=b"\x07", is_extended_id=False))
        assert bytes(b.recv(5.0).data) == b"\x07"


@pytest.mark.parametrize("size", [0, 5, 125, 126, 300])
def test_hub_parses_masked_frames_only_when_complete(size):
    payload, mask = bytes(range(256)) * 2, b"\x12\x34\x56\x78"
    payload = payload[:size]
    masked = bytes(p ^ mask[i % 4] for i, p in enumerate(payload))
    head = bytes((0x80 | BINARY, 0x80 | min(size, 126)))
    head += size.to_bytes(2, "big") if size >= 126 else b""
    wire = bytearray(head + mask + masked + b"next")
    assert parse_frame(wire[:len(wire) - 5]) is None
    assert parse_frame(wire) == (BINARY, payload, len(wire) - 4)


@pytest.mark.vcan
class TestSocketcan(TransportContract):
    @pytest.fixture
    def bus_cfg(self, vcan_channel):
        return BusConfig("socketcan", vcan_channel)

    def test_the_raw_path_is_the_kernel_socket_and_carries_fd(self, bus_cfg):
        mtu = Path(f"/sys/class/net/{bus_cfg.channel}/mtu")
        if mtu.is_file() and int(mtu.read_text()) < 72:  # CANFD_MTU
            pytest.skip(f"{bus_cfg.channel} has MTU {mtu.read_text().strip()}: no CAN FD")
        cfg = replace(bus_cfg, fd=True)
        a, b = self._pair(cfg)
        with a, b:
            assert isinstance(a._raw, SocketcanRawFrames)
            a.send_raw(0x123, bytes(range(24)), is_fd=True, is_extended_id=False,
                       bitrate_switch=True)
            msg = b.recv(5.0)
            a.send_raw(0x124, bytes(range(64)), is_fd=True, is_extended_id=False)
            raw = b.recv_raw(5.0)
        assert (msg.is_fd, msg.bitrate_switch, bytes(msg.data)) == (True, True, bytes(range(24)))
        assert raw[:4] == (0x124, bytes(range(64)), True, False)


def test_embedded_refuses_non_loopback_host():
    with pytest.raises(TransportOpenError, match="only 127.0.0.1"):
        embedded_url("10.0.0.1", 1234)


def test_embedded_without_port_says_what_to_do():
    with pytest.raises(TransportOpenError, match="picks one"):
        open_transport(BusConfig("embedded", port=0))


def test_unreachable_embedded_server_is_an_open_error():
    with pytest.raises(TransportOpenError):
        open_transport(BusConfig("embedded", port=free_port()))


def test_embedded_server_stops_cleanly():
    server = EmbeddedServer().start()
    server.stop()
    assert server.proc.returncode is not None
    server.stop()

"""The embedded hub (bridge/can/can_hub.py) against clients it did not write (issues 12 and 13):
joining a busy bus, broken frames and headers, floods, running out of file descriptors, and the
protocol features python-can's ``remote`` client has (own messages, filters, periodic tasks,
the JSON subprotocol)."""

from __future__ import annotations

import resource
import socket
import subprocess
import sys
import threading
import time

import can
import can_hub_helpers
import pytest
from can_hub_helpers import (
    BINARY,
    TEXT,
    WAIT_S,
    RawClient,
    binary_can,
    bus_cfg,
    exchange,
    masked,
    open_transport,
    remote_bus,
    running_hub,
)
from can_remote.protocol import RemoteError
from can_remote.websocket import get_accept_key

from bridge.can.bus_config import BusConfig
from bridge.can.can_hub import INVALID_DATA, POLICY, TOO_BIG, Hub, main
from bridge.can.transport import EmbeddedServer, TransportOpenError, embedded_url, free_port
from bridge.config.hil_config import load_hil_config
from smc_hil.errors import ConfigError

pytestmark = pytest.mark.usefixtures("bridge_leak_check")


@pytest.fixture
def hub():
    with running_hub() as h:
        yield h


@pytest.fixture
def pair(hub):
    """Two well-behaved clients joined before the test's abuse starts."""
    with open_transport(bus_cfg(hub.port)) as a, open_transport(bus_cfg(hub.port)) as b:
        yield a, b


def assert_bus_survives(hub, pair) -> None:
    """The clients joined before still exchange frames, and a new one can join."""
    a, b = pair
    got = exchange(a, b, 0x321, b"ok")
    assert (got.arbitration_id, bytes(got.data)) == (0x321, b"ok")
    with open_transport(bus_cfg(hub.port)) as c:
        got = exchange(c, b, 0x322, b"new")
    assert (got.arbitration_id, bytes(got.data)) == (0x322, b"new")
    assert hub.thread.is_alive()


# -- issue 12: frames only after bus_response --------------------------------------------------
def test_joining_a_streaming_bus_never_fails(embedded_server):
    """100 RemoteBus() joins while another client streams: before the fix about a third failed
    with AttributeError ('Message' object has no attribute 'get')."""
    cfg = bus_cfg(embedded_server.port)
    stop, failures = threading.Event(), []
    with open_transport(cfg) as streamer:
        def stream():
            while not stop.is_set():
                streamer.send(can.Message(arbitration_id=0x10, data=bytes(8), is_extended_id=False))
                time.sleep(1e-4)
        thread = threading.Thread(target=stream)
        thread.start()
        try:
            for _ in range(100):
                try:
                    open_transport(cfg).close()
                except Exception as exc:  # noqa: BLE001 -- counted, whatever it is
                    failures.append(repr(exc))
        finally:
            stop.set()
            thread.join()
    assert failures == []


def _fake_server(behaviour: str) -> tuple[socket.socket, threading.Thread]:
    """A server that is not a CAN hub: it answers the upgrade, then misbehaves."""
    listener = socket.create_server(("127.0.0.1", 0))

    def serve():
        conn, _ = listener.accept()
        with conn:
            request = conn.recv(65536)
            if behaviour == "http 400":
                conn.sendall(b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n")
                return
            key = next(line.split(b":", 1)[1].strip() for line in request.split(b"\r\n")
                       if line.lower().startswith(b"sec-websocket-key"))
            conn.sendall(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                         b"Connection: Upgrade\r\nSec-WebSocket-Accept: "
                         + get_accept_key(key.decode()).encode()
                         + b"\r\nSec-WebSocket-Protocol: can.binary+json.v1\r\n\r\n")
            conn.recv(65536)  # the bus_request
            if behaviour == "frame before bus_response":
                conn.sendall(bytes((0x82, 24)) + binary_can(0x10, bytes(8)))
            # "close after upgrade": nothing more
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return listener, thread


@pytest.mark.parametrize("behaviour", ["frame before bus_response", "http 400",
                                       "close after upgrade"])
def test_failing_to_join_is_one_line_naming_the_url(behaviour):
    listener, thread = _fake_server(behaviour)
    url = f"ws://127.0.0.1:{listener.getsockname()[1]}/"
    with listener, pytest.raises(TransportOpenError) as info:
        open_transport(bus_cfg(listener.getsockname()[1]))
    thread.join(WAIT_S)
    assert str(info.value).startswith(f"cannot join embedded bus {url}: ")
    assert "\n" not in str(info.value)


# -- issue 13: one bad client costs only its own connection -----------------------------------
@pytest.mark.parametrize("size", [1, 7, 9, 14])
def test_short_binary_frame_closes_only_that_connection(hub, pair, size):
    """1-7 bytes crashed the hub (struct.error); 9-14 were forwarded and every other client's
    recv raised struct.error."""
    with RawClient(hub.port) as bad:
        assert bad.join()["type"] == "bus_response"
        bad.send(masked(BINARY, b"\x01" + bytes(size - 1)))
        assert bad.close_code() == INVALID_DATA
    assert_bus_survives(hub, pair)


@pytest.mark.parametrize("payload", [
    pytest.param(b"{" + b'"a": 1, ' * 1000 + b'"b": 2}', id="well-formed-but-not-an-event"),
    pytest.param(b"[" * 100_000, id="100000-brackets")])
def test_deep_or_large_json_costs_only_that_connection(hub, pair, payload):
    """100 000 '[' crashed the hub (RecursionError in json.loads): now too big (closed)."""
    with RawClient(hub.port) as bad:
        bad.join()
        bad.send(masked(TEXT, payload))
        if len(payload) > 65536:
            assert bad.close_code() == TOO_BIG
        else:
            assert bad.read_event()["type"] == "error"
    assert_bus_survives(hub, pair)


def test_deeply_nested_json_within_the_size_limit_is_an_error_event(hub, pair):
    """5000 '[' are under the size limit: RecursionError answered with an error event, and the
    client stays joined (a valid frame of it still reaches the others)."""
    with RawClient(hub.port) as bad:
        bad.join()
        bad.send(masked(TEXT, b"[" * 5000))
        event = bad.read_event()
        assert (event["type"], "RecursionError" in event["payload"]) == ("error", True)
        bad.send(masked(BINARY, binary_can(0x55, b"\x05")))
        got = pair[1].recv(WAIT_S)
        assert (got.arbitration_id, bytes(got.data)) == (0x55, b"\x05")
    assert_bus_survives(hub, pair)


@pytest.mark.parametrize("protocol, key, status", [
    ("can.binary+json.v1é", None, b"400"),
    ("é, can.binary+json.v1", None, b"101"),  # one offer is ours: accepted, as can-remote does
    ("can.binary+json.v1", "AAAAAAAAAAAAAAAAAAAAAé==", b"400")])
def test_non_ascii_upgrade_header_is_answered(hub, pair, protocol, key, status):
    """A non-ASCII Sec-WebSocket-Protocol or -Key crashed the hub (UnicodeDecodeError)."""
    with RawClient(hub.port) as bad:
        head = bad.upgrade(protocol.encode("latin-1"),
                           key.encode("latin-1") if key else can_hub_helpers.GOOD_KEY)
        assert head.split(b" ")[1] == status
    assert_bus_survives(hub, pair)


def test_frame_announcing_2_to_the_40_bytes_is_refused_at_its_header(hub, pair):
    """The hub buffered such a frame without bound (330 MB and growing)."""
    with RawClient(hub.port) as bad:
        bad.join()
        bad.send(masked(BINARY, b"", length=1 << 40) + bytes(1000))
        assert bad.close_code() == TOO_BIG
    assert_bus_survives(hub, pair)


def test_a_client_that_never_reads_is_cut_off_at_the_output_bound(hub_with_fast_reader):
    """Output the hub holds per client is bounded: a client that joins and never reads is
    dropped once max_output_bytes are unread; the reader gets every frame."""
    hub, sender, reader = hub_with_fast_reader
    stalled = socket.socket()
    stalled.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    stalled.connect(("127.0.0.1", hub.port))
    bad = RawClient.__new__(RawClient)
    bad.sock, bad.buf, bad.eof = stalled, bytearray(), False
    with bad:
        bad.join()
        batch, sent = masked(BINARY, binary_can(0x77, bytes(64), flags=0x8)) * 1000, 0
        while len(hub.clients) == 2 + 1 and sent < 400:  # sender, reader, the stalled one
            sender.sendall(batch)
            sent += 1
            time.sleep(0.001)
        assert len(hub.clients) == 2
        assert all(len(c.outbuf) <= hub.max_output_bytes for c in list(hub.clients.values()))
    assert reader.count(sent * 1000) == sent * 1000


class CountingReader:
    """A raw joined client that counts the 64-byte CAN FD frames it receives (fast, in a
    thread)."""

    FRAME = 2 + 15 + 64

    def __init__(self, port: int) -> None:
        self.raw = RawClient(port)
        self.raw.join()
        self.bytes = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        try:
            while (data := self.raw.sock.recv(1 << 16)):
                self.bytes += len(data)
        except OSError:  # closed by the fixture
            pass

    def count(self, expected: int) -> int:
        deadline = time.monotonic() + 30
        while self.bytes < expected * self.FRAME and time.monotonic() < deadline:
            time.sleep(0.01)
        return self.bytes // self.FRAME


@pytest.fixture
def hub_with_fast_reader():
    with running_hub(max_output_bytes=64 * 1024) as h:
        sender = RawClient(h.port)
        sender.join()
        reader = CountingReader(h.port)
        yield h, sender.sock, reader
        reader.raw.close()
        sender.close()


def test_running_out_of_file_descriptors_pauses_accepting_only(tmp_path):
    """accept() failing with EMFILE killed the hub; now it pauses accepting and serves on."""
    port = free_port()

    def low_fd_limit():
        resource.setrlimit(resource.RLIMIT_NOFILE, (24, 24))

    proc = subprocess.Popen([sys.executable, "-m", "bridge.can.can_hub", "-p", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, preexec_fn=low_fd_limit)
    try:
        assert proc.stdout.readline().startswith(b"smc-hil hub listening")
        a, b = open_transport(bus_cfg(port)), open_transport(bus_cfg(port))
        with a, b:
            flood = [socket.create_connection(("127.0.0.1", port)) for _ in range(40)]
            time.sleep(0.3)  # let the hub hit EMFILE
            got = exchange(a, b, 0x99, b"fd")
            for s in flood:
                s.close()
            assert proc.poll() is None
            assert (got.arbitration_id, bytes(got.data)) == (0x99, b"fd")
            with open_transport(bus_cfg(port)) as c:  # accepting again once fds are free
                got = exchange(c, b, 0x98, b"again")
            assert bytes(got.data) == b"again"
    finally:
        proc.terminate()
        _out, err = proc.communicate(timeout=WAIT_S)
    assert b"accept paused" in err


# -- features of the protocol: as python-can-remote's server does -----------------------------
@pytest.fixture(scope="module", params=["hub", "can-remote"])
def any_server(request):
    with EmbeddedServer(kind=request.param) as server:
        yield server


def same(msg: can.Message | None, ref: can.Message) -> bool:
    return msg is not None and msg.equals(ref, timestamp_delta=None, check_channel=False)


def test_receive_own_messages(any_server):
    a = remote_bus(any_server.port, receive_own_messages=True)
    b = remote_bus(any_server.port)
    msg = can.Message(arbitration_id=0x42, data=b"own", is_extended_id=False)
    try:
        a.send(msg)
        assert [same(a.recv(WAIT_S), msg), same(b.recv(WAIT_S), msg)] == [True, True]
        b.send(msg)
        assert same(a.recv(WAIT_S), msg)
        assert b.recv(0.1) is None
    finally:
        a.shutdown()
        b.shutdown()


def test_can_filters(any_server):
    filters = [{"can_id": 0x100, "can_mask": 0x7F0, "extended": False},
               {"can_id": 0x1ABC, "can_mask": 0x1FFFFFFF}]
    a, b = remote_bus(any_server.port), remote_bus(any_server.port, can_filters=filters)
    sent = [(0x105, False), (0x205, False), (0x105, True), (0x1ABC, True), (0x10F, False)]
    try:
        for arb_id, ext in sent:
            a.send(can.Message(arbitration_id=arb_id, is_extended_id=ext, data=b"f"))
        got = []
        while (m := b.recv(WAIT_S)) is not None and (m.arbitration_id, m.is_extended_id) \
                != (0x10F, False):
            got.append((m.arbitration_id, m.is_extended_id))
        assert got + [(0x10F, False)] == [(0x105, False), (0x1ABC, True), (0x10F, False)]
    finally:
        a.shutdown()
        b.shutdown()


def test_periodic_task_runs_for_its_duration_then_stops(any_server):
    """send_periodic sent nothing through the hub and the sender's next recv raised."""
    a, b = remote_bus(any_server.port), remote_bus(any_server.port)
    msg = can.Message(arbitration_id=0x1ABCDEF, data=bytes(range(8)))
    try:
        task = a.send_periodic(msg, 0.01, duration=0.2)
        got = []
        while (m := b.recv(0.5)) is not None:
            got.append(m)
        task.stop()
        assert a.recv(0.05) is None  # no error event for the sender
    finally:
        a.shutdown()
        b.shutdown()
    assert 1 <= len(got) <= 21  # one per period, from 0 to 0.2 s, missed ones skipped
    assert all(same(m, msg) for m in got)


def test_periodic_task_stop(hub):
    a, b = remote_bus(hub.port), remote_bus(hub.port)
    msg = can.Message(arbitration_id=0x300, data=b"p", is_extended_id=False)
    try:
        task = a.send_periodic(msg, 0.005)
        assert all(same(b.recv(WAIT_S), msg) for _ in range(3))
        task.stop()
        while b.recv(0.1) is not None:  # the ones in flight
            pass
        assert b.recv(0.1) is None
        assert [c.tasks for c in hub.clients.values()] == [{}, {}]
    finally:
        a.shutdown()
        b.shutdown()


def test_json_subprotocol(any_server):
    b = remote_bus(any_server.port)
    with RawClient(any_server.port) as j:
        assert j.join(protocol=b"can.json.v1")["type"] == "bus_response"
        fields = {"arbitration_id": 0x1ABCDE, "is_extended_id": True, "is_remote_frame": False,
                  "is_error_frame": False, "dlc": 3, "data": [1, 2, 3]}
        j.send_event("message", fields)
        assert same(b.recv(WAIT_S), can.Message(**fields))
        b.send(can.Message(arbitration_id=0x12, data=b"\x09", is_extended_id=False))
        event = j.read_event()
        assert event["type"] == "message"
        assert {k: event["payload"][k] for k in ("arbitration_id", "is_extended_id", "data")} \
            == {"arbitration_id": 0x12, "is_extended_id": False, "data": [9]}
    b.shutdown()


def test_unknown_event_is_an_error_naming_it(hub, pair):
    with RawClient(hub.port) as raw:
        raw.join()
        raw.send_event("frobnicate", {})
        event = raw.read_event()
    assert event["type"] == "error" and "'frobnicate' is not supported" in event["payload"]
    assert_bus_survives(hub, pair)


def test_unsupported_join_config_is_refused_at_connect(hub):
    with pytest.raises(RemoteError, match="'preserve_timestamps' not supported by the smc-hil hub"):
        remote_bus(hub.port, preserve_timestamps=True)


def test_frames_before_bus_request_are_refused(hub, pair):
    with RawClient(hub.port) as raw:
        assert raw.upgrade().startswith(b"HTTP/1.1 101")
        raw.send(masked(BINARY, binary_can(0x11, b"x")))
        assert raw.close_code() == POLICY
    assert_bus_survives(hub, pair)


# -- who may talk to it ------------------------------------------------------------------------
def test_hub_listens_on_loopback_by_default():
    hub = Hub()
    try:
        assert hub.listener.getsockname()[0] == "127.0.0.1"
    finally:
        hub.listener.close()
        hub.sel.close()


def test_hub_refuses_a_non_loopback_address_without_permission(capsys):
    with pytest.raises(ValueError, match="not a loopback address"):
        Hub("0.0.0.0")
    assert main(["-H", "0.0.0.0", "-p", "0"]) == 2
    assert "--allow-non-loopback" in capsys.readouterr().err


def test_config_refuses_a_non_loopback_host_without_allow_non_loopback():
    with pytest.raises(ConfigError, match=r"bus\.host: value '10\.1\.2\.3' is not a loopback "
                                          r"address .*bus\.allow_non_loopback = true"):
        load_hil_config(None, ["bus.host=10.1.2.3"])
    hub = "bus.embedded_server=hub"  # the default config's bus is the unix bus: no server
    cfg = load_hil_config(None, ["bus.host=10.1.2.3", "bus.allow_non_loopback=true",
                                 "bus.port=5", hub])
    assert embedded_url(cfg["bus"]["host"], 5, cfg["bus"]["allow_non_loopback"]) == "ws://10.1.2.3:5/"
    assert EmbeddedServer.for_bus(BusConfig.from_table(cfg["bus"])).hub_args == ("--allow-non-loopback",)
    assert EmbeddedServer.for_bus(BusConfig.from_table(load_hil_config(None, [hub])["bus"])).hub_args == ()

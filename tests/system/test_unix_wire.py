"""``bus.emulate_timing`` on the unix bus (issue 21 item 4): the wire node holds each frame for its
bit time, one at a time, arbitration by identifier, stamps it when it ends; it delivers what it
holds before it leaves. Stamps are epoch floats (0.24 us resolution at 1.8e9 s): spacings are
compared within 1 us, as for the hub (tests/system/test_can_hub_timing.py)."""

from __future__ import annotations

import signal
import subprocess
import sys
from contextlib import contextmanager

import can
import pytest

from bridge.can import unix_bus as ub
from bridge.can import unix_wire, wire_time
from bridge.can.bus_config import BusConfig
from bridge.can.transport import EmbeddedServer, TransportOpenError, free_port, open_transport
from bridge.can.unix_wire import UnixBusHost
from bridge.config.hil_config import load_hil_config
from smc_hil.errors import ConfigError

pytestmark = pytest.mark.usefixtures("bridge_leak_check")
WAIT_S = 10.0
STAMP_TOL_S = 1e-6


def wire_cfg(directory, bitrate: int, data_bitrate: int) -> BusConfig:
    return BusConfig("embedded", str(directory), embedded_server="unix", emulate_timing=True,
                     bitrate=bitrate, data_bitrate=data_bitrate)


def expected_s(msg: can.Message, bitrate: float, data_bitrate: float) -> float:
    """The wire time of ``msg`` computed from its fields (worst-case stuffing)."""
    length = 0 if msg.is_remote_frame else len(msg.data)
    return wire_time.frame_time_s(length, bitrate, msg.is_fd,
                                  data_bitrate if msg.bitrate_switch else 0.0,
                                  extended=msg.is_extended_id)


BURST = [can.Message(arbitration_id=0x100, data=bytes(8), is_extended_id=False),
         can.Message(arbitration_id=0x101, data=b"", is_extended_id=False),
         can.Message(arbitration_id=0x1ABCDEF, data=bytes(8), is_extended_id=True),
         can.Message(arbitration_id=0x102, data=bytes(64), is_fd=True, bitrate_switch=True,
                     is_extended_id=False),
         can.Message(arbitration_id=0x103, data=bytes(12), is_fd=True, is_extended_id=False),
         can.Message(arbitration_id=0x104, is_remote_frame=True, dlc=8, is_extended_id=False),
         can.Message(arbitration_id=0x105, data=bytes(3), is_extended_id=False)]


@contextmanager
def wire_stopped(host: UnixBusHost):
    """The wire process stopped (SIGSTOP) meanwhile: what is sent waits in its queue, then it
    finds every frame waiting at once (a loaded machine cannot space them out)."""
    host.proc.send_signal(signal.SIGSTOP)
    try:
        yield
    finally:
        host.proc.send_signal(signal.SIGCONT)


def received(bus: can.BusABC, n: int) -> list[can.Message]:
    got = [bus.recv(WAIT_S) for _ in range(n)]
    assert None not in got
    return got


def test_a_burst_is_spaced_by_each_frames_wire_time(tmp_path):
    with UnixBusHost(wire_cfg(tmp_path / "bus", 1_000_000, 5_000_000)) as host:
        tx = can.Bus(interface=ub.INTERFACE, channel=host.channel)
        rx = can.Bus(interface=ub.INTERFACE, channel=host.channel)
        try:
            with wire_stopped(host):  # all waiting at once
                for msg in BURST:
                    tx.send(msg)
            got = received(rx, len(BURST))
        finally:
            tx.shutdown(), rx.shutdown()
    assert [m.arbitration_id for m in got] == [m.arbitration_id for m in BURST]
    spacing = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert spacing == pytest.approx([expected_s(m, 1e6, 5e6) for m in BURST[1:]],
                                    abs=STAMP_TOL_S)


def test_frames_of_two_senders_waiting_for_the_wire_go_by_identifier(tmp_path):
    """All four waiting at once: the lowest identifier among the senders' next frames wins
    each time; each sender's own frames stay in order (a's 0x500 waits behind its 0x700)."""
    with UnixBusHost(wire_cfg(tmp_path / "bus", 10_000, 10_000)) as host:
        a, b, rx = (can.Bus(interface=ub.INTERFACE, channel=host.channel) for _ in range(3))
        try:
            with wire_stopped(host):
                a.send(can.Message(arbitration_id=0x700, data=bytes(64), is_fd=True,
                                   is_extended_id=False))
                a.send(can.Message(arbitration_id=0x500, data=b"a", is_extended_id=False))
                b.send(can.Message(arbitration_id=0x100, data=b"b", is_extended_id=False))
                b.send(can.Message(arbitration_id=0x050, data=b"b", is_extended_id=False))
            got = received(rx, 4)
        finally:
            a.shutdown(), b.shutdown(), rx.shutdown()
    assert [m.arbitration_id for m in got] == [0x100, 0x050, 0x700, 0x500]
    spacing = [y.timestamp - x.timestamp for x, y in zip(got, got[1:])]
    assert spacing == pytest.approx([expected_s(m, 1e4, 1e4) for m in got[1:]], abs=STAMP_TOL_S)


def test_the_sender_hears_its_own_frames_only_when_asked(tmp_path):
    with UnixBusHost(wire_cfg(tmp_path / "bus", 1_000_000, 2_000_000)) as host:
        quiet = can.Bus(interface=ub.INTERFACE, channel=host.channel)
        echo = can.Bus(interface=ub.INTERFACE, channel=host.channel, receive_own_messages=True)
        try:
            quiet.send(can.Message(arbitration_id=1, is_extended_id=False))
            echo.send(can.Message(arbitration_id=2, is_extended_id=False))
            assert quiet.recv(WAIT_S).arbitration_id == 2 and quiet.recv(0.1) is None
            assert [echo.recv(WAIT_S).arbitration_id for _ in range(2)] == [1, 2]
        finally:
            quiet.shutdown(), echo.shutdown()


def test_the_wire_delivers_what_it_holds_before_it_leaves(tmp_path):
    """Three frames of 71 ms each are on the wire when the run ends (SIGTERM): all three reach
    the bus, after their wire time, and the sender may already be gone."""
    with UnixBusHost(wire_cfg(tmp_path / "bus", 10_000, 10_000)) as host:
        rx = can.Bus(interface=ub.INTERFACE, channel=host.channel)
        tx = can.Bus(interface=ub.INTERFACE, channel=host.channel)
        try:
            for i in range(3):
                tx.send(can.Message(arbitration_id=0x10 + i, data=bytes(64), is_fd=True,
                                    is_extended_id=False))
            tx.shutdown()
            host.finish()  # SIGTERM to the wire, then wait for it to exit
            assert host.proc.returncode == 0
            got = [rx.recv(0) for _ in range(4)]
        finally:
            rx.shutdown()
    assert [m.arbitration_id for m in got[:3]] == [0x10, 0x11, 0x12] and got[3] is None


def test_config_starts_the_wire_only_with_emulate_timing(tmp_path):
    plain = BusConfig.from_table(load_hil_config(None, [f"bus.channel={tmp_path / 'a'}"])["bus"])
    with EmbeddedServer.for_bus(plain) as host:
        assert isinstance(host, UnixBusHost) and host.proc is None
    timed = load_hil_config(None, [f"bus.channel={tmp_path / 'b'}", "bus.emulate_timing=true"])
    with EmbeddedServer.for_bus(BusConfig.from_table(timed["bus"])) as host:
        assert ub.WIRE_NODE in ub.node_names(host.channel) and host.proc.poll() is None
    assert ub.node_names(tmp_path / "b") == []


def test_the_hosts_remote_server_is_the_one_for_bus_passes_in(tmp_path):
    bus = BusConfig("embedded", str(tmp_path / "bus"), embedded_server="unix", remote_port=free_port())
    with EmbeddedServer.for_bus(bus) as host:
        assert isinstance(host.remote, EmbeddedServer) and host.remote.kind == "can-remote-unix"
        assert (host.remote.port, host.remote.channel) == (bus.remote_port, bus.channel)
        assert host.remote.proc.poll() is None
    assert host.remote.proc.poll() is not None
    with pytest.raises(ValueError, match="remote_port > 0 needs remote_server"):
        UnixBusHost(bus)


def test_a_wire_killed_at_the_stop_timeout_leaves_no_node_behind(tmp_path, monkeypatch):
    monkeypatch.setattr(unix_wire, "STOP_TIMEOUT_S", 0.5)  # the SIGTERM below cannot be handled
    with UnixBusHost(wire_cfg(tmp_path / "bus", 1_000_000, 2_000_000)) as host:
        host.proc.send_signal(signal.SIGSTOP)
        host.finish()
        assert host.proc.returncode == -signal.SIGKILL
    assert ub.node_names(tmp_path / "bus") == []


def test_hil_makes_and_removes_a_bus_directory_of_its_own():
    cfg = load_hil_config(None)["bus"]
    assert cfg["channel"] == ""
    with EmbeddedServer.for_bus(BusConfig.from_table(cfg)) as host:
        directory = host.channel
        assert ub.prepare_directory(directory).stat().st_mode & 0o777 == 0o700
    assert not __import__("os").path.exists(directory)


def test_wire_command_line_refuses_a_zero_bit_rate(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "bridge.can.unix_wire", str(tmp_path / "bus"),
                           "--emulate-timing", "0", "1"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 2 and "must be > 0" in proc.stderr


def test_remote_port_only_on_the_unix_bus():
    with pytest.raises(ConfigError, match="bus.remote_port: value 5: only the unix bus"):
        load_hil_config(None, ["bus.remote_port=5", "bus.embedded_server=hub"])


def test_a_relative_bus_directory_is_refused():
    with pytest.raises(ConfigError, match="bus.channel: value 'smc_hil' is not an absolute path"):
        load_hil_config(None, ["bus.channel=smc_hil"])


def test_a_node_without_a_directory_is_one_clear_error():
    with pytest.raises(TransportOpenError, match="embedded bus channel is empty: 'smc-hil hil' "
                                                 "makes the unix bus's directory"):
        open_transport(BusConfig.from_table(load_hil_config(None)["bus"]))
